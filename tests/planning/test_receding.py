"""Receding horizon: whole-plan refinement on random forests and a maze, the closed loop on the
exact double integrator (Theorem 2), the driver the MPC service calls, and time scaling."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from polyhop.planning import generators
from polyhop.planning.cut import segments_hit
from polyhop.planning.graph import GraphConfig
from polyhop.planning.mpc import Mpc, MpcStatus
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planfile import check_plan
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.receding import (
    RecedingHorizon,
    ReferenceWindow,
    arc_length,
    graph_knots,
    make_driver,
    offline_config,
    refine_plan,
    refine_trajectory,
    time_scale,
)
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import MpcConfig, ReferenceLimits, RobotConfig

# Explicit limits and planner settings: the tests must not follow the tuning of the YAML files.
LIM = ReferenceLimits(vmax_mps=1.0, amax_mps2=3.0, margin_m=0.1, tube_position_m=0.05)
CFG = MpcConfig()
DT = CFG.dt_s
FOREST_SEEDS = range(50)


@pytest.fixture(scope="module")
def forest_planner(tmp_path_factory):
    """One graph for every 6 x 6 m forest (the workspace is the same for all seeds)."""
    cache = tmp_path_factory.mktemp("graphs")
    return Planner(
        (0.0, 0.0, 6.0, 6.0), LIM, PlannerConfig(graph=GraphConfig(cache_dir=str(cache)))
    )


@pytest.fixture(scope="module")
def forest_mpc(forest_planner):
    """The MPC as :func:`refine_plan` runs it (offline iteration limits)."""
    return Mpc(offline_config(CFG), LIM, forest_planner.node_box)


@pytest.fixture(scope="module")
def online_mpc(forest_planner):
    """The MPC as the service runs it (real-time iteration limits)."""
    return Mpc(CFG, LIM, forest_planner.node_box)


def plan_forest(planner, seed: int):
    sc = generators.forest(30, seed=seed, size_m=6)
    assert sc.workspace == planner.workspace
    obs = ObstacleSet.from_polygons(list(sc.obstacles), LIM.margin_m)
    res = planner.plan(sc.start, sc.goal, obs)
    assert res.ok, res.message
    return sc, obs, res


def assert_contract(traj: BezierTrajectory, sc, graph: BezierTrajectory) -> None:
    problems = check_plan(traj, sc, LIM.margin_m).problems(LIM.as_plan_dict())
    assert problems == []
    assert arc_length(traj) <= arc_length(graph) * (1.0 + 1e-6)


# ---------------------------------------------------------------------- the reference
def test_graph_knots_are_the_subdivided_graph():
    edge = np.array([[0.0, 0.0, 0.0, 0.0], [0.1, 0.05, 0.4, -0.2], [0.3, 0.1, 0.0, 0.0]])
    graph = BezierTrajectory.from_states(edge, 0.5)
    knots = graph_knots(graph, DT)
    assert knots.shape == (11, 4)
    chain = BezierTrajectory.from_states(knots, DT)
    assert np.allclose(chain.control_points, graph.subdivide(DT).control_points, atol=1e-14)
    with pytest.raises(ValueError, match="multiples"):
        graph_knots(graph, 0.3)


def test_window_holds_a_resting_goal_only():
    rest = ReferenceWindow.from_graph(
        BezierTrajectory.from_states(np.array([[0.0, 0, 0, 0], [0.1, 0, 0, 0]]), 0.5), DT
    )
    w = rest.states(3, 6)
    assert np.array_equal(w[2:], np.repeat(rest.knots[-1:], 4, axis=0))
    moving = ReferenceWindow.from_graph(
        BezierTrajectory.from_states(np.array([[0.0, 0, 0, 0], [0.1, 0, 0.2, 0]]), 0.5), DT
    )
    assert moving.states(0, 6) is not None and moving.states(3, 6) is None


# ---------------------------------------------------------------------- whole plans
@pytest.mark.parametrize("seed", FOREST_SEEDS)
def test_refined_forest_plans_meet_the_contract(forest_planner, forest_mpc, seed):
    sc, obs, res = plan_forest(forest_planner, seed)
    out = refine_trajectory(res.graph_trajectory, forest_mpc, obs)
    assert out.refined and out.status == "ok", out.status
    assert np.allclose(out.trajectory.durations_s, DT)
    assert out.trajectory.duration_s == pytest.approx(res.graph_trajectory.duration_s)
    assert_contract(out.trajectory, sc, res.graph_trajectory)
    assert out.length_m < out.graph_length_m  # and it does shorten the path


def test_refined_maze_plan_meets_the_contract(tmp_path):
    sc = generators.maze(6, 8, seed=1)
    cfg = PlannerConfig(
        graph=GraphConfig(
            segment_duration_s=0.6,
            density_per_m2=0.0,
            rest_grid=True,
            rest_grid_spacing_m=0.4 / 3,
            rest_grid_origin_m=(0.2, 0.2),
            cache_dir=str(tmp_path),
        )
    )
    planner = Planner(sc.workspace, LIM, cfg)
    res = planner.plan(sc.start, sc.goal, list(sc.obstacles))
    assert res.ok, res.message
    robot = dataclasses.replace(RobotConfig(), mpc=CFG)
    out = refine_plan(res, planner, list(sc.obstacles), robot)
    assert out.refined and res.trajectory is out.trajectory
    assert res.timings_ms["refine"] > 0.0
    assert_contract(res.trajectory, sc, res.graph_trajectory)


def test_short_path_gets_a_horizon_of_its_own(forest_mpc):
    graph = BezierTrajectory.from_states(
        np.array([[1.0, 1.0, 0, 0], [1.1, 1.05, 0.2, 0], [1.25, 1.1, 0, 0]]), 0.5
    )
    out = refine_trajectory(graph, forest_mpc, ObstacleSet.from_polygons([], LIM.margin_m))
    assert out.refined and out.solves == 1 and out.trajectory.n_segments == 10
    assert np.allclose(out.trajectory.evaluate(out.trajectory.duration_s), [1.25, 1.1])


# ---------------------------------------------------------------------- closed loop
def run_closed_loop(mpc, graph, obs, max_ticks=None):
    """Apply the first step of every solve to the exact double integrator, until the goal."""
    rh = RecedingHorizon(mpc)
    rh.set_path(graph)
    goal = graph_knots(graph, DT)[-1]
    state = graph_knots(graph, DT)[0]
    applied, statuses = [], []
    max_ticks = max_ticks or rh.window.steps + 3 * mpc.N
    for k in range(max_ticks):
        now = k * DT
        ref = rh.step(now, obs)
        assert ref is not None and ref.trajectory.t0_s <= now + 1e-12
        statuses.append(ref.mpc.status if ref.mpc else None)
        traj = ref.trajectory
        i = int(round((now - traj.t0_s) / DT))
        seg = traj.control_points[i]  # the step the robot executes now: u linear over dt
        assert np.allclose(seg[0], state[:2], atol=1e-12)
        state = np.r_[seg[3], 3.0 * (seg[3] - seg[2]) / DT]
        applied.append(seg)
        if rh.anchor_index(now + DT) >= rh.window.steps and np.abs(state - goal).max() < 1e-9:
            break
    return np.array(applied), state, goal, statuses


@pytest.mark.parametrize("seed", [0, 7])
def test_closed_loop_reaches_the_goal_safely(forest_planner, online_mpc, seed):
    sc, obs, res = plan_forest(forest_planner, seed)
    cps, state, goal, statuses = run_closed_loop(online_mpc, res.graph_trajectory, obs)
    assert np.abs(state - goal).max() < 1e-9  # goal reached (Theorem 2)
    executed = BezierTrajectory(cps, np.full(len(cps), DT))
    assert not segments_hit(cps, obs).any()
    # starts at the start, ends at the goal, C1, within the limits, clear by the margin
    assert check_plan(executed, sc, LIM.margin_m).problems(LIM.as_plan_dict()) == []
    ok = sum(s is MpcStatus.OK for s in statuses)
    assert ok >= 0.9 * len(statuses)
    assert arc_length(executed) < arc_length(res.graph_trajectory)


def _corridor() -> tuple[ObstacleSet, BezierTrajectory]:
    """Two walls on both sides of a straight 2.4 m run north, and the graph path along it."""
    left = polygon_from_rect(0.5, 0.8, 1.05, 2.6)
    right = polygon_from_rect(1.45, 0.8, 2.0, 2.6)
    obs = ObstacleSet.from_polygons([left, right], LIM.margin_m)
    knots = np.array(
        [
            [1.25, 0.3, 0, 0],
            [1.25, 0.6, 0, 0.5],
            [1.25, 1.1, 0, 0.5],
            [1.25, 1.6, 0, 0.5],
            [1.25, 2.2, 0, 0.5],
            [1.25, 2.7, 0, 0.0],
        ]
    )
    return obs, BezierTrajectory.from_states(knots, 1.0)


def test_closed_loop_through_a_corridor():
    """Two obstacles on both sides of every step of a straight run."""
    obs, graph = _corridor()
    assert not segments_hit(graph.control_points, obs).any()
    mpc = Mpc(CFG, LIM, (0.05, 0.05, 2.95, 2.95))
    cps, state, goal, statuses = run_closed_loop(mpc, graph, obs)
    assert np.abs(state - goal).max() < 1e-9
    assert not segments_hit(cps, obs).any()
    assert all(s is not None for s in statuses)


# ---------------------------------------------------------------------- the service's driver
def test_driver_for_the_mpc_service():
    robot = dataclasses.replace(RobotConfig(), mpc=CFG)
    driver = make_driver(robot, LIM, workspace=(0.0, 0.0, 3.0, 3.0))
    xy = np.c_[0.5 + 0.1 * np.arange(11), 0.5 + 0.08 * np.arange(11)]
    way = np.c_[xy, np.zeros_like(xy)]  # rest-to-rest edges, like a rest-grid graph path
    graph = BezierTrajectory.from_states(way, 0.5)
    path = SimpleNamespace(plan_id=1, t0_s=10.0, trajectory=lambda: graph.starting_at(10.0))
    polys = [polygon_from_rect(1.0, 0.2, 1.5, 0.6)]
    obs = ObstacleSet.from_polygons(polys, LIM.margin_m)
    assert driver.update(10.0, way[0], None, obs) is None
    last_value = None
    for k in range(150):  # 100 Hz for 1.5 s, obstacles stale now and then
        now = 10.0 + 0.01 * k
        out = driver.update(now, way[0], path, obs if k % 7 else None)
        assert out.status in ("ok", "fallback")
        traj = out.trajectory
        assert traj.t0_s <= now + 1e-9 <= traj.end_s
        value = traj.evaluate(now)
        if last_value is not None:  # the reference at "now" moves continuously
            assert np.linalg.norm(value - last_value) < 0.05
        last_value = value
        assert not segments_hit(
            traj.control_points, ObstacleSet.from_polygons(polys, LIM.margin_m)
        ).any()
    assert driver.horizon.counts.get("ok", 0) > 100


def test_driver_follows_the_graph_path_while_no_chain_is_certified():
    """A new path whose first solve fails (here: its warm start crosses an obstacle the MPC
    knows about) gives the graph path itself from the step being tracked, not None."""
    robot = dataclasses.replace(RobotConfig(), mpc=CFG)
    driver = make_driver(robot, LIM, workspace=(0.0, 0.0, 3.0, 3.0))
    xy = np.c_[0.5 + 0.1 * np.arange(11), 0.5 + 0.08 * np.arange(11)]
    graph = BezierTrajectory.from_states(np.c_[xy, np.zeros_like(xy)], 0.5)
    path = SimpleNamespace(plan_id=1, t0_s=10.0, trajectory=lambda: graph.starting_at(10.0))
    blocking = [polygon_from_rect(0.95, 0.85, 1.05, 0.95)]  # on the path at 2.5 s
    assert segments_hit(
        graph.control_points, ObstacleSet.from_polygons(blocking, LIM.margin_m)
    ).any()
    for now in (10.0, 10.23, 10.5):
        out = driver.update(now, xy[0], path, ObstacleSet.from_polygons(blocking, LIM.margin_m))
        assert out is not None and out.status == "fallback", now
        assert "graph path" in out.message
        traj = out.trajectory
        assert traj.t0_s <= now <= traj.t0_s + DT + 1e-9  # starts with the step being tracked
        for t in (now, now + 0.37, now + 2.0):  # it is the graph path, on the path's clock
            np.testing.assert_allclose(traj.evaluate(t), graph.evaluate(t - 10.0), atol=1e-12)
    assert driver.horizon.counts["graph"] == 3
    # the obstacle moves away: the next tick certifies a chain of the same path again
    out = driver.update(
        10.6,
        xy[0],
        path,
        ObstacleSet.from_polygons([polygon_from_rect(2.5, 0.1, 2.8, 0.3)], LIM.margin_m),
    )
    assert out.status in ("ok", "fallback") and out.mpc is not None
    assert out.mpc.trajectory is not None


# ---------------------------------------------------------------------- time scaling
def test_time_scale_keeps_the_limits(forest_planner, forest_mpc):
    sc, obs, res = plan_forest(forest_planner, 3)
    out = refine_trajectory(res.graph_trajectory, forest_mpc, obs)
    gentle = BezierTrajectory(out.trajectory.control_points, out.trajectory.durations_s * 2.0)
    fast, sigma = time_scale(gentle, LIM)
    assert sigma > 1.0 and fast.duration_s == pytest.approx(gentle.duration_s / sigma)
    assert np.array_equal(fast.control_points, gentle.control_points)
    assert check_plan(fast, sc, LIM.margin_m).problems(LIM.as_plan_dict()) == []
    _, _, vel, acc = fast.sample(40)
    assert max(np.abs(vel).max() / LIM.vmax_mps, np.abs(acc).max() / LIM.amax_mps2) > 0.999
    moving = BezierTrajectory.from_states(np.array([[0.0, 0, 0.1, 0], [0.1, 0, 0.1, 0]]), 1.0)
    assert time_scale(moving, LIM)[1] == 1.0


# ---------------------------------------------------------------------- MPC_ic
def test_measured_initial_constraint_keeps_x0_in_the_tube_and_the_reference_feasible():
    """Paper eq. MPC_ic: x_0 free in Π(x) ⊕ E around the measured state. Every reference stays
    C¹, feasible and collision-free (checked by the safety kernel), x_0 stays in the box, and a
    robot outside its tube is not certified (the nominal problem is solved instead)."""
    from polyhop.planning.safety import Envelope, check

    obs, graph = _corridor()
    tube = np.array([0.02, 0.02, 0.2, 0.2])
    rh = RecedingHorizon(Mpc(CFG, LIM, (0.05, 0.05, 2.95, 2.95)), tube=tube)
    rh.set_path(graph)
    env = Envelope(LIM.vmax_mps, LIM.amax_mps2, (0.05, 0.05, 2.95, 2.95))
    rng = np.random.default_rng(0)
    last = None
    for k in range(60):
        now = 0.05 * k  # twice per step: the step being tracked is re-solved as well
        tr = None if last is None else last.trajectory
        if tr is None:
            x = graph_knots(graph, DT)[0]
        else:  # the robot near the last reference, within 0.7 of the tube
            x = np.r_[tr.evaluate(now), tr.evaluate(now, 1)]
            x = x + rng.uniform(-0.7, 0.7, 4) * tube
        ref = rh.step(now, obs, (now, x))
        assert ref is not None and ref.status in ("ok", "fallback"), ref.message
        traj = ref.trajectory
        assert max(traj.continuity_error()) < 1e-9
        assert check(traj, now, obs, env).ok
        if last is not None:  # the reference at now moves continuously
            assert np.linalg.norm(traj.evaluate(now) - tr.evaluate(now)) < 0.03
        last = ref
    assert rh.counts.get("ic_outside", 0) == 0
    # a robot 5 tubes off: not in its tube, not certified by MPC_ic
    n0 = rh.counts.get("ic_outside", 0)
    far = np.r_[traj.evaluate(3.0), traj.evaluate(3.0, 1)] + 5 * tube
    rh.step(3.0, obs, (3.0, far))
    assert rh.counts["ic_outside"] == n0 + 1


def test_measured_initial_constraint_box_follows_the_measurement():
    rh = RecedingHorizon(
        Mpc(CFG, LIM, (0.05, 0.05, 2.95, 2.95)), tube=np.array([0.05, 0.05, 0.3, 0.3])
    )
    graph = BezierTrajectory.from_states(np.array([[1.0, 1.0, 0, 0], [1.5, 1.0, 0, 0.0]]), 1.0)
    rh.set_path(graph.starting_at(10.0))
    x0, box = rh._initial_box(3, (10.25, np.array([1.1, 1.0, 0.4, 0.0])))
    delta = 0.05  # knot 3 is at 10.3 s
    np.testing.assert_allclose(x0, [1.1 + 0.4 * delta, 1.0, 0.4, 0.0])
    np.testing.assert_allclose(
        box, [0.05 + 0.5 * LIM.amax_mps2 * delta**2] * 2 + [0.3 + LIM.amax_mps2 * delta] * 2
    )
    nominal = RecedingHorizon(Mpc(CFG, LIM, (0.05, 0.05, 2.95, 2.95)))
    assert nominal._initial_box(3, (10.25, np.zeros(4))) == (None, None)
