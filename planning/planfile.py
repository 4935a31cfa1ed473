"""The plan-file contract (README, "Scenario file"): scenario in, ``plan.json`` out, and its checker.

``plan_scenario`` is what ``polyhop plan`` runs; ``plan_document`` turns its result into the
exact JSON the acceptance checks read; ``check_plan`` verifies a plan against its scenario with
dense sampling (used by the tests and by ``polyhop plan --check``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import numpy as np

from polyhop.planning.limits import resolve_limits
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planner import Planner, PlannerConfig, PlanResult, PlanStatus
from polyhop.planning.scenario import Scenario
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import RobotConfig

__all__ = [
    "resolve_limits",
    "plan_scenario",
    "plan_document",
    "invalid_document",
    "check_plan",
    "PlanCheck",
]


def plan_scenario(
    scenario: Scenario,
    robot: RobotConfig,
    config: PlannerConfig,
    refine: bool = True,
    point_mass: bool = False,
) -> tuple[PlanResult, Planner]:
    """Build (or load) the graph for the scenario's workspace and plan start → goal once.

    With objective ``time`` or ``weighted`` the planner's own re-timed trajectory is the plan's
    (:mod:`polyhop.planning.retime`; ``timings_ms["refine"]`` its time). With objective
    ``length`` and ``refine``, an ``ok`` plan's ``trajectory`` is the MPC's refinement of the
    graph path (:func:`polyhop.planning.receding.refine_plan`: segments of the MPC's ``dt``,
    start to goal, checked like the graph path, on the graph's clock); without ``refine`` it is
    the graph trajectory. ``point_mass``: the scenario's limits as given
    (:func:`polyhop.planning.limits.resolve_limits`); the message says so.

    Raises:
        ScenarioError: scenario limits that loosen the robot's, without ``point_mass``.
    """
    limits = resolve_limits(robot, scenario, point_mass=point_mass)
    planner = Planner(scenario.workspace, limits, config)
    result = planner.plan(scenario.start, scenario.goal, list(scenario.obstacles))
    if point_mass:
        from polyhop.planning.limits import POINT_MASS_NOTE

        result.message = f"{POINT_MASS_NOTE}: {result.message}"
    if refine and result.ok and config.objective == "length":
        from polyhop.planning.receding import refine_plan

        out = refine_plan(result, planner, list(scenario.obstacles), robot)
        result.message += (
            f"; MPC: {out.length_m:.2f} m (graph {out.graph_length_m:.2f} m)"
            if out.refined
            else f"; MPC kept the graph path ({out.status})"
        )
    return result, planner


def _traj(t: Optional[BezierTrajectory]) -> dict[str, Any]:
    return t.to_dict() if t is not None else {"segments": []}


def plan_document(result: PlanResult, planner: Planner) -> dict[str, Any]:
    """The plan file's JSON object, keys exactly as the plan file contract."""
    return {
        "status": result.status.value,
        "message": result.message,
        "limits": planner.limits.as_plan_dict(),
        "graph": {
            "nodes": planner.graph.n_nodes,
            "edges": planner.graph.n_edges,
            "edges_after_cut": result.edges_after_cut,
        },
        "graph_path": np.asarray(result.graph_path).tolist(),
        "graph_trajectory": _traj(result.graph_trajectory),
        "trajectory": _traj(result.trajectory),
        "timings_ms": {
            k: round(float(result.timings_ms.get(k, 0.0)), 3)
            for k in ("build", "cut", "search", "refine")
        },
    }


def invalid_document(message: str, limits: Optional[dict[str, Any]] = None) -> dict[str, Any]:
    """Plan file for input that never reached the planner (a malformed scenario)."""
    return {
        "status": PlanStatus.INVALID_INPUT.value,
        "message": message,
        "limits": limits or {},
        "graph": {"nodes": 0, "edges": 0, "edges_after_cut": 0},
        "graph_path": [],
        "graph_trajectory": {"segments": []},
        "trajectory": {"segments": []},
        "timings_ms": {"build": 0.0, "cut": 0.0, "search": 0.0, "refine": 0.0},
    }


@dataclass(frozen=True)
class PlanCheck:
    """Measured properties of one trajectory against its scenario."""

    start_error: float  # max |state - start| at t = 0
    goal_error: float  # max |state - goal| at the end
    c1_position_jump_m: float
    c1_velocity_jump_mps: float
    max_speed_axis_mps: float  # max_i |v_i(t)| over dense samples
    max_accel_axis_mps2: float
    min_clearance_m: float  # min L2 distance of samples to any raw obstacle (inf if none)
    hull_hits: int  # segments whose control-point hull meets an inflated obstacle

    def problems(self, limits: dict[str, float], tol: float = 1e-6) -> list[str]:
        out = []
        if self.start_error > tol:
            out.append(f"does not start at the start state (error {self.start_error:.3g})")
        if self.goal_error > tol:
            out.append(f"does not end at the goal state (error {self.goal_error:.3g})")
        if self.c1_position_jump_m > tol or self.c1_velocity_jump_mps > tol:
            out.append("is not C1 across segments")
        if self.max_speed_axis_mps > limits["vmax"] + tol:
            out.append(f"speed {self.max_speed_axis_mps:.4f} > vmax {limits['vmax']}")
        if self.max_accel_axis_mps2 > limits["amax"] + tol:
            out.append(f"acceleration {self.max_accel_axis_mps2:.4f} > amax {limits['amax']}")
        if self.min_clearance_m < limits["margin"] - tol:
            out.append(f"clearance {self.min_clearance_m:.4f} < margin {limits['margin']}")
        if self.hull_hits:
            out.append(f"{self.hull_hits} segment hulls meet inflated obstacles")
        return out


def _point_polygon_distance(pts: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Euclidean distance of points ``(S, 2)`` to a convex CCW polygon ``(k, 2)`` (0 inside)."""
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a  # (k, 2)
    ap = pts[:, None, :] - a[None]  # (S, k, 2)
    t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = (cross >= 0).all(axis=1)
    return np.where(inside, 0.0, d)


def check_plan(
    traj: BezierTrajectory, scenario: Scenario, margin_m: float, per_segment: int = 60
) -> PlanCheck:
    """Measure a trajectory against the plan contract with dense sampling."""
    from polyhop.planning.cut import segments_hit

    t, pos, vel, acc = traj.sample(per_segment)
    state0 = np.concatenate([pos[0], vel[0]])
    state1 = np.concatenate([pos[-1], vel[-1]])
    dp, dv = traj.continuity_error()
    clearance = np.inf
    for poly in scenario.obstacles:  # a checker: clarity over speed
        clearance = min(clearance, float(_point_polygon_distance(pos, np.asarray(poly)).min()))
    obs = ObstacleSet.from_polygons(list(scenario.obstacles), margin_m)
    hits = int(segments_hit(traj.control_points, obs).sum()) if len(scenario.obstacles) else 0
    return PlanCheck(
        start_error=float(np.abs(state0 - np.asarray(scenario.start)).max()),
        goal_error=float(np.abs(state1 - np.asarray(scenario.goal)).max()),
        c1_position_jump_m=dp,
        c1_velocity_jump_mps=dv,
        max_speed_axis_mps=float(np.abs(vel).max()),
        max_accel_axis_mps2=float(np.abs(acc).max()),
        min_clearance_m=clearance,
        hull_hits=hits,
    )
