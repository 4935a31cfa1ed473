"""Closed loop in lockstep MuJoCo: hop in place, a straight line at the limit, a planned path
through the demo forest, and the measured tube against the configured one (Theorem 1's
tracking-invariant assumption, checked on our own robot model)."""

from __future__ import annotations

import numpy as np
import pytest

from polyhop.commands.common import DEFAULT_PLANNER
from polyhop.config import load_config
from polyhop.planning.planfile import plan_scenario
from polyhop.planning.planner import PlannerConfig
from polyhop.planning.scenario import load_scenario, scenario_from_dict
from polyhop.robot import CONFIG_DIR
from polyhop.sim.evaluate import tilt_series
from polyhop.sim.runs import run_hop, run_track
from polyhop.tools.characterize import chain_from_accelerations, characterize


def test_hops_in_place_for_20_s(robot):
    out = run_hop(robot, 20.0)
    a = out.log.arrays()
    assert a["t"][-1] == pytest.approx(19.999)
    assert np.all(a["status"] == 0)
    assert np.max(tilt_series(a["quat"])) < 0.3
    assert np.min(a["torso_pos"][:, 2]) > 0.25
    h = out.summary["hop"]
    assert h["hops"] >= 50
    assert 0.28 < h["period_s"] < 0.42  # ARCHER-like: ≈0.34 s
    assert 0.04 < h["stance_s"] < 0.09  # ≈0.07 s
    assert h["apex_m"] == pytest.approx(robot.hop.apex_target_m, abs=0.02)
    assert out.summary["drift_m"] < 0.02


def _open_field(goal):
    return scenario_from_dict(
        {
            "name": "open",
            "workspace": [-1, -1, 3, 1],
            "start": [0, 0, 0, 0],
            "goal": goal,
            "obstacles": [],
        }
    )


def test_straight_2m_at_the_velocity_limit(robot):
    lim = robot.reference_limits()
    v, a = lim.vmax_mps, lim.amax_mps2
    ta = v / a
    cruise = (2.0 - v * ta) / v
    traj = chain_from_accelerations((0, 0, 0, 0), [(ta, (a, 0)), (cruise, (0, 0)), (ta, (-a, 0))])
    assert traj.evaluate(traj.duration_s)[0] == pytest.approx(2.0)
    out = run_track(robot, _open_field([2.0, 0.0, 0.0, 0.0]), traj)
    s = out.summary
    assert s["within_tube"], s["tracking"]
    assert s["contacts"]["count"] == 0 and s["goal_reached"]
    assert max(s["tracking"]["max_abs_vel_mps"]) < robot.tube.velocity_mps


@pytest.fixture(scope="module")
def forest_plan(robot):
    scenario = load_scenario(CONFIG_DIR / "scenarios" / "demo-forest.yaml")
    result, _ = plan_scenario(scenario, robot, load_config(PlannerConfig, DEFAULT_PLANNER))
    assert result.ok, result.message
    return scenario, result.trajectory


def test_planned_path_through_the_forest(robot, forest_plan):
    scenario, traj = forest_plan
    assert len(scenario.obstacles) == 50
    out = run_track(robot, scenario, traj)
    s = out.summary
    assert s["contacts"]["count"] == 0 and s["contacts"]["ticks"] == 0
    assert s["within_tube"], s["tracking"]
    assert s["goal_reached"], s["final_goal_distance_m"]
    # the disc of the body never came closer than the position tube allows
    assert s["min_clearance_m"] > 0.0
    assert s["hop"]["max_tilt_rad"] <= robot.tube.tilt_rad  # the body cover of the margin holds


def test_configured_tube_contains_the_measured_one(robot):
    res = characterize(robot)
    t = res["tube"]
    assert res["contained"], (t, res["configured_tube"])
    assert t["position_m"] <= robot.tube.position_m
    assert t["velocity_mps"] <= robot.tube.velocity_mps
    # and the state box X_d of Theorem 1 holds: |v_i| <= vmax_state
    assert res["max_speed_mps"] <= robot.reduced_order.vmax_state_mps
    # the leg and foot stay within the margin's body cover: the torso never tilted past the
    # tilt the cover assumes
    assert t["tilt_rad"] <= robot.tube.tilt_rad
    assert robot.reference_limits().margin_m == robot.body_cover_m() + robot.tube.position_m
    names = {c["name"] for c in res["cases"]}
    assert {
        "hold",
        "line_x",
        "line_y",
        "diagonal",
        "slalom",
        "stop_and_go",
        "retimed_forest",
        "retimed_reversal",
    } <= names
