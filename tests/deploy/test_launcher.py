"""Launcher: supervision (restart with back-off, give up), stop, log files, with stand-in
processes instead of the real services."""

from __future__ import annotations

import sys
import threading
import time

import yaml

from polyhop.deploy.graph import load_graph
from polyhop.deploy.launcher import Launcher, LaunchOptions

PY = sys.executable
SLEEP = "import time; print('hello from child', flush=True); time.sleep(60)"


def _graph(tmp_path, services: dict):
    doc = {"version": 1, "robot": "archer", "zenoh": "local", "services": {}}
    for name, (code, restart) in services.items():
        doc["services"][name] = {"command": [PY, "-c", code], "modes": ["sim"], "restart": restart}
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    return load_graph(p)


def _opts(tmp_path, **kw) -> LaunchOptions:
    return LaunchOptions(run_dir=tmp_path / "run", quiet=True, stop_timeout_s=3.0, **kw)


def test_crashing_service_is_restarted_then_given_up(tmp_path) -> None:
    g = _graph(
        tmp_path,
        {
            "crash": (
                "import sys; print('dying'); sys.exit(3)",
                {"max_restarts": 2, "backoff_s": 0.05},
            ),
            "steady": (SLEEP, {}),
        },
    )
    launcher = Launcher(g, _opts(tmp_path, duration_s=20))
    t0 = time.monotonic()
    assert launcher.run() == 1
    assert time.monotonic() - t0 < 10
    assert launcher.restarts == {"crash": 2, "steady": 0}
    assert "service crash failed (exit 3) and was restarted 2 times" in launcher.gave_up
    assert all(c.poll() is not None for c in launcher.children)  # the steady one was stopped
    log = (tmp_path / "run" / "logs" / "crash.log").read_text()
    assert log.count("dying") == 3 and "--- restart 2 ---" in log


def test_restart_recovers_and_stop_ends_everything(tmp_path) -> None:
    marker = tmp_path / "once"
    flaky = (
        f"import pathlib, sys, time; m = pathlib.Path({str(marker)!r})\n"
        f"if not m.exists(): m.touch(); sys.exit(1)\n"
        f"print('second life', flush=True); time.sleep(60)"
    )
    g = _graph(
        tmp_path, {"flaky": (flaky, {"max_restarts": 3, "backoff_s": 0.05}), "steady": (SLEEP, {})}
    )
    launcher = Launcher(g, _opts(tmp_path))
    result = []
    th = threading.Thread(target=lambda: result.append(launcher.run()))
    th.start()
    deadline = time.monotonic() + 10
    log = tmp_path / "run" / "logs" / "flaky.log"
    while time.monotonic() < deadline and not (log.exists() and "second life" in log.read_text()):
        time.sleep(0.05)
    launcher.stop("test")
    th.join(timeout=15)
    assert result == [0] and launcher.stopped_by == "test"
    assert launcher.restarts["flaky"] == 1
    assert all(c.poll() is not None for c in launcher.children)
    assert "hello from child" in (tmp_path / "run" / "logs" / "steady.log").read_text()
    assert (tmp_path / "run" / "launch.json").is_file()


def test_duration_stops_the_run(tmp_path) -> None:
    g = _graph(tmp_path, {"steady": (SLEEP, {})})
    launcher = Launcher(g, _opts(tmp_path, duration_s=0.5))
    assert launcher.run() == 0
    assert launcher.stopped_by == "duration 0.5 s" and launcher.wall_s < 6


def test_a_configuration_error_is_not_restarted(tmp_path) -> None:
    """exit 2 from a polyhop service (bad arguments or config) fails the same on every try: the
    launcher gives up at once, with the reason from the service's log."""
    import os

    from polyhop.deploy.graph import load_graph

    doc = {
        "version": 1,
        "robot": "archer",
        "zenoh": "local",
        "services": {
            "planner": {
                "command": ["polyhop", "service", "planner"],
                "modes": ["sim"],
                "config": "configs/services/planner.yaml",
                "scenario": False,
                "restart": {"max_restarts": 3, "backoff_s": 0.05},
            }
        },
    }
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    launcher = Launcher(load_graph(p), _opts(tmp_path, duration_s=60, isolated=True))
    t0 = time.monotonic()
    assert launcher.run() == 2  # `up` exits with it
    assert launcher.restarts == {"planner": 0}
    assert "configuration error (exit 2)" in launcher.gave_up
    assert "needs --scenario" in launcher.gave_up and "not restarted" in launcher.gave_up
    assert time.monotonic() - t0 < 50
    assert os.path.exists(tmp_path / "run" / "logs" / "planner.log")


def test_wait_running_holds_the_next_start_until_its_limit_or_the_exit(tmp_path, caplog) -> None:
    """``wait_running_s``: the services after it start once it runs; a stand-in that never
    says so holds them for the limit (then they start, with a warning), and one that exits
    holds them no longer."""
    doc = {"version": 1, "robot": "archer", "zenoh": "local", "services": {}}
    for name, code, wait in (
        ("first", SLEEP, 1.0),  # no heartbeat: never "running"
        ("quitter", "import sys; sys.exit(0)", 30.0),  # exits at once: no 30 s wait
        ("last", SLEEP, 0.0),
    ):
        doc["services"][name] = {
            "command": [PY, "-c", code],
            "modes": ["sim"],
            "restart": {"policy": "never"},
            "wait_running_s": wait,
        }
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    g = load_graph(p)
    assert g.services["first"].wait_running_s == 1.0 and g.services["last"].wait_running_s == 0
    launcher = Launcher(g, _opts(tmp_path, duration_s=3.0))
    with caplog.at_level("WARNING", logger="polyhop.deploy.launcher"):
        launcher.run()
    first, quitter, last = launcher.children
    assert quitter.started_at - first.started_at >= 1.0  # held for the limit
    assert last.started_at - quitter.started_at < 10.0  # not for the quitter's 30 s
    assert "first is not running 1 s after its start: starting the others" in caplog.text


def test_wait_running_must_be_a_number(tmp_path) -> None:
    import pytest

    from polyhop.deploy.graph import GraphError

    doc = {"version": 1, "robot": "archer", "zenoh": "local", "services": {}}
    doc["services"]["x"] = {"command": [PY, "-c", SLEEP], "modes": ["sim"], "wait_running_s": "5"}
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(GraphError, match="services.x.wait_running_s: must be a number"):
        load_graph(p)


def test_starved_is_told_from_hung_by_the_run_queue_and_the_cpu_it_got() -> None:
    """Overdue and runnable most of the time but given almost no CPU: starved (killing it would
    not give it a CPU); sleeping (a deadlock) or busy (a loop that spins): hung."""
    from polyhop.deploy.launcher import starved

    def run(runnable: bool, share: float, n: int = 31) -> list:
        return [(0.5 * k, runnable, share * 0.5 * k) for k in range(n)]

    assert starved(run(True, 0.02), 15.0, 15.0) == (1.0, 0.02)  # waited, got 2 % of a core
    assert starved(run(False, 0.0), 15.0, 15.0) is None  # asleep: deadlocked
    assert starved(run(True, 0.9), 15.0, 15.0) is None  # busy: a loop that never steps
    assert starved(run(True, 0.02, n=3), 1.0, 15.0) is None  # too few samples to tell
    half = [(t, k % 2 == 0, c) for k, (t, _, c) in enumerate(run(True, 0.05))]
    assert starved(half, 15.0, 15.0) is not None  # runnable in half the samples is enough


def test_a_process_sample_reads_its_state_and_cpu() -> None:
    import os
    import subprocess

    from polyhop.deploy.launcher import _proc_sample

    if not os.path.exists("/proc/self/stat"):
        import pytest

        pytest.skip("no /proc")
    spin = subprocess.Popen([PY, "-c", "import time\nt=time.time()\nwhile time.time()-t<3: pass"])
    sleep = subprocess.Popen([PY, "-c", "import time; time.sleep(3)"])
    try:
        time.sleep(1.0)
        runnable, cpu = _proc_sample(spin.pid)
        assert runnable and cpu > 0.0  # computing: running or waiting for a CPU (state R)
        assert _proc_sample(sleep.pid)[0] is False  # asleep: S
    finally:
        spin.kill()
        sleep.kill()
        spin.wait()
        sleep.wait()
    assert _proc_sample(spin.pid) is None  # gone
