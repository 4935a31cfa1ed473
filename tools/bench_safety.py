"""``polyhop bench safety``: many seeded runs of the stack, each with moving obstacles and one
random fault, and what became of the robot.

Each run is ``polyhop up --mode sim --isolated --stop-at-goal`` as its own process (so that
the launcher itself can be a fault's target), on a seeded scene:

* ``forest``: a random forest on the built-in small forest's field (3.5 x 2.5 m, the same start
  and goal, a few obstacles), planned with its planner config;
* ``maze``: the built-in small maze.

Both get one or two obstacles moved onto the path ahead of the robot at seeded times
(``sim.moves``: a small box parked in a corner, moved 0.5-1 m ahead of the robot onto its
path), and one fault from :data:`FAULTS` at a seeded sim time: SIGKILL or SIGSTOP (a freeze of
seeded length) of a service, an mpc crash loop, the launcher killed, or none (every fault once
per 11 runs, in a seeded order). Per run it records the outcome (exit code, verdict, contacts,
fall), the braking reaction times of control's monitor, restart-to-running times, and the input
bounds actually kept: the commanded tilt against the tracker's clip, the reference's
acceleration against ``amax``, and the commands the robot side had to clip.

Targets: 0 contacts; 0 falls, except where the fault is the controller itself, and then the
run must fail; 0 input-bound violations; restart-to-running <= 1.5 s; braking within 50 ms of
the obstacle's arrival or of the reference's expiry.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from polyhop.progress import progress
from polyhop.resources import resolve_path
from polyhop.signals import process_alive

__all__ = ["bench_safety", "FAULTS", "TARGETS"]

log = logging.getLogger(__name__)

FAULTS = (
    "none",
    "kill:mpc",
    "stop:mpc",
    "crashloop:mpc",
    "kill:planner",
    "stop:planner",
    "kill:control",
    "stop:control",
    "kill:viz",
    "kill:sim",
    "kill:launcher",
)
TARGETS = {
    "contacts": 0,
    "falls_not_from_control": 0,
    "input_bound_violations": 0,
    "restart_to_running_s": 1.5,
    "brake_reaction_ms": 50.0,
}
_SCENES = {
    "forest": ("configs/scenarios/forest-small.yaml", "configs/services/planner-small.yaml"),
    "maze": ("configs/scenarios/maze-small.yaml", "configs/services/planner-maze-small.yaml"),
}


#: The movable obstacle every scene gets: a 0.1 m box parked in a corner, which the moves put
#: onto the path (moving a maze wall instead would drop a 3 m wall across the robot).
_PARKED = {"forest": (0.2, 0.2), "maze": (0.2, 1.8)}
_BOX_HALF_M = 0.05


def _scene(kind: str, seed: int, out: Path) -> tuple[Path, Path, int]:
    """The scenario file written for this run, its planner config and the index of the
    movable box."""
    import dataclasses

    from polyhop.planning import generators
    from polyhop.planning.scenario import load_scenario, save_scenario

    path, planner = (resolve_path(p) for p in _SCENES[kind])
    base = load_scenario(path)
    polys = list(base.obstacles)
    if kind == "forest":  # a seeded forest on the small forest's field and endpoints
        rng = np.random.default_rng(seed)
        sc = generators.forest(
            int(rng.integers(7, 11)),
            seed=seed,
            size_m=3.5,
            radius_m=(0.1, 0.22),
            clearance_m=0.55,
            min_gap_m=0.5,
        )
        w = base.workspace
        polys = [
            p
            for p in sc.obstacles
            if p[:, 0].min() > w[0] + 0.3
            and p[:, 0].max() < w[2] - 0.3
            and p[:, 1].min() > w[1] + 0.3
            and p[:, 1].max() < w[3] - 0.3
            and min(
                np.hypot(*(p.mean(axis=0) - np.asarray(e[:2]))) for e in (base.start, base.goal)
            )
            > 0.6
        ]
    cx, cy = _PARKED[kind]
    h = _BOX_HALF_M
    polys.append(np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]]))
    scen = dataclasses.replace(base, name=f"{base.name}-s{seed}", obstacles=tuple(polys))
    file = out / f"{kind}-s{seed}.yaml"
    save_scenario(scen, file)
    return file, planner, len(polys) - 1


class _Beats:
    """The newest heartbeat of each service of one run (a tool session filtered by run id)."""

    def __init__(self, profile: str, run_id: int) -> None:
        from polyhop.deploy.bus import Bus, load_profile
        from polyhop.deploy.messages import Message, Status

        self.bus = Bus(load_profile(profile), None, run_id=run_id).open()
        self.latest: dict[str, Any] = {}

        def on_status(st: Message, _ns: int) -> None:
            if isinstance(st, Status):  # (subscribed to status only)
                self.latest[st.service] = st

        inbox = self.bus.inbox("bench")
        self.bus.subscribe(
            inbox,
            "status",
            "status",
            sub="*",
            timeout_s=5.0,
            on_message=on_status,
        )

    def running(self, service: str):
        st = self.latest.get(service)
        return st if st is not None and st.metrics.get("running") else None

    def close(self) -> None:
        self.bus.close()


def _inject(
    fault: str, proc: subprocess.Popen, beats: _Beats, freeze_s: float, done: threading.Event
) -> dict[str, Any]:
    """Carry out ``fault`` now; what happened (pids, how long the children outlived a killed
    launcher)."""
    kind, _, target = fault.partition(":")
    out: dict[str, Any] = {}
    if kind == "none":
        return out
    if target == "launcher":
        pids = [st.pid for st in beats.latest.values()]
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        while any(process_alive(p) for p in pids) and time.monotonic() - t0 < 20:
            time.sleep(0.02)
        out["children_gone_s"] = round(time.monotonic() - t0, 3)
        return out
    deadline = time.monotonic() + 30.0  # a low-priority service may still be starting
    st = beats.running(target)
    while st is None and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
        st = beats.running(target)
    if st is None:
        out["skipped"] = f"{target} not running"
        return out
    out["pid"] = st.pid
    if kind == "kill":
        os.kill(st.pid, signal.SIGKILL)
    elif kind == "stop":
        os.kill(st.pid, signal.SIGSTOP)
        done.wait(freeze_s)
        if process_alive(st.pid):
            os.kill(st.pid, signal.SIGCONT)
            out["resumed"] = True
    elif kind == "crashloop":
        killed = set()
        while not done.is_set() and proc.poll() is None:
            hb = beats.latest.get(target)
            if hb is not None and hb.pid not in killed and process_alive(hb.pid):
                os.kill(hb.pid, signal.SIGKILL)
                killed.add(hb.pid)
            time.sleep(0.05)
        out["killed"] = len(killed)
    return out


def _input_bounds(run_dir: Path, robot) -> dict[str, Any]:
    """The input bounds the run kept, from control's records and the robot side's counters."""
    from polyhop.deploy.summary import instances

    tilt_max = robot.tracker.tilt_max_rad
    amax = robot.reference_limits().amax_mps2
    lean, acc = 0.0, 0.0
    for f in instances(run_dir, "control.npz"):
        with np.load(f) as z:
            ok = z["status"] == 0
            if ok.any():
                lean = max(lean, float(np.abs(z["lean"][ok]).max()))
                acc = max(acc, float(np.abs(z["ref_acc"][ok]).max()))
    clipped = 0
    for f in instances(run_dir, "metrics/sim.json"):
        clipped += int(json.loads(f.read_text()).get("robot_side", {}).get("commands_clipped", 0))
    violations = int(lean > tilt_max + 1e-9) + int(acc > amax * (1 + 1e-6)) + int(clipped > 0)
    return {
        "max_lean_rad": lean,
        "tilt_max_rad": tilt_max,
        "max_ref_acc_mps2": acc,
        "amax_mps2": amax,
        "commands_clipped": clipped,
        "violations": violations,
    }


def _one_run(k: int, seed: int, out: Path, duration_s: float, fault: str) -> dict[str, Any]:
    from polyhop.robot import load_robot

    rng = np.random.default_rng(seed)
    kind = ("forest", "maze")[k % 2]
    at = float(rng.uniform(2.0, 5.0))
    freeze = float(rng.uniform(0.5, 6.0))
    scenario, planner, box = _scene(kind, seed, out)
    moves = [
        {
            "t_s": round(float(rng.uniform(2.5, 6.0)), 2),
            "index": box,
            "onto_path_ahead_m": round(float(rng.uniform(0.5, 1.0)), 2),
        }
        for _ in range(int(rng.integers(1, 3)))
    ]
    run_dir = out / f"run{k:03d}-{kind}-{fault.replace(':', '-')}"
    argv = [
        sys.executable,
        "-m",
        "polyhop.cli",
        "up",
        "--mode",
        "sim",
        "--isolated",
        "--stop-at-goal",
        "--duration",
        str(duration_s),
        "--quiet",
        "--scenario",
        str(scenario),
        "--config",
        f"planner={planner}",
        "--run-dir",
        str(run_dir),
        "--set",
        "sim.moves=" + json.dumps(moves).replace('"', ""),
    ]
    row: dict[str, Any] = {
        "run": k,
        "seed": seed,
        "scene": kind,
        "fault": fault,
        "fault_at_s": round(at, 2),
        "moves": moves,
    }
    if fault.startswith("stop:"):
        row["freeze_s"] = round(freeze, 2)
    with open(str(run_dir) + "-up.log", "w") as logf:
        proc = subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT, start_new_session=True)
        beats = None
        done = threading.Event()
        try:
            deadline = time.monotonic() + 120
            while not (run_dir / "launch.json").is_file():
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"polyhop up did not start; see {logf.name}")
                time.sleep(0.1)
            doc = json.loads((run_dir / "launch.json").read_text())
            beats = _Beats(doc["zenoh"], int(doc["run_id"], 16))
            while proc.poll() is None:
                sim = beats.running("sim")
                if sim is not None and sim.metrics.get("sim_time_s", 0.0) >= at:
                    break
                time.sleep(0.05)
            injector = threading.Thread(
                target=lambda: row.update(injected=_inject(fault, proc, beats, freeze, done)),
                daemon=True,
            )
            if proc.poll() is None:
                injector.start()
            rc = proc.wait(timeout=duration_s + 120)
            done.set()
            if injector.is_alive():
                injector.join(25)
        finally:
            done.set()
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(10)
            if beats is not None:
                beats.close()
    if fault == "kill:launcher" or not (run_dir / "summary.json").is_file():
        subprocess.run(
            [sys.executable, "-m", "polyhop.cli", "summary", str(run_dir)],
            capture_output=True,
            timeout=120,
        )
    s = json.loads((run_dir / "summary.json").read_text())
    robot = load_robot()
    ctl_reports = [
        json.loads(f.read_text()) for f in sorted((run_dir / "metrics").glob("control*.json"))
    ]
    brake_ms = [
        x
        for r in ctl_reports
        for v in (r.get("brake_reaction_ms") or {}).values()
        for x in ([v["max"]] if v.get("max") is not None else [])
    ]
    from_control = fault.endswith(":control") or fault == "kill:launcher"
    row.update(
        {
            "exit_code": rc,
            "verdict": s["verdict"],
            "goal_reached": s["goal_reached"],
            "contacts": s["contacts"] or 0,
            "fallen": s["fallen"],
            "fall_from_control_fault": bool(s["fallen"]) and from_control,
            "fall_ok": (not s["fallen"]) or (from_control and not s["verdict"]["ok"]),
            "restarts": s["restarts"],
            "hung": s["hung"],
            "restart_to_running_s": s["restart_to_running_s"],
            "brakes": s["brakes"],
            "brake_reaction_ms_max": max(brake_ms) if brake_ms else None,
            "mpc_stops": s["mpc_stops"],
            "tube_exits": s["tube_exits"],
            "input_bounds": _input_bounds(run_dir, robot),
            "run_dir": str(run_dir),
        }
    )
    return row


def bench_safety(
    out: Path, *, runs: int = 10, seed: int = 0, duration_s: float = 60.0
) -> dict[str, Any]:
    """Run the safety benchmark (module docstring); returns the report."""
    from polyhop.machine import machine_info

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    # every fault once per len(FAULTS) runs, in a seeded order (a draw with replacement left
    # some out of a short bench)
    order = [FAULTS[i] for i in np.random.default_rng(seed).permutation(len(FAULTS))]
    for k in progress(range(runs), "bench safety", unit="run"):
        t0 = time.monotonic()
        row = _one_run(k, seed + k, out, duration_s, order[k % len(order)])
        row["wall_s"] = round(time.monotonic() - t0, 1)
        log.info(
            "bench safety: run %d %s %s: exit %s, %s contacts, fallen %s",
            k,
            row["scene"],
            row["fault"],
            row["exit_code"],
            row["contacts"],
            row["fallen"],
        )
        rows.append(row)
    r2r = [x for r in rows for v in r["restart_to_running_s"].values() for x in v]
    brakes = [r["brake_reaction_ms_max"] for r in rows if r["brake_reaction_ms_max"] is not None]
    gone = [
        r.get("injected", {}).get("children_gone_s")
        for r in rows
        if r.get("injected", {}).get("children_gone_s") is not None
    ]
    agg: dict[str, Any] = {
        "runs": len(rows),
        "contacts": int(sum(r["contacts"] for r in rows)),
        "falls": int(sum(bool(r["fallen"]) for r in rows)),
        "falls_not_from_control": int(
            sum(bool(r["fallen"]) and not r["fall_from_control_fault"] for r in rows)
        ),
        "falls_with_a_passing_run": int(
            sum(bool(r["fallen"]) and r["verdict"]["ok"] for r in rows)
        ),
        "input_bound_violations": int(sum(r["input_bounds"]["violations"] for r in rows)),
        "restart_to_running_s": {
            "n": len(r2r),
            "median": float(np.median(r2r)) if r2r else None,
            "max": max(r2r) if r2r else None,
        },
        "brake_reaction_ms": {
            "n": len(brakes),
            "median": float(np.median(brakes)) if brakes else None,
            "max": max(brakes) if brakes else None,
        },
        "children_gone_after_launcher_kill_s": gone,
        "failed_runs": int(sum(not r["verdict"]["ok"] for r in rows)),
        "goal_reached": int(sum(r["goal_reached"] for r in rows)),
    }
    met = {
        "contacts": agg["contacts"] == 0,
        "falls": agg["falls_not_from_control"] == 0 and agg["falls_with_a_passing_run"] == 0,
        "input_bounds": agg["input_bound_violations"] == 0,
        "restart_to_running": (
            agg["restart_to_running_s"]["max"] is None
            or agg["restart_to_running_s"]["max"] <= TARGETS["restart_to_running_s"]
        ),
        "brake_reaction": (
            agg["brake_reaction_ms"]["max"] is None
            or agg["brake_reaction_ms"]["max"] <= TARGETS["brake_reaction_ms"]
        ),
    }
    return {
        "bench": "safety",
        "machine": machine_info(),
        "seed": seed,
        "targets": TARGETS,
        "aggregate": agg,
        "met": met,
        "runs": rows,
    }
