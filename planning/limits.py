"""The reference limits a run plans with: the robot's, with a scenario's ``limits:`` applied.

Kept apart from the planner so that a service that needs only the limits (the MPC, control's
monitor) does not import the graph machinery (scipy's KD-tree: ~0.6 s at start-up).
"""

from __future__ import annotations

import dataclasses

from polyhop.planning.scenario import Scenario
from polyhop.robot import ReferenceLimits, RobotConfig

__all__ = ["resolve_limits"]


def resolve_limits(robot: RobotConfig, scenario: Scenario) -> ReferenceLimits:
    """Robot-derived reference limits with the scenario's ``limits`` overrides applied."""
    base = robot.reference_limits()
    lim = scenario.limits
    return dataclasses.replace(
        base,
        vmax_mps=base.vmax_mps if lim.vmax_mps is None else lim.vmax_mps,
        amax_mps2=base.amax_mps2 if lim.amax_mps2 is None else lim.amax_mps2,
        margin_m=base.margin_m if lim.margin_m is None else lim.margin_m,
    )
