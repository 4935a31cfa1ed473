"""Certifying a reference against the obstacles of *now*, and the certified stop.

This is the one implementation of "may the robot be handed this reference": the MPC service runs
it on everything it publishes (solve, fallback, hold) and control's collision monitor runs it on
what it tracks, at its own rate and on every new obstacle set.

A reference is a :class:`~polyhop.planning.trajectory.BezierTrajectory` (cubic, planar, metres,
world frame) that carries its start time ``t0_s`` on the robot clock; before ``t0_s`` it holds its
first point, after its end its last point, both at rest (how control evaluates it). :func:`check` certifies the part from
``now_s`` on (up to a horizon):

* **dynamics**: every velocity and acceleration control point of the remaining segments within
  ``vmax`` / ``amax`` per axis, and every position control point in the position box. These are
  exactly the rows of :meth:`ReachablePolytope.from_bounds` (Theorem 1) for each segment's own
  duration, written on the control points directly, so segments of any duration (braking
  segments too) are checked without building a polytope per duration. A segment split at
  ``now`` is checked whole for its derivatives (a piece's derivative points lie in the hull of
  the whole segment's, and a sliver of a millisecond would turn position rounding into
  acceleration noise: ``Δ²p / du²``);
* **collision**: the exact separating-axis test of every piece's control-point hull against every
  inflated obstacle, after a box broad phase (:func:`polyhop.planning.separating.collisions`,
  the graph cut's axes and arithmetic per pair; for the few dozen pieces of a reference it is
  2-3x faster than :func:`polyhop.planning.cut.hit_matrix`, which builds the cut's edge
  records). The
  piece that starts at ``now`` is split there (de Casteljau: its control points are convex
  combinations of the segment's, so nothing already passed can fail it).

:func:`certified_stop` is what replaces a reference that fails: the collision-free prefix of it
followed by a straight braking segment at the acceleration limit, ending at rest. The braking
segment from state ``(p, v)`` is the quadratic ``p(t) = p + v t - v t² / (2T)`` written as a
cubic, ``T = max_i |v_i| / amax``: its velocity control points ``v, 2v/3, v/3, 0`` and its
constant acceleration ``-v / T`` are inside the limits by construction, its hull is the segment
from ``p`` to ``p + v T / 2``. Braking points are tried every ``step_s`` from ``now`` along the
certified prefix (the earliest that works: the shortest stop); the first whose prefix, split piece
and braking segment all pass :func:`check`'s tests is the stop.

The mathematics and what differs from the paper: docs/design.md §6.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Optional

import numpy as np
from numpy.typing import NDArray

from polyhop.planning import bezier
from polyhop.planning.cut import hit_matrix
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.separating import collisions
from polyhop.planning.trajectory import BezierTrajectory

if TYPE_CHECKING:
    from polyhop.robot import ReferenceLimits

__all__ = [
    "Envelope",
    "Verdict",
    "Stop",
    "Vetted",
    "window",
    "state_at",
    "check",
    "braking_segment",
    "certified_stop",
    "stop_from_state",
    "piece_violations",
    "resync_needed",
    "tube_excess",
    "vet",
]

_F64 = NDArray[np.float64]
_TOL = 1e-9  # relative tolerance of the dynamics rows (rounding of subdivided control points)
_MIN_BRAKE_S = 0.05  # shortest braking segment (from rest it is a hold of this length)
_UNBOUNDED = (-math.inf, -math.inf, math.inf, math.inf)
_H1 = bezier.hodograph_matrix(3, 1.0, order=1)  # (4, 4): velocity points of a unit-time cubic
_H2 = bezier.hodograph_matrix(3, 1.0, order=2)  # (4, 4): acceleration points


@dataclasses.dataclass(frozen=True)
class Envelope:
    """What every piece of a reference must satisfy.

    Attributes:
        vmax_mps: bound on every velocity control point, per axis (m/s).
        amax_mps2: bound on every acceleration control point, per axis (m/s²).
        position_box: ``(xmin, ymin, xmax, ymax)`` metres for every position control point (the
            workspace shrunk by the position tube); unbounded by default (control's monitor has
            no workspace: only the obstacles and the dynamics bounds are checked there).
    """

    vmax_mps: float
    amax_mps2: float
    position_box: tuple[float, float, float, float] = _UNBOUNDED

    def __post_init__(self) -> None:
        if not (self.vmax_mps > 0 and self.amax_mps2 > 0):
            raise ValueError(
                f"vmax_mps={self.vmax_mps!r} and amax_mps2={self.amax_mps2!r} must be > 0"
            )
        b = self.position_box
        if len(b) != 4 or not (b[0] < b[2] and b[1] < b[3]):
            raise ValueError(f"position_box {b!r} must be (xmin, ymin, xmax, ymax), non-empty")

    @classmethod
    def from_limits(
        cls, limits: ReferenceLimits, position_box: Optional[Sequence[float]] = None
    ) -> "Envelope":
        """From :class:`~polyhop.robot.ReferenceLimits` (and a position box, default none)."""
        box = _UNBOUNDED
        if position_box is not None:
            b = tuple(float(v) for v in position_box)
            if len(b) != 4:
                raise ValueError(f"position_box {b!r} must be (xmin, ymin, xmax, ymax), non-empty")
            box = b
        return cls(float(limits.vmax_mps), float(limits.amax_mps2), box)


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The outcome of :func:`check`.

    Attributes:
        ok: the checked part is certified.
        reason: ``""`` when ok, else ``collision``, ``velocity``, ``acceleration``,
            ``workspace`` or ``not_finite`` (the first failure in time).
        detail: one line for a person.
        t_fail_s: clock time at which the first failing piece starts (``inf`` when ok).
        checked_until_s: clock time up to which the reference was checked.
    """

    ok: bool
    reason: str = ""
    detail: str = ""
    t_fail_s: float = math.inf
    checked_until_s: float = -math.inf


@dataclasses.dataclass(frozen=True)
class Stop:
    """A stop reference from :func:`certified_stop` or :func:`stop_from_state`.

    Attributes:
        trajectory: prefix pieces then the braking segment (ends at rest), starting at ``now``.
        brake_s: clock time at which braking starts.
        certified: every piece passed the dynamics and collision tests. ``False`` only when no
            candidate passed: then it is the braking segment from ``now`` anyway (stopping is
            still the best the robot can do), and the caller must report it as uncertified.
        detail: one line for a person.
    """

    trajectory: BezierTrajectory
    brake_s: float
    certified: bool
    detail: str


# ---------------------------------------------------------------------------- evaluation
def state_at(traj: BezierTrajectory, t_s: float) -> _F64:
    """``(4,)`` reference state ``[x, y, vx, vy]`` at clock time ``t_s`` as control reads it
    (the first or last point at rest outside the curve's time span)."""
    cp = traj.control_points
    if t_s < traj.t0_s:
        return np.concatenate([cp[0, 0], [0.0, 0.0]])
    if t_s >= traj.end_s:
        return np.concatenate([cp[-1, -1], [0.0, 0.0]])
    return traj.state(t_s)


def window(
    traj: BezierTrajectory, start_s: float, end_s: float = math.inf
) -> Optional[BezierTrajectory]:
    """The part of a reference on the clock interval ``[start_s, end_s]``.

    Args:
        traj: the reference curve, started at its ``t0_s``.
        start_s, end_s: clock interval; before ``t0_s`` nothing is added (the held first point
            is the curve's first control point).

    Returns:
        The pieces (split with de Casteljau at the interval's ends), started at the clock time
        of the first; ``None`` when the interval is past the curve's end (only the held end
        point is left, or a sliver of less than a nanosecond).
    """
    got = _window(traj, start_s, end_s)
    return None if got is None else got[0]


def _window(
    traj: BezierTrajectory, start_s: float, end_s: float
) -> Optional[tuple[BezierTrajectory, NDArray[np.int64]]]:
    """:func:`window`, and ``(S,)`` the segment of ``traj`` each piece was cut from."""
    t0_s = traj.t0_s
    a = max(start_s - t0_s, 0.0)  # times into the curve
    b = min(end_s - t0_s, traj.duration_s)
    if not a < b:
        return None
    starts = traj.start_times_s - t0_s
    ends = starts + traj.durations_s
    first = int(np.searchsorted(ends, a, side="right"))
    last = int(np.searchsorted(starts, b, side="left")) - 1
    first = min(first, traj.n_segments - 1)
    last = max(last, first)
    cp = np.array(traj.control_points[first : last + 1])
    du = np.array(traj.durations_s[first : last + 1])
    # cut the last piece at b, then the first at a (same piece when first == last)
    cut_b = (b - starts[last]) / du[-1]
    if cut_b < 1.0 - 1e-12:
        cp[-1], _ = bezier.de_casteljau_split(cp[-1], max(cut_b, 1e-12))
        du[-1] *= max(cut_b, 1e-12)
    cut_a = (a - starts[first]) / du[0]
    if cut_a > 1e-12:
        _, cp[0] = bezier.de_casteljau_split(cp[0], min(cut_a, 1.0 - 1e-12))
        du[0] *= 1.0 - cut_a
    keep = du > 1e-9  # a sliver left by rounding at a knot
    if not keep.any():
        return None
    parent = np.arange(first, last + 1)[keep]
    return BezierTrajectory(cp[keep], du[keep], t0_s + a), parent


def piece_violations(
    control_points: _F64, durations_s: _F64, envelope: Envelope
) -> tuple[_F64, _F64, _F64]:
    """How far each piece exceeds the envelope's dynamics rows (``<= 0``: within).

    Args:
        control_points: ``(S, 4, 2)`` float64 cubic pieces, metres, world frame.
        durations_s: ``(S,)`` float64 seconds.
        envelope: the bounds.

    Returns:
        ``(velocity, acceleration, workspace)``, each ``(S,)`` float64: the largest excess of a
        control point over its bound, relative to ``1 + bound`` for the derivatives and in
        metres for the box (0 or below: satisfied).
    """
    cp = np.asarray(control_points, dtype=float)
    du = np.asarray(durations_s, dtype=float)[:, None, None]
    # the derivatives' control points degree-elevated back to 3, as Theorem 1's rows take them
    # (the elevated velocity points are convex combinations of the degree-2 ones: a tighter
    # hull, so a graph edge inside F can have a degree-2 velocity point beyond vmax)
    vel = np.einsum("ij,sjd->sid", _H1, cp) / du  # (S, 4, 2)
    acc = np.einsum("ij,sjd->sid", _H2, cp) / du**2
    e = envelope
    v = (np.abs(vel).max(axis=(1, 2)) - e.vmax_mps) / (1.0 + e.vmax_mps)
    a = (np.abs(acc).max(axis=(1, 2)) - e.amax_mps2) / (1.0 + e.amax_mps2)
    lo = np.array(e.position_box[:2])
    hi = np.array(e.position_box[2:])
    w = np.maximum((lo - cp).max(axis=(1, 2)), (cp - hi).max(axis=(1, 2)))
    return v, a, w


def _first_failure(
    cp: _F64,
    du: _F64,
    obstacles: ObstacleSet,
    envelope: Envelope,
    dyn: Optional[tuple[_F64, _F64]] = None,
) -> tuple[int, str, str]:
    """Index, reason and detail of the first failing piece (``-1`` when all pass).

    ``dyn``: ``(control_points, durations)`` per piece whose derivatives are checked instead of
    the piece's own (the whole segment a piece was split from)."""
    if not np.all(np.isfinite(cp)):
        i = int(np.flatnonzero(~np.all(np.isfinite(cp), axis=(1, 2)))[0])
        return i, "not_finite", f"piece {i} holds NaN or inf"
    v, a, _ = piece_violations(*(dyn if dyn is not None else (cp, du)), envelope)
    _, _, w = piece_violations(cp, du, envelope)
    hit = collisions(cp, obstacles) if len(obstacles) else np.zeros(cp.shape[0], bool)
    fail = {"velocity": v > _TOL, "acceleration": a > _TOL, "workspace": w > 1e-9, "collision": hit}
    first, why = cp.shape[0], ""
    for name, bad in fail.items():
        if bad.any() and int(np.argmax(bad)) < first:
            first, why = int(np.argmax(bad)), name
    if not why:
        return -1, "", ""
    if why == "collision":
        hits = np.flatnonzero(hit_matrix(cp[first : first + 1], obstacles)[0])
        which = f"obstacle {int(hits[0])}" if hits.size else "an obstacle"  # touching, rounding
        detail = f"piece {first} meets {which} (inflated by {obstacles.margin_m:.3f} m)"
    elif why == "velocity":
        detail = f"piece {first} exceeds vmax {envelope.vmax_mps:.3f} m/s"
    elif why == "acceleration":
        detail = f"piece {first} exceeds amax {envelope.amax_mps2:.3f} m/s^2"
    else:
        detail = f"piece {first} leaves the position box {envelope.position_box}"
    return first, why, detail


def check(
    traj: BezierTrajectory,
    now_s: float,
    obstacles: ObstacleSet,
    envelope: Envelope,
    *,
    horizon_s: float = math.inf,
) -> Verdict:
    """Certify a reference from ``now_s`` over ``horizon_s`` (see the module docstring).

    Past its end the reference holds its last point: that point is checked for collision too
    (as a zero-length piece) when the horizon reaches it.

    Args:
        traj: the reference curve: cubic, planar, started at its ``t0_s``.
        now_s: clock time from which it is checked.
        obstacles: the obstacles as they are now, inflated by the margin.
        envelope: dynamics bounds and position box.
        horizon_s: how far ahead of ``now_s`` to check (``inf``: to its end).

    Returns:
        The :class:`Verdict`; it never raises for a bad curve (reason ``not_finite``).
    """
    end = now_s + horizon_s
    t0_s, t_end = traj.t0_s, traj.end_s
    part = _window(traj, now_s, end)
    cps, dus, starts, dcp, ddu = [], [], [], [], []
    if part is not None:
        cps.append(part[0].control_points)
        dus.append(part[0].durations_s)
        starts.append(part[0].start_times_s)
        dcp.append(traj.control_points[part[1]])
        ddu.append(traj.durations_s[part[1]])
    if part is None or end >= t_end:  # the held end point (or, before the start, first point)
        held = traj.control_points[0, 0] if end < t0_s else traj.control_points[-1, -1]
        cps.append(np.repeat(held[None, None, :], 4, axis=1))
        dus.append(np.ones(1))
        starts.append(np.array([max(now_s, t_end) if end >= t0_s else now_s]))
        dcp.append(cps[-1])
        ddu.append(dus[-1])
    cp, du, t_start = np.concatenate(cps), np.concatenate(dus), np.concatenate(starts)
    until = min(end, t_end)
    i, why, detail = _first_failure(
        cp, du, obstacles, envelope, (np.concatenate(dcp), np.concatenate(ddu))
    )
    if i < 0:
        return Verdict(True, checked_until_s=until)
    return Verdict(False, why, detail, float(t_start[i]), until)


# ---------------------------------------------------------------------------- stopping
def braking_segment(state: _F64, amax_mps2: float) -> tuple[_F64, float]:
    """The straight stop from ``state`` at the acceleration limit.

    Args:
        state: ``(4,)`` ``[x, y, vx, vy]`` (m, m/s).
        amax_mps2: the per-axis acceleration bound.

    Returns:
        ``(control_points (4, 2), duration_s)``: the quadratic ``p + v t - v t²/(2T)`` as a cubic,
        ``T = max(max_i |v_i| / amax, 0.05 s)``; it ends at ``p + v T / 2`` at rest.
    """
    x = np.asarray(state, dtype=float)
    p, v = x[:2], x[2:]
    t = max(float(np.abs(v).max()) / amax_mps2 * (1.0 + 1e-9), _MIN_BRAKE_S)
    end = p + 0.5 * t * v
    return np.stack([p, p + v * (t / 3.0), end, end]), t


def _pieces_ok(
    cp: _F64,
    du: _F64,
    obstacles: ObstacleSet,
    envelope: Envelope,
    dyn_cp: Optional[_F64] = None,
    dyn_du: Optional[_F64] = None,
) -> NDArray[np.bool_]:
    """``(S,)`` bool: each piece within the dynamics rows (of ``dyn_cp``/``dyn_du``, the whole
    segments the pieces were cut from, when given) and free of every obstacle."""
    if cp.shape[0] == 0:
        return np.ones(0, dtype=bool)
    if not np.all(np.isfinite(cp)):
        return np.zeros(cp.shape[0], dtype=bool)
    v, a, _ = piece_violations(
        cp if dyn_cp is None else dyn_cp, du if dyn_du is None else dyn_du, envelope
    )
    _, _, w = piece_violations(cp, du, envelope)
    ok = (v <= _TOL) & (a <= _TOL) & (w <= 1e-9)
    if len(obstacles):
        ok &= ~collisions(cp, obstacles)
    return ok


def certified_stop(
    traj: BezierTrajectory,
    now_s: float,
    obstacles: ObstacleSet,
    envelope: Envelope,
    *,
    step_s: float = 0.1,
    max_delay_s: float = 1.0,
    prefer: str = "earliest",
) -> Stop:
    """Stop along a reference: its certified prefix, then brake at the acceleration limit.

    Args:
        traj: the reference being tracked (started at its ``t0_s``).
        now_s: clock time of the stop's start.
        obstacles: the obstacles as they are now (inflated).
        envelope: dynamics bounds and position box.
        step_s: spacing of the braking points tried, seconds (``> 0``).
        max_delay_s: latest braking point tried, seconds after ``now_s`` (``>= 0``).
        prefer: ``earliest`` (the shortest stop: a reference that expired or is about to
            collide) or ``latest`` (keep as much of the reference as is certified: a reference
            whose far part fails, which a newer one will most likely replace before then).

    Returns:
        The chosen certified :class:`Stop`; when none passes, the uncertified braking segment
        from the reference's state at ``now_s`` (``certified=False``).

    Raises:
        ValueError: bad ``step_s``, ``max_delay_s`` or ``prefer``.
    """
    if not (step_s > 0 and max_delay_s >= 0 and prefer in ("earliest", "latest")):
        raise ValueError(
            f"step_s={step_s!r} must be > 0, max_delay_s={max_delay_s!r} >= 0 and "
            f"prefer={prefer!r} one of 'earliest', 'latest'"
        )
    t0_s = traj.t0_s
    tail = _window(traj, now_s, now_s + max_delay_s)
    delays = np.arange(0.0, max_delay_s + 1e-9, step_s)
    if tail is None or now_s < t0_s:
        # over, or not started yet: the robot holds a point (a reference that starts moving
        # later would step into motion from the hold; a stop does not follow it there)
        delays = delays[:1]
        pieces, ts = None, now_s
    else:
        pieces, parent = tail
        ts = pieces.t0_s
        delays = delays[now_s + delays <= ts + pieces.duration_s + 1e-9]
    tb = now_s + delays  # (C,) braking instants
    # the reference's state at each braking instant, as control reads it (held ends at rest)
    inside = (tb >= t0_s) & (tb < traj.end_s)
    pos = traj.evaluate(tb)  # held at the ends
    vel = np.where(inside[:, None], traj.evaluate(tb, 1), 0.0)
    brakes = [
        braking_segment(np.concatenate([p, v]), envelope.amax_mps2) for p, v in zip(pos, vel)
    ]  # C <= max_delay_s / step_s + 1 (11): not a hot loop
    brake_cp = np.stack([b[0] for b in brakes])
    brake_du = np.array([b[1] for b in brakes])
    # prefix of candidate c: the window's pieces before the one holding tb[c], then that piece
    # split at tb[c] (de Casteljau, batched)
    n_full = np.zeros(len(tb), dtype=np.int64)
    part_cp = np.zeros((len(tb), 4, 2))
    part_du = np.zeros(len(tb))
    has_part = np.zeros(len(tb), dtype=bool)
    if pieces is not None:
        starts = pieces.start_times_s - ts
        local = tb - ts
        idx = np.clip(np.searchsorted(starts, local, side="right") - 1, 0, pieces.n_segments - 1)
        frac = np.where(local > 0.0, (local - starts[idx]) / pieces.durations_s[idx], 0.0)
        whole = frac >= 1.0 - 1e-9
        n_full = np.where(local > 0.0, idx + whole, 0)
        has_part = (local > 0.0) & (frac > 1e-9) & ~whole
        if has_part.any():
            left, _ = bezier.de_casteljau_split(
                pieces.control_points[idx[has_part]], frac[has_part]
            )
            part_cp[has_part] = left
            part_du[has_part] = frac[has_part] * pieces.durations_s[idx[has_part]]
        full_ok = _pieces_ok(
            pieces.control_points,
            pieces.durations_s,
            obstacles,
            envelope,
            traj.control_points[parent],
            traj.durations_s[parent],
        )
        part_dyn_cp = traj.control_points[parent[idx[has_part]]]
        part_dyn_du = traj.durations_s[parent[idx[has_part]]]
    else:
        full_ok = np.ones(0, dtype=bool)
        part_dyn_cp, part_dyn_du = np.zeros((0, 4, 2)), np.zeros(0)
    ok_cp = np.concatenate([part_cp[has_part], brake_cp])
    ok_du = np.concatenate([part_du[has_part], brake_du])
    ok = _pieces_ok(
        ok_cp,
        ok_du,
        obstacles,
        envelope,
        np.concatenate([part_dyn_cp, brake_cp]),
        np.concatenate([part_dyn_du, brake_du]),
    )
    part_ok = np.ones(len(tb), dtype=bool)
    part_ok[has_part] = ok[: int(has_part.sum())]
    brake_ok = ok[int(has_part.sum()) :]
    prefix_ok = np.concatenate([[True], np.cumprod(full_ok).astype(bool)])[n_full]
    good = np.flatnonzero(prefix_ok & part_ok & brake_ok)
    pick = (good[0] if prefer == "earliest" else good[-1]) if good.size else 0

    cps: list[_F64] = []
    dus: list[float] = []
    if pieces is not None and ts > now_s + 1e-9 and (n_full[pick] or has_part[pick]):
        first = pieces.control_points[0, 0]  # held until the reference starts
        cps.append(np.repeat(first[None], 4, axis=0))
        dus.append(ts - now_s)
    if pieces is not None:
        cps.extend(pieces.control_points[: n_full[pick]])
        dus.extend(pieces.durations_s[: n_full[pick]])
        if has_part[pick]:
            cps.append(part_cp[pick])
            dus.append(part_du[pick])
    cps.append(brake_cp[pick])
    dus.append(brake_du[pick])
    stop = BezierTrajectory(np.stack(cps), np.array(dus), now_s)
    if good.size:
        return Stop(
            stop,
            float(tb[pick]),
            True,
            f"certified stop: braking {tb[pick] - now_s:.2f} s from now, at rest after "
            f"{stop.duration_s:.2f} s",
        )
    return Stop(
        stop,
        now_s,
        False,
        "no certified stop: every braking point tried meets an obstacle or a bound; braking now",
    )


def stop_from_state(state: _F64, now_s: float, obstacles: ObstacleSet, envelope: Envelope) -> Stop:
    """Brake from a measured state (no reference to stop along).

    The velocity is clipped into ``vmax`` per axis first (a measured state may exceed what a
    reference may demand); the returned detail says so when it was.
    """
    x = np.array(state, dtype=float)
    clipped = bool(np.any(np.abs(x[2:]) > envelope.vmax_mps))
    x[2:] = np.clip(x[2:], -envelope.vmax_mps, envelope.vmax_mps)
    cp, t = braking_segment(x, envelope.amax_mps2)
    traj = BezierTrajectory(cp[None], np.array([t]), now_s)
    i, why, detail = _first_failure(traj.control_points, traj.durations_s, obstacles, envelope)
    note = " (measured velocity clipped to vmax)" if clipped else ""
    if i < 0:
        return Stop(traj, now_s, True, f"certified stop from the measured state{note}")
    return Stop(traj, now_s, False, f"no certified stop from the measured state: {detail}{note}")


# ---------------------------------------------------------------------------- the gate
def tube_excess(
    state: _F64, reference_state: _F64, tube_position_m: float, tube_velocity_mps: float
) -> tuple[float, float]:
    """How far the measured reduced state is outside the tube box around the reference's.

    Args:
        state: ``(4,)`` measured ``[x, y, vx, vy]``.
        reference_state: ``(4,)`` the reference's state at the same instant.
        tube_position_m, tube_velocity_mps: the tube's per-axis half-widths.

    Returns:
        ``(position, velocity)`` excess ``max_i |e_i| - tube`` (``<= 0``: inside), m and m/s.
    """
    e = np.asarray(state, dtype=float) - np.asarray(reference_state, dtype=float)
    return (
        float(np.abs(e[:2]).max()) - tube_position_m,
        float(np.abs(e[2:]).max()) - tube_velocity_mps,
    )


def resync_needed(state: _F64, reference_state: _F64, tube_position_m: float) -> bool:
    """Whether the robot has left its tube around the reference so far that the next path must
    start from its measured state (a resync) instead of continuing the reference.

    The position half-width decides, not the velocity's: the hopper changes its horizontal
    velocity only in stance, so in flight a reference that brakes or turns leaves the measured
    velocity behind by up to ``amax`` times the flight time while the position is still well
    inside (a reversal at 0.4 m/s: 0.3-0.45 m/s for a few ticks). A path planned from that
    mid-flight velocity jumped the reference onto the robot's old motion while the hop it had
    committed to still followed the previous one, and took the robot out of its position tube
    (0.07-0.073 m against 0.07). The tracker corrects a velocity error at the next stance; a
    position error beyond the tube is what the obstacles' margin does not cover.

    Args:
        state, reference_state: ``(4,)`` measured and reference ``[x, y, vx, vy]``.
        tube_position_m: the tube's position half-width.
    """
    ep, _ = tube_excess(state, reference_state, tube_position_m, np.inf)
    return ep > 0.0


@dataclasses.dataclass(frozen=True)
class Vetted:
    """What :func:`vet` lets through.

    Attributes:
        trajectory: the reference to hand the robot (the candidate, or a stop), with its start
            time.
        passed: the candidate itself passed (``trajectory`` is the candidate).
        certified: ``trajectory`` passed the tests (a stop that none could certify: ``False``).
        reason: ``""`` when passed, else why it did not: ``collision``, ``velocity``,
            ``acceleration``, ``workspace``, ``not_finite``, ``tube`` or the caller's
            ``force_stop`` reason.
        detail: one line for a person.
    """

    trajectory: BezierTrajectory
    passed: bool
    certified: bool
    reason: str
    detail: str


def vet(
    candidate: BezierTrajectory,
    now_s: float,
    obstacles: ObstacleSet,
    envelope: Envelope,
    *,
    tracked: Optional[BezierTrajectory] = None,
    state: Optional[_F64] = None,
    tube: Optional[tuple[float, float]] = None,
    horizon_s: float = math.inf,
    stop_delay_s: float = 1.0,
    prefer: str = "latest",
    step_s: float = 0.1,
    force_stop: Optional[str] = None,
) -> Vetted:
    """The candidate if it is certified now, else the certified stop (one decision, one place).

    Args:
        candidate: the reference about to be handed to the robot (with its start time).
        now_s: clock time it takes effect (the robot clock).
        obstacles: the obstacles as they are now (inflated).
        envelope: dynamics bounds and position box.
        tracked: what the robot tracks now: a stop goes along it.
            Without it, the stop starts from ``state`` (or, without that, along the candidate's
            certified prefix).
        state: ``(4,)`` measured reduced state; with ``tube``, a robot outside the tube box
            around the candidate at ``now_s`` fails it (reason ``tube``) and the stop starts
            from the measured state (the robot is on neither reference).
        tube: ``(position_m, velocity_mps)`` half-widths of the tube box.
        horizon_s: how far ahead the candidate is checked.
        stop_delay_s, prefer, step_s: braking points of a stop (:func:`certified_stop`).
        force_stop: a reason to stop whatever the candidate (e.g. ``stale_obstacles``).

    Returns:
        The :class:`Vetted` reference.
    """
    reason, detail, from_state = "", "", False
    if force_stop:
        reason, detail = force_stop, f"stop: {force_stop}"
    else:
        if state is not None and tube is not None:
            ep, ev = tube_excess(state, state_at(candidate, now_s), *tube)
            if ep > 0.0 or ev > 0.0:
                reason = "tube"
                detail = (
                    f"robot off the reference: position error {ep + tube[0]:.3f} m "
                    f"(limit {tube[0]:.3f}), velocity error {ev + tube[1]:.3f} m/s "
                    f"(limit {tube[1]:.3f})"
                )
                from_state = True
        if not reason:
            v = check(candidate, now_s, obstacles, envelope, horizon_s=horizon_s)
            if v.ok:
                return Vetted(candidate, True, True, "", "")
            reason, detail = v.reason, v.detail
    if from_state and state is not None:
        stop = stop_from_state(state, now_s, obstacles, envelope)
    elif tracked is not None:
        stop = certified_stop(
            tracked,
            now_s,
            obstacles,
            envelope,
            step_s=step_s,
            max_delay_s=stop_delay_s,
            prefer=prefer,
        )
    elif state is not None:
        stop = stop_from_state(state, now_s, obstacles, envelope)
    else:
        stop = certified_stop(
            candidate,
            now_s,
            obstacles,
            envelope,
            step_s=step_s,
            max_delay_s=stop_delay_s,
            prefer=prefer,
        )
    return Vetted(stop.trajectory, False, stop.certified, reason, f"{detail}; {stop.detail}")
