"""Process priorities of the stack services: graph ``sched`` → launcher → ``polyhop service``
→ every thread of the process."""

from __future__ import annotations

import copy
import subprocess
import sys

import pytest
import yaml

from polyhop.deploy.graph import GRAPH_PATH, GraphError, load_graph
from polyhop.deploy.launcher import Launcher, LaunchOptions
from polyhop.priority import Priority, apply_process_priority


@pytest.mark.parametrize(
    "kw",
    [
        {"nice": 20},
        {"nice": -21},
        {"nice": 1.5},
        {"nice": True},
        {"rt_priority": 0},
        {"rt_priority": 100},
        {"rt_priority": "high"},
    ],
)
def test_out_of_range_priorities_are_rejected(kw) -> None:
    with pytest.raises(ValueError, match="nice|rt_priority"):
        Priority(**kw)


def test_argv() -> None:
    assert Priority().argv() == [] and Priority().default
    assert Priority(nice=10).argv() == ["--nice", "10"]
    assert Priority(rt_priority=30).argv() == ["--rt-priority", "30"]


def test_every_thread_gets_the_nice_value_new_threads_inherit_it() -> None:
    # a subprocess: an unprivileged process cannot take a positive nice value back
    code = """
import os, threading
from polyhop.priority import Priority, apply_process_priority
ready, go = threading.Event(), threading.Event()
ids = {}
def early():
    ids["early"] = threading.get_native_id(); ready.set(); go.wait()
t = threading.Thread(target=early); t.start(); ready.wait()
assert apply_process_priority(Priority(nice=7)) is None
def late():
    ids["late"] = os.getpriority(os.PRIO_PROCESS, 0)  # 0: the calling thread
t2 = threading.Thread(target=late); t2.start(); t2.join()
print(os.getpriority(os.PRIO_PROCESS, 0), os.getpriority(os.PRIO_PROCESS, ids["early"]),
      ids["late"])
go.set(); t.join()
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout.split()
    assert sorted(out) == ["7", "7", "7"]


def test_refusal_is_reported_not_raised(monkeypatch) -> None:
    import os

    def refuse(*_):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    msg = apply_process_priority(Priority(rt_priority=20))
    assert (
        msg is not None
        and "SCHED_FIFO priority 20 refused for" in msg
        and "keep the priority they had" in msg
    )
    assert apply_process_priority(Priority()) is None


def _write(tmp_path, doc):
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


def test_graph_sched_is_strict_and_reaches_the_service_argv(tmp_path) -> None:
    doc = yaml.safe_load(GRAPH_PATH.read_text())
    g = load_graph()
    # the shipped graph: the event chain before the visualiser (docs/deploy.md)
    chain = [
        g.services[n].priority.rt_priority
        for n in ("planner", "mpc", "control", "sim", "perception")
    ]
    assert all(p is not None for p in chain) and chain == sorted(chain, reverse=True)
    # the visualiser (and the recorder and the bridge) at the lowest FIFO priority: below
    # every service of the chain, above normal processes
    assert g.services["viz"].priority.rt_priority == 1 < min(chain)
    launcher = Launcher(
        g, LaunchOptions(mode="sim", scenario=tmp_path / "s.yaml", run_dir=tmp_path / "run")
    )
    viz = launcher.argv(g.services["viz"], [])
    assert viz[viz.index("--rt-priority") + 1] == "1" and "--nice" not in viz
    mpc = launcher.argv(g.services["mpc"], [])
    assert mpc[mpc.index("--rt-priority") + 1] == str(g.services["mpc"].priority.rt_priority)
    d = copy.deepcopy(doc)
    d["services"]["viz"]["sched"] = {"nice": 10}
    viz = Launcher(
        load_graph(_write(tmp_path, d)),
        LaunchOptions(mode="sim", scenario=tmp_path / "s.yaml", run_dir=tmp_path / "run"),
    ).argv(load_graph(_write(tmp_path, d)).services["viz"], [])
    assert viz[viz.index("--nice") + 1] == "10"
    for bad, match in (
        ({"nice": 5, "rt_priority": 10}, "either nice or rt_priority"),
        ({"niceness": 5}, "unknown key 'niceness'.*did you mean 'nice'"),
        ({"rt_priority": 120}, "sched: rt_priority must be an integer in 1..99"),
    ):
        d = copy.deepcopy(doc)
        d["services"]["viz"]["sched"] = bad
        with pytest.raises(GraphError, match=match):
            load_graph(_write(tmp_path, d))


def test_service_cli_rejects_a_bad_priority() -> None:
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "service", "viz", "--nice", "40"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "nice must be an integer in -20..19, got 40" in r.stderr


def test_heartbeat_and_status_say_what_took_effect() -> None:
    """``polyhop status`` shows each service's scheduling as it is, from the heartbeat."""
    from polyhop.commands.status import format_status
    from polyhop.deploy.messages import Status
    from polyhop.priority import current_priority, describe

    code = """
import os
from polyhop.priority import Priority, apply_process_priority, current_priority
apply_process_priority(Priority(nice=4))
print(current_priority())
"""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout
    assert "'sched_nice': 4.0" in out and "'sched_fifo': 0.0" in out
    assert describe({"sched_fifo": 30.0, "sched_nice": 0.0}) == "fifo 30"
    assert describe({"sched_nice": 10.0}) == "nice 10" and describe({}) == ""
    here = current_priority()
    st = Status(
        service="viz",
        health="ok",
        rate_hz=10.0,
        target_hz=10.0,
        metrics={"sched_nice": 10.0, "sched_fifo": 0.0},
    )
    assert " nice 10 " in format_status(st)
    assert " normal " in format_status(Status(service="viz", health="ok"))
    assert set(here) == {"sched_fifo", "sched_nice"}


def test_sched_on_a_foreign_command_is_a_graph_problem_and_children_get_one_blas_thread(
    tmp_path, monkeypatch
) -> None:
    import threading

    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        monkeypatch.delenv(k, raising=False)

    from polyhop.deploy.graph import check_graph
    from polyhop.deploy.launcher import LaunchError, _Child

    code = (
        "import os; print(os.environ.get('OPENBLAS_NUM_THREADS'), "
        "os.environ.get('OMP_NUM_THREADS'))"
    )
    doc = {
        "version": 1,
        "robot": "archer",
        "zenoh": "local",
        "services": {
            "other": {
                "command": [sys.executable, "-c", code],
                "modes": ["sim"],
                "sched": {"rt_priority": 10},
                "restart": {"policy": "never"},
            }
        },
    }
    g = load_graph(_write(tmp_path, doc))
    assert any(
        "sched applies to polyhop commands only" in p for p in check_graph(g, check_configs=False)
    )
    with pytest.raises(LaunchError, match="sched applies to polyhop commands only"):
        Launcher(g, LaunchOptions(mode="sim", run_dir=tmp_path / "run", quiet=True)).run()
    (tmp_path / "logs").mkdir()
    child = _Child(
        g.services["other"],
        [sys.executable, "-c", code],
        tmp_path / "logs" / "o.log",
        None,
        threading.Lock(),
    )
    child.start()
    child.proc.wait(30)
    child._reader.join(10)
    assert (tmp_path / "logs" / "o.log").read_text().split() == ["1", "1"]
    # a normal-priority service: numpy's BLAS pool off too, OpenMP (torch) left alone
    import dataclasses

    from polyhop.priority import Priority

    spec = dataclasses.replace(g.services["other"], priority=Priority(nice=5))
    child = _Child(
        spec, [sys.executable, "-c", code], tmp_path / "logs" / "n.log", None, threading.Lock()
    )
    child.start()
    child.proc.wait(30)
    child._reader.join(10)
    assert (tmp_path / "logs" / "n.log").read_text().split() == ["1", "None"]
