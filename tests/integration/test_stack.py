"""The running stack end to end: every service a real process, zenoh on loopback, MuJoCo HIL.

Each test runs ``polyhop up --mode sim`` on a small built-in scenario (``configs/scenarios``)
and reads the run directory it leaves behind. Runtime: about 25-35 s per test on 2 cores.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.deploy.registry import REPO_ROOT

pytestmark = pytest.mark.slow

SMALL = ("--config", "planner=configs/services/planner-small.yaml")
SCENARIOS_USED = REPO_ROOT / "configs" / "scenarios"
MAZE = ("--config", "planner=configs/services/planner-maze-small.yaml")


def _check_run_dir(stack) -> dict:
    s = stack.summary()
    run = stack.run_dir
    for name in ("robot.npz", "obstacles.jsonl", "recording.rrd", "summary.json"):
        assert (run / name).is_file(), name
    for svc in ("sim", "control", "planner", "mpc", "viz"):
        assert (run / "logs" / f"{svc}.log").is_file(), svc
        metrics = run / "metrics" / f"{svc}.json"
        assert metrics.is_file(), (f"{svc} wrote no final report (killed?)", _tails(stack, svc))
        m = json.loads(metrics.read_text())
        assert m["exit_code"] == 0, (svc, m["last_error"])
    with np.load(run / "robot.npz") as z:
        t, pos = z["t"], z["torso_pos"]
    assert pos.shape == (len(t), 3) and len(t) > 100
    assert np.median(np.diff(t)) <= 0.01  # ground truth at >= 100 Hz
    assert s["restarts"] == {k: 0 for k in s["restarts"]}
    return s


def _tails(stack, svc: str, n: int = 25) -> str:
    """The last lines of the launcher's output and of one service's log (failure messages)."""
    out = []
    for path in (
        stack.run_dir.parent / f"{stack.run_dir.name}-up.log",
        stack.run_dir / "logs" / f"{svc}.log",
    ):
        lines = path.read_text(errors="replace").splitlines() if path.is_file() else ["(none)"]
        out.append(f"--- {path.name}:\n" + "\n".join(lines[-n:]))
    return "\n".join(out)


def _reached(s: dict, goal_xy, *, tracking_in_tube: bool = True) -> None:
    assert s["goal_reached"], s
    assert s["stopped_by"] == "goal reached"
    assert np.hypot(*(np.array(s["final_torso_pos"][:2]) - goal_xy)) < 0.3
    assert s["contacts"] == 0, s
    assert s["min_clearance_m"] > 0.0
    tr = s["tracking"]
    assert tr["source"] == "control.npz" and tr["samples"] > 1000, tr
    if tracking_in_tube:
        # the robot stayed in its tube around the reference control was tracking, on every
        # 1 kHz tick (issue #5: it ran 0.08-0.24 m ahead): the distance, so also the per-axis
        # box the margin assumes (obstacles are inflated by body radius + tube)
        assert tr["max_m"] <= tr["tube_position_m"], tr
        assert tr["within_tube"], tr


def test_forest_goal_reached_without_contact(stack) -> None:
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL)
    assert st.wait(150) == 0
    s = _check_run_dir(st)
    _reached(s, [3.0, 1.25])
    # lockstep: the loop runs at the sim's pace, which the machine's load sets (280-600 Hz on
    # the loaded 2-core CI machine); this only catches a loop that stalled
    assert s["rates_hz"]["control"]["achieved_median"] > 100
    assert s["rates_hz"]["mpc"]["achieved_median"] > 40


def test_maze_goal_reached_without_contact(stack) -> None:
    st = stack("maze-small.yaml", "--stop-at-goal", *MAZE)
    assert st.wait(150) == 0
    _reached(_check_run_dir(st), [2.5, 1.5])


def test_obstacle_moved_onto_path_forces_replan(stack) -> None:
    st = stack(
        "forest-small.yaml",
        "--stop-at-goal",
        *SMALL,
        "--set",
        "sim.moves=[{t_s: 3.0, onto_path_ahead_m: 1.0}]",
    )
    assert st.wait(150) == 0
    s = _check_run_dir(st)
    _reached(s, [3.0, 1.25])
    assert s["obstacle_changes"] == 1
    lines = (st.run_dir / "obstacles.jsonl").read_text().splitlines()
    assert json.loads(lines[1])["event"].startswith("move")
    # the change reached control through a new plan and a new reference
    assert s["latency_obstacle_to_reference_ms"]["n"] >= 1
    planner = json.loads((st.run_dir / "metrics" / "planner.json").read_text())
    # planned at the start and again for the change (a cut of the moved set, not a reuse)
    c = planner["counters"]
    assert c.get("plans.ok", 0) >= 2, c
    assert c.get("cuts.full", 0) + c.get("cuts.incremental", 0) >= 2, c


def test_new_goal_mid_run_is_followed(stack) -> None:
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL)
    st.wait_for_sim_time(3.0)
    # a goal inside the central block: rejected with the reason, the old goal kept
    no = st.heartbeats().goal(1.75, 1.25)
    assert not no.goal_accepted and no.status == "goal_in_collision", no.message
    assert "keeping goal (3.00, 1.25)" in no.message
    # (polyhop status and polyhop goal as processes: test_faults.py, against a run that does
    # not end at its goal while they start on a busy machine)
    yes = st.heartbeats().goal(0.5, 0.6)
    assert yes.goal_accepted and yes.status == "ok", yes.message
    assert st.wait(150) == 0
    s = _check_run_dir(st)
    assert s["goal"] == [0.5, 0.6]
    # Held to the tube since the planner keeps the tracked motion for lead_s before a new path
    # leaves it: without that, the new goal turned the reference round at once and the hopper,
    # which changes speed only in stance, overshot by about a hop at speed (0.03-0.078 m).
    _reached(s, [0.5, 0.6])


def test_the_stack_runs_on_an_authenticated_bus(stack, tmp_path) -> None:
    """Every link mutual TLS with per-key access rules (the multihost profile's setting) on
    loopback: the stack reaches a goal sent by the operator's tool is followed."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    import zenoh

    from polyhop.cli import main
    from polyhop.deploy.bus import load_profile

    cfg = zenoh.Config.from_json5(load_profile("local").text)
    listen = {
        n: [f"tls/127.0.0.1:{7600 + i}"]
        for i, n in enumerate(("sim", "control", "planner", "mpc", "viz", "perception"))
    }
    cfg.insert_json5(
        "metadata",
        json.dumps({"polyhop": {"tls": {"dir": str(tmp_path / "tls")}, "listen": listen}}),
    )
    profile = tmp_path / "secure.json5"
    profile.write_text(str(cfg))
    assert main(["bus", "keygen", str(tmp_path / "tls"), "--zenoh", str(profile)]) == 0
    st = stack("forest-small.yaml", "--stop-at-goal", *SMALL, "--zenoh", str(profile))
    st.wait_for_sim_time(2.0)
    assert load_profile(st.profile).tls_dir == tmp_path / "tls"  # the run's copy keeps TLS
    yes = st.heartbeats().goal(3.2, 1.6)
    assert yes.goal_accepted and yes.status == "ok", yes.message
    assert st.wait(150) == 0
    _reached(_check_run_dir(st), [3.2, 1.6])
