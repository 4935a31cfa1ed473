"""``polyhop bench planning``: build, cut, search and whole-replan timings on benchmark cases.

Every figure is a wall-clock measurement on the machine that runs it (recorded in the output
with its CPU, core count and library versions); ``docs/benchmarks.md`` quotes them.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, TypeVar

import numpy as np

from polyhop.config import load_config
from polyhop.machine import machine_info
from polyhop.planning import generators
from polyhop.planning.cut import Backend, Cutter, Method
from polyhop.planning.cut_incremental import IncrementalCutter
from polyhop.planning.graph import BezierGraph
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planfile import resolve_limits
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.scenario import Scenario
from polyhop.progress import progress
from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot

__all__ = ["machine_info", "bench_planning", "CASES"]

log = logging.getLogger(__name__)


def _stats(samples_ms: list[float], cpu_ms: list[float] | None = None) -> dict:
    a = np.asarray(samples_ms, dtype=float)
    out = {
        "median_ms": round(float(np.median(a)), 4),
        "p99_ms": round(float(np.percentile(a, 99)), 4),
        "min_ms": round(float(a.min()), 4),
        "n": int(a.size),
    }
    if cpu_ms is not None:  # this thread's CPU time: what the other tenants disturb less
        c = np.asarray(cpu_ms, dtype=float)
        out.update(
            {
                "cpu_median_ms": round(float(np.median(c)), 4),
                "cpu_p99_ms": round(float(np.percentile(c, 99)), 4),
            }
        )
    return out


_R = TypeVar("_R")


def _time(fn: Callable[[], _R], ticks: int) -> tuple[list[float], _R | None]:
    out: list[float] = []
    last: _R | None = None
    for _ in range(ticks):
        t0 = time.perf_counter()
        last = fn()
        out.append(1e3 * (time.perf_counter() - t0))
    return out, last


def _timed(fn: Callable[[], _R]) -> tuple[float, float, _R]:
    """``(wall_ms, cpu_ms, result)`` of one call (CPU = ``time.thread_time``)."""
    c0, t0 = time.thread_time(), time.perf_counter()
    r = fn()
    return 1e3 * (time.perf_counter() - t0), 1e3 * (time.thread_time() - c0), r


def _one_moved(
    scenario: Scenario, ticks: int, seed: int = 1, step_m: float = 0.02
) -> list[list[np.ndarray]]:
    """Obstacle sets as the running stack sees them: each tick one random obstacle moves by
    ``step_m`` (the previous moves stay), the other polygons are identical."""
    rng = np.random.default_rng(seed)
    polys = [np.asarray(p, dtype=float) for p in scenario.obstacles]
    out = []
    for _ in range(ticks):
        polys = list(polys)
        i = int(rng.integers(len(polys)))
        ang = rng.uniform(0.0, 2.0 * np.pi)
        polys[i] = polys[i] + step_m * np.array([np.cos(ang), np.sin(ang)])
        out.append(polys)
    return out


def bench_incremental(planner: Planner, scenario: Scenario, margin_m: float, ticks: int) -> dict:
    """Replans with one obstacle moved per tick (incremental cut) and with the same obstacles
    (state-driven replans: no cut), against the full cut on the same sequence.

    Every tick's incremental answer is compared with a full cut (outside the timing). ``cut``
    and ``search`` are the planner's own stage timings (wall); ``replan`` is the whole
    :meth:`Planner.plan`, wall and this thread's CPU time.
    """
    inc = planner.cutter
    if not isinstance(inc, IncrementalCutter):  # not an incremental planner: nothing to compare
        return {}
    full = inc.cutter
    seq = [ObstacleSet.from_polygons(p, margin_m) for p in _one_moved(scenario, ticks + 1)]
    start, goal = np.asarray(scenario.start, float), np.asarray(scenario.goal, float)
    out: dict = {"ticks": ticks, "moved_per_tick": 1, "step_m": 0.02}
    for label, cutter in (("full", full), ("incremental", inc)):
        planner.cutter = cutter
        try:
            if cutter is inc:
                inc.reset()
            planner.plan(start, goal, seq[0])  # warm-up; the incremental base
            cut_ms, plan_w, plan_c, search, updates, differ = [], [], [], [], [], 0
            for obs in seq[1:]:
                w, c, r = _timed(lambda: planner.plan(start, goal, obs))
                plan_w.append(w)
                plan_c.append(c)
                cut_ms.append(r.timings_ms["cut"])
                search.append(r.timings_ms["search"])
                updates.append(r.cut_update)
                if cutter is inc:  # outside the timing: the answer against a full cut
                    differ += int(np.count_nonzero(r.keep != full.cut(obs).keep))
            entry = {
                "cut": _stats(cut_ms),
                "search": _stats(search),
                "replan": _stats(plan_w, plan_c),
                "replan_hz": round(1e3 / float(np.median(plan_w)), 1),
                "cut_updates": {u: updates.count(u) for u in sorted(set(updates))},
            }
            if cutter is inc:
                entry["edges_differing_from_full_cut"] = differ
            out[label] = entry
        finally:
            planner.cutter = inc
    # state-driven replans: the same obstacle set, the start nudged by up to 2 cm each tick
    planner.plan(start, goal, seq[-1])
    rng = np.random.default_rng(2)
    plan_w, plan_c, updates = [], [], []
    for _ in range(ticks):
        s = start + np.r_[rng.uniform(-0.02, 0.02, 2), 0.0, 0.0]
        w, c, r = _timed(lambda: planner.plan(s, goal, seq[-1]))
        plan_w.append(w)
        plan_c.append(c)
        updates.append(r.cut_update)
    out["same_obstacles"] = {
        "replan": _stats(plan_w, plan_c),
        "cut_updates": {u: updates.count(u) for u in sorted(set(updates))},
    }
    return out


def _jittered(
    scenario: Scenario, ticks: int, seed: int = 0, sigma_m: float = 0.005
) -> list[list[np.ndarray]]:
    """Obstacle sets that move a little every tick (5 mm rms), as a camera would report them."""
    rng = np.random.default_rng(seed)
    base = [np.asarray(p) for p in scenario.obstacles]
    return [[p + rng.normal(0.0, sigma_m, size=2) for p in base] for _ in range(ticks)]


def _case_forest() -> tuple[Scenario, Path]:
    # 22 m, not the generator's 20 m square: at the robot's margin (0.179 m, body cover + tube)
    # the 20 m forest of seed 0 has no path from start to goal
    return generators.forest(500, seed=0, size_m=22.0), CONFIG_DIR / "planner" / "forest.yaml"


def _case_maze() -> tuple[Scenario, Path]:
    return generators.maze(20, 30, seed=0), CONFIG_DIR / "planner" / "maze.yaml"


#: name -> (scenario factory). forest-500: 500 obstacles on 22 x 22 m;
#: maze-600: the paper's 20 x 30 cell maze.
CASES: dict[str, Callable[[], tuple[Scenario, Path]]] = {
    "forest-500": _case_forest,
    "maze-600": _case_maze,
}


def _cut_variants(include_paper: bool) -> list[tuple[Method, Backend, str | None]]:
    variants: list[tuple[Method, Backend, str | None]] = [("exact", "numpy", None)]
    try:
        import torch

        variants.append(("exact", "torch", "cpu"))
        if torch.cuda.is_available():
            variants.append(("exact", "torch", "cuda"))
    except ImportError:
        log.info("torch not installed: torch cut backends skipped")
    if include_paper:
        variants.append(("paper", "numpy", None))
    return variants


def bench_case(
    name: str,
    scenario: Scenario,
    config: PlannerConfig,
    robot: RobotConfig,
    *,
    ticks: int = 30,
    paper_ticks: int = 20,
) -> dict:
    """Measure one case; the graph is built cold in a private cache, then loaded warm."""
    limits = resolve_limits(robot, scenario)
    tmp = Path(tempfile.mkdtemp(prefix="polyhop-bench-"))
    try:
        cfg = dataclasses.replace(
            config, graph=dataclasses.replace(config.graph, cache=True, cache_dir=str(tmp))
        )
        t0 = time.perf_counter()
        planner = Planner(scenario.workspace, limits, cfg)
        cold_ms = 1e3 * (time.perf_counter() - t0)
        graph_build_ms = 1e3 * planner.graph.build_s
        load_ms, _ = _time(lambda: Planner(scenario.workspace, limits, cfg), 5)
        cache_file = next(tmp.glob("graph-*.npz"))
        graph_load_ms, _ = _time(lambda: BezierGraph.load(cache_file), 10)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    g = planner.graph
    ob_sets = _jittered(scenario, ticks)
    packed = [ObstacleSet.from_polygons(o, limits.margin_m) for o in ob_sets]
    pack_ms, _ = _time(lambda: ObstacleSet.from_polygons(ob_sets[0], limits.margin_m), ticks)

    cuts = {}
    ref_keep = None
    for method, backend, device in _cut_variants(include_paper=True):
        threads = None
        if backend == "torch" and device == "cpu":
            # torch's default intra-op pool spins against numpy on 2 cores; one thread is its
            # best CPU figure here (its value is CUDA)
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(1)
        cutter = Cutter(planner.geometry, method=method, backend=backend, device=device)
        n = paper_ticks if method == "paper" else ticks
        it = iter(packed * 2)
        cutter.cut(packed[0])  # warm-up (allocations, torch kernels)
        samples, _ = _time(lambda: cutter.cut(next(it)), n)
        label = f"{method}/{backend}" + (f"-{device}" if device else "")
        entry = _stats(samples)
        res0 = cutter.cut(packed[0])
        if ref_keep is None:
            ref_keep = res0.keep
        entry["edges_kept"] = int(res0.keep.sum())
        entry["agrees_with_exact_numpy"] = bool(np.array_equal(res0.keep, ref_keep))
        entry["disagreeing_edges"] = int((res0.keep != ref_keep).sum())
        entry["stage_ms"] = {k: round(float(v), 3) for k, v in res0.stage_ms.items()}
        cuts[label] = entry
        if threads is not None:
            torch.set_num_threads(threads)

    plan_ms, search_ms, statuses = [], [], []
    for obs in packed:
        t0 = time.perf_counter()
        r = planner.plan(scenario.start, scenario.goal, obs)
        plan_ms.append(1e3 * (time.perf_counter() - t0))
        search_ms.append(r.timings_ms.get("search", 0.0))
        statuses.append(r.status.value)
    replan = _stats(plan_ms)
    incremental = bench_incremental(planner, scenario, limits.margin_m, max(ticks, 100))
    return {
        "case": name,
        "scenario": scenario.name,
        "obstacles": len(scenario.obstacles),
        "graph": {"nodes": g.n_nodes, "edges": g.n_edges, "segment_duration_s": g.duration_s},
        "build": {
            "cold_ms": round(cold_ms, 2),
            "graph_build_ms": round(graph_build_ms, 2),
            "graph_file_load": _stats(graph_load_ms),
            "planner_ready_from_cache": _stats(load_ms),
        },
        "pack_obstacles": _stats(pack_ms),
        "cut": cuts,
        "search": _stats(search_ms),
        "replan": replan,
        "replan_hz": round(1e3 / replan["median_ms"], 1),
        "statuses": sorted(set(statuses)),
        "one_obstacle_moved": incremental,
    }


def bench_planning(
    cases: list[str] | None = None,
    *,
    ticks: int = 30,
    paper_ticks: int = 20,
    robot: RobotConfig | None = None,
) -> dict:
    """Run the named cases (default all) and return the JSON-ready report."""
    robot = robot or load_robot()
    out: dict[str, Any] = {"machine": machine_info(), "ticks": ticks, "cases": []}
    for name in progress(cases or list(CASES), "bench planning", unit="case"):
        if name not in CASES:
            raise ValueError(f"unknown bench case {name!r}; choose from {sorted(CASES)}")
        scenario, cfg_path = CASES[name]()
        config = load_config(PlannerConfig, cfg_path)
        log.info("bench %s: %s", name, scenario.summary())
        out["cases"].append(
            bench_case(name, scenario, config, robot, ticks=ticks, paper_ticks=paper_ticks)
        )
    return out
