"""Lockstep runs used by the CLI and the tests: hop in place, track a plan's trajectory.

Both drive the controller through the in-process MuJoCo link (lockstep, faster than real time)
and return the recorded log and a JSON-ready summary.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass

import numpy as np

from polyhop.control.link import MujocoLinkConfig, make_link
from polyhop.control.reference import HoldReference, TrajectoryReference
from polyhop.control.session import ControlSession, RunLog
from polyhop.planning.scenario import Scenario
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import RobotConfig
from polyhop.sim.evaluate import hop_stats, min_clearance, tracking_errors
from polyhop.sim.link import MujocoLink
from polyhop.sim.simulator import ObstacleMove

__all__ = ["RunOutcome", "run_hop", "run_track"]

log = logging.getLogger(__name__)


@dataclass
class RunOutcome:
    log: RunLog
    summary: dict
    contacts_xy: np.ndarray  # (K, 2) torso xy at the onset of each contact episode


def run_hop(
    robot: RobotConfig, duration_s: float, *, stop: threading.Event | None = None
) -> RunOutcome:
    """Hop in place at the origin for ``duration_s`` of simulated time."""
    link = make_link(MujocoLinkConfig(), robot)
    with link:
        session = ControlSession(robot, link)
        session.controller.reset(0.0, hold_xy=np.zeros(2))
        res = session.run(HoldReference(np.zeros(2)), duration_s, stop=stop)
    arr = res.log.arrays()
    summary = {
        "kind": "hop",
        "duration_s": float(arr["t"][-1]) if len(arr["t"]) else 0.0,
        "hop": hop_stats(arr, t_from_s=1.0),
        "drift_m": float(np.nanmax(np.hypot(arr["torso_pos"][:, 0], arr["torso_pos"][:, 1]))),
        "loop": res.loop.as_dict(),
        "link": res.link,
        "controller": res.controller,
    }
    return RunOutcome(res.log, summary, np.zeros((0, 2)))


def run_track(
    robot: RobotConfig,
    scenario: Scenario,
    trajectory: BezierTrajectory,
    *,
    lead_s: float = 1.0,
    tail_s: float = 2.0,
    goal_tolerance_m: float | None = None,
    moves: tuple[ObstacleMove, ...] = (),
    stop: threading.Event | None = None,
) -> RunOutcome:
    """Track ``trajectory`` (plan time 0 = ``lead_s`` into the run) among the scenario's
    obstacles, starting at rest at the trajectory's first point.

    Args:
        robot: Robot config.
        scenario: Obstacles, workspace, goal.
        trajectory: Reference (plan file's ``trajectory``).
        lead_s: Hopping in place before the reference starts.
        tail_s: Time after its end.
        goal_tolerance_m: Final distance to the goal that counts as reached (default: the
            configured position tube).
        moves: Scripted obstacle moves (simulated time).
        stop: Ends the run early when set.
    """
    start_xy = trajectory.control_points[0, 0]
    link = make_link(MujocoLinkConfig(), robot, scenario=scenario)
    assert isinstance(link, MujocoLink)  # what a MujocoLinkConfig makes
    contact_steps = 0
    episodes: dict[int, int] = {}
    onset_xy: list[np.ndarray] = []
    active: set[tuple[int, str]] = set()
    with link:
        sim = link.sim
        assert sim is not None  # set by open
        sim.reset(start_xy=start_xy)
        if moves:
            sim.schedule(moves)

        def on_tick(t: float, state, out) -> None:
            nonlocal contact_steps, active
            now = {(c.obstacle, c.robot_geom) for c in sim.contacts()}
            if now:
                contact_steps += 1
                for key in now - active:
                    episodes[key[0]] = episodes.get(key[0], 0) + 1
                    onset_xy.append(sim.data.qpos[0:2].copy())
            active = now

        session = ControlSession(robot, link)
        session.controller.reset(0.0, hold_xy=start_xy)
        ref = TrajectoryReference(trajectory.starting_at(lead_s))
        res = session.run(ref, lead_s + trajectory.duration_s + tail_s, stop=stop, on_tick=on_tick)
        polygons = sim.obstacle_polygons()
    arr = res.log.arrays()
    err = tracking_errors(arr)
    tube = robot.tube
    goal = np.asarray(scenario.goal[:2])
    final = arr["torso_pos"][-1, :2]
    tol = tube.position_m if goal_tolerance_m is None else goal_tolerance_m
    d_centre, clearance = min_clearance(arr["torso_pos"][:, :2], polygons, robot.body.radius_m)
    summary = {
        "kind": "track",
        "duration_s": float(arr["t"][-1]) if len(arr["t"]) else 0.0,
        "reference_duration_s": trajectory.duration_s,
        "lead_s": lead_s,
        "tail_s": tail_s,
        "tracking": err,
        "tube": {"position_m": tube.position_m, "velocity_mps": tube.velocity_mps},
        "within_tube": bool(
            max(err["max_abs_pos_m"]) <= tube.position_m
            and max(err["max_abs_vel_mps"]) <= tube.velocity_mps
        ),
        "contacts": {
            "count": int(sum(episodes.values())),
            "ticks": contact_steps,
            "by_obstacle": {str(k): v for k, v in sorted(episodes.items())},
        },
        "min_clearance_m": clearance if math.isfinite(clearance) else None,
        "min_centre_distance_m": d_centre if math.isfinite(d_centre) else None,
        "margin_m": robot.reference_limits().margin_m,
        "goal": goal.tolist(),
        "final_position_m": final.tolist(),
        "final_goal_distance_m": float(np.hypot(*(final - goal))),
        "goal_tolerance_m": tol,
        "goal_reached": bool(np.hypot(*(final - goal)) <= tol),
        "hop": hop_stats(arr),
        "loop": res.loop.as_dict(),
        "link": res.link,
        "controller": res.controller,
    }
    return RunOutcome(res.log, summary, np.array(onset_xy).reshape(-1, 2))
