"""``summary.json`` of a run directory, from what the services left in it.

Inputs (all written by the services themselves): ``metrics/<service>.json`` (achieved rates,
CPU, counters; control's latency samples and tracking error; the sim's contacts and goal),
``robot.npz`` (ground truth ``t`` (N,), ``torso_pos`` (N, 3), ``foot_pos`` (N, 3), metres, world
frame, sim clock) and ``obstacles.jsonl`` (every obstacle configuration with its sim time).

Tracking error (``tracking``): the torso's xy against the reference control was tracking at
that instant, from control's own record ``control.npz`` (every fresh 1 kHz tick: ``t``,
``torso_pos``, ``ref_pos``, ``status``) when there is one, else from control's metrics: p50,
p99 and max of the distance, the largest per-axis error, and whether it stayed within the
robot's position tube (``tube.position_m``, a per-axis box: the margin that obstacles are
inflated by is the body radius plus this). ``tracking_error_m`` keeps control's own figure.

Minimum clearance is computed here, offline, from the ground truth: at every truth sample the
signed distance from the torso centre (minus the torso radius) and from the foot centre (minus
the foot radius) to every obstacle polygon in place at that time; the smallest value over the
run. Negative means penetration (MuJoCo's contact list, reported as ``contacts``, is the exact
count).
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path
from typing import Any, Optional

import numpy as np

from polyhop.deploy.service import plain_json

__all__ = ["summarize", "min_clearance_m", "load_obstacle_log", "tracking_summary"]

log = logging.getLogger(__name__)


def load_obstacle_log(path: Path) -> list[tuple[float, list[np.ndarray]]]:
    """``obstacles.jsonl`` as ``[(t_s, [(k, 2) polygons]), ...]`` in time order.

    Each line is ``{"t_s", "wall_ns", "event", "polygons": [...]}`` (every obstacle) or
    ``{"t_s", "wall_ns", "event", "index": i, "polygon": [...]}`` (obstacle ``i`` changed).
    """
    out: list[tuple[float, list[np.ndarray]]] = []
    if not path.is_file():
        return out
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        d = json.loads(line)
        if "polygons" in d:  # a full snapshot
            polys = [np.asarray(p, dtype=float) for p in d["polygons"]]
        elif out and "index" in d:  # one obstacle changed
            polys = list(out[-1][1])
            polys[int(d["index"])] = np.asarray(d["polygon"], dtype=float)
        else:
            continue
        out.append((float(d["t_s"]), polys))
    return out


def _signed_distance(points: np.ndarray, polygons: list[np.ndarray]) -> np.ndarray:
    """``(N,)`` smallest signed distance from each point to any polygon (< 0 inside)."""
    from polyhop.sim.evaluate import polygon_distance

    best = np.full(len(points), np.inf)
    if not len(points):
        return best
    lo, hi = points.min(axis=0) - 2.0, points.max(axis=0) + 2.0
    for poly in polygons:
        pmin, pmax = poly.min(axis=0), poly.max(axis=0)
        if np.any(pmax < lo) or np.any(pmin > hi):
            continue  # far from the whole batch: cannot be the nearest within 2 m
        best = np.minimum(best, polygon_distance(points, poly))
    return best


def min_clearance_m(truth: dict[str, np.ndarray], obstacles: list[tuple[float, list]],
                    torso_radius_m: float, foot_radius_m: float) -> Optional[float]:
    """Smallest body-to-obstacle clearance over the run (see module docstring)."""
    t = truth.get("t")
    if t is None or not len(t) or not obstacles:
        return None
    best = math.inf
    times = [o[0] for o in obstacles] + [math.inf]
    for k, (t0, polys) in enumerate(obstacles):
        sel = (t >= t0) & (t < times[k + 1])
        if k == 0:
            sel |= t < t0
        if not sel.any() or not polys:
            continue
        for key, r in (("torso_pos", torso_radius_m), ("foot_pos", foot_radius_m)):
            if key in truth:
                pts = np.asarray(truth[key], dtype=float)[sel, :2]
                best = min(best, float(_signed_distance(pts, polys).min()) - r)
    return None if math.isinf(best) else best


def tracking_summary(run_dir: Path, control_metrics: dict[str, Any],
                     tube_position_m: Optional[float]) -> dict[str, Any]:
    """Robot-vs-reference tracking error of a run (see the module docstring).

    Returns:
        ``{"source", "samples", "p50_m", "p99_m", "max_m", "axis_max_m", "tube_position_m",
        "within_tube"}``; figures a source lacks are None (``within_tube`` too).
    """
    out: dict[str, Any] = {"source": None, "samples": 0, "p50_m": None, "p99_m": None,
                           "max_m": None, "axis_max_m": None,
                           "tube_position_m": tube_position_m, "within_tube": None}
    path = Path(run_dir) / "control.npz"
    err = None
    if path.is_file():
        try:
            with np.load(path) as z:
                ok = (z["status"] == 0) & np.all(np.isfinite(z["torso_pos"]), axis=1)
                err = z["torso_pos"][ok, :2] - z["ref_pos"][ok]
        except (OSError, KeyError, ValueError) as e:
            log.warning("summary: cannot read %s: %s", path, e)
    if err is not None and len(err):
        dist = np.hypot(err[:, 0], err[:, 1])
        out.update(source="control.npz", samples=int(len(dist)),
                   p50_m=float(np.percentile(dist, 50)), p99_m=float(np.percentile(dist, 99)),
                   max_m=float(dist.max()), axis_max_m=float(np.abs(err).max()))
        if tube_position_m is not None:
            out["within_tube"] = bool(out["axis_max_m"] <= tube_position_m)
        return out
    m = control_metrics.get("tracking_error_m") or {}
    if m:
        out.update(source="metrics", p50_m=m.get("p50"), p99_m=m.get("p99"), max_m=m.get("max"))
        if tube_position_m is not None and out["max_m"] is not None:
            # the distance bounds each axis: within the box if the distance is
            out["within_tube"] = bool(out["max_m"] <= tube_position_m) or None
    return out


def _read(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def summarize(run_dir: Path, *, scenario: Any = None, robot: Any = None,
              restarts: Optional[dict[str, int]] = None, wall_s: Optional[float] = None,
              extra: Optional[dict] = None) -> dict[str, Any]:
    """Build (and write) ``run_dir/summary.json``.

    Args:
        run_dir: the run directory.
        scenario: the :class:`~polyhop.planning.scenario.Scenario` run (name, goal).
        robot: the :class:`~polyhop.robot.RobotConfig` (torso and foot radii).
        restarts: service → number of restarts by the launcher.
        wall_s: wall-clock length of the run.
        extra: more top-level entries (mode, command line, ...).

    Returns:
        The summary dict (also written to ``summary.json``).
    """
    run_dir = Path(run_dir)
    metrics = {p.stem: _read(p) for p in sorted((run_dir / "metrics").glob("*.json"))}
    sim = metrics.get("sim", {})
    ctl = metrics.get("control", {})
    truth: dict[str, np.ndarray] = {}
    if (run_dir / "robot.npz").is_file():
        with np.load(run_dir / "robot.npz") as z:
            truth = {k: z[k] for k in z.files}
    obstacles = load_obstacle_log(run_dir / "obstacles.jsonl")
    torso_r = robot.body.radius_m if robot is not None else 0.05
    foot_r = robot.leg.foot_radius_m if robot is not None and hasattr(robot, "leg") else 0.02
    lat = ctl.get("latency_ms", {})
    summary = {
        "scenario": getattr(scenario, "name", None),
        "goal": ([sim["metrics"]["goal_x"], sim["metrics"]["goal_y"]]
                 if "goal_x" in sim.get("metrics", {}) else
                 list(scenario.goal[:2]) if scenario is not None else None),
        "scenario_goal": list(scenario.goal[:2]) if scenario is not None else None,
        "final_torso_pos": (np.asarray(truth["torso_pos"])[-1].tolist()
                            if len(truth.get("torso_pos", [])) else None),
        "goal_reached": bool(sim.get("goal_reached", False)),
        "time_to_goal_s": sim.get("time_to_goal_s"),
        "contacts": int(sim.get("contacts", 0)) if sim else None,
        "contact_steps": int(sim.get("contact_steps", 0)) if sim else None,
        "min_clearance_m": min_clearance_m(truth, obstacles, torso_r, foot_r),
        "obstacle_changes": max(0, len(obstacles) - 1),
        "rates_hz": {name: {"target": m.get("target_hz"),
                            "achieved_median": m.get("achieved_hz_median"),
                            "achieved_p1": m.get("achieved_hz_p1")}
                     for name, m in metrics.items()},
        "cpu_percent": {name: m.get("cpu_percent_mean") for name, m in metrics.items()},
        "latency_obstacle_to_reference_ms": {"p50": lat.get("p50"), "p99": lat.get("p99"),
                                             "n": len(ctl.get("latency_samples_ms", [])),
                                             "stages": ctl.get("latency_stages_ms")},
        "tracking_error_m": ctl.get("tracking_error_m"),
        "tracking": tracking_summary(
            run_dir, ctl, robot.tube.position_m if robot is not None else None),
        "sim_time_s": sim.get("sim_time_s"),
        "real_time_factor": sim.get("real_time_factor"),
        "restarts": restarts or {},
        "exit_codes": {name: m.get("exit_code") for name, m in metrics.items()},
        "wall_s": wall_s,
        "truth_samples": int(len(truth.get("t", []))),
        "recording": "recording.rrd" if (run_dir / "recording.rrd").is_file() else None,
    }
    if extra:
        summary.update(extra)
    summary = plain_json(summary)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary
