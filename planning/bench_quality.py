"""``polyhop bench quality``: plan length, duration and online time on shared scenarios, every
trajectory judged by :mod:`polyhop.planning.judge` (not by the planner's own checks).

The scenarios are the paper's maze (20 x 30 cells), Moving AI maps (the two in
``tests/data/movingai``, two long problems each), 50-box 10 m fields (5 seeds) and a
200-obstacle forest, all at the comparison limits ``|v_i| <= 0.5 m/s``, ``|a_i| <= 1 m/s²``,
margin 0.1 m (``LIMITS``). Online time is the whole ``Planner.plan`` call (cut, search,
re-timing; median of ``repeats``) and is reported apart from the preprocessing (graph build or
cache load, planner construction).

Peers (Drake's GCS, fastpathplanning, OMPL) are looked up by import; this version of the bench
has no adapter for them yet and says so in the report (``peers``) rather than leaving them out.
"""

from __future__ import annotations

import importlib.util
import logging
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from polyhop.config import load_config
from polyhop.machine import machine_info
from polyhop.planning import generators
from polyhop.planning.judge import judge
from polyhop.planning.limits import resolve_limits
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.scenario import Limits, Scenario
from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot

__all__ = ["LIMITS", "SCENARIOS", "bench_quality", "unknown_scenarios", "TARGET_ONLINE_MS"]

log = logging.getLogger(__name__)

#: the comparison limits (per axis), as in the peers' published set-ups
LIMITS = Limits(vmax_mps=0.5, amax_mps2=1.0, margin_m=0.1)
TARGET_ONLINE_MS = 50.0  # median whole online plan on the maze and the 500-obstacle forest
_DATA = Path(__file__).resolve().parents[1] / "tests" / "data" / "movingai"


def _movingai(stem: str, scen: str, cell_m: float, rank: int) -> Callable[[], Scenario]:
    def make() -> Scenario:
        rows = generators.read_movingai_scen(_DATA / scen)
        order = np.argsort([-r.optimal_length for r in rows], kind="stable")
        return generators.from_movingai(_DATA / stem, _DATA / scen, row=int(order[rank]),
                                        cell_m=cell_m, limits=LIMITS)
    return make


#: name -> (scenario factory, planner config file)
SCENARIOS: dict[str, tuple[Callable[[], Scenario], str]] = {
    "maze-20x30": (lambda: generators.maze(20, 30, seed=0, limits=LIMITS), "maze.yaml"),
    "forest-200": (lambda: generators.forest(200, seed=0, limits=LIMITS), "forest.yaml"),
    "forest-500": (lambda: generators.forest(500, seed=0, limits=LIMITS), "forest.yaml"),
    **{f"boxes-50-s{s}": ((lambda s=s: generators.boxes(
        50, seed=s, vmax_mps=LIMITS.vmax_mps, amax_mps2=LIMITS.amax_mps2,
        margin_m=LIMITS.margin_m)), "default.yaml") for s in range(5)},
    **{f"movingai-random-32-r{k}": (_movingai("random-32-32-20.map",
                                              "random-32-32-20-random-1.scen", 0.4, k),
                                    "default.yaml") for k in range(2)},
    **{f"movingai-arena-r{k}": (_movingai("arena.map", "arena.map.scen", 0.25, k),
                                "default.yaml") for k in range(2)},
}

_PEERS = {"drake_gcs": "pydrake", "fastpathplanning": "fastpathplanning", "ompl_bitstar": "ompl"}


def _peers() -> dict[str, str]:
    out = {}
    for name, module in _PEERS.items():
        if importlib.util.find_spec(module) is None:
            out[name] = f"skipped: {module} is not installed (pip install '.[peers]')"
        else:
            out[name] = (f"skipped: {module} is installed but this version of the bench has no "
                         f"adapter for it")
    return out


def bench_one(name: str, scenario: Scenario, config_file: str, *, repeats: int = 5,
              cache_dir: Optional[str] = None, robot: Optional[RobotConfig] = None) -> dict:
    """Plan ``scenario`` with polyhop (objective from the config: weighted by default), time
    it, judge the trajectory; one report entry. ``robot``: the default robot config if None
    (the scenario's limits override its own)."""
    robot = load_robot() if robot is None else robot
    # a full cut on every repeat: the incremental cutter would answer "unchanged" after the first
    overrides = ["incremental_max_changed=0"]
    if cache_dir is not None:
        overrides.append(f"graph.cache_dir={cache_dir}")
    cfg = load_config(PlannerConfig, CONFIG_DIR / "planner" / config_file, overrides=overrides)
    lim = resolve_limits(robot, scenario)
    t0 = time.perf_counter()
    planner = Planner(scenario.workspace, lim, cfg)
    ready_ms = 1e3 * (time.perf_counter() - t0)
    obs = ObstacleSet.from_polygons(list(scenario.obstacles), lim.margin_m)
    walls = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        r = planner.plan(scenario.start, scenario.goal, obs)
        walls.append(1e3 * (time.perf_counter() - t0))
    entry: dict = {"scenario": name, "obstacles": len(scenario.obstacles),
                   "workspace": list(scenario.workspace), "planner_config": config_file,
                   "objective": cfg.objective,
                   "preprocessing_ms": {"planner_ready": round(ready_ms, 1),
                                        "graph_build_or_load": round(planner.build_ms, 1)},
                   "graph": {"nodes": planner.graph.n_nodes,
                             "edges": int(len(planner.graph.src))},
                   "status": r.status.value, "message": r.message}
    if not r.ok:
        return entry
    j = judge(r.trajectory, obstacles=scenario.obstacles, margin_m=lim.margin_m,
              vmax_mps=lim.vmax_mps, amax_mps2=lim.amax_mps2, start=scenario.start,
              goal=scenario.goal, workspace=scenario.workspace)
    entry.update({
        "length_m": round(j.length_m, 3), "duration_s": round(j.duration_s, 3),
        "graph_path_duration_s": round(r.graph_trajectory.duration_s, 3),
        "online_ms": {"median": round(float(np.median(walls)), 2),
                      "min": round(float(np.min(walls)), 2), "n": len(walls),
                      "stages_last": {k: round(float(v), 2) for k, v in r.timings_ms.items()}},
        "judge": j.as_dict(),
    })
    return entry


def unknown_scenarios(names: list[str]) -> str:
    """The error for names that are not in :data:`SCENARIOS` ("" when all are)."""
    unknown = [n for n in names if n not in SCENARIOS]
    return f"unknown scenarios {unknown}; known: {', '.join(SCENARIOS)}" if unknown else ""


def bench_quality(names: Optional[list[str]] = None, *, repeats: int = 5,
                  cache_dir: Optional[str] = None) -> dict:
    """Every scenario of ``names`` (default all of :data:`SCENARIOS`): the JSON report."""
    names = list(SCENARIOS) if names is None else names
    problem = unknown_scenarios(names)
    if problem:
        raise ValueError(problem)
    robot = load_robot()
    cases = []
    for n in names:
        make, cfg = SCENARIOS[n]
        log.info("bench quality: %s", n)
        cases.append(bench_one(n, make(), cfg, repeats=repeats, cache_dir=cache_dir,
                               robot=robot))
    targets = {}
    for n in ("maze-20x30", "forest-500"):
        c = next((c for c in cases if c["scenario"] == n and "online_ms" in c), None)
        if c is not None:
            med = c["online_ms"]["median"]
            targets[f"{n}_online_ms"] = {"median": med, "target": TARGET_ONLINE_MS,
                                         "met": med <= TARGET_ONLINE_MS,
                                         "over_by": round(max(0.0, med - TARGET_ONLINE_MS), 2)}
    return {"machine": machine_info(), "limits": {"vmax_mps": LIMITS.vmax_mps,
                                                  "amax_mps2": LIMITS.amax_mps2,
                                                  "margin_m": LIMITS.margin_m},
            "peers": _peers(), "cases": cases, "targets": targets,
            "all_judged_ok": all(c.get("judge", {}).get("ok", False) for c in cases
                                 if c["status"] == "ok")}
