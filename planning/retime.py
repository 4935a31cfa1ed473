"""Fast plans from a graph path: shortcut, rounded corners, time-optimal along them, certified.

The graph is a rest grid of fixed-duration edges: a path on it stops at every rest node it
passes (a rest-to-rest cubic covers at most ``amax T²/6``), so it averages a fraction of the
speed the limits allow. The graph path is kept for what it is good at — a collision-free route
through the clutter, found in milliseconds — and the trajectory the robot tracks is made anew
along it:

1. **Shortcut.** Dense samples of the graph path (chords between consecutive samples lie in
   the edges' collision-free hulls) are joined greedily to the farthest sample a straight
   segment reaches without meeting an inflated obstacle (the exact cut on the segment).
2. **Corners.** At every corner of that polyline a cubic blend (control points
   ``P - d u, P, P, P + d w``: zero curvature at both ends, so the curve is G2 and the
   acceleration along it does not jump) replaces the corner, ``d`` halved until the blend's hull
   (the triangle) misses every obstacle; where none does, the robot stops at the corner (a
   kink, speed 0).
3. **Time-optimal speed along the curve.** With ``x = ṡ²`` and ``u = s̈`` the per-axis bounds
   are linear: ``|p'_i| √x ≤ vmax`` and ``|p''_i x + p'_i u| ≤ amax``. A forward pass at the
   largest ``u`` and a backward pass at the smallest, capped by the maximum-velocity curve, give
   the fastest profile from rest to rest (the classic phase-plane construction; bounds scaled
   by ``1 - headroom`` for step 4).
4. **Cubic pieces.** The timed curve is sampled at every multiple of ``dt`` (the MPC's step:
   the stack's MPC takes the result as its path) and joined by the unique cubics through those
   states (Lemma 1), so the result is a C¹ chain of Bézier pieces from the start to the goal.
5. **Certified.** Every piece is checked by :func:`polyhop.planning.safety.check` — the
   reachable polytope's rows for its duration (Theorem 1) and the exact cut against the inflated
   obstacles. A failure shrinks that corner's blend or the headroom and retries; what cannot
   be certified keeps the graph path, which is.

Only the part of the path between rest states is re-timed: a path that starts moving (a
stitched replan) keeps its graph edges up to its first node at rest, one that ends moving keeps
them from its last.

The mathematics and what differs from the paper: docs/design.md §4.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_banded

from polyhop.planning import bezier
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.safety import Envelope, check, piece_violations
from polyhop.planning.separating import collisions
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points

__all__ = [
    "RetimeConfig",
    "RetimeResult",
    "retime",
    "shortcut",
    "Curve",
    "speed_profile",
    "bang_bang_time",
    "line_knots",
]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_REST = 1e-9  # a state this slow (per axis, m/s) is at rest


@dataclasses.dataclass(frozen=True, kw_only=True)
class RetimeConfig:
    dt_s: float = 0.1  # piece duration of the result (the MPC's step: the stack follows it)
    # the speed profile keeps this fraction of vmax and amax in hand: the cubic through two
    # knots has a linear acceleration, so where the profile switches from full acceleration to
    # cruising inside a piece the cubic's end accelerations overshoot it (up to 1.5x)
    # (a straight section from rest to rest needs none: :func:`line_knots` is exact there)
    headroom: float = 0.05
    accel_headroom: float = 0.34
    # the share of the planner's vmax and amax the re-timed plan may use (the headrooms come
    # on top): 1 for the fastest plan; a tracker that lags sudden changes (a hopper, which
    # changes speed only in stance) stays closer to gentler plans
    speed_fraction: float = 1.0
    accel_fraction: float = 1.0
    sample_m: float = 0.02  # arc-length step of the speed profile
    graph_samples: int = 2  # samples per graph edge for the shortcut
    window_m: float = 2.0  # the shortcut's first-pass look-ahead (arc length)
    shortcut_chords: int = 4  # chords the first pass tests from each point (in the window)
    # new chords keep this clearance: the cubics between the knots stray from the lines and
    # blends by millimetres, and a chord that grazes an obstacle would fail them all
    clearance_m: float = 0.01
    blend_m: float = 0.6  # largest corner blend (distance from the corner along each side)
    attempts: int = 6  # certification rounds (each shrinks what failed)
    # a moving start that cannot be re-timed (too fast for the turn ahead) is tried from the
    # next graph nodes, up to this many, then from the first node at rest
    start_nodes: int = 3

    def __post_init__(self) -> None:
        if not (
            self.dt_s > 0
            and 0 <= self.headroom < 0.5
            and 0 <= self.accel_headroom < 0.9
            and 0 < self.speed_fraction <= 1
            and 0 < self.accel_fraction <= 1
            and self.sample_m > 0
            and self.graph_samples >= 1
            and self.window_m > 0
            and self.shortcut_chords >= 1
            and self.clearance_m >= 0
            and self.blend_m >= 0
            and self.attempts >= 1
            and self.start_nodes >= 1
        ):
            raise ValueError(f"retime config out of range: {self}")


@dataclasses.dataclass
class RetimeResult:
    """What :func:`retime` made.

    Attributes:
        trajectory: the certified chain (the graph trajectory when nothing better passed).
        retimed: ``trajectory`` is the re-timed one.
        message: one line for a person.
        corners: corners of the shortcut polyline; ``stops`` of them the robot stops at.
        attempts: certification rounds used.
    """

    trajectory: BezierTrajectory
    retimed: bool
    message: str
    corners: int = 0
    stops: int = 0
    attempts: int = 0


# ------------------------------------------------------------------------------ geometry
def _segments_free(
    a: _F64, b: _F64, obstacles: ObstacleSet, clearance_m: float = 0.0
) -> NDArray[np.bool_]:
    """``(S,)`` bool: the straight segments ``a[s] -> b[s]``, widened to rectangles
    ``2 clearance_m`` wide, miss every inflated obstacle."""
    if len(obstacles) == 0:
        return np.ones(len(a), dtype=bool)
    d = b - a
    n = (
        np.stack([-d[:, 1], d[:, 0]], axis=1)
        / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)[:, None]
        * clearance_m
    )
    cp = np.stack([a + n, a - n, b - n, b + n], axis=1)
    return ~collisions(cp, obstacles)


def shortcut(
    points: _F64,
    obstacles: ObstacleSet,
    *,
    window_m: float = 2.0,
    clearance_m: float = 0.0,
    per_point: int = 8,
) -> _F64:
    """Greedy shortcut of a polyline whose consecutive points are joined by free chords.

    Every chord from a point to the later points within ``window_m`` of arc length is tested in
    one batched exact cut (at most ``per_point`` of them from each point, evenly spaced); from
    each kept point the farthest free one is kept next. A second
    pass over the kept points (each to the next eight) finds the longer chords the window left
    out. A new chord is free when the rectangle ``2 clearance_m`` wide around it is: the
    curves later laid along it stray that far from it without meeting an obstacle.

    Args:
        points: ``(K, 2)`` metres; consecutive chords must be collision-free.
        obstacles: inflated obstacles.
        window_m: arc length of the first pass's look-ahead, metres.
        clearance_m: half-width of the tested rectangle, metres.
        per_point: chords tested from each point in the first pass.

    Returns:
        ``(M, 2)`` the kept points, first and last included.
    """
    pts = np.asarray(points, dtype=float)
    arc = np.r_[0.0, np.cumsum(np.hypot(*np.diff(pts, axis=0).T))]
    reach = np.searchsorted(arc, arc + window_m, side="right") - 1  # last index in the window
    kept = pts[_greedy(pts, reach, obstacles, clearance_m, per_point)]
    if len(kept) > 2:
        reach = np.minimum(np.arange(len(kept)) + 8, len(kept) - 1)
        kept = kept[_greedy(kept, reach, obstacles, clearance_m)]
    return kept


def _greedy(
    pts: _F64,
    reach: NDArray[np.int64],
    obstacles: ObstacleSet,
    clearance_m: float,
    per_row: int = 8,
) -> NDArray[np.int64]:
    """Indices of the greedy farthest-free walk. Chords ``i -> j`` for ``i + 1 < j <=
    reach[i]`` are tested at once, at most ``per_row`` of them per ``i`` (evenly spaced, the
    last always); ``i -> i + 1`` is kept when none is free."""
    k = len(pts)
    idx = np.arange(k)
    span = np.maximum(reach - idx - 1, 0)  # candidates beyond the next point
    stride = np.maximum(np.ceil(span / per_row), 1).astype(np.int64)
    count = np.where(span > 0, np.ceil(span / stride), 0).astype(np.int64)
    i_idx = np.repeat(idx, count)
    pos = np.arange(i_idx.size) - np.repeat(np.cumsum(count) - count, count)  # 0 .. count-1
    # the farthest candidate first, then back by the stride: reach[i], reach[i] - stride, ...
    j_idx = np.repeat(reach, count) - pos * np.repeat(stride, count)
    free = _segments_free(pts[i_idx], pts[j_idx], obstacles, clearance_m)
    best = np.minimum(idx + 1, k - 1)  # default: the next point
    if free.any():
        np.maximum.at(best, i_idx[free], j_idx[free])
    out, i = [0], 0
    while i < k - 1:
        i = int(best[i])
        out.append(i)
    return np.asarray(out)


def _cubic_samples(cp: _F64, intervals: int) -> tuple[_F64, _F64, _F64, _F64]:
    """Samples of planar cubic Béziers ``cp (J, 4, 2)`` at ``intervals + 1`` equal parameter
    steps: arc length from each start ``(J, n)``, position, unit tangent and curvature vector
    ``(J, n, 2)`` (the arc length by chords)."""
    tau = np.linspace(0.0, 1.0, intervals + 1)  # per unit parameter (duration 1)
    q, dq, ddq = (bezier.evaluate(cp, tau, 1.0, k) for k in range(3))
    speed = np.maximum(np.hypot(dq[..., 0], dq[..., 1]), 1e-12)[..., None]
    unit = dq / speed
    curv = (ddq - np.sum(unit * ddq, axis=-1, keepdims=True) * unit) / speed**2
    chords = np.hypot(*np.moveaxis(np.diff(q, axis=1), -1, 0))
    s = np.concatenate([np.zeros((len(cp), 1)), np.cumsum(chords, axis=1)], axis=1)
    return s, q, unit, curv


@dataclasses.dataclass
class Curve:
    """A C¹ curve of lines and cubic pieces, sampled by arc length.

    Attributes:
        s: ``(n,)`` arc length of each sample, metres (0 to the length).
        p: ``(n, 2)`` positions.
        d1: ``(n, 2)`` unit tangent ``dp/ds``.
        d2: ``(n, 2)`` curvature vector ``d²p/ds²`` (1/m).
        kink: ``(n,)`` bool: a corner without blend at this sample (the speed must be 0).
    """

    s: _F64
    p: _F64
    d1: _F64
    d2: _F64
    kink: NDArray[np.bool_]

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    @classmethod
    def from_polyline(
        cls,
        pts: _F64,
        blends: ArrayLike,
        step_m: float,
        lead: Optional[_F64] = None,
        blend_intervals: int = 16,
    ) -> "Curve":
        """Lines between the points, corner ``j`` (interior point ``j + 1``) blended over
        ``blends[j]`` metres each side (0: a kink).

        Args:
            pts: ``(m, 2)`` the polyline.
            blends: ``(m - 2,)`` blend distances.
            step_m: sample spacing on the lines (along a line the speed profile is exact
                between any two samples; the spacing only bounds the cubics' knots' error).
            lead: ``(4, 2)`` a cubic from ``pts[0]`` to a point on the first line (a moving
                start's lead-in); the first line then starts at its end.
            blend_intervals: samples per blend (and lead-in), evenly in its parameter.
        """
        pts = np.asarray(pts, dtype=float)
        m = len(pts)
        dirs = np.diff(pts, axis=0)
        lens = np.hypot(dirs[:, 0], dirs[:, 1])
        units = dirs / np.maximum(lens, 1e-12)[:, None]
        d = np.zeros(m)
        d[1:-1] = np.asarray(blends, dtype=float)
        # cubic blend A, B, B, C at each blended corner (B the corner): its curvature is 0 at
        # both ends, so the curve is G2 with the lines and the acceleration has no jumps there
        bj = np.flatnonzero(d[1:-1] > 0) + 1  # blended corners (point indices)
        cubes = np.stack(
            [
                pts[bj] - d[bj, None] * units[bj - 1],
                pts[bj],
                pts[bj],
                pts[bj] + d[bj, None] * units[bj],
            ],
            axis=1,
        )
        if lead is not None:
            cubes = np.concatenate([np.asarray(lead, dtype=float)[None], cubes])
        samples = _cubic_samples(cubes, blend_intervals) if len(cubes) else None
        line_a = pts[:-1] + d[:-1, None] * units
        if lead is not None:
            line_a[0] = lead[-1]
        line_b = pts[1:] - d[1:, None] * units
        line_len = np.hypot(*(line_b - line_a).T)
        nl = np.maximum(np.ceil(line_len / step_m).astype(np.int64), 1)
        # the pieces in order, each without its first sample but for the very first piece
        s_out, p_out, t_out, k_out, kink_out = [], [], [], [], []
        s0, c = 0.0, 0
        blended = np.zeros(m, dtype=bool)
        blended[bj] = True

        def add_cubic(first: bool) -> None:
            nonlocal s0, c
            assert samples is not None  # called once per cubic piece
            cs, cq, cu, ck = samples
            sl = slice(0 if first else 1, None)
            s_out.append(s0 + cs[c, sl])
            p_out.append(cq[c, sl])
            t_out.append(cu[c, sl])
            k_out.append(ck[c, sl])
            kink_out.append(np.zeros(len(cs[c, sl]), dtype=bool))
            s0 += float(cs[c, -1])
            c += 1

        if lead is not None:
            add_cubic(True)
        for seg in range(m - 1):  # a line, then the blend at its end (m - 1 pieces, small m)
            tt = np.linspace(0.0, 1.0, nl[seg] + 1)
            if s_out:
                tt = tt[1:]
            s_out.append(s0 + tt * line_len[seg])
            p_out.append(line_a[seg] + tt[:, None] * (line_b[seg] - line_a[seg]))
            t_out.append(np.broadcast_to(units[seg], (len(tt), 2)))
            k_out.append(np.zeros((len(tt), 2)))
            kk = np.zeros(len(tt), dtype=bool)
            kink_out.append(kk)
            s0 += float(line_len[seg])
            if seg < m - 2:
                if blended[seg + 1]:
                    add_cubic(False)
                else:
                    kk[-1] = True  # a kink at pts[seg + 1]: the next line starts there
        s, kink = np.concatenate(s_out), np.concatenate(kink_out)
        # a line that the blends at both its ends use up has no length: its samples repeat
        keep = np.r_[True, np.diff(s) > 1e-12]
        if not keep.all():
            kink = np.logical_or.reduceat(kink, np.flatnonzero(keep))
        return cls(
            s[keep],
            np.concatenate(p_out)[keep],
            np.concatenate(t_out)[keep],
            np.concatenate(k_out)[keep],
            kink,
        )


# ------------------------------------------------------------------------------ speed
def speed_profile(
    curve: Curve, vmax: float | _F64, amax: float | _F64, x0: float = 0.0
) -> Optional[_F64]:
    """``(n,)`` the fastest ``x = ṡ²`` at each sample, from ``x0`` to rest, per-axis bounds.

    With ``p' = dp/ds`` and ``p''`` the bounds per axis ``i`` are ``|p'_i| √x <= vmax`` and
    ``|p''_i x + p'_i u| <= amax`` (``u = s̈``): ``u`` lies in
    ``[-A_i - B_i x, A_i - B_i x]`` with ``A_i = amax / |p'_i|``, ``B_i = p''_i / p'_i``.
    Forward pass at the largest ``u``, backward pass at the smallest, both capped by the
    maximum-velocity curve (``vmax``, and the speed at which the curvature alone uses
    ``amax``); zero at kinks and at the end.

    Args:
        curve: the path.
        vmax, amax: per-axis bounds (m/s, m/s²), scalars or ``(n,)`` per sample.
        x0: the squared speed at the start (a moving start: ``|v0|²``).

    Returns:
        The profile, or None when no profile within the bounds starts at ``x0`` (the start is
        faster than the curve allows there, or too fast to brake for what follows).
    """
    n = len(curve.s)
    vmax = np.broadcast_to(np.asarray(vmax, dtype=float), (n,))[:, None]
    amax = np.broadcast_to(np.asarray(amax, dtype=float), (n,))[:, None]
    a1 = np.abs(curve.d1)
    a2 = np.abs(curve.d2)
    on = a1 > 1e-12
    safe1 = np.where(on, a1, 1.0)
    lim_v = np.where(on, (vmax / safe1) ** 2, np.inf).min(axis=1)
    lim_a = np.where(a2 > 1e-12, amax / np.where(a2 > 1e-12, a2, 1.0), np.inf).min(axis=1)
    mvc = np.minimum(lim_v, lim_a)  # with s̈ = 0 the curvature alone may not exceed amax
    mvc[curve.kink] = 0.0
    mvc[-1] = 0.0
    if x0 > mvc[0] * (1 + 1e-9) + 1e-12:
        return None
    mvc[0] = x0
    big = 1e300  # an axis the tangent does not move along bounds nothing
    A = np.where(on, amax / safe1, big)
    B = np.where(on, curve.d2 / np.where(on, curve.d1, 1.0), 0.0)
    ax, ay, bx, by = A[:, 0].tolist(), A[:, 1].tolist(), B[:, 0].tolist(), B[:, 1].tolist()
    cap = mvc.tolist()
    ds2 = (2.0 * np.diff(curve.s)).tolist()
    x = [0.0] * n
    x[0] = xk = x0
    for k in range(n - 1):  # forward: u = min_i(A_i - B_i x), at least 0 (never brake here)
        hi = min(ax[k] - bx[k] * xk, ay[k] - by[k] * xk)
        xk = xk + ds2[k] * hi if hi > 0.0 else xk
        if xk > cap[k + 1]:
            xk = cap[k + 1]
        x[k + 1] = xk
    x[-1] = xk = 0.0
    for k in range(n - 2, -1, -1):  # backward from rest: u = max_i(-A_i - B_i x) at k + 1
        lo = max(-ax[k + 1] - bx[k + 1] * xk, -ay[k + 1] - by[k + 1] * xk)
        prev = xk - ds2[k] * lo if lo < 0.0 else xk
        xk = x[k] if x[k] < prev else prev
        x[k] = xk
    if x[0] < x0 * (1 - 1e-6) - 1e-12:
        return None  # cannot brake in time from the start speed
    x[0] = x0
    return np.asarray(x)


def bang_bang_time(distance_m: float, vmax: float, amax: float) -> float:
    """Fastest rest-to-rest time over ``distance_m`` with ``|v| <= vmax``, ``|a| <= amax``."""
    d = abs(distance_m)
    if d <= vmax * vmax / amax:
        return 2.0 * math.sqrt(d / amax)
    return d / vmax + vmax / amax


def line_knots(length_m: float, vmax: float, amax: float, dt: float) -> tuple[_F64, _F64]:
    """The fastest rest-to-rest motion over ``length_m`` whose acceleration is constant on
    every ``dt`` step: knot arc lengths and speeds ``(J + 1,)`` each.

    ``k`` steps at ``+a``, ``m`` at the cruise speed ``a k dt``, ``k`` at ``-a``, with
    ``a = L / (k (k + m) dt²)``: the least ``J = 2k + m`` with ``a <= amax`` and
    ``a k dt <= vmax``. On a line the cubics through these states are the motion itself (each
    piece a quadratic in time), so the chain meets the bounds exactly; it is at most ``2 dt``
    slower than the bang-bang time (:func:`bang_bang_time`).
    """
    L = float(length_m)
    kmax = int(math.ceil(math.sqrt(L / amax) / dt)) + 1
    k = np.arange(1, kmax + 1)
    # k + m >= L / (vmax dt) (cruise speed) and >= L / (amax k dt²) (acceleration)
    km = np.maximum(
        np.ceil(np.maximum(L / (vmax * dt), L / (amax * k * dt * dt)) * (1 - 1e-12)), k
    ).astype(np.int64)
    km = np.where(L / (k * km * dt * dt) <= amax * (1 + 1e-12), km, km + 1)
    km = np.where(L / (km * dt) <= vmax * (1 + 1e-12), km, km + 1)
    i = int(np.argmin(k + km))  # J = 2k + m
    k_, m_ = int(k[i]), int(km[i] - k[i])
    a = L / (k_ * (k_ + m_) * dt * dt)
    J = 2 * k_ + m_
    j = np.arange(J + 1, dtype=float)
    back = J - j  # the braking part measured from the end: exact at the goal
    h = 0.5 * a * dt * dt
    s = np.where(
        j <= k_, h * j * j, np.where(back <= k_, L - h * back * back, h * k_ * (2.0 * j - k_))
    )
    v = a * dt * np.minimum(np.minimum(j, back), k_)
    return s, v


def _timed_states(
    curve: Curve,
    x: _F64,
    dt: float,
    v0: Optional[_F64] = None,
    line_limits: Optional[tuple[_F64, _F64]] = None,
) -> Optional[tuple[_F64, _F64]]:
    """States ``[p, v]`` at every multiple of ``dt`` along the profile (``(J + 1, 4)``), and
    their arc lengths ``(J + 1,)``.

    The curve is cut at its kinks (the robot stops there) into sections from rest (or ``v0``)
    to rest. Each section's profile time ``T`` is stretched to the next multiple of ``dt``,
    ``J dt``, by the warp ``t = g(τ) = τ - c τ²`` (``g(J dt) = T``): ``g'(0) = 1`` keeps the
    start speed, every later one only shrinks (``g' <= 1``), and the warp adds an acceleration
    ``-2 c ṡ`` along the path. The knots are the positions the profile reaches at those
    times; their velocities are those of the C² cubic spline through them (end velocities
    fixed): the chain's acceleration is then continuous, where the profile's own knot states
    would make a cubic overshoot the profile's acceleration steps by up to 5/3 (a switch from
    full acceleration to full braking inside one piece).

    A section that is one straight line from rest to rest takes :func:`line_knots` instead,
    with ``line_limits`` (per-sample ``vmax``, ``amax``: the limits without the headroom, which
    exists only for the cubics' overshoot) scaled to the line's direction: exact, no headroom.
    """
    s = curve.s
    v = np.sqrt(np.maximum(x, 0.0))
    ds = np.diff(s)
    vs = v[:-1] + v[1:]
    if np.any(vs <= 0.0):
        return None  # two consecutive samples at rest: a stall (a kink next to an end)
    dts = 2.0 * ds / vs
    t = np.r_[0.0, np.cumsum(dts)]
    cuts = np.unique(np.r_[0, np.flatnonzero(curve.kink), len(s) - 1])
    states, arcs = [], []
    for n_sec, (a, b) in enumerate(zip(cuts[:-1], cuts[1:])):
        start_v = v0 if (n_sec == 0 and v0 is not None) else np.zeros(2)
        if line_limits is not None and not start_v.any() and not np.any(curve.d2[a : b + 1]):
            u = curve.d1[a]
            big = float(np.abs(u).max())
            sl, vl = line_knots(
                float(s[b] - s[a]),
                float(np.min(line_limits[0][a : b + 1])) / big,
                float(np.min(line_limits[1][a : b + 1])) / big,
                dt,
            )
            sec = np.concatenate([curve.p[a] + sl[:, None] * u, vl[:, None] * u], axis=1)
            sec[-1, :2] = curve.p[b]
            states.append(sec if n_sec == 0 else sec[1:])
            arcs.append(s[a] + (sl if n_sec == 0 else sl[1:]))
            continue
        t0, total = float(t[a]), float(t[b] - t[a])
        steps = max(int(math.ceil(total / dt - 1e-9)), 1)
        span = steps * dt
        c = (span - total) / (span * span)  # in [0, 1 / (2 span)): g' > 0 on [0, span]
        tau_knots = np.arange(steps + 1) * dt
        tq = t0 + tau_knots - c * tau_knots**2  # the profile's own times of the knots
        k = np.clip(np.searchsorted(t, tq, side="right") - 1, a, b - 1)
        tau = tq - t[k]
        u = (x[k + 1] - x[k]) / (2.0 * ds[k])  # constant s̈ over the interval
        sq = np.clip(s[k] + v[k] * tau + 0.5 * u * tau * tau, s[k], s[k + 1])
        f = (sq - s[k]) / ds[k]
        p = curve.p[k] + f[:, None] * (curve.p[k + 1] - curve.p[k])
        p[0], p[-1] = curve.p[a], curve.p[b]
        vel = _spline_velocities(p, dt, start_v, np.zeros(2))
        sec = np.concatenate([p, vel], axis=1)
        states.append(sec if n_sec == 0 else sec[1:])
        arcs.append(sq if n_sec == 0 else sq[1:])
    return np.concatenate(states), np.concatenate(arcs)


def _spline_velocities(p: _F64, dt: float, v_start: _F64, v_end: _F64) -> _F64:
    """``(J + 1, 2)`` knot velocities of the C² cubic spline through ``p (J + 1, 2)`` at
    spacing ``dt``, with the end velocities given: ``v_{k-1} + 4 v_k + v_{k+1} =
    3 (p_{k+1} - p_{k-1}) / dt`` at the interior knots (tridiagonal, solved banded)."""
    n = len(p)
    vel = np.empty((n, 2))
    vel[0], vel[-1] = v_start, v_end
    if n <= 2:
        return vel
    rhs = 3.0 * (p[2:] - p[:-2]) / dt
    rhs[0] -= v_start
    rhs[-1] -= v_end
    m = n - 2
    ab = np.empty((3, m))
    ab[0], ab[1], ab[2] = 1.0, 4.0, 1.0
    vel[1:-1] = solve_banded((1, 1), ab, rhs)
    return vel


def _chain(states: _F64, dt: float) -> BezierTrajectory:
    cp = states_to_control_points(states[:-1], states[1:], dt)
    return BezierTrajectory(cp, np.full(cp.shape[0], dt))


# ------------------------------------------------------------------------------ the pipeline
def _is_rest(states: _F64) -> NDArray[np.bool_]:
    rest: NDArray[np.bool_] = np.all(np.abs(states[:, 2:]) <= _REST, axis=1)
    return rest


def retime(
    graph: BezierTrajectory,
    graph_states: _F64,
    obstacles: ObstacleSet,
    envelope: Envelope,
    config: RetimeConfig = RetimeConfig(),
) -> RetimeResult:
    """A fast certified trajectory along a graph path (module docstring).

    The re-timed part starts at the path's start, moving or not; when no certified profile
    starts there (too fast for the turn ahead), at the next graph node, and so on for
    ``config.start_nodes`` nodes, then at the first node at rest. The graph edges before it are
    kept. It ends at the goal (at rest), or at the last node at rest of a path that ends moving.

    Args:
        graph: the graph trajectory (one cubic per edge), collision-free and inside F.
        graph_states: ``(K + 1, 4)`` its node states.
        obstacles: the obstacles it was cut against (inflated).
        envelope: the limits and position box every piece must keep.
        config: settings.

    Returns:
        The :class:`RetimeResult`; its trajectory is never slower than the graph's (the graph
        trajectory is returned when the re-timed one would be, or fails its certification).
    """
    states = np.asarray(graph_states, dtype=float)
    rest = np.flatnonzero(_is_rest(states))
    last = len(states) - 1
    if not _is_rest(states[-1:])[0]:
        if rest.size == 0:
            return RetimeResult(graph, False, "the path ends moving and has no rest state")
        last = int(rest[-1])
    firsts = list(range(min(config.start_nodes, last)))
    later_rest = rest[(rest >= len(firsts)) & (rest < last)]
    if later_rest.size:
        firsts.append(int(later_rest[0]))
    message = "no stretch to re-time"
    for first in firsts:
        out, start_failed = _span(graph, states, first, last, obstacles, envelope, config)
        if out.retimed:
            if out.trajectory.duration_s >= graph.duration_s - 1e-9:
                return RetimeResult(
                    graph,
                    False,
                    f"the re-timed path is not faster ({out.trajectory.duration_s:.1f} s)",
                    out.corners,
                    out.stops,
                    out.attempts,
                )
            out.message = (
                f"re-timed from node {first}: {graph.duration_s:.1f} -> "
                f"{out.trajectory.duration_s:.1f} s, {out.corners} corners "
                f"({out.stops} stops)"
            )
            return out
        message = out.message
        if not start_failed:
            break
    return RetimeResult(graph, False, f"{message}; keeping the graph path")


def _span(
    graph: BezierTrajectory,
    states: _F64,
    first: int,
    last: int,
    obstacles: ObstacleSet,
    envelope: Envelope,
    config: RetimeConfig,
) -> tuple[RetimeResult, bool]:
    """Re-time graph nodes ``first .. last`` (the whole chain when it passes).

    Returns:
        The result, and whether its failure was the start's (a later start may pass).
    """
    middle = BezierTrajectory(graph.control_points[first:last], graph.durations_s[first:last])
    # dense samples of the certified curve: consecutive chords lie in its collision-free hulls
    t = np.linspace(0.0, middle.duration_s, middle.n_segments * config.graph_samples + 1)
    pts = middle.evaluate(t)
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-9]
    pts = pts[keep]
    if len(pts) < 2:
        return RetimeResult(graph, False, f"the path from node {first} has no length"), True
    v0 = states[first, 2:]
    speed0 = float(np.hypot(*v0))
    moving = speed0 > _REST
    headroom = config.headroom
    vmax = envelope.vmax_mps * config.speed_fraction
    amax = envelope.amax_mps2 * config.accel_fraction
    if moving and np.abs(v0).max() > vmax * (1 - headroom) * (1 + 1e-9):
        return RetimeResult(
            graph, False, f"node {first} is faster than the re-timing's {1 - headroom:g} vmax"
        ), True
    poly = shortcut(
        pts,
        obstacles,
        window_m=config.window_m,
        clearance_m=config.clearance_m,
        per_point=config.shortcut_chords,
    )
    corners = len(poly) - 2
    lead = None
    first_len = float(np.hypot(*(poly[1] - poly[0])))
    if moving:
        lead = _lead_in(poly, v0 / speed0, 0.5 * first_len, obstacles)
        if lead is None:
            return RetimeResult(graph, False, f"no free lead-in from node {first}"), True
    blends = np.asarray(_initial_blends(poly, config.blend_m, None if lead is None else lead[-1]))
    vmax_r = vmax * (1 - headroom)
    amax_r = amax * (1 - max(headroom, config.accel_headroom))
    slow_f = np.zeros(0)  # local slow-downs: a factor at each curve sample
    message, rebuild = "", True
    curve: Curve | None = None
    for attempt in range(1, config.attempts + 1):
        if rebuild:
            old = curve
            blends = _free_blends(poly, blends, obstacles)
            curve = Curve.from_polyline(poly, blends, config.sample_m, lead)
            # carry the slow-downs over to the new curve by arc length
            slow_f = np.ones(len(curve.s)) if old is None else np.interp(curve.s, old.s, slow_f)
            rebuild = False
        assert curve is not None  # built on the first attempt
        x = speed_profile(curve, vmax_r * slow_f, amax_r * slow_f, speed0 * speed0)
        if x is None:
            return RetimeResult(graph, False, f"node {first} is too fast for the path ahead"), True
        timed = _timed_states(
            curve, x, config.dt_s, v0 if moving else None, (vmax * slow_f, amax * slow_f)
        )
        if timed is None:
            return RetimeResult(graph, False, "the speed profile stalls"), False
        knots, s_knots = timed
        mid = _chain(knots, config.dt_s)
        stops = int(np.sum(blends == 0))
        # the certification; on a failure, every failing piece at once (the kernel's own tests)
        v = check(mid, 0.0, obstacles, envelope)
        if v.ok:
            return RetimeResult(
                _join(graph, first, last, mid), True, "", corners, stops, attempt
            ), False
        vel, acc, box = piece_violations(mid.control_points, mid.durations_s, envelope)
        hit = (
            collisions(mid.control_points, obstacles)
            if len(obstacles)
            else np.zeros(mid.n_segments, bool)
        )
        dyn = (vel > 0) | (acc > 0)
        if not (dyn.any() or hit.any() or (box > 0).any()):
            message = f"attempt {attempt} from node {first}: {v.reason}: {v.detail}"
            break
        message = (
            f"attempt {attempt} from node {first}: {int(dyn.sum())} pieces beyond the "
            f"bounds, {int(hit.sum())} meeting an obstacle, "
            f"{int((box > 0).sum())} leaving the box"
        )
        log.debug("retime: %s", message)
        if (box > 0).any():
            break  # the polyline lies in the box (the graph does): rounding; not fixable here
        if dyn.any():  # slow down around each failing piece (0.1 m either side)
            i = np.flatnonzero(dyn)
            lo, hi = s_knots[i] - 0.1, s_knots[i + 1] + 0.1
            near = np.zeros(len(curve.s), dtype=bool)
            for a_, b_ in zip(lo, hi):
                near |= (curve.s >= a_) & (curve.s <= b_)
            slow_f = np.where(near, 0.85 * slow_f, slow_f)
        if hit.any():  # shrink the blends nearest the failing pieces
            where = mid.control_points[hit].mean(axis=1)
            if not corners:
                break
            j = np.unique(
                np.argmin(
                    np.hypot(
                        poly[None, 1:-1, 0] - where[:, None, 0],
                        poly[None, 1:-1, 1] - where[:, None, 1],
                    ),
                    axis=1,
                )
            )
            j = j[blends[j] > 0]
            if j.size == 0:  # on a line or the lead-in: nothing to shrink there
                return RetimeResult(
                    graph, False, message, corners, stops, attempt
                ), lead is not None
            blends[j] = np.where(blends[j] < 0.02, 0.0, 0.5 * blends[j])
            rebuild = True
    return RetimeResult(
        graph, False, f"not certified after {attempt} attempts ({message})", corners, 0, attempt
    ), False


def _lead_in(poly: _F64, e0: _F64, reach_m: float, obstacles: ObstacleSet) -> Optional[_F64]:
    """``(4, 2)`` a cubic from ``poly[0]`` leaving along ``e0`` and joining the first line at
    a point ``Q`` up to ``reach_m`` along it (tangent to it there), its hull free of every
    obstacle; ``Q`` halved towards the start until it is (None: no free one)."""
    p0 = poly[0]
    u = poly[1] - poly[0]
    u = u / max(float(np.hypot(*u)), 1e-12)
    lengths = reach_m * 0.5 ** np.arange(6)
    q = p0[None] + lengths[:, None] * u[None]
    cps = np.stack(
        [
            np.repeat(p0[None], len(q), 0),
            p0 + (lengths / 3)[:, None] * e0,
            q - (lengths / 3)[:, None] * u,
            q,
        ],
        axis=1,
    )
    hit = collisions(cps, obstacles) if len(obstacles) else np.zeros(len(q), bool)
    free = np.flatnonzero(~hit)
    return cps[free[0]] if free.size else None


def _initial_blends(poly: _F64, limit: float, lead_end: Optional[_F64] = None) -> list[float]:
    """Blend distance at each corner: at most ``limit`` and half of either side (the first
    side measured from the lead-in's end when there is one)."""
    lens = np.hypot(*np.diff(poly, axis=0).T)
    if lead_end is not None and len(lens):
        lens[0] = float(np.hypot(*(poly[1] - lead_end))) * 2.0  # the lead-in took half
    return [float(min(limit, 0.5 * lens[j], 0.5 * lens[j + 1])) for j in range(len(poly) - 2)]


def _free_blends(poly: _F64, blends: _F64, obstacles: ObstacleSet) -> _F64:
    """Each corner's blend halved until its hull (the triangle ``A, corner, C`` of the cubic
    ``A, B, B, C``) misses every obstacle (at most 6 halvings, then 0: stop at the corner).
    One batched test per round."""
    out = np.array(blends, dtype=float)
    if out.size == 0 or len(obstacles) == 0:
        return out
    dirs = np.diff(poly, axis=0)
    units = dirs / np.maximum(np.hypot(dirs[:, 0], dirs[:, 1]), 1e-12)[:, None]
    for _ in range(7):
        idx = np.flatnonzero(out > 0.0)
        if idx.size == 0:
            break
        corner = poly[idx + 1]
        a = corner - out[idx, None] * units[idx]
        c = corner + out[idx, None] * units[idx + 1]
        hit = collisions(np.stack([a, corner, corner, c], axis=1), obstacles)
        if not hit.any():
            break
        j = idx[hit]
        out[j] = np.where(out[j] < 0.02, 0.0, 0.5 * out[j])
    return out


def _join(
    graph: BezierTrajectory, first: int, last: int, mid: BezierTrajectory
) -> BezierTrajectory:
    """The graph edges before node ``first``, the re-timed middle, the edges after ``last``."""
    cps = [graph.control_points[:first], mid.control_points, graph.control_points[last:]]
    dus = [graph.durations_s[:first], mid.durations_s, graph.durations_s[last:]]
    return BezierTrajectory(np.concatenate(cps), np.concatenate(dus))
