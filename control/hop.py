"""Flight/stance detection from the robot's own signals, and the leg (hop) controller.

Phase detection uses only what the robot reports about itself: the
spring's compression and compression rate and the torso's vertical velocity. Never a
simulator contact. In flight the foot motor holds the spring compressed by a *preload*; at
touchdown the ground pushes the foot further in, quickly, while the torso is falling: that is
the touchdown event, and the motor lets go so the stored energy is released into the hop. The
spring then extends; when it is back near full extension the foot leaves the ground
(liftoff), and the set point ramps back to the preload. Once per hop the preload is adapted to
the apex height seen in the flight just ended.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from polyhop.hardware import HopConfig, LegConfig

__all__ = ["Phase", "PhaseDetector", "LegController", "HopEvent"]


class Phase(enum.IntEnum):
    FLIGHT = 0
    STANCE = 1


@dataclass(frozen=True, slots=True)
class HopEvent:
    """A phase change: ``kind`` is ``"touchdown"`` or ``"liftoff"``, at controller time."""

    kind: str
    t_s: float


class PhaseDetector:
    """Flight/stance from compression ``x`` (m), its rate ``xd`` (m/s) and torso ``vz`` (m/s).

    Touchdown: in flight for at least ``min_flight_s``, ``x`` above the set point by
    ``touchdown_excess_m``, ``xd > touchdown_rate_mps`` and the torso not rising.
    Liftoff: in stance for at least ``min_stance_s`` and ``x < liftoff_compression_m``.
    """

    def __init__(self, config: HopConfig, t0_s: float = 0.0) -> None:
        self.config = config
        self.reset(t0_s)

    def reset(self, t0_s: float = 0.0) -> None:
        self.phase = Phase.FLIGHT
        self.since_s = t0_s

    def update(
        self, t_s: float, x: float, xd: float, vz: float, setpoint_m: float
    ) -> HopEvent | None:
        c = self.config
        dwell = t_s - self.since_s
        if self.phase is Phase.FLIGHT:
            if (
                dwell >= c.min_flight_s
                and x > setpoint_m + c.touchdown_excess_m
                and xd > c.touchdown_rate_mps
                and vz <= 0.0
            ):
                self.phase, self.since_s = Phase.STANCE, t_s
                return HopEvent("touchdown", t_s)
        elif dwell >= c.min_stance_s and x < c.liftoff_compression_m:
            self.phase, self.since_s = Phase.FLIGHT, t_s
            return HopEvent("liftoff", t_s)
        return None


class LegController:
    """Foot-motor force: hold the preload in flight, release in stance, adapt the preload.

    Args:
        config: ``hop:`` section.
        leg: ``leg:`` section (spring stiffness, force limit).
    """

    def __init__(self, config: HopConfig, leg: LegConfig) -> None:
        self.config = config
        self.leg = leg
        self.detector = PhaseDetector(config)
        self.reset()

    def reset(self, t0_s: float = 0.0) -> None:
        self.detector.reset(t0_s)
        self.preload_m = self.config.preload_m
        self.setpoint_m = 0.0
        self.apex_m = float("-inf")  # highest torso z seen in the current flight
        self.last_apex_m = float("nan")
        self.hops = 0
        self._liftoff_s = t0_s

    @property
    def phase(self) -> Phase:
        return self.detector.phase

    def step(
        self, t_s: float, x: float, xd: float, z: float, vz: float
    ) -> tuple[float, HopEvent | None]:
        """One tick.

        Args:
            t_s: Controller time, s.
            x: Spring compression, m. xd: its rate, m/s.
            z: Torso height, m (world). vz: torso vertical velocity, m/s (world).

        Returns:
            Foot motor force (N, positive compresses; within ±force_max_n) and the phase event
            of this tick, if any.
        """
        c = self.config
        event = self.detector.update(t_s, x, xd, vz, self.setpoint_m)
        if event is not None:
            if event.kind == "touchdown":
                if self.apex_m > float("-inf"):
                    self.last_apex_m = self.apex_m
                    err = c.apex_target_m - self.apex_m
                    self.preload_m = min(
                        max(self.preload_m + c.apex_gain * err, c.preload_min_m), c.preload_max_m
                    )
                self.hops += 1
            else:
                self._liftoff_s = t_s
                self.apex_m = float("-inf")
        if self.detector.phase is Phase.STANCE:
            self.setpoint_m = 0.0
            return 0.0, event
        self.apex_m = max(self.apex_m, z)
        ramp = min(1.0, (t_s - self._liftoff_s) / c.retract_s) if c.retract_s > 0 else 1.0
        self.setpoint_m = self.preload_m * ramp
        f = (
            self.leg.spring_n_per_m * self.setpoint_m
            + c.foot_kp_n_per_m * (self.setpoint_m - x)
            - c.foot_kd_ns_per_m * xd
        )
        fmax = self.leg.force_max_n
        return min(max(f, -fmax), fmax), event
