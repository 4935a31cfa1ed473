"""Reduced-order references ``x_d(t), u_d(t)`` the tracker follows, on the controller's clock.

A reference signal is a :class:`HoldReference` (a point) or a :class:`TrajectoryReference`: a
:class:`~polyhop.planning.trajectory.BezierTrajectory` (position ``(S, 4, 2)`` control points,
metres, world frame) that starts at its own ``t0_s`` on the controller's clock; before its start it
holds the first point, after its end the last point with zero velocity and acceleration. (The bus
message that carries one is :class:`polyhop.deploy.messages.Reference`; this is what the tracker
samples.)
:func:`check_reference` is how a new one is accepted or refused (NaN, in the past, ...) without
raising into the control loop.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.bezier import bernstein
from polyhop.planning.trajectory import BezierTrajectory

__all__ = [
    "RefSample",
    "ReferenceSignal",
    "HoldReference",
    "TrajectoryReference",
    "ReferenceStatus",
    "check_reference",
    "reference_from_plan",
    "REST_TOL_MPS",
]

_F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RefSample:
    """``x_d(t)`` and ``u_d(t)`` at one instant: each ``(2,)`` float64, world frame.

    Attributes:
        pos_m: Reference position, m.
        vel_mps: Reference velocity, m/s.
        acc_mps2: Reference acceleration (the reduced-order input ``u_d``), m/s².
    """

    pos_m: _F64
    vel_mps: _F64
    acc_mps2: _F64


#: A curve starting slower than this (per axis, m/s) starts at rest: the hold before it is
#: continuous with it (up to a velocity step of this size).
REST_TOL_MPS = 0.02


class ReferenceSignal:
    """Base: ``sample(t_s)`` on the controller clock; ``end_s`` after which it holds still.

    Before ``start_s`` a reference holds its first point at rest. Where the curve itself starts
    at rest that hold is its natural past (``past_is_hold``); where it starts moving, the hold
    is not a past it could have had (a velocity step), only what is read there: a reference
    cut to start a step before "now" (the MPC's) has simply left its past out.
    """

    start_s: float = -math.inf
    end_s: float = math.inf
    past_is_hold: bool = True
    expires_s: float = math.inf  # controller time after which it is not followed any more
    is_stop: bool = False  # a stop (ends at rest): followed to its end, never expires

    def sample(self, t_s: float) -> RefSample:  # pragma: no cover - interface
        raise NotImplementedError


class HoldReference(ReferenceSignal):
    """Stay at ``pos_m`` ``(2,)`` (m, world) with zero velocity: hopping in place."""

    def __init__(self, pos_m: _F64, end_s: float = math.inf) -> None:
        self._s = RefSample(np.asarray(pos_m, dtype=float).copy(), np.zeros(2), np.zeros(2))
        self.end_s = end_s

    def sample(self, t_s: float) -> RefSample:
        return self._s


class TrajectoryReference(ReferenceSignal):
    """A Bézier chain on the controller clock, from its ``t0_s`` (= :attr:`start_s`).

    Args:
        trajectory: The reference curve: cubic, planar, started at its ``t0_s``.
        expires_s: Controller time after which it must not be followed any more (control's
            collision monitor then brakes along it).
        is_stop: it is a stop (ends at rest): it never expires.

    Raises:
        ValueError: not a cubic chain of 2D points.
    """

    def __init__(
        self,
        trajectory: BezierTrajectory,
        *,
        expires_s: float = math.inf,
        is_stop: bool = False,
    ) -> None:
        self.expires_s = math.inf if is_stop else float(expires_s)
        self.is_stop = bool(is_stop)
        if trajectory.degree != 3 or trajectory.control_points.shape[2] != 2:
            raise ValueError(
                f"reference must be a planar cubic chain, got control points of "
                f"shape {trajectory.control_points.shape}"
            )
        self.trajectory = trajectory
        self.start_s = trajectory.t0_s
        self.end_s = trajectory.end_s
        cp = trajectory.control_points
        # derivative control points per segment, computed once (the hot path only evaluates)
        self._cp0 = cp
        self._cp1 = trajectory.derivative_points(1)
        self._cp2 = trajectory.derivative_points(2)
        self._starts = trajectory.start_times_s
        self._du = trajectory.durations_s
        self._end = RefSample(cp[-1, -1].copy(), np.zeros(2), np.zeros(2))
        self._first = RefSample(cp[0, 0].copy(), np.zeros(2), np.zeros(2))
        self.past_is_hold = bool(np.all(np.abs(self._cp1[0, 0]) <= REST_TOL_MPS))

    def sample(self, t_s: float) -> RefSample:
        if t_s < self.start_s:  # at the start the curve itself (its velocity, not the hold's 0)
            return self._first
        if t_s >= self.end_s:
            return self._end
        k = int(np.searchsorted(self._starts, t_s, side="right") - 1)
        s = float((t_s - self._starts[k]) / self._du[k])
        return RefSample(
            bernstein(3, s) @ self._cp0[k],
            bernstein(2, s) @ self._cp1[k],
            bernstein(1, s) @ self._cp2[k],
        )


class ReferenceStatus(enum.Enum):
    OK = "ok"
    NON_FINITE = "non_finite"  # NaN/inf anywhere (also a trajectory that failed to build)
    IN_PAST = "in_past"  # ends before now: nothing of it is left to track


def check_reference(ref: object, now_s: float) -> ReferenceStatus:
    """Whether ``ref`` may replace the current reference at controller time ``now_s``."""
    if isinstance(ref, HoldReference):
        s = ref.sample(now_s)
        return ReferenceStatus.OK if np.all(np.isfinite(s.pos_m)) else ReferenceStatus.NON_FINITE
    if not isinstance(ref, TrajectoryReference):
        return ReferenceStatus.NON_FINITE
    tr = ref.trajectory
    if not (math.isfinite(ref.start_s) and np.all(np.isfinite(tr.control_points))):
        return ReferenceStatus.NON_FINITE
    if ref.end_s < now_s:
        return ReferenceStatus.IN_PAST
    return ReferenceStatus.OK


def reference_from_plan(
    trajectory: Mapping[str, Any], start_s: float
) -> tuple[TrajectoryReference | None, ReferenceStatus]:
    """Build a reference from a plan file's ``trajectory`` object.

    Returns ``(None, NON_FINITE)`` instead of raising when the data are malformed or hold NaN.
    """
    if not math.isfinite(start_s):
        return None, ReferenceStatus.NON_FINITE
    try:
        traj = BezierTrajectory.from_dict(trajectory, start_s)
    except (ValueError, KeyError, TypeError):
        return None, ReferenceStatus.NON_FINITE
    return TrajectoryReference(traj), ReferenceStatus.OK
