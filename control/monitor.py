"""Control's collision monitor: the last line of defence, inside the 1 kHz process.

The role Nav2's ``collision_monitor`` plays beside a planner and a controller, with the stack's
own geometry: control subscribes to the obstacles directly (not through the planner or the
MPC, which may be dead or frozen) and, at its own rate, decides whether the reference it tracks
may still be followed. It brakes along that reference, with the certified stop of
:mod:`polyhop.planning.safety` (the same kernel the MPC's gate uses), when

* the reference would meet an obstacle within ``horizon_s`` (checked every ``period_s`` of
  robot clock and on every new obstacle set: a moved obstacle is acted on at once);
* the reference expired: its ``expires_s``, or ``reference_timeout_s`` after it arrived,
  passed on the robot clock (the MPC stopped publishing);
* the newest obstacle set is older than ``obstacles_timeout_s`` of wall clock (nothing says
  the way is still clear; perception or the sim stopped).

A new reference is refused (the tracked one stays) when it fails the same check over
``horizon_s``, when its value now is farther than ``accept_tube_scale`` tubes from the
measured state (a reference that jumped away from the robot), or before any obstacle set
arrived. A stop is itself watched: an obstacle that moves onto it gives a shorter stop.

Braking starts on the tick that sees the cause: the monitor runs inside the control loop, so
its reaction time is one tick plus the obstacle message's transport (target: 50 ms).
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any, Optional

import numpy as np
from numpy.typing import NDArray

from polyhop.control.reference import ReferenceSignal, TrajectoryReference
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.safety import Envelope, certified_stop, check, state_at, tube_excess

__all__ = ["MonitorConfig", "CollisionMonitor", "Decision"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]


@dataclasses.dataclass(frozen=True, kw_only=True)
class MonitorConfig:
    horizon_s: float = 1.0  # the reference is checked this far ahead (>= the braking time)
    period_s: float = 0.01  # robot clock between two checks of the tracked reference
    obstacles_timeout_s: float = 2.0  # wall clock: an older obstacle set stops the robot
    # a new reference whose value now is more than this many tubes (per axis) from the measured
    # state is refused: it jumped away from the robot
    accept_tube_scale: float = 2.0
    stop_step_s: float = 0.05  # braking points of a stop, this far apart along the reference

    def __post_init__(self) -> None:
        for name in (
            "horizon_s",
            "period_s",
            "obstacles_timeout_s",
            "accept_tube_scale",
            "stop_step_s",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"monitor.{name} must be finite and > 0, got {v!r}")


@dataclasses.dataclass(frozen=True)
class Decision:
    """A brake the monitor asks for.

    Attributes:
        reference: the stop to track from now.
        reason: ``collision``, ``expired``, ``stale_obstacles``.
        detail: one line for a person.
        certified: the stop passed the checks.
        late_ms: how long after its cause it was decided: after the expiry (robot clock) or
            after the obstacle set that showed the collision arrived (wall clock); ``nan``
            when the cause has no instant (stale obstacles).
    """

    reference: TrajectoryReference
    reason: str
    detail: str
    certified: bool
    late_ms: float


class CollisionMonitor:
    """See the module docstring.

    Args:
        config: rates and limits.
        envelope: dynamics bounds a reference must keep (the robot's reference limits).
        margin_m: obstacle inflation (the robot's body-plus-tube margin).
        tube: ``(position_m, velocity_mps)`` the tracking tube's half-widths.
        clock: wall clock for the obstacles' age (``time.monotonic``; tests pass a fake).
    """

    def __init__(
        self,
        config: MonitorConfig,
        envelope: Envelope,
        margin_m: float,
        tube: tuple[float, float],
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.config = config
        self.envelope = envelope
        self.margin_m = float(margin_m)
        self.tube = (float(tube[0]), float(tube[1]))
        self.clock = clock
        self._lock = threading.Lock()
        self._obstacles: Optional[ObstacleSet] = None
        self._digest = b""
        self._received_s = -math.inf  # wall clock of the newest obstacle message
        self._changed_s = -math.inf  # wall clock of the newest message with new content
        self._generation = 0  # +1 per content change
        self._checked_gen = -1
        self._next_check_s = -math.inf
        self._stop_ref: Optional[TrajectoryReference] = None  # the last stop this monitor made
        self._stop_gen = -1  # the obstacle set it was made against
        self._reacted_gen = -1  # the obstacle set whose reaction time was recorded
        self._last_now_s = -math.inf
        self.counters: dict[str, int] = {}

    # -- obstacles (zenoh's thread) --------------------------------------------------------
    def set_obstacles(
        self,
        vertices_m: _F64,
        counts: NDArray[np.integer[Any]],
        received_s: Optional[float] = None,
    ) -> bool:
        """A new obstacle message (flat layout, raw polygons). Returns whether its content
        changed (then the set is rebuilt and the tracked reference re-checked next tick)."""
        now = self.clock() if received_s is None else received_s
        digest = hashlib.blake2b(
            np.ascontiguousarray(counts).tobytes() + np.ascontiguousarray(vertices_m).tobytes(),
            digest_size=16,
        ).digest()
        if digest == self._digest:
            self._received_s = now
            return False
        obs = ObstacleSet.from_flat(vertices_m, counts, self.margin_m)
        with self._lock:
            self._obstacles, self._digest = obs, digest
            self._received_s = self._changed_s = now
            self._generation += 1
        return True

    @property
    def obstacles(self) -> Optional[ObstacleSet]:
        return self._obstacles

    def obstacles_age_s(self) -> float:
        return self.clock() - self._received_s

    # -- a new reference -------------------------------------------------------------------
    def refuse(
        self, ref: TrajectoryReference, now_s: float, state: Optional[_F64]
    ) -> Optional[str]:
        """Why a new reference may not replace the tracked one (``None``: it may)."""
        obs = self._obstacles
        if obs is None:
            return "no_obstacles"
        if self.obstacles_age_s() > self.config.obstacles_timeout_s:
            return "stale_obstacles"
        if now_s > ref.expires_s:  # it would be braked along on this very tick
            return "expired"
        if state is not None:
            k = self.config.accept_tube_scale
            ep, ev = tube_excess(
                state,
                state_at(ref.trajectory, now_s),
                k * self.tube[0],
                k * self.tube[1],
            )
            if ep > 0.0 or ev > 0.0:
                return "off_tube"
        v = check(ref.trajectory, now_s, obs, self.envelope, horizon_s=self.config.horizon_s)
        return None if v.ok else v.reason

    # -- every tick ------------------------------------------------------------------------
    def watch(self, ref: ReferenceSignal, now_s: float) -> Optional[Decision]:
        """Whether to brake along the tracked reference now (called every control tick; it
        does real work only when a check is due, on new obstacles or at an expiry)."""
        if not isinstance(ref, TrajectoryReference):
            return None  # a hold: hopping in place, nothing to brake
        obs = self._obstacles
        c = self.config
        age = self.obstacles_age_s()
        if obs is None:
            return None
        if not ref.is_stop and age > c.obstacles_timeout_s:
            return self._brake(
                ref,
                now_s,
                obs,
                "stale_obstacles",
                f"obstacles {age:.2f} s old (> {c.obstacles_timeout_s} s)",
                math.nan,
            )
        if not ref.is_stop and now_s > ref.expires_s:
            return self._brake(
                ref,
                now_s,
                obs,
                "expired",
                f"reference expired {1e3 * (now_s - ref.expires_s):.0f} ms ago",
                1e3 * (now_s - ref.expires_s),
            )
        with self._lock:  # the set and its generation together (set_obstacles' thread)
            latest, gen, changed_s = self._obstacles, self._generation, self._changed_s
        if latest is not None:  # always: a set once received is only ever replaced
            obs = latest
        if now_s < self._last_now_s:  # the robot clock went back (a reset): check at once
            self._next_check_s = -math.inf
        self._last_now_s = now_s
        if gen == self._checked_gen and now_s < self._next_check_s:
            return None
        if ref.is_stop and ref is self._stop_ref and gen == self._stop_gen:
            return None  # a stop made against these very obstacles: braking again changes nothing
        self._checked_gen, self._next_check_s = gen, now_s + c.period_s
        self.counters["checks"] = self.counters.get("checks", 0) + 1
        v = check(ref.trajectory, now_s, obs, self.envelope, horizon_s=c.horizon_s)
        if v.ok:
            return None
        # reaction time of the first brake for this obstacle set (not of a repeat)
        late = 1e3 * (self.clock() - changed_s) if gen != self._reacted_gen else math.nan
        self._reacted_gen = gen
        return self._brake(
            ref,
            now_s,
            obs,
            "collision" if v.reason == "collision" else v.reason,
            f"{v.detail} within {c.horizon_s:.1f} s",
            late,
        )

    def _brake(
        self,
        ref: TrajectoryReference,
        now_s: float,
        obs: ObstacleSet,
        reason: str,
        detail: str,
        late_ms: float,
    ) -> Decision:
        stop = certified_stop(
            ref.trajectory,
            now_s,
            obs,
            self.envelope,
            step_s=self.config.stop_step_s,
            max_delay_s=self.config.horizon_s,
            prefer="earliest",
        )
        self.counters[f"brakes.{reason}"] = self.counters.get(f"brakes.{reason}", 0) + 1
        if not stop.certified:
            self.counters["brakes.uncertified"] = self.counters.get("brakes.uncertified", 0) + 1
        new = TrajectoryReference(stop.trajectory, is_stop=True)
        self._checked_gen = self._stop_gen = self._generation  # checked against this set
        self._stop_ref = new
        self._next_check_s = now_s + self.config.period_s
        return Decision(new, reason, f"{detail}; {stop.detail}", stop.certified, late_ms)
