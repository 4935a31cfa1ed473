"""Re-timing of graph paths (planning/retime.py): certified, faster, from the actual start."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polyhop.config import load_config
from polyhop.planning import generators
from polyhop.planning.graph import GraphConfig
from polyhop.planning.limits import resolve_limits
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.retime import bang_bang_time, line_knots
from polyhop.planning.safety import check
from polyhop.planning.scenario import Scenario, load_scenario
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points
from polyhop.robot import CONFIG_DIR, ReferenceLimits, load_robot
from polyhop.tools.judge import judge


@pytest.fixture(scope="module")
def demo():
    sc = load_scenario(CONFIG_DIR / "scenarios" / "demo-forest.yaml")
    lim = resolve_limits(load_robot(), sc)
    cfg = load_config(PlannerConfig, CONFIG_DIR / "planner" / "default.yaml")
    planner = Planner(sc.workspace, lim, cfg)
    return sc, planner, ObstacleSet.from_polygons(list(sc.obstacles), lim.margin_m)


def _certified(traj, start, goal, obs, planner):
    assert check(traj, 0.0, obs, planner.envelope).ok
    dp, dv = traj.continuity_error()
    assert dp < 1e-9 and dv < 1e-9
    np.testing.assert_allclose(traj.evaluate(0.0), start[:2], atol=1e-9)
    np.testing.assert_allclose(traj.evaluate(0.0, 1), start[2:], atol=1e-9)
    np.testing.assert_allclose(traj.evaluate(traj.duration_s), goal[:2], atol=1e-9)
    np.testing.assert_allclose(traj.evaluate(traj.duration_s, 1), 0.0, atol=1e-9)


def test_retimed_plan_is_certified_and_faster(demo):
    sc, planner, obs = demo
    r = planner.plan(sc.start, sc.goal, obs)
    assert r.ok and r.retime is not None and r.retime.retimed, r.message
    assert r.trajectory.duration_s < 0.8 * r.graph_trajectory.duration_s
    _certified(r.trajectory, np.asarray(sc.start), np.asarray(sc.goal), obs, planner)


def test_retime_from_moving_starts_keeps_the_start_state(demo):
    sc, planner, obs = demo
    first = planner.plan(sc.start, sc.goal, obs).trajectory
    for t in np.linspace(0.5, first.duration_s - 1.0, 4):
        start = np.concatenate([first.evaluate(t), first.evaluate(t, 1)])
        r = planner.plan(start, sc.goal, obs)
        assert r.ok, r.message
        _certified(r.trajectory, start, np.asarray(sc.goal), obs, planner)
        assert r.trajectory.duration_s <= r.graph_trajectory.duration_s


# ------------------------------------------------------------------ closed forms, independent judge

BENCH = ReferenceLimits(vmax_mps=0.5, amax_mps2=1.0, margin_m=0.1)  # the comparison limits
FIELD = (0.0, 0.0, 6.0, 6.0)


def _judged(traj, sc, lim=BENCH):
    j = judge(
        traj,
        obstacles=sc.obstacles,
        margin_m=lim.margin_m,
        vmax_mps=lim.vmax_mps,
        amax_mps2=lim.amax_mps2,
        start=sc.start,
        goal=sc.goal,
        workspace=sc.workspace,
    )
    assert j.ok, j.failures
    return j


@pytest.fixture(scope="module")
def field_planners(tmp_path_factory):
    """One 6 x 6 m graph, searched for time (re-timed) and for length (the graph path)."""
    g = GraphConfig(
        cache_dir=str(tmp_path_factory.mktemp("g")), segment_duration_s=0.8, density_per_m2=2.0
    )
    return {
        o: Planner(FIELD, BENCH, PlannerConfig(graph=g, objective=o))
        for o in ("time", "length", "weighted")
    }


@given(length=st.floats(0.05, 30.0), vmax=st.floats(0.1, 3.0), amax=st.floats(0.1, 5.0))
def test_line_knots_is_the_quantised_bang_bang(length, vmax, amax):
    dt = 0.1
    s, v = line_knots(length, vmax, amax, dt)
    assert s[0] == 0 and s[-1] == length and v[0] == 0 and v[-1] == 0
    cp = states_to_control_points(np.c_[s[:-1], v[:-1]], np.c_[s[1:], v[1:]], dt)
    traj = BezierTrajectory(cp, np.full(len(cp), dt))
    t = np.linspace(0, traj.duration_s, 20 * len(cp) + 1)
    assert np.abs(traj.evaluate(t, 1)).max() <= vmax * (1 + 1e-9)
    assert np.abs(traj.evaluate(t, 2)).max() <= amax * (1 + 1e-9)
    bb = bang_bang_time(length, vmax, amax)
    assert bb - 1e-9 <= traj.duration_s <= bb + 2 * dt + 1e-9


@pytest.mark.parametrize("goal", [(5.5, 1.0), (5.5, 5.5), (1.7, 5.5)])
def test_straight_corridor_within_two_percent_of_bang_bang(field_planners, goal):
    """Rest to rest along a free line: the per-axis bang-bang time (the axis that moves most
    sets it), within 2 % once the line is long against dt."""
    sc = Scenario(name="line", workspace=FIELD, start=(0.5, 1.0, 0, 0), goal=(*goal, 0, 0))
    r = field_planners["weighted"].plan(sc.start, sc.goal, [])
    assert r.ok and r.retime.retimed, r.message
    d = np.subtract(goal, sc.start[:2])
    big = np.abs(d).max() / np.hypot(*d)  # the direction's largest axis component
    bb = bang_bang_time(float(np.hypot(*d)), BENCH.vmax_mps / big, BENCH.amax_mps2 / big)
    assert bb - 1e-9 <= r.trajectory.duration_s <= 1.02 * bb
    _judged(r.trajectory, sc)


def test_right_angle_turn_between_its_closed_form_bounds(field_planners):
    """Down a 1.2 m wide corridor and right: no path beats the per-axis bang-bang of the longer
    leg, and stopping at the corner (two bang-bangs) is what rounding it must beat."""
    wall = np.array([[1.6, 1.6], [6.0, 1.6], [6.0, 6.0], [1.6, 6.0]])
    sc = Scenario(
        name="turn",
        workspace=FIELD,
        start=(0.8, 5.4, 0, 0),
        goal=(5.4, 0.8, 0, 0),
        obstacles=(wall,),
    )
    obs = ObstacleSet.from_polygons([wall], BENCH.margin_m)
    r = field_planners["weighted"].plan(sc.start, sc.goal, obs)
    assert r.ok and r.retime.retimed, r.message
    leg = 4.6
    lower = bang_bang_time(leg, BENCH.vmax_mps, BENCH.amax_mps2)
    stop_at_corner = 2 * lower
    assert lower <= r.trajectory.duration_s <= stop_at_corner
    assert r.retime.corners >= 1 and r.retime.stops == 0
    _judged(r.trajectory, sc)


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 10_000), n=st.integers(0, 25))
def test_every_retimed_piece_is_certified_and_never_slower_than_length(field_planners, seed, n):
    """Random clutter: every re-timed piece inside F and G and missing every inflated obstacle
    (the safety kernel), the independent judge agrees against the original obstacles, and the
    time objective is never slower than the length objective on the same graph."""
    sc = generators.forest(n, seed=seed, size_m=FIELD[2], clearance_m=0.8)
    obs = ObstacleSet.from_polygons(list(sc.obstacles), BENCH.margin_m)
    by = {o: p.plan(sc.start, sc.goal, obs) for o, p in field_planners.items()}
    if not by["length"].ok:
        assert not by["time"].ok  # the same graph: no path for one is no path for the other
        return
    for o in ("time", "weighted"):
        r = by[o]
        assert r.ok, r.message
        _certified(r.trajectory, np.asarray(sc.start), np.asarray(sc.goal), obs, field_planners[o])
        _judged(r.trajectory, sc)
    assert by["time"].trajectory.duration_s <= by["length"].trajectory.duration_s + 1e-9


@pytest.mark.parametrize("speed, accel", [(0.6, 1.0), (1.0, 0.5), (0.7, 0.4)])
def test_speed_and_accel_fractions_bound_the_plan(speed, accel, tmp_path):
    """retime.speed_fraction / accel_fraction: the judge holds the plan to that share of the
    limits (dense samples), and the gentler plan is slower than the full one on the same
    graph, but still faster than the graph path."""
    g = GraphConfig(cache_dir=str(tmp_path), segment_duration_s=0.8, density_per_m2=2.0)
    sc = generators.forest(12, seed=3, size_m=FIELD[2], clearance_m=0.8)
    obs = ObstacleSet.from_polygons(list(sc.obstacles), BENCH.margin_m)
    full = Planner(FIELD, BENCH, PlannerConfig(graph=g)).plan(sc.start, sc.goal, obs)
    cfg = load_config(
        PlannerConfig,
        CONFIG_DIR / "planner" / "default.yaml",
        overrides=[
            f"graph.cache_dir={tmp_path}",
            "graph.segment_duration_s=0.8",
            "graph.density_per_m2=2.0",
            f"retime.speed_fraction={speed}",
            f"retime.accel_fraction={accel}",
        ],
    )
    r = Planner(FIELD, BENCH, cfg).plan(sc.start, sc.goal, obs)
    assert full.ok and r.ok and r.retime.retimed, r.message
    scaled = ReferenceLimits(
        vmax_mps=speed * BENCH.vmax_mps, amax_mps2=accel * BENCH.amax_mps2, margin_m=BENCH.margin_m
    )
    _judged(r.trajectory, sc, scaled)
    assert full.trajectory.duration_s < r.trajectory.duration_s < r.graph_trajectory.duration_s


def test_retime_fractions_out_of_range_are_refused():
    from polyhop.planning.retime import RetimeConfig

    for bad in ({"speed_fraction": 0.0}, {"accel_fraction": 1.5}):
        with pytest.raises(ValueError, match="retime config"):
            RetimeConfig(**bad)
