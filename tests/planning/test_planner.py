"""Planner: statuses, exact start/goal insertion, and the plan contract on generated scenarios."""

import dataclasses

import numpy as np
import pytest

from polyhop.planning import generators
from polyhop.planning.cut import Cutter, EdgeGeometry
from polyhop.planning.graph import GraphConfig
from polyhop.planning.planfile import check_plan, plan_document, resolve_limits
from polyhop.planning.planner import Planner, PlannerConfig, PlanStatus
from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.search import EdgeCSR
from polyhop.robot import load_robot

ROBOT = load_robot()
LIM = ROBOT.reference_limits()


@pytest.fixture(scope="module")
def planner(tmp_path_factory):
    cfg = PlannerConfig(
        graph=GraphConfig(cache_dir=str(tmp_path_factory.mktemp("g")), density_per_m2=4.0)
    )
    return Planner((0.0, 0.0, 4.0, 4.0), LIM, cfg)


def test_free_space_path_starts_and_ends_exactly(planner):
    start = [0.5, 0.5, 0.0, 0.0]
    goal = [3.43, 3.1, 0.0, 0.0]  # not a node
    r = planner.plan(start, goal, [])
    assert r.status is PlanStatus.OK, r.message
    np.testing.assert_array_equal(r.graph_path[0], start)
    np.testing.assert_array_equal(r.graph_path[-1], goal)
    traj = r.graph_trajectory
    assert traj.continuity_error() == (0.0, 0.0) or max(traj.continuity_error()) < 1e-12
    np.testing.assert_allclose(traj.evaluate(0.0), start[:2])
    np.testing.assert_allclose(traj.evaluate(traj.duration_s), goal[:2])
    np.testing.assert_allclose(traj.evaluate(traj.duration_s, 1), goal[2:], atol=1e-12)
    assert r.cost_m >= np.hypot(goal[0] - start[0], goal[1] - start[1])


def test_wall_forces_detour_and_contract_holds(planner):
    wall = polygon_from_rect(1.8, 0.0, 2.2, 3.2)
    scen = generators.Scenario(
        name="wall",
        workspace=(0, 0, 4, 4),
        start=(0.5, 0.5, 0, 0),
        goal=(3.5, 0.5, 0, 0),
        obstacles=(wall,),
    )
    r = planner.plan(scen.start, scen.goal, scen.obstacles)
    assert r.ok, r.message
    _, pos, _, _ = r.graph_trajectory.sample(30)
    assert pos[:, 1].max() > 3.2 + LIM.margin_m  # went over the top of the wall
    chk = check_plan(r.graph_trajectory, scen, LIM.margin_m)
    assert chk.problems(LIM.as_plan_dict()) == []
    assert r.edges_after_cut < planner.graph.n_edges


def test_statuses(planner):
    box = polygon_from_rect(0.3, 0.3, 0.7, 0.7)
    r = planner.plan([0.5, 0.5, 0, 0], [3, 3, 0, 0], [box])
    assert r.status is PlanStatus.START_IN_COLLISION and "start" in r.message
    r = planner.plan([3, 3, 0, 0], [0.5, 0.5, 0, 0], [box])
    assert r.status is PlanStatus.GOAL_IN_COLLISION
    # start just outside the obstacle but within the margin: still in collision
    r = planner.plan([0.7 + 0.5 * LIM.margin_m, 0.5, 0, 0], [3, 3, 0, 0], [box])
    assert r.status is PlanStatus.START_IN_COLLISION
    wall = polygon_from_rect(1.8, -1.0, 2.2, 5.0)
    r = planner.plan([0.5, 0.5, 0, 0], [3.5, 3.5, 0, 0], [wall])
    assert r.status is PlanStatus.NO_PATH and "obstacles cut every path" in r.message
    r = planner.plan([np.nan, 0.5, 0, 0], [3, 3, 0, 0], [])
    assert r.status is PlanStatus.INVALID_INPUT and "NaN" in r.message
    r = planner.plan([0.5, 0.5, 1.5 * LIM.vmax_mps, 0], [3, 3, 0, 0], [])
    assert r.status is PlanStatus.INVALID_INPUT and "vmax" in r.message
    r = planner.plan([0.5 * LIM.tube_position_m, 0.5, 0, 0], [3, 3, 0, 0], [])
    assert r.status is PlanStatus.INVALID_INPUT and "tracking tube" in r.message


def test_disconnected_graph_is_reported_as_such(tmp_path, caplog):
    cfg = PlannerConfig(graph=GraphConfig(cache=False, density_per_m2=0.0))
    p = Planner((0.0, 0.0, 4.0, 4.0), LIM, cfg)
    # sever every edge crossing x = 2: the graph itself (not any obstacle) separates the halves
    g = p.graph
    x0, x1 = g.nodes[g.src, 0], g.nodes[g.dst, 0]
    keep = ~((x0 < 2.0) ^ (x1 < 2.0))
    p.csr = EdgeCSR.from_edges(g.n_nodes, g.src[keep], g.dst[keep], g.weights[keep])
    p.graph = dataclasses.replace(
        g,
        src=g.src[keep],
        dst=g.dst[keep],
        control_points=g.control_points[keep],
        weights=g.weights[keep],
    )
    p.geometry = EdgeGeometry.from_control_points(p.graph.control_points)
    p.cutter = Cutter(p.geometry)
    with caplog.at_level("WARNING"):
        r = p.plan([0.5, 0.5, 0, 0], [3.5, 3.5, 0, 0], [])
    assert r.status is PlanStatus.NO_PATH
    assert "disconnected in the graph even without obstacles" in r.message
    assert any("before any cut" in m for m in caplog.messages)
    r = p.plan([0.5, 0.5, 0, 0], [1.5, 3.5, 0, 0], [])  # same half: fine
    assert r.ok


def test_moving_start_state_is_respected(planner):
    start = [1.0, 1.0, 0.6 * LIM.vmax_mps, -0.2 * LIM.vmax_mps]
    r = planner.plan(start, [3.0, 3.0, 0.0, 0.0], [])
    if r.ok:  # when the graph offers a successor, the path leaves with exactly that velocity
        np.testing.assert_allclose(r.graph_trajectory.evaluate(0.0, 1), start[2:], atol=1e-12)
    else:
        assert r.status is PlanStatus.NO_PATH and "leaves the start" in r.message


@pytest.mark.parametrize("seed", range(6))
def test_forests_meet_the_plan_contract(planner, seed):
    # obstacles apart by a little more than two margins: there is room for the inflated ones
    scen = generators.forest(
        20,
        seed=seed,
        size_m=4.0,
        radius_m=(0.08, 0.2),
        clearance_m=0.4,
        min_gap_m=2 * LIM.margin_m + 0.05,
    )
    r = planner.plan(scen.start, scen.goal, scen.obstacles)
    if r.status is PlanStatus.NO_PATH:
        pytest.fail(f"seed {seed}: {r.message}")
    assert r.ok
    chk = check_plan(r.graph_trajectory, scen, LIM.margin_m)
    assert chk.problems(LIM.as_plan_dict()) == [], chk
    # independent geometry reference: shapely distance of the dense curve to every obstacle
    from shapely.geometry import LineString, Polygon

    _, pos, _, _ = r.graph_trajectory.sample(80)
    line = LineString(pos)
    assert min(line.distance(Polygon(o)) for o in scen.obstacles) >= LIM.margin_m - 1e-9
    doc = plan_document(r, planner)
    assert doc["status"] == "ok" and doc["graph"]["edges_after_cut"] == r.edges_after_cut
    assert len(doc["graph_trajectory"]["segments"]) == len(r.graph_path) - 1


def test_scenario_limits_may_only_tighten_the_robots_unless_a_point_mass_study():
    from polyhop.planning.scenario import ScenarioError

    base = ROBOT.reference_limits()
    scen = generators.boxes(5, seed=1, vmax_mps=0.3, amax_mps2=1.0, margin_m=0.25)
    lim = resolve_limits(ROBOT, scen)
    assert (lim.vmax_mps, lim.amax_mps2, lim.margin_m) == (0.3, 1.0, 0.25)
    assert resolve_limits(ROBOT, generators.boxes(5, seed=1)).vmax_mps == base.vmax_mps
    for kw, field in (
        ({"vmax_mps": 1e300}, "limits.vmax"),
        ({"amax_mps2": 3.0}, "limits.amax"),
        ({"margin_m": 0.05}, "limits.margin"),
    ):
        scen = generators.boxes(5, seed=1, **kw)
        with pytest.raises(ScenarioError, match="may only tighten.*--point-mass") as e:
            resolve_limits(ROBOT, scen)
        assert e.value.field == field
        lim = resolve_limits(ROBOT, scen, point_mass=True)  # taken as given
        assert getattr(lim, next(iter(kw))) == next(iter(kw.values()))


def test_incremental_cut_plans_exactly_as_the_full_cut(tmp_path):
    """A replan sequence (one obstacle moved, the same set again, a new start, one obstacle
    removed, everything moved) gives the same plans with the incremental cut as without."""
    graph = GraphConfig(cache_dir=str(tmp_path), density_per_m2=4.0)
    inc = Planner((0.0, 0.0, 4.0, 4.0), LIM, PlannerConfig(graph=graph))
    full = Planner(
        (0.0, 0.0, 4.0, 4.0), LIM, PlannerConfig(graph=graph, incremental_max_changed=0.0)
    )
    assert not isinstance(full.cutter, type(inc.cutter))
    scen = generators.forest(40, seed=3, size_m=4.0, radius_m=(0.08, 0.2), clearance_m=0.4)
    rng = np.random.default_rng(0)
    polys = [np.asarray(p) for p in scen.obstacles]
    start = np.asarray(scen.start, dtype=float)
    updates = []
    for tick in range(12):
        if tick in (1, 2, 5, 8):
            i = int(rng.integers(len(polys)))
            polys[i] = polys[i] + rng.normal(0.0, 0.05, 2)
        elif tick == 4:
            start = start + np.array([0.05, 0.0, 0.0, 0.0])
        elif tick == 6:
            polys.pop(3)
        elif tick == 10:
            polys = [p + rng.normal(0.0, 0.005, 2) for p in polys]
        a, b = inc.plan(start, scen.goal, polys), full.plan(start, scen.goal, polys)
        assert a.status == b.status and a.message == b.message
        np.testing.assert_array_equal(a.keep, b.keep)
        np.testing.assert_array_equal(a.graph_path, b.graph_path)
        assert a.cost_m == b.cost_m
        assert b.cut_update == "full"
        updates.append(a.cut_update)
    assert updates[0] == "full" and updates[3] == updates[4] == "unchanged"
    assert updates[1] == updates[6] == "incremental" and updates[10] == "full"
