"""Faults injected into the running stack from outside, as a reliability engineer would.

Every test runs ``polyhop up --mode sim`` (real processes, zenoh, the MuJoCo robot) on the
small forest, injects one fault (SIGKILL, SIGSTOP, a crash loop, a killed launcher, a second
stack), often with an obstacle moved onto the path while the fault lasts, and checks the run's
outcome: zero contacts, or a run that fails loudly (exit 1 and a verdict that says why).
The figures of many such runs are ``polyhop bench safety`` (docs/reliability.md).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from polyhop.deploy.registry import REPO_ROOT
from polyhop.signals import process_alive

pytestmark = pytest.mark.slow

SMALL = ("--config", "planner=configs/services/planner-small.yaml")
MOVE = "sim.moves=[{t_s: 3.5, onto_path_ahead_m: 0.6}]"  # an obstacle onto the path ahead


def test_frozen_mpc_with_an_obstacle_moved_onto_the_path(stack) -> None:
    """The mpc frozen (SIGSTOP) while an obstacle lands on the path: control's monitor brakes
    on its own obstacles, the launcher kills the silent mpc and restarts it, the robot goes on
    to the goal. Before: 3-9 contacts and exit 0."""
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL, "--set", MOVE)
    st.wait_for_sim_time(2.5)
    pid = st.signal("mpc", signal.SIGSTOP)
    time.sleep(6.0)
    if process_alive(pid):
        os.kill(pid, signal.SIGCONT)
    assert st.wait(150) == 0, st.summary()["verdict"]
    s = st.summary()
    assert s["contacts"] == 0 and s["verdict"]["ok"], s["verdict"]
    assert s["hung"].get("mpc") == 1 and s["restarts"]["mpc"] == 1
    assert s["brakes"].get("collision", 0) + s["brakes"].get("expired", 0) >= 1, s["brakes"]
    assert s["goal_reached"]
    # the restarted copy wrote numbered files (the killed one could write nothing)
    assert (st.run_dir / "metrics" / "mpc.1.json").is_file()
    assert (st.run_dir / "logs" / "mpc.log").read_text().count("--- restart 1 ---") == 1


def test_mpc_crash_loop_with_an_obstacle_moved_onto_the_path(stack) -> None:
    """Every mpc is killed as soon as it runs: the launcher gives up after its restarts and
    the run fails loudly; meanwhile control brakes for the moved obstacle: no contact."""
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL, "--set", MOVE)
    st.wait_for_sim_time(2.5)
    beats = st.heartbeats()
    done = threading.Event()

    def killer() -> None:
        killed = set()
        while not done.is_set() and st.proc.poll() is None:
            hb = beats.latest.get("mpc")
            if hb is not None and hb.pid not in killed and process_alive(hb.pid):
                os.kill(hb.pid, signal.SIGKILL)
                killed.add(hb.pid)
            time.sleep(0.05)

    t = threading.Thread(target=killer, daemon=True)
    t.start()
    rc = st.wait(150)
    done.set()
    s = st.summary()
    assert rc == 1 and not s["verdict"]["ok"]
    assert "mpc" in s["gave_up"] and any("gave up" in f for f in s["verdict"]["failures"])
    assert s["contacts"] == 0, s
    assert s["fallen"] is None


def test_killed_control_in_lockstep_resumes_from_the_live_state(stack) -> None:
    """Control killed just before an obstacle lands on the path: the restarted controller
    resumes from the robot's live state (lockstep: the robot waited) and its monitor and the
    mpc's gate keep it clear."""
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL, "--set", MOVE)
    st.wait_for_sim_time(3.0)
    st.signal("control", signal.SIGKILL)
    assert st.wait(150) == 0
    s = st.summary()
    assert s["verdict"]["ok"] and s["goal_reached"] and s["contacts"] == 0
    assert s["restarts"]["control"] == 1
    assert len(s["restart_to_running_s"]["control"]) == 1
    # the restarted copy's record is its own file; the summary's tracking read every record
    assert (st.run_dir / "control.1.npz").is_file()
    assert (st.run_dir / "metrics" / "control.1.json").is_file()
    assert s["tracking"]["samples"] > 1000


def test_frozen_control_in_real_time_is_a_fall_and_a_failed_run(stack) -> None:
    """The robot does not wait for a frozen controller in real time: the launcher kills the
    silent control after its liveness limit (2 s) and restarts it; by then the robot lies on the
    floor, which the new controller sees and reports (fallen, safe mode, never ok again), and
    the run fails. Before: the restarted controller said "ok" for 31 s, exit 0."""
    st = stack(
        "forest-small.yaml", "--stop-at-goal", *SMALL, "--set", "sim.sync=realtime", duration_s=30.0
    )
    st.wait_for_sim_time(3.0)
    st.signal("control", signal.SIGSTOP)
    rc = st.wait(120)
    s = st.summary()
    assert rc == 1 and s["fallen"], s
    assert any("fell" in f for f in s["verdict"]["failures"])
    assert s["hung"].get("control") == 1 and s["restarts"]["control"] == 1


def test_killed_sim_stops_and_fails_the_run(stack) -> None:
    """The sim holds the robot's physical state: it is not restarted at the start with the
    clock at 0 (before: the controller chased the old reference and the robot fell, exit 0)."""
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL)
    st.wait_for_sim_time(3.0)
    st.signal("sim", signal.SIGKILL)
    rc = st.wait(120)
    s = st.summary()
    assert rc == 1 and s["critical_failure"] == "sim"
    assert s["restarts"]["sim"] == 0 and "sim" in s["gave_up"]


def test_a_second_stack_on_the_same_ports_is_refused(stack) -> None:
    # (stopped at teardown: its wall-clock duration only has to outlast the test, which on a
    # loaded CI machine took more than 90 s)
    first = stack("forest-small.yaml", *SMALL, duration_s=400.0, isolated=False)
    first.wait_for_sim_time(1.0)
    second = stack("forest-small.yaml", *SMALL, duration_s=10.0, isolated=False)
    assert second.wait(60) == 2
    text = (second.run_dir.parent / f"{second.run_dir.name}-up.log").read_text()
    assert "another process holds ports" in text and "--isolated" in text
    assert not (second.run_dir / "summary.json").exists()
    # on the default profile only the first run answers
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "status", "--wait", "5"],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=60,
    )
    assert r.returncode == 0 and r.stdout.count("run ") == 1, r.stdout
    assert first.wait_for_launch()["run_id"] in r.stdout
    # polyhop goal finds the run and reports the planner's verdict (this run does not end at
    # its goal: a slow tool on a busy machine still gets its answer)
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "goal", "1.75", "1.25", "--timeout", "40"],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=60,
    )
    assert r.returncode == 3 and "rejected" in r.stdout, r.stdout + r.stderr
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "goal", "0.5", "0.6", "--timeout", "40"],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=60,
    )
    assert r.returncode == 0 and "taken" in r.stdout, r.stdout + r.stderr
    first.stop()


def test_a_killed_launcher_takes_its_services_with_it(stack) -> None:
    st = stack("forest-small.yaml", *SMALL)
    st.wait_for_sim_time(2.0)
    pids = [st.heartbeats().wait(n).pid for n in ("sim", "control", "planner", "mpc", "viz")]
    os.kill(st.proc.pid, signal.SIGKILL)
    st.proc.wait(10)
    t0 = time.monotonic()
    while any(process_alive(p) for p in pids) and time.monotonic() - t0 < 10:
        time.sleep(0.02)
    gone = time.monotonic() - t0
    assert not any(process_alive(p) for p in pids), "services outlived their launcher"
    assert gone < 3.0, gone  # the target is 1 s; bench safety reports the figure
    # every service wrote its report on the way out, so the summary can be rebuilt
    for name in ("sim", "control", "planner", "mpc", "viz"):
        assert (st.run_dir / "metrics" / f"{name}.json").is_file(), name
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "summary", str(st.run_dir)],
        capture_output=True,
        text=True,
        cwd=REPO_ROOT,
        timeout=60,
    )
    assert r.returncode == 1 and "polyhop summary:" in r.stdout, r.stdout + r.stderr
    s = st.summary()
    assert "note" in s and s["contacts"] == 0
    assert any("launcher did not finish" in f for f in s["verdict"]["failures"])
