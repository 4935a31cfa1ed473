"""``polyhop bench mpc``: MPC step time, separating-line time and path quality, as JSON.

Cases:

* **forest-500** (the planning benchmark's scene: 500 obstacles on 20 x 20 m, its planner
  config): the receding-horizon MPC (``N`` = 50) runs in closed loop on the exact double
  integrator along the graph path, one solve per step; every solve's time is recorded (total and
  its parts), and the separating lines (50 steps x 500 obstacles, the paper's
  ``adjacentHyperplane``) are also timed on their own on the recorded warm starts. The whole
  graph path is then refined start to goal (:func:`~polyhop.planning.receding.refine_trajectory`)
  for the path-length reduction.
* **quality** (``boxes(50, seed)``: 10 x 10 m, start (0.5, 0.5) -> goal (9.5, 9.5),
  |v| <= 2, |a| <= 3): graph and refined path length and duration per seed.

All times are wall clock on the machine that runs it (recorded with the report).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from typing import Any, Sequence

import numpy as np

from polyhop.config import load_config
from polyhop.planning import generators
from polyhop.planning.mpc import Mpc
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planfile import resolve_limits
from polyhop.planning.planner import Planner, PlannerConfig, PlanResult
from polyhop.planning.receding import (
    RecedingHorizon,
    arc_length,
    offline_config,
    refine_trajectory,
    time_scale,
)
from polyhop.planning.separating import separating_lines
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.progress import progress
from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot
from polyhop.tools.bench_planning import CASES, machine_info

__all__ = ["bench_mpc", "TARGETS_MS"]

log = logging.getLogger(__name__)

#: The issue's targets on 2 cores: separating lines (median) and a whole MPC step (p99).
TARGETS_MS = {"separating_lines_median": 0.2, "mpc_step_p99": 3.0}


def _stats(samples: Sequence[float]) -> dict:
    a = np.asarray(samples, dtype=float)
    return {
        "median_ms": round(float(np.median(a)), 4),
        "p99_ms": round(float(np.percentile(a, 99)), 4),
        "max_ms": round(float(a.max()), 4),
        "n": int(a.size),
    }


def _closed_loop(
    mpc: Mpc, graph: BezierTrajectory, obs: ObstacleSet, ticks: int, warmup: int
) -> dict:
    """Run the receding horizon on the exact double integrator; time every step."""
    rh = RecedingHorizon(mpc, resolve_within_step=False)
    rh.set_path(graph)
    wall, cpu, iters, lines_n, warm_cps = [], [], [], [], []
    parts: dict[str, list[float]] = {}
    statuses: dict[str, int] = {}
    applied = []
    for k in range(ticks + warmup):
        now = k * mpc.dt
        t0, c0 = time.perf_counter(), time.thread_time()
        ref = rh.step(now, obs)
        wall_ms = 1e3 * (time.perf_counter() - t0)
        cpu_ms = 1e3 * (time.thread_time() - c0)
        if ref is None or ref.mpc is None:
            break
        res = ref.mpc
        traj = ref.trajectory
        applied.append(traj.control_points[int(round((now - traj.t0_s) / mpc.dt))])
        if k < warmup:
            continue
        wall.append(wall_ms)
        cpu.append(cpu_ms)
        for key, v in res.timings_ms.items():
            parts.setdefault(key, []).append(v)
        iters.append(res.iterations)
        statuses[res.status.value] = statuses.get(res.status.value, 0) + 1
        lines_n.append(res.n_lines)
        chain, window = rh.chain_states, rh.window
        assert chain is not None and window is not None  # a path is set and stepped
        warm_cps.append(mpc.control_points(chain))  # the next solve's warm start
        if rh.anchor_index(now + mpc.dt) >= window.steps:
            break
    executed = BezierTrajectory(np.array(applied), np.full(len(applied), mpc.dt))
    return {
        "ticks": len(wall),
        "step": _stats(wall),
        "step_cpu": _stats(cpu),  # this thread's CPU time: less sensitive to other load
        "parts": {k: _stats(v) for k, v in parts.items()},
        "osqp_iterations": {
            "median": float(np.median(iters)),
            "p99": float(np.percentile(iters, 99)),
            "max": int(max(iters)),
        },
        "statuses": statuses,
        "lines_per_solve_median": float(np.median(lines_n)),
        "executed_length_m": round(arc_length(executed), 4),
        "_warm_cps": warm_cps,
    }


def _time_lines(
    warm_cps: list[np.ndarray], obs: ObstacleSet, near_m: float, k: int, repeats: int = 5
) -> dict:
    """The separating lines alone, on the closed loop's warm starts (N steps x all obstacles)."""
    samples, cpu = [], []
    for _ in range(repeats):
        for cp in warm_cps:
            t0, c0 = time.perf_counter(), time.thread_time()
            separating_lines(cp, obs, near_m=near_m, max_lines=k)
            samples.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.thread_time() - c0))
    out = _stats(samples)
    out["cpu"] = _stats(cpu)
    out["steps"], out["obstacles"] = int(warm_cps[0].shape[0]), len(obs)
    return out


def _planner(scenario, cfg_path, robot: RobotConfig) -> tuple[Planner, PlanResult]:
    limits = resolve_limits(robot, scenario, point_mass=True)  # the field's own limits
    planner = Planner(scenario.workspace, limits, load_config(PlannerConfig, cfg_path))
    return planner, planner.plan(scenario.start, scenario.goal, list(scenario.obstacles))


def bench_forest(robot: RobotConfig, ticks: int = 300, warmup: int = 20) -> dict:
    scenario, cfg_path = CASES["forest-500"]()
    planner, plan = _planner(scenario, cfg_path, robot)
    out: dict[str, Any] = {
        "case": "forest-500",
        "scenario": scenario.name,
        "obstacles": len(scenario.obstacles),
        "limits": planner.limits.as_plan_dict(),
        "plan_status": plan.status.value,
    }
    if not plan.ok:
        out["error"] = plan.message
        return out
    graph = plan.graph_trajectory
    assert graph is not None  # an ok plan has its path
    obs = ObstacleSet.from_polygons(list(scenario.obstacles), planner.limits.margin_m)
    mpc = Mpc(robot.mpc, planner.limits, planner.node_box)
    loop = _closed_loop(mpc, graph, obs, ticks, warmup)
    warm_cps = loop.pop("_warm_cps")
    out["horizon_steps"], out["dt_s"] = mpc.N, mpc.dt
    out["mpc_step"] = loop
    out["separating_lines"] = _time_lines(warm_cps, obs, robot.mpc.near_m, mpc.K)
    ref = refine_trajectory(
        graph, Mpc(offline_config(robot.mpc), planner.limits, planner.node_box), obs
    )
    out["refine"] = {
        "graph_length_m": round(ref.graph_length_m, 4),
        "refined_length_m": round(ref.length_m, 4),
        "reduction_pct": round(100.0 * (1.0 - ref.length_m / ref.graph_length_m), 2),
        "duration_s": round(ref.trajectory.duration_s, 2),
        "solves": ref.solves,
        "elapsed_ms": round(ref.elapsed_ms, 1),
        "status": ref.status,
    }
    out["targets_ms"] = dict(TARGETS_MS)
    out["meets_targets"] = {
        "separating_lines_median": out["separating_lines"]["median_ms"]
        <= TARGETS_MS["separating_lines_median"],
        "mpc_step_p99": loop["step"]["p99_ms"] <= TARGETS_MS["mpc_step_p99"],
    }
    return out


def bench_quality(robot: RobotConfig, seeds: Sequence[int]) -> dict:
    rows = []
    for seed in progress(seeds, "bench quality", unit="seed"):
        scenario = generators.boxes(50, seed=int(seed), vmax_mps=2.0, amax_mps2=3.0)
        planner, plan = _planner(scenario, CONFIG_DIR / "planner" / "default.yaml", robot)
        row: dict[str, Any] = {"seed": int(seed), "status": plan.status.value}
        if plan.ok:
            assert plan.graph_trajectory is not None  # an ok plan has its path
            obs = ObstacleSet.from_polygons(list(scenario.obstacles), planner.limits.margin_m)
            mpc = Mpc(offline_config(robot.mpc), planner.limits, planner.node_box)
            ref = refine_trajectory(plan.graph_trajectory, mpc, obs)
            fast, sigma = time_scale(ref.trajectory, planner.limits)
            row.update(
                graph_length_m=round(ref.graph_length_m, 3),
                refined_length_m=round(ref.length_m, 3),
                duration_s=round(ref.trajectory.duration_s, 2),
                time_scaled_duration_s=round(fast.duration_s, 2),
                refine_ms=round(ref.elapsed_ms, 1),
                refined=ref.refined,
            )
        rows.append(row)
    ok = [r for r in rows if "refined_length_m" in r]
    summary: dict[str, float] = {}
    if ok:
        for key in ("graph_length_m", "refined_length_m", "duration_s"):
            summary[f"mean_{key}"] = round(float(np.mean([r[key] for r in ok])), 3)
    limits = (
        resolve_limits(
            robot,
            generators.boxes(50, seed=int(seeds[0]), vmax_mps=2.0, amax_mps2=3.0),
            point_mass=True,
        )
        if seeds
        else None
    )
    return {
        "case": "boxes-50",
        "limits": limits.as_plan_dict() if limits else {},
        "seeds": rows,
        "summary": summary,
    }


def bench_mpc(
    *, ticks: int = 300, quality_seeds: Sequence[int] = range(5), robot: RobotConfig | None = None
) -> dict:
    """Run both cases and return the JSON-ready report."""
    robot = robot or load_robot()
    return {
        "machine": machine_info(),
        "load_average": list(os.getloadavg()),
        "mpc_config": dataclasses.asdict(robot.mpc),
        "forest": bench_forest(robot, ticks=ticks),
        "quality": bench_quality(robot, list(quality_seeds)),
    }
