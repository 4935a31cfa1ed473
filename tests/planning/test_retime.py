"""Re-timing of graph paths (planning/retime.py): certified, faster, from the actual start."""

import numpy as np
import pytest

from polyhop.config import load_config
from polyhop.planning.limits import resolve_limits
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.planner import Planner, PlannerConfig
from polyhop.planning.safety import check
from polyhop.planning.scenario import load_scenario
from polyhop.robot import CONFIG_DIR, load_robot


@pytest.fixture(scope="module")
def demo():
    sc = load_scenario(CONFIG_DIR / "scenarios" / "demo-forest.yaml")
    lim = resolve_limits(load_robot(), sc)
    cfg = load_config(PlannerConfig, CONFIG_DIR / "planner" / "default.yaml")
    planner = Planner(sc.workspace, lim, cfg)
    return sc, planner, ObstacleSet.from_polygons(list(sc.obstacles), lim.margin_m)


def _certified(traj, start, goal, obs, planner):
    assert check(traj, 0.0, 0.0, obs, planner.envelope).ok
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
