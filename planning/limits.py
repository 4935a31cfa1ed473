"""The reference limits a run plans with: the robot's, tightened by a scenario's ``limits:``.

Kept apart from the planner so that a service that needs only the limits (the MPC, control's
monitor) does not import the graph machinery (scipy's KD-tree: ~0.6 s at start-up).

A scenario may only *tighten* what the robot can do: a lower ``vmax`` or ``amax``, a wider
``margin``. The robot's limits are what its tracker was characterised at (the tube) and what
its margin covers (body plus tube), so a scenario that raised ``vmax`` to 1e300 would get a
"successful" plan no robot could follow, and a smaller margin would drop the cover. Anything
that loosens them is an error naming the field, unless the caller asks for a *point-mass
study* (``polyhop plan --point-mass``): the scenario's limits taken as given, for a point with
no tracker, said loudly in the log and in the plan's message.
"""

from __future__ import annotations

import dataclasses
import logging

from polyhop.planning.scenario import Scenario, ScenarioError
from polyhop.robot import ReferenceLimits, RobotConfig

__all__ = ["resolve_limits", "POINT_MASS_NOTE"]

log = logging.getLogger(__name__)

#: What a point-mass plan's message starts with.
POINT_MASS_NOTE = "point-mass study (the scenario's limits as given, not the robot's)"


def resolve_limits(
    robot: RobotConfig, scenario: Scenario, *, point_mass: bool = False
) -> ReferenceLimits:
    """The robot's reference limits with the scenario's ``limits`` applied.

    Raises:
        ScenarioError: (without ``point_mass``) a scenario ``vmax`` or ``amax`` above the
            robot's, or a ``margin`` below it; ``field`` names it.
    """
    base = robot.reference_limits()
    lim = scenario.limits
    if not point_mass:
        tighten = (
            "a scenario may only tighten the robot's limits (lower vmax or amax, a wider "
            "margin); pass --point-mass for a study of a point with no tracker"
        )
        for key, value, robot_value, worse, unit in (
            ("vmax", lim.vmax_mps, base.vmax_mps, "exceeds", "m/s"),
            ("amax", lim.amax_mps2, base.amax_mps2, "exceeds", "m/s^2"),
            ("margin", lim.margin_m, base.margin_m, "is below", "m"),
        ):
            if value is None:
                continue
            loosens = value > robot_value if key != "margin" else value < robot_value
            if loosens:
                raise ScenarioError(
                    f"{value:g} {unit} {worse} the robot's {robot_value:.4g} {unit}: {tighten}",
                    field=f"limits.{key}",
                    source=f"scenario {scenario.name}",
                )
    elif any(v is not None for v in (lim.vmax_mps, lim.amax_mps2, lim.margin_m)):
        log.warning(
            "%s: vmax %s, amax %s, margin %s; the robot %s cannot be expected to follow this plan",
            POINT_MASS_NOTE,
            lim.vmax_mps,
            lim.amax_mps2,
            lim.margin_m,
            robot.name,
        )
    return dataclasses.replace(
        base,
        vmax_mps=base.vmax_mps if lim.vmax_mps is None else lim.vmax_mps,
        amax_mps2=base.amax_mps2 if lim.amax_mps2 is None else lim.amax_mps2,
        margin_m=base.margin_m if lim.margin_m is None else lim.margin_m,
    )
