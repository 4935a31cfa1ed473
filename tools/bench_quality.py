"""``polyhop bench quality``: plan length, duration and online time on shared scenarios, every
trajectory judged by :mod:`polyhop.tools.judge` (not by the planner's own checks).

The scenarios are the paper's maze (20 x 30 cells), Moving AI maps (the two in
``tests/data/movingai``, two long problems each), 50-box 10 m fields (5 seeds) and a
200-obstacle forest, all at the comparison limits ``|v_i| <= 0.5 m/s``, ``|a_i| <= 1 m/s²``,
margin 0.1 m (``LIMITS``): a point-mass study, above the robot's own speed and below its margin
(:func:`polyhop.planning.limits.resolve_limits` with ``point_mass``; the report says
``"point_mass": true``). Online time is the whole ``Planner.plan`` call (cut, search,
re-timing; median of ``repeats``) and is reported apart from the preprocessing (graph build or
cache load, planner construction).

Peers (:mod:`polyhop.tools.bench_peers`: Drake's GCS, fastpathplanning, OMPL's BIT*) run on
the same scenario, limits and margin, each in a child process with a solve time limit; the
box-based two plan through one shared :func:`~polyhop.tools.free_boxes.free_boxes`
decomposition. Every peer trajectory goes through the same :func:`judge` call as polyhop's. A
peer that is not installed is reported ``skipped: <module> is not installed`` (not left out).
Per scenario, ``targets`` compares polyhop with them: its duration against GCS's, its length
against 1.02 x the shortest peer length (only peers whose trajectory passed the judge count; with
none the target reads "no peer answer").
"""

from __future__ import annotations

import importlib.metadata
import logging
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from polyhop.config import load_config
from polyhop.machine import machine_info
from polyhop.planning import generators
from polyhop.planning.limits import resolve_limits
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.scenario import Limits, Scenario
from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot
from polyhop.tools import bench_peers
from polyhop.tools.free_boxes import FreeBoxes, free_boxes
from polyhop.tools.judge import judge

__all__ = [
    "LIMITS",
    "SCENARIOS",
    "bench_quality",
    "unknown_scenarios",
    "TARGET_ONLINE_MS",
    "TARGET_LENGTH_RATIO",
    "select_peers",
    "peer_time_limits",
    "bench_peers_on",
]

log = logging.getLogger(__name__)

#: the comparison limits (per axis), as in the peers' published set-ups
LIMITS = Limits(vmax_mps=0.5, amax_mps2=1.0, margin_m=0.1)
TARGET_ONLINE_MS = 50.0  # median whole online plan on the maze and the 500-obstacle forest
TARGET_LENGTH_RATIO = 1.02  # polyhop's length <= this x the shortest peer length
#: free-box grid resolution per scenario (default: free_boxes' own, margin / 2 = 0.05 m); the
#: forests at 0.05 m give 2,100 / 5,100 boxes, which neither box-based peer solves in its limit
BOX_RESOLUTION_M: dict[str, float] = {"forest-200": 0.1, "forest-500": 0.1}
_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "movingai"


def _movingai(stem: str, scen: str, cell_m: float, rank: int) -> Callable[[], Scenario]:
    def make() -> Scenario:
        rows = generators.read_movingai_scen(_DATA / scen)
        order = np.argsort([-r.optimal_length for r in rows], kind="stable")
        return generators.from_movingai(
            _DATA / stem, _DATA / scen, row=int(order[rank]), cell_m=cell_m, limits=LIMITS
        )

    return make


#: name -> (scenario factory, planner config file)
SCENARIOS: dict[str, tuple[Callable[[], Scenario], str]] = {
    "maze-20x30": (lambda: generators.maze(20, 30, seed=0, limits=LIMITS), "maze.yaml"),
    "forest-200": (lambda: generators.forest(200, seed=0, limits=LIMITS), "forest.yaml"),
    "forest-500": (lambda: generators.forest(500, seed=0, limits=LIMITS), "forest.yaml"),
    **{
        f"boxes-50-s{s}": (
            (
                lambda s=s: generators.boxes(
                    50,
                    seed=s,
                    vmax_mps=LIMITS.vmax_mps,
                    amax_mps2=LIMITS.amax_mps2,
                    margin_m=LIMITS.margin_m,
                )
            ),
            "default.yaml",
        )
        for s in range(5)
    },
    **{
        f"movingai-random-32-r{k}": (
            _movingai("random-32-32-20.map", "random-32-32-20-random-1.scen", 0.4, k),
            "default.yaml",
        )
        for k in range(2)
    },
    **{
        f"movingai-arena-r{k}": (_movingai("arena.map", "arena.map.scen", 0.25, k), "default.yaml")
        for k in range(2)
    },
}


def select_peers(spec: Optional[str]) -> list[str]:
    """Peer names from ``--peers``: ``all`` / None (every peer; missing ones are reported
    skipped), ``none``, or a comma-separated subset of :data:`bench_peers.PEERS`."""
    if spec is None or spec.strip() in ("", "all"):
        return list(bench_peers.PEERS)
    if spec.strip() == "none":
        return []
    names = [n.strip() for n in spec.split(",") if n.strip()]
    unknown = [n for n in names if n not in bench_peers.PEERS]
    if unknown:
        raise ValueError(
            f"unknown peers {unknown}; known: {', '.join(bench_peers.PEERS)}, all, none"
        )
    return names


def _peers(selected: list[str]) -> dict[str, str]:
    """Report-level line per peer: skipped (why) or what ran."""
    out = {}
    for name, module in bench_peers.PEERS.items():
        skip = bench_peers.missing(name)
        if skip:
            out[name] = skip
        elif name not in selected:
            out[name] = "skipped: not selected (--peers)"
        else:
            out[name] = f"ran: {module} {_version(module)}"
    return out


def _version(module: str) -> str:
    dist = {"pydrake": "drake"}.get(module, module)
    try:
        return importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return "(version unknown)"


def _judged(traj, scenario: Scenario, lim) -> dict:
    return judge(
        traj,
        obstacles=scenario.obstacles,
        margin_m=lim.margin_m,
        vmax_mps=lim.vmax_mps,
        amax_mps2=lim.amax_mps2,
        start=scenario.start,
        goal=scenario.goal,
        workspace=scenario.workspace,
    ).as_dict()


def peer_time_limits(spec: Optional[str]) -> dict[str, float]:
    """``--peer-time-limit``: ``S`` (every peer) and/or ``name=S`` items, comma-separated, e.g.
    ``120,fastpathplanning=600``; seconds per peer (default :data:`DEFAULT_TIME_LIMIT_S`)."""
    out = {n: bench_peers.DEFAULT_TIME_LIMIT_S for n in bench_peers.PEERS}
    for item in (spec or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, _, value = item.rpartition("=")
        try:
            seconds = float(value)
        except ValueError:
            raise ValueError(f"bad peer time limit {item!r}: expected S or name=S") from None
        if not seconds > 0:
            raise ValueError(f"peer time limit {item!r} must be > 0 s")
        if name and name not in bench_peers.PEERS:
            raise ValueError(
                f"unknown peer {name!r} in {item!r}; known: {', '.join(bench_peers.PEERS)}"
            )
        for n in [name] if name else out:
            out[n] = seconds
    return out


def bench_peers_on(
    name: str,
    scenario: Scenario,
    selected: list[str],
    *,
    time_limit_s: "float | dict[str, float]" = bench_peers.DEFAULT_TIME_LIMIT_S,
    bitstar_budget_s: float = bench_peers.DEFAULT_BITSTAR_BUDGET_S,
    robot: Optional[RobotConfig] = None,
) -> tuple[dict, Optional[dict]]:
    """Every peer on ``scenario`` (the limits polyhop plans with); ``(peers entry, free-box
    facts or None)``. Peers not in ``selected`` or not installed are reported skipped."""
    robot = load_robot() if robot is None else robot
    lim = resolve_limits(robot, scenario, point_mass=True)  # LIMITS: a point
    run = [n for n in selected if bench_peers.missing(n) is None]
    boxes: Optional[FreeBoxes] = None
    box_facts = None
    if any(n in ("drake_gcs", "fastpathplanning") for n in run):
        boxes = free_boxes(
            scenario.workspace,
            scenario.obstacles,
            lim.margin_m,
            resolution_m=BOX_RESOLUTION_M.get(name),
            points=[scenario.start[:2], scenario.goal[:2]],
        )
        box_facts = {
            "boxes": len(boxes),
            "resolution_m": round(boxes.resolution_m[0], 4),
            "grid": list(boxes.grid_shape),
            "overlaps": int(len(boxes.overlaps())),
            "build_ms": round(boxes.build_ms, 1),
            "uncovered_points": boxes.uncovered.tolist(),
        }
    out: dict = {}
    for peer in bench_peers.PEERS:
        skip = bench_peers.missing(peer)
        if skip is None and peer not in selected:
            skip = "skipped: not selected (--peers)"
        if skip:
            out[peer] = {"status": "skipped", "message": skip}
            continue
        log.info("bench quality: %s: %s", name, peer)
        kw: dict = {
            "time_limit_s": (
                time_limit_s[peer] if isinstance(time_limit_s, dict) else float(time_limit_s)
            )
        }
        if peer == "ompl_bitstar":
            kw["budget_s"] = bitstar_budget_s
        r = bench_peers.ADAPTERS[peer](scenario, lim, boxes, **kw)
        e: dict = {
            "status": r.status,
            "message": r.message,
            "online_ms": r.online_ms,
            "preprocessing_ms": r.preprocessing_ms,
            "info": r.info,
        }
        if r.trajectory is not None:
            j = _judged(r.trajectory, scenario, lim)
            e.update(
                {
                    "length_m": round(j["length_m"], 3),
                    "duration_s": round(j["duration_s"], 3),
                    "judge": j,
                }
            )
        out[peer] = e
    return out, box_facts


_TIMING_FAILURES = ("per-axis speed", "per-axis acceleration", "velocity jumps")


def _path_valid(entry: dict) -> bool:
    """A peer's trajectory passed every geometric check of the judge (clearance, workspace,
    sampling, position continuity, start and goal): only speed, acceleration or velocity
    continuity may have failed, which do not change a path's length."""
    j = entry.get("judge")
    if not j:
        return False
    return all(f.startswith(_TIMING_FAILURES) for f in j["failures"])


def _peer_targets(case: dict) -> dict:
    """Per-scenario targets against the peers (module docstring): the duration against GCS's
    (its trajectory must pass the whole judge), the length against the shortest peer path that
    passed the judge's geometric checks (:func:`_path_valid`; the entry says whether that
    peer's whole judgement passed)."""
    n = case["scenario"]
    peers = case.get("peers", {})
    answered = {
        k: v for k, v in peers.items() if v.get("status") == "ok" and v.get("judge", {}).get("ok")
    }
    paths = {k: v for k, v in peers.items() if v.get("status") == "ok" and _path_valid(v)}

    def why_none(names: list[str]) -> str:
        parts = []
        for k in names:
            v = peers.get(k, {"status": "skipped", "message": "not run"})
            if v.get("status") == "ok":
                parts.append(
                    f"{k}: its trajectory failed the judge: "
                    + "; ".join(v.get("judge", {}).get("failures", []))
                )
            else:
                parts.append(
                    f"{k}: {v.get('status')}" + (f" ({v['message']})" if v.get("message") else "")
                )
        return "no peer answer (" + "; ".join(parts) + ")" if parts else "no peer answer"

    out: dict = {}
    have = "duration_s" in case
    g = answered.get("drake_gcs")
    if g is None or not have:
        out[f"{n}_duration_vs_gcs"] = {
            "met": None,
            "note": why_none(["drake_gcs"]) if have else "polyhop did not answer",
        }
    else:
        d, gd = case["duration_s"], g["duration_s"]
        out[f"{n}_duration_vs_gcs"] = {
            "polyhop_s": d,
            "gcs_s": gd,
            "ratio": round(d / gd, 4),
            "met": d <= gd,
            "over_by_s": round(max(0.0, d - gd), 3),
        }
    if not paths or not have:
        out[f"{n}_length_vs_peers"] = {
            "met": None,
            "note": why_none(list(peers)) if have else "polyhop did not answer",
        }
    else:
        best = min(paths, key=lambda k: paths[k]["length_m"])
        lp, length = paths[best]["length_m"], case["length_m"]
        bound = TARGET_LENGTH_RATIO * lp
        out[f"{n}_length_vs_peers"] = {
            "polyhop_m": length,
            "shortest_peer_m": lp,
            "shortest_peer": best,
            "shortest_peer_judge_ok": bool(paths[best]["judge"]["ok"]),
            "ratio": round(length / lp, 4),
            "target_ratio": TARGET_LENGTH_RATIO,
            "met": length <= bound,
            "over_by_m": round(max(0.0, length - bound), 3),
            "over_by_ratio": round(max(0.0, length / lp - TARGET_LENGTH_RATIO), 4),
        }
    return out


def bench_one(
    name: str,
    scenario: Scenario,
    config_file: str,
    *,
    repeats: int = 5,
    cache_dir: Optional[str] = None,
    robot: Optional[RobotConfig] = None,
) -> dict:
    """Plan ``scenario`` with polyhop (objective from the config: weighted by default), time
    it, judge the trajectory; one report entry. ``robot``: the default robot config if None
    (the scenario's limits override its own)."""
    robot = load_robot() if robot is None else robot
    # a full cut on every repeat: the incremental cutter would answer "unchanged" after the first
    overrides = ["incremental_max_changed=0"]
    if cache_dir is not None:
        overrides.append(f"graph.cache_dir={cache_dir}")
    cfg = load_config(PlannerConfig, CONFIG_DIR / "planner" / config_file, overrides=overrides)
    lim = resolve_limits(robot, scenario, point_mass=True)  # LIMITS: a point
    t0 = time.perf_counter()
    planner = Planner(scenario.workspace, lim, cfg)
    ready_ms = 1e3 * (time.perf_counter() - t0)
    obs = ObstacleSet.from_polygons(list(scenario.obstacles), lim.margin_m)
    walls = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        r = planner.plan(scenario.start, scenario.goal, obs)
        walls.append(1e3 * (time.perf_counter() - t0))
    entry: dict = {
        "scenario": name,
        "obstacles": len(scenario.obstacles),
        "workspace": list(scenario.workspace),
        "planner_config": config_file,
        "objective": cfg.objective,
        "preprocessing_ms": {
            "planner_ready": round(ready_ms, 1),
            "graph_build_or_load": round(planner.build_ms, 1),
        },
        "graph": {"nodes": planner.graph.n_nodes, "edges": int(len(planner.graph.src))},
        "status": r.status.value,
        "message": r.message,
    }
    if not r.ok:
        return entry
    assert r.trajectory is not None and r.graph_trajectory is not None  # an ok plan has both
    j = judge(
        r.trajectory,
        obstacles=scenario.obstacles,
        margin_m=lim.margin_m,
        vmax_mps=lim.vmax_mps,
        amax_mps2=lim.amax_mps2,
        start=scenario.start,
        goal=scenario.goal,
        workspace=scenario.workspace,
    )
    entry.update(
        {
            "length_m": round(j.length_m, 3),
            "duration_s": round(j.duration_s, 3),
            "graph_path_duration_s": round(r.graph_trajectory.duration_s, 3),
            "online_ms": {
                "median": round(float(np.median(walls)), 2),
                "min": round(float(np.min(walls)), 2),
                "n": len(walls),
                "stages_last": {k: round(float(v), 2) for k, v in r.timings_ms.items()},
            },
            "judge": j.as_dict(),
        }
    )
    return entry


def unknown_scenarios(names: list[str]) -> str:
    """The error for names that are not in :data:`SCENARIOS` ("" when all are)."""
    unknown = [n for n in names if n not in SCENARIOS]
    return f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}" if unknown else ""


def bench_quality(
    names: Optional[list[str]] = None,
    *,
    repeats: int = 5,
    cache_dir: Optional[str] = None,
    peers: Optional[list[str]] = None,
    peer_time_limit_s: "float | dict[str, float]" = bench_peers.DEFAULT_TIME_LIMIT_S,
    bitstar_budget_s: float = bench_peers.DEFAULT_BITSTAR_BUDGET_S,
) -> dict:
    """Every scenario of ``names`` (default all of :data:`SCENARIOS`): the JSON report.

    ``peers``: the peers to run (default every one; those not installed are reported skipped),
    each solve bounded by ``peer_time_limit_s`` (seconds, or seconds per peer name); BIT* plans
    for ``bitstar_budget_s``."""
    names = list(SCENARIOS) if names is None else names
    problem = unknown_scenarios(names)
    if problem:
        raise ValueError(problem)
    selected = list(bench_peers.PEERS) if peers is None else list(peers)
    limits_s = (
        dict(peer_time_limit_s)
        if isinstance(peer_time_limit_s, dict)
        else {n: float(peer_time_limit_s) for n in bench_peers.PEERS}
    )
    robot = load_robot()
    cases = []
    targets: dict = {}
    for n in names:
        make, cfg = SCENARIOS[n]
        log.info("bench quality: %s", n)
        scenario = make()
        case = bench_one(n, scenario, cfg, repeats=repeats, cache_dir=cache_dir, robot=robot)
        case["peers"], box_facts = bench_peers_on(
            n,
            scenario,
            selected,
            time_limit_s=limits_s,
            bitstar_budget_s=bitstar_budget_s,
            robot=robot,
        )
        if box_facts is not None:
            case["free_boxes"] = box_facts
        cases.append(case)
        targets.update(_peer_targets(case))
    for n in ("maze-20x30", "forest-500"):
        c = next((c for c in cases if c["scenario"] == n and "online_ms" in c), None)
        if c is not None:
            med = c["online_ms"]["median"]
            targets[f"{n}_online_ms"] = {
                "median": med,
                "target": TARGET_ONLINE_MS,
                "met": med <= TARGET_ONLINE_MS,
                "over_by": round(max(0.0, med - TARGET_ONLINE_MS), 2),
            }
    return {
        "machine": machine_info(),
        "point_mass": True,
        "limits": {
            "vmax_mps": LIMITS.vmax_mps,
            "amax_mps2": LIMITS.amax_mps2,
            "margin_m": LIMITS.margin_m,
        },
        "peers": _peers(selected),
        "peer_settings": bench_peers.settings(limits_s, bitstar_budget_s),
        "cases": cases,
        "targets": targets,
        "all_judged_ok": all(
            c.get("judge", {}).get("ok", False) for c in cases if c["status"] == "ok"
        ),
        "peers_judged": {
            p: {
                c["scenario"]: c["peers"][p]["judge"]["ok"]
                for c in cases
                if "judge" in c["peers"].get(p, {})
            }
            for p in bench_peers.PEERS
        },
    }
