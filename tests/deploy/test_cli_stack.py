"""CLI of the running stack: graph, status, goal and service argument handling."""

from __future__ import annotations

import subprocess
import sys

from polyhop.cli import main
from polyhop.deploy.bus import Bus, Inbox, load_profile
from polyhop.deploy.messages import Status
from polyhop.deploy.registry import REPO_ROOT


def _run(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "polyhop.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=REPO_ROOT,
    )


def _wait_until_stepping(profile, service: str, timeout_s: float) -> None:
    """Until ``service``'s heartbeat says its loop runs and has stepped (past configure())."""
    import time

    inbox = Inbox("test")
    with Bus(profile, None) as bus:
        bus.subscribe(inbox, "status", Status, sub="*", timeout_s=5.0)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = inbox.all("status").get(service)
            if st is not None and st.msg.metrics.get("running") == 1.0 and st.msg.rate_hz > 0:
                return
            time.sleep(0.05)
    raise AssertionError(f"{service} did not start stepping within {timeout_s:.0f} s")


def test_graph_check_and_mermaid(capsys) -> None:
    from polyhop.deploy.registry import SERVICES

    assert main(["graph", "--check"]) == 0
    out = capsys.readouterr().out
    assert f"ok ({len(SERVICES)} services" in out  # every registered service is in the graph
    assert main(["graph", "--mermaid", "--mode", "hardware"]) == 0
    assert "perception -- obstacles --> planner" in capsys.readouterr().out


def test_status_and_goal_without_a_stack(tmp_path, make_profile) -> None:
    profile = make_profile(["planner", "sim"]).save(tmp_path / "p.json5")
    r = _run("status", "--zenoh", str(profile), "--wait", "0.3")
    assert r.returncode == 1 and "no service answered" in r.stdout
    assert "--run RUN_DIR" in r.stdout  # the hint for an --isolated run
    r = _run("goal", "1", "2", "--zenoh", str(profile), "--timeout", "0.3")
    assert r.returncode == 1 and "no service answered" in r.stdout
    r = _run("goal", "nan", "2", "--zenoh", str(profile))
    assert r.returncode == 2 and "not_finite" in r.stdout
    r = _run("status", "--run", str(tmp_path))  # not a run directory
    assert r.returncode == 2 and "launch.json" in r.stdout


def test_service_rejects_bad_config(tmp_path) -> None:
    bad = tmp_path / "planner.yaml"
    bad.write_text("rate_hz: 10\nplaner_config: x\n")
    r = _run("service", "planner", "--config", str(bad))
    assert r.returncode == 2 and "planer_config" in r.stderr and "planner_config" in r.stderr
    r = _run("service", "mpc", "--set", "rate_hz=-1")
    assert r.returncode == 2 and "rate_hz" in r.stderr
    r = _run("service", "sim", "--zenoh", "nowhere")
    assert r.returncode == 2 and "zenoh profile 'nowhere' not found" in r.stderr


def test_up_rejects_bad_arguments(tmp_path) -> None:
    r = _run("up", "--scenario", str(tmp_path / "none.yaml"))
    assert r.returncode == 2
    r = _run("up", "--set", "ghost.rate_hz=1", "--run-dir", str(tmp_path / "r"), "--duration", "1")
    assert r.returncode == 2 and "must be SERVICE.key=value" in r.stderr


def test_service_stops_cleanly_on_sigterm(tmp_path, make_profile) -> None:
    import json
    import signal

    profile = make_profile(["viz"]).save(tmp_path / "p.json5")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "service",
            "viz",
            "--zenoh",
            str(profile),
            "--run-dir",
            str(tmp_path / "run"),
            "--duration",
            "60",
        ],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    try:
        _wait_until_stepping(load_profile(profile), "viz", timeout_s=60.0)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    rep = json.loads((tmp_path / "run" / "metrics" / "viz.json").read_text())
    assert rep["exit_code"] == 0 and rep["steps"] > 0
    assert (tmp_path / "run" / "recording.rrd").stat().st_size > 0
