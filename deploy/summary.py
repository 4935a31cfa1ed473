"""``summary.json`` of a run directory, from what the services left in it.

Inputs (all written by the services themselves): ``metrics/<service>.json`` (achieved rates,
CPU, counters; control's latency samples and tracking error; the sim's contacts and goal),
``robot.npz`` (ground truth ``t`` (N,), ``torso_pos`` (N, 3), ``foot_pos`` (N, 3), metres, world
frame, sim clock) and ``obstacles.jsonl`` (every obstacle configuration with its sim time).
A restarted service wrote numbered copies beside them (``metrics/control.1.json``,
``control.1.npz``, ...): every instance is read, nothing of an earlier one is lost.

The ``verdict`` says whether the run succeeded: it fails when the robot fell (control latched
``fallen``), touched an obstacle (any contact), the launcher gave up (a service kept failing,
a critical one died) or, for a run that had to reach its goal, did not reach it.

Tracking error (``tracking``): the torso's xy against the reference control was tracking at
that instant, from control's own record ``control.npz`` (every fresh 1 kHz tick: ``t``,
``torso_pos``, ``ref_pos``, ``status``) when there is one, else from control's metrics: p50,
p99 and max of the distance, the largest per-axis error, and whether it stayed within the
robot's position tube (``tube.position_m``, a per-axis box: the margin that obstacles are
inflated by is the body cover plus this). ``tracking_error_m`` keeps control's own figure.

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
import re
from pathlib import Path
from typing import Any, Optional

import numpy as np

from polyhop.deploy.service import plain_json

__all__ = [
    "summarize",
    "min_clearance_m",
    "load_obstacle_log",
    "tracking_summary",
    "verdict",
    "verdict_line",
    "instances",
    "plot_run",
]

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


def min_clearance_m(
    truth: dict[str, np.ndarray],
    obstacles: list[tuple[float, list]],
    torso_radius_m: float,
    foot_radius_m: float,
) -> Optional[float]:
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


def tracking_summary(
    run_dir: Path, control_metrics: dict[str, Any], tube_position_m: Optional[float]
) -> dict[str, Any]:
    """Robot-vs-reference tracking error of a run (see the module docstring).

    Returns:
        ``{"source", "samples", "p50_m", "p99_m", "max_m", "axis_max_m", "tube_position_m",
        "within_tube"}``; figures a source lacks are None (``within_tube`` too).
    """
    out: dict[str, Any] = {
        "source": None,
        "samples": 0,
        "p50_m": None,
        "p99_m": None,
        "max_m": None,
        "axis_max_m": None,
        "tube_position_m": tube_position_m,
        "within_tube": None,
    }
    errs = []
    for path in instances(Path(run_dir), "control.npz"):  # every control instance's record
        try:
            with np.load(path) as z:
                ok = (z["status"] == 0) & np.all(np.isfinite(z["torso_pos"]), axis=1)
                errs.append(z["torso_pos"][ok, :2] - z["ref_pos"][ok])
        except (OSError, KeyError, ValueError) as e:
            log.warning("summary: cannot read %s: %s", path, e)
    err = np.concatenate(errs) if errs else None
    if err is not None and len(err):
        dist = np.hypot(err[:, 0], err[:, 1])
        out.update(
            source="control.npz",
            samples=int(len(dist)),
            p50_m=float(np.percentile(dist, 50)),
            p99_m=float(np.percentile(dist, 99)),
            max_m=float(dist.max()),
            axis_max_m=float(np.abs(err).max()),
        )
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


_NUMBERED = re.compile(r"^(?P<stem>.+?)(?:\.(?P<n>\d+))?(?P<suffix>\.[a-z0-9]+)$")


def instances(run_dir: Path, name: str) -> list[Path]:
    """``name`` and the numbered files restarted copies wrote beside it (``control.npz``,
    ``control.1.npz``, ...), in instance order; only those that exist."""
    p = Path(run_dir) / name
    m = _NUMBERED.match(p.name)
    stem, suffix = (m.group("stem"), m.group("suffix")) if m else (p.stem, p.suffix)
    found = []
    for f in p.parent.glob(f"{stem}*{suffix}"):
        mm = _NUMBERED.match(f.name)
        if mm and mm.group("stem") == stem and mm.group("suffix") == suffix:
            found.append((int(mm.group("n") or 0), f))
    return [f for _, f in sorted(found)]


def _metrics(run_dir: Path) -> dict[str, list[dict[str, Any]]]:
    """service -> the final reports of each of its instances (instance order)."""
    out: dict[str, list[tuple[int, dict]]] = {}
    for p in (run_dir / "metrics").glob("*.json"):
        m = _NUMBERED.match(p.name)
        if not m:
            continue
        out.setdefault(m.group("stem"), []).append((int(m.group("n") or 0), _read(p)))
    return {k: [d for _, d in sorted(v, key=lambda x: x[0])] for k, v in sorted(out.items())}


def _truth(run_dir: Path) -> dict[str, np.ndarray]:
    """Every sim instance's ``robot.npz``, concatenated in time order."""
    parts: list[dict[str, np.ndarray]] = []
    for f in instances(run_dir, "robot.npz"):
        try:
            with np.load(f) as z:
                parts.append({k: z[k] for k in z.files})
        except (OSError, ValueError) as e:
            log.warning("summary: cannot read %s: %s", f, e)
    if not parts:
        return {}
    keys = set.intersection(*(set(p) for p in parts))
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


def verdict(summary: dict[str, Any], *, stop_at_goal: bool) -> dict[str, Any]:
    """Whether the run succeeded, and every reason it did not.

    A run fails when the robot fell, touched an obstacle, the launcher gave up, did not finish
    (killed) or a critical service died, or (``stop_at_goal``) the goal was not reached.
    """
    failures = []
    if summary.get("fallen"):
        failures.append(f"the robot fell ({summary['fallen']})")
    if summary.get("contacts"):
        failures.append(f"the robot touched obstacles ({summary['contacts']} contacts)")
    if summary.get("launcher_finished") is False:
        failures.append("the launcher did not finish (killed?): the run was cut short")
    if summary.get("gave_up"):  # a critical service that died says so here
        failures.append(f"gave up: {summary['gave_up']}")
    elif summary.get("critical_failure"):
        failures.append(f"critical service {summary['critical_failure']} died")
    if stop_at_goal and not summary.get("goal_reached"):
        failures.append("the goal was not reached")
    return {"ok": not failures, "failures": failures}


def verdict_line(summary: dict[str, Any]) -> str:
    """One line for a person: success or failure, goal, contacts, time, tracking, restarts."""
    v = summary.get("verdict") or {}
    head = "OK" if v.get("ok") else "FAILED (" + "; ".join(v.get("failures", [])) + ")"
    parts = [head, "goal reached" if summary.get("goal_reached") else "goal not reached"]
    if summary.get("time_to_goal_s") is not None:
        plan = summary.get("plan_duration_s")
        parts.append(
            f"time to goal {summary['time_to_goal_s']:.1f} s"
            + (f" (first plan {plan:.1f} s)" if plan is not None else "")
        )
    parts.append(f"{summary.get('contacts') or 0} contacts")
    tr = summary.get("tracking") or {}
    if tr.get("max_m") is not None:
        parts.append(f"worst tracking error {tr['max_m']:.3f} m")
    restarts = sum((summary.get("restarts") or {}).values())
    parts.append(f"{restarts} restarts")
    starved = summary.get("starved") or {}
    if starved:  # the machine was too small for the stack: worth saying in the one line
        parts.append("starved of CPU: " + ", ".join(sorted(starved)))
    return "polyhop up: " + ", ".join(parts)


def summarize(
    run_dir: Path,
    *,
    scenario: Any = None,
    robot: Any = None,
    restarts: Optional[dict[str, int]] = None,
    wall_s: Optional[float] = None,
    extra: Optional[dict] = None,
    stop_at_goal: Optional[bool] = None,
) -> dict[str, Any]:
    """Build (and write) ``run_dir/summary.json``.

    Everything comes from the run directory, so a summary can be rebuilt from it after the
    fact (``polyhop summary RUN_DIR``; the launcher may have been killed): the services' final
    reports of every instance (``metrics/<name>.json``, ``metrics/<name>.<N>.json`` of restarted
    copies), ground truth and control records of every instance, ``launch.json`` and, when the
    launcher lived to write it, ``launcher.json`` (restarts, hangs, why it stopped).

    Args:
        run_dir: the run directory.
        scenario: the :class:`~polyhop.planning.scenario.Scenario` run (name, goal).
        robot: the :class:`~polyhop.robot.RobotConfig` (torso and foot radii).
        restarts: service → number of restarts by the launcher (default: from the files).
        wall_s: wall-clock length of the run.
        extra: more top-level entries (mode, command line, ...).
        stop_at_goal: the run had to reach its goal (default: from ``launch.json``).

    Returns:
        The summary dict (also written to ``summary.json``), with a ``verdict``.
    """
    run_dir = Path(run_dir)
    launch = _read(run_dir / "launch.json")
    launcher = _read(run_dir / "launcher.json")
    by_service = _metrics(run_dir)
    metrics = {k: v[0] for k, v in by_service.items() if v}
    sims = by_service.get("sim", [])
    sim = sims[-1] if sims else {}
    controls = by_service.get("control", [])
    ctl = controls[0] if controls else {}
    truth = _truth(run_dir)
    obstacles: list[tuple[float, list[np.ndarray]]] = []
    for f in instances(run_dir, "obstacles.jsonl"):
        obstacles += load_obstacle_log(f)
    obstacles.sort(key=lambda o: o[0])
    torso_r = robot.body.radius_m if robot is not None else 0.05
    foot_r = robot.leg.foot_radius_m if robot is not None and hasattr(robot, "leg") else 0.02
    lat = ctl.get("latency_ms", {})
    fallen = next((c.get("fallen") for c in controls if c.get("fallen")), None)
    if restarts is None:
        restarts = launcher.get("restarts") or {k: len(v) - 1 for k, v in by_service.items()}
    contacts = sum(int(m.get("contacts", 0)) for m in sims) if sims else None
    logged = _logged_contacts(run_dir)  # written as they happen: also by a sim that was killed
    if logged and (contacts is None or len(sims) < len(instances(run_dir, "obstacles.jsonl"))):
        contacts = max(contacts or 0, logged)
    summary = {
        "scenario": getattr(scenario, "name", None),
        "run_id": launch.get("run_id"),
        "goal": (
            [sim["metrics"]["goal_x"], sim["metrics"]["goal_y"]]
            if "goal_x" in sim.get("metrics", {})
            else list(scenario.goal[:2])
            if scenario is not None
            else None
        ),
        "scenario_goal": list(scenario.goal[:2]) if scenario is not None else None,
        "final_torso_pos": (
            np.asarray(truth["torso_pos"])[-1].tolist() if len(truth.get("torso_pos", [])) else None
        ),
        "goal_reached": bool(sim.get("goal_reached", False)),
        "time_to_goal_s": sim.get("time_to_goal_s"),
        # the first plan's own duration from the start (re-timed, or the graph path's) and the
        # graph path's: the time to goal is the plan's plus start-up and tracking
        "plan_duration_s": _first_planner_metric(by_service, "plan_duration_s"),
        "graph_duration_s": _first_planner_metric(by_service, "graph_duration_s"),
        "contacts": contacts,
        "contact_steps": sum(int(m.get("contact_steps", 0)) for m in sims) if sims else None,
        "min_clearance_m": min_clearance_m(truth, obstacles, torso_r, foot_r),
        "obstacle_changes": max(0, len(obstacles) - 1),
        "fallen": fallen,
        "rates_hz": {
            name: {
                "target": m.get("target_hz"),
                "achieved_median": m.get("achieved_hz_median"),
                "achieved_p1": m.get("achieved_hz_p1"),
            }
            for name, m in metrics.items()
        },
        "cpu_percent": {name: m.get("cpu_percent_mean") for name, m in metrics.items()},
        "latency_obstacle_to_reference_ms": {
            "p50": lat.get("p50"),
            "p99": lat.get("p99"),
            "n": len(ctl.get("latency_samples_ms", [])),
            "stages": ctl.get("latency_stages_ms"),
        },
        "tracking_error_m": ctl.get("tracking_error_m"),
        "tracking": tracking_summary(
            run_dir, ctl, robot.tube.position_m if robot is not None else None
        ),
        "tube_exits": sum(int(c.get("tube_exits", 0)) for c in controls),
        "brakes": _merged_counters(controls, "brakes."),
        "brake_reaction_ms": ctl.get("brake_reaction_ms"),
        "mpc_stops": _merged_counters(by_service.get("mpc", []), "stop."),
        "sim_time_s": sim.get("sim_time_s"),
        "real_time_factor": sim.get("real_time_factor"),
        "restarts": restarts,
        "instances": {k: len(v) for k, v in by_service.items()},
        "hung": launcher.get("hung", {}),
        # overdue but starved of CPU, not killed (the machine was overloaded): episodes
        "starved": launcher.get("starved", {}),
        "restart_to_running_s": launcher.get("restart_to_running_s", {}),
        "exit_codes": {name: [m.get("exit_code") for m in v] for name, v in by_service.items()},
        "stopped_by": launcher.get("stopped_by"),
        "gave_up": launcher.get("gave_up"),
        "critical_failure": launcher.get("critical_failure"),
        "wall_s": wall_s if wall_s is not None else launcher.get("wall_s"),
        "truth_samples": int(len(truth.get("t", []))),
        "recording": "recording.rrd" if (run_dir / "recording.rrd").is_file() else None,
    }
    if launch:
        summary["launcher_finished"] = bool(launcher)
    if not launcher and launch:
        summary["note"] = (
            "rebuilt without launcher.json: the launcher did not finish (killed?); "
            "restarts are counted from the numbered files"
        )
    if extra:
        summary.update(extra)
    goal_needed = bool(launch.get("stop_at_goal")) if stop_at_goal is None else stop_at_goal
    summary["verdict"] = verdict(summary, stop_at_goal=goal_needed)
    summary = plain_json(summary)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _logged_contacts(run_dir: Path) -> int:
    """Contacts the sim logged to ``obstacles.jsonl`` as they happened (every instance)."""
    n = 0
    for f in instances(run_dir, "obstacles.jsonl"):
        for line in f.read_text(errors="replace").splitlines():
            if '"contact"' in line:
                try:
                    n += json.loads(line).get("event") == "contact"
                except ValueError:
                    continue
    return n


def _first_planner_metric(by_service: dict[str, list[dict[str, Any]]], key: str) -> Optional[float]:
    for m in by_service.get("planner", []):  # instances in order: the first that planned
        v = (m.get("metrics") or {}).get(key)
        if v is not None:
            return float(v)
    return None


def _merged_counters(reports: list[dict[str, Any]], prefix: str) -> dict[str, int]:
    """``counters`` entries starting with ``prefix``, summed over instances (prefix removed)."""
    out: dict[str, int] = {}
    for r in reports:
        for k, v in (r.get("counters") or {}).items():
            if k.startswith(prefix):
                out[k[len(prefix) :]] = out.get(k[len(prefix) :], 0) + int(v)
    return out


def _load_paths(run_dir: Path) -> list[dict[str, Any]]:
    """The planner's ``paths.jsonl`` (every instance), in the order written."""
    out = []
    for f in instances(run_dir, "paths.jsonl"):
        for line in f.read_text().splitlines():
            if line.strip():
                try:
                    out.append(json.loads(line))
                except ValueError:  # a line cut short by a killed planner
                    continue
    return out


def plot_run(run_dir: Path, scenario: Any = None, out: Optional[Path] = None) -> Optional[Path]:
    """Draw ``run_dir/run.png``: the obstacles (at the start, and at the end where they moved),
    the first and the last graph path, the reference control tracked and the robot's trail,
    start and goal. Reads only the run directory (also after the fact).

    Returns:
        The picture's path, or None when the run left nothing to draw (no trail, no paths).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from polyhop.planning.bezier import bernstein

    run_dir = Path(run_dir)
    out = Path(out) if out is not None else run_dir / "run.png"
    obstacles: list[tuple[float, list[np.ndarray]]] = []
    for f in instances(run_dir, "obstacles.jsonl") + instances(
        run_dir, "obstacles_perception.jsonl"
    ):
        obstacles += load_obstacle_log(f)
    obstacles.sort(key=lambda o: o[0])
    truth = _truth(run_dir)
    trail = np.asarray(truth.get("torso_pos", np.zeros((0, 3))))[:, :2]
    ref = np.zeros((0, 2))
    for f in instances(run_dir, "control.npz"):
        try:
            with np.load(f) as z:
                r = z["ref_pos"] if "ref_pos" in z.files else np.zeros((0, 2))
                if not len(trail) and "torso_pos" in z.files:  # no sim: control's measured
                    trail = z["torso_pos"][:, :2]
        except (OSError, ValueError, KeyError):
            continue
        ref = np.concatenate([ref, r[np.all(np.isfinite(r), axis=1)]])
    trail = trail[np.all(np.isfinite(trail), axis=1)] if len(trail) else trail
    paths = _load_paths(run_dir)
    if not len(trail) and not paths:
        return None
    s = np.linspace(0.0, 1.0, 16)
    z = bernstein(3, s)

    def curve(doc: dict[str, Any]) -> np.ndarray:
        cp = np.asarray(doc["control_points_m"], dtype=float)  # (S, 4, 2)
        return np.einsum("nj,sjd->snd", z, cp).reshape(-1, 2)

    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    if scenario is not None:
        x0, y0, x1, y1 = scenario.workspace
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, color="0.6", lw=1))
    shown = [(obstacles[0][1], "0.35", "obstacles at the start")] if obstacles else []
    if len(obstacles) > 1:
        shown.append((obstacles[-1][1], "tab:red", "obstacles at the end"))
    for polys, color, label in shown:
        for k, p in enumerate(polys):
            ax.fill(*np.asarray(p).T, color=color, alpha=0.45, lw=0, label=label if not k else None)
    if paths:
        ax.plot(*curve(paths[0]).T, color="tab:blue", lw=1.2, ls="--", label="first plan")
        if len(paths) > 1:
            ax.plot(*curve(paths[-1]).T, color="tab:purple", lw=1.0, ls=":", label="last plan")
    if len(ref):
        ax.plot(*ref[:: max(1, len(ref) // 4000)].T, color="tab:orange", lw=1.0, label="reference")
    if len(trail):
        ax.plot(*trail.T, color="k", lw=1.0, label="robot")
    if scenario is not None:
        ax.plot(*scenario.start[:2], "go", ms=7, label="start")
        ax.plot(*scenario.goal[:2], "r*", ms=11, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{getattr(scenario, 'name', '') or run_dir.name}: {len(paths)} plans")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)
    return out
