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
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.safety import Envelope, check
from polyhop.planning.separating import collisions
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points

__all__ = ["RetimeConfig", "RetimeResult", "retime", "shortcut", "Curve", "speed_profile",
           "bang_bang_time"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_REST = 1e-9  # a state this slow (per axis, m/s) is at rest


@dataclasses.dataclass(frozen=True, kw_only=True)
class RetimeConfig:
    dt_s: float = 0.1  # piece duration of the result (the MPC's step: the stack follows it)
    # the speed profile keeps this fraction of vmax and amax in hand: the cubic through two
    # knots has a linear acceleration, so where the profile switches from full acceleration to
    # cruising inside a piece the cubic's end accelerations overshoot it (up to 1.5x)
    # (the velocity headroom also keeps a stitched replan's start inside the planner service's
    # start_vmax_fraction, 0.95: its start is then never clamped)
    headroom: float = 0.05
    accel_headroom: float = 0.34
    sample_m: float = 0.02  # arc-length step of the speed profile
    graph_samples: int = 8  # samples per graph edge for the shortcut
    blend_m: float = 0.6  # largest corner blend (distance from the corner along each side)
    attempts: int = 6  # certification rounds (each shrinks what failed)

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and 0 <= self.headroom < 0.5 and 0 <= self.accel_headroom < 0.9
                and self.sample_m > 0
                and self.graph_samples >= 2 and self.blend_m >= 0 and self.attempts >= 1):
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
def _segments_free(a: _F64, b: _F64, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """``(S,)`` bool: the straight segments ``a[s] -> b[s]`` miss every inflated obstacle."""
    if len(obstacles) == 0:
        return np.ones(len(a), dtype=bool)
    cp = np.stack([a, a, b, b], axis=1)
    return ~collisions(cp, obstacles)


def shortcut(points: _F64, obstacles: ObstacleSet, *, stride: int = 1) -> _F64:
    """Greedy shortcut of a polyline whose consecutive points are joined by free chords.

    From each kept point, the farthest later point (every ``stride``-th, and the next one) that
    a straight segment reaches without meeting an inflated obstacle is kept next.

    Args:
        points: ``(K, 2)`` metres; consecutive chords must be collision-free.
        obstacles: inflated obstacles.
        stride: test every ``stride``-th later point (the next one always).

    Returns:
        ``(M, 2)`` the kept points, first and last included.
    """
    pts = np.asarray(points, dtype=float)
    out = [0]
    i, k = 0, len(pts)
    while i < k - 1:
        cand = np.unique(np.r_[np.arange(i + 1, k, stride), k - 1])
        free = _segments_free(np.repeat(pts[i][None], len(cand), axis=0), pts[cand], obstacles)
        j = int(cand[free].max()) if free.any() else i + 1
        out.append(j)
        i = j
    return pts[out]


@dataclasses.dataclass
class Curve:
    """A C¹ curve of lines and quadratic corner blends, sampled by arc length.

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
    def from_polyline(cls, pts: _F64, blends: Sequence[float], step_m: float) -> "Curve":
        """Lines between the points, corner ``j`` (interior point ``j + 1``) blended over
        ``blends[j]`` metres each side (0: a kink)."""
        pts = np.asarray(pts, dtype=float)
        m = len(pts)
        dirs = np.diff(pts, axis=0)
        lens = np.hypot(dirs[:, 0], dirs[:, 1])
        units = dirs / np.maximum(lens, 1e-12)[:, None]
        d = np.zeros(m)
        d[1:-1] = np.asarray(blends, dtype=float)
        s_out, p_out, t_out, k_out, kink_out = [], [], [], [], []
        s0 = 0.0
        for seg in range(m - 1):  # a line, then the blend at its end (m - 1 pieces, small m)
            a = pts[seg] + d[seg] * units[seg]
            b = pts[seg + 1] - d[seg + 1] * units[seg]
            ln = float(np.hypot(*(b - a)))
            n = max(int(math.ceil(ln / step_m)), 1)
            tt = np.linspace(0.0, 1.0, n + 1)
            if seg > 0:
                tt = tt[1:]  # the blend before ended at a
            s_out.append(s0 + tt * ln)
            p_out.append(a + tt[:, None] * (b - a))
            t_out.append(np.repeat(units[seg][None], len(tt), axis=0))
            k_out.append(np.zeros((len(tt), 2)))
            kk = np.zeros(len(tt), dtype=bool)
            if seg > 0 and d[seg] == 0.0 and len(kk):
                kink_out[-1][-1] = True  # the corner at the start of this line
            kink_out.append(kk)
            s0 += ln
            if seg == m - 2:
                break
            j = seg + 1
            if d[j] == 0.0:
                continue  # a kink at pts[j]: the next line starts there
            # cubic blend A, B, B, C (B the corner): its curvature is 0 at both ends, so the
            # curve is G2 with the lines and the acceleration along it has no jumps there
            A, B, C = pts[j] - d[j] * units[seg], pts[j], pts[j] + d[j] * units[j]
            tau = np.linspace(0.0, 1.0, 4 * max(int(math.ceil(2 * d[j] / step_m)), 4) + 1)
            w0, w1, w3 = (1 - tau) ** 3, 3 * (1 - tau) ** 2 * tau + 3 * (1 - tau) * tau ** 2, \
                tau ** 3
            q = w0[:, None] * A + w1[:, None] * B + w3[:, None] * C
            dq = 3 * ((1 - tau) ** 2)[:, None] * (B - A) + 3 * (tau ** 2)[:, None] * (C - B)
            ddq = 6 * (1 - tau)[:, None] * (A - B) + 6 * tau[:, None] * (C - B)
            speed = np.hypot(dq[:, 0], dq[:, 1])
            unit = dq / speed[:, None]
            curv = (ddq - (np.einsum("ij,ij->i", unit, ddq))[:, None] * unit) / (speed ** 2)[:, None]
            ds = 0.5 * (speed[1:] + speed[:-1]) * np.diff(tau)
            sb = s0 + np.r_[0.0, np.cumsum(ds)]
            s_out.append(sb[1:])
            p_out.append(q[1:])
            t_out.append(unit[1:])
            k_out.append(curv[1:])
            kink_out.append(np.zeros(len(tau) - 1, dtype=bool))
            s0 = float(sb[-1])
        return cls(np.concatenate(s_out), np.concatenate(p_out), np.concatenate(t_out),
                   np.concatenate(k_out), np.concatenate(kink_out))


# ------------------------------------------------------------------------------ speed
def speed_profile(curve: Curve, vmax: float, amax: float) -> _F64:
    """``(n,)`` the fastest ``x = ṡ²`` at each sample, from rest to rest, per-axis bounds.

    Forward pass at the largest ``s̈`` the four acceleration rows allow, backward pass at the
    smallest, both capped by the maximum-velocity curve (``vmax`` per axis, and the speed at
    which the curvature alone uses ``amax``); zero at kinks and at both ends.
    """
    n = len(curve.s)
    d1x, d1y = curve.d1[:, 0].tolist(), curve.d1[:, 1].tolist()
    d2x, d2y = curve.d2[:, 0].tolist(), curve.d2[:, 1].tolist()
    ds = np.diff(curve.s).tolist()
    mvc = []
    for k in range(n):
        lim = math.inf
        for a1, a2 in ((d1x[k], d2x[k]), (d1y[k], d2y[k])):
            if abs(a1) > 1e-12:
                lim = min(lim, (vmax / abs(a1)) ** 2)
            if abs(a2) > 1e-12:
                lim = min(lim, amax / abs(a2))  # with s̈ = 0 the curvature alone may not exceed
        mvc.append(0.0 if curve.kink[k] else lim)
    mvc[0] = mvc[-1] = 0.0

    def u_range(k: int, x: float) -> tuple[float, float]:
        lo, hi = -math.inf, math.inf
        for a1, a2 in ((d1x[k], d2x[k]), (d1y[k], d2y[k])):
            c = a2 * x
            if abs(a1) > 1e-12:
                u1, u2 = (-amax - c) / a1, (amax - c) / a1
                if u1 > u2:
                    u1, u2 = u2, u1
                lo, hi = max(lo, u1), min(hi, u2)
        return lo, hi

    fwd = [0.0] * n
    for k in range(n - 1):
        _, hi = u_range(k, fwd[k])
        nxt = fwd[k] + 2.0 * ds[k] * max(hi, 0.0) if math.isfinite(hi) else mvc[k + 1]
        fwd[k + 1] = min(max(nxt, 0.0), mvc[k + 1])
    x = fwd[:]
    x[-1] = 0.0
    for k in range(n - 2, -1, -1):
        lo, _ = u_range(k + 1, x[k + 1])
        prev = x[k + 1] - 2.0 * ds[k] * min(lo, 0.0) if math.isfinite(lo) else mvc[k]
        x[k] = min(x[k], max(prev, 0.0))
    return np.asarray(x)


def bang_bang_time(distance_m: float, vmax: float, amax: float) -> float:
    """Fastest rest-to-rest time over ``distance_m`` with ``|v| <= vmax``, ``|a| <= amax``."""
    d = abs(distance_m)
    if d <= vmax * vmax / amax:
        return 2.0 * math.sqrt(d / amax)
    return d / vmax + vmax / amax


def _timed_states(curve: Curve, x: _F64, dt: float) -> Optional[_F64]:
    """States ``[p, v]`` at every multiple of ``dt`` along the profile, the whole motion
    slowed uniformly so that it ends exactly on a multiple (``(J + 1, 4)``)."""
    s = curve.s
    v = np.sqrt(np.maximum(x, 0.0))
    ds = np.diff(s)
    vs = v[:-1] + v[1:]
    if np.any(vs <= 0.0):
        return None  # two consecutive samples at rest: a stall (a kink next to an end)
    dts = 2.0 * ds / vs
    t = np.r_[0.0, np.cumsum(dts)]
    total = float(t[-1])
    steps = max(int(math.ceil(total / dt - 1e-9)), 1)
    sigma = steps * dt / total  # >= 1: the whole motion slowed a little
    tq = np.arange(steps + 1) * dt / sigma  # the profile's own times of the knots
    k = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(s) - 2)
    tau = tq - t[k]
    u = (x[k + 1] - x[k]) / (2.0 * ds[k])  # constant s̈ over the interval
    sq = s[k] + v[k] * tau + 0.5 * u * tau * tau
    sq = np.clip(sq, s[k], s[k + 1])
    vq = np.clip(v[k] + u * tau, 0.0, None) / sigma
    f = (sq - s[k]) / ds[k]
    p = curve.p[k] + f[:, None] * (curve.p[k + 1] - curve.p[k])
    tan = curve.d1[k] + f[:, None] * (curve.d1[k + 1] - curve.d1[k])
    tan /= np.maximum(np.hypot(tan[:, 0], tan[:, 1]), 1e-12)[:, None]
    out = np.concatenate([p, tan * vq[:, None]], axis=1)
    out[0, :2], out[-1, :2] = curve.p[0], curve.p[-1]
    out[0, 2:] = out[-1, 2:] = 0.0
    return out


def _chain(states: _F64, dt: float) -> BezierTrajectory:
    cp = states_to_control_points(states[:-1], states[1:], dt)
    return BezierTrajectory(cp, np.full(cp.shape[0], dt))


# ------------------------------------------------------------------------------ the pipeline
def _rest_span(graph_states: _F64) -> tuple[int, int]:
    """First and last node index of the graph path that is at rest (-1, -1: none)."""
    rest = np.flatnonzero(np.all(np.abs(graph_states[:, 2:]) <= _REST, axis=1))
    return (int(rest[0]), int(rest[-1])) if rest.size else (-1, -1)


def retime(graph: BezierTrajectory, graph_states: _F64, obstacles: ObstacleSet,
           envelope: Envelope, config: RetimeConfig = RetimeConfig()) -> RetimeResult:
    """A fast certified trajectory along a graph path (module docstring).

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
    first, last = _rest_span(states)
    if first < 0 or last <= first:
        return RetimeResult(graph, False, "no stretch between rest states to re-time")
    starts = np.r_[0.0, np.cumsum(graph.durations_s)]
    middle = BezierTrajectory(graph.control_points[first:last], graph.durations_s[first:last])
    # dense samples of the certified curve: consecutive chords lie in its collision-free hulls
    t = np.linspace(0.0, middle.duration_s, middle.n_segments * config.graph_samples + 1)
    pts = middle.evaluate(t)
    keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-9]
    pts = pts[keep]
    if len(pts) < 2:
        return RetimeResult(graph, False, "the path between rest states has no length")
    poly = shortcut(pts, obstacles, stride=2)
    corners = len(poly) - 2
    blends = _initial_blends(poly, config.blend_m)
    headroom = config.headroom
    message = ""
    for attempt in range(1, config.attempts + 1):
        blends = _free_blends(poly, blends, obstacles)
        curve = Curve.from_polyline(poly, blends, config.sample_m)
        x = speed_profile(curve, envelope.vmax_mps * (1 - headroom),
                          envelope.amax_mps2 * (1 - max(headroom, config.accel_headroom)))
        timed = _timed_states(curve, x, config.dt_s)
        if timed is None:
            message = "the speed profile stalls"
            break
        mid = _chain(timed, config.dt_s)
        v = check(mid, 0.0, 0.0, obstacles, envelope)
        if v.ok:
            out = _join(graph, first, last, mid)
            if out.duration_s >= graph.duration_s - 1e-9:
                return RetimeResult(graph, False, f"the re-timed path is not faster "
                                    f"({out.duration_s:.1f} s)", corners,
                                    int(np.sum(np.asarray(blends) == 0)), attempt)
            stops = int(np.sum(np.asarray(blends) == 0))
            return RetimeResult(out, True, f"re-timed: {graph.duration_s:.1f} -> "
                                f"{out.duration_s:.1f} s, {corners} corners ({stops} stops)",
                                corners, stops, attempt)
        message = f"attempt {attempt}: {v.reason}: {v.detail}"
        log.debug("retime: %s", message)
        if v.reason == "collision":  # shrink the blend nearest the failing piece
            where = mid.evaluate(v.t_fail_s)
            j = int(np.argmin(np.hypot(*(poly[1:-1] - where).T))) if corners else -1
            if j >= 0:
                blends[j] = 0.0 if blends[j] < 0.02 else 0.5 * blends[j]
        else:  # a bound: more headroom for the cubics between the knots
            headroom = min(0.5 * (1 + headroom), headroom + 0.05)
    return RetimeResult(graph, False, f"not certified after {config.attempts} attempts "
                        f"({message}); keeping the graph path", corners, 0, config.attempts)


def _initial_blends(poly: _F64, limit: float) -> list[float]:
    """Blend distance at each corner: at most ``limit`` and half of either side."""
    lens = np.hypot(*np.diff(poly, axis=0).T)
    return [float(min(limit, 0.5 * lens[j], 0.5 * lens[j + 1])) for j in range(len(poly) - 2)]


def _free_blends(poly: _F64, blends: list[float], obstacles: ObstacleSet) -> list[float]:
    """Each corner's blend halved until its hull (the triangle ``A, corner, C``) misses every
    obstacle (at most 6 halvings, then 0: stop at the corner). One batched test per round."""
    out = list(blends)
    if not out:
        return out
    dirs = np.diff(poly, axis=0)
    units = dirs / np.maximum(np.hypot(dirs[:, 0], dirs[:, 1]), 1e-12)[:, None]
    for _ in range(7):
        todo = [j for j, d in enumerate(out) if d > 0.0]
        if not todo:
            break
        idx = np.array(todo)
        corner = poly[idx + 1]
        a = corner - np.asarray(out)[idx, None] * units[idx]
        c = corner + np.asarray(out)[idx, None] * units[idx + 1]
        cp = np.stack([a, (a + 2 * corner) / 3, (c + 2 * corner) / 3, c], axis=1)
        hit = collisions(cp, obstacles) if len(obstacles) else np.zeros(len(idx), bool)
        if not hit.any():
            break
        for j, h in zip(todo, hit):
            if h:
                out[j] = 0.0 if out[j] < 0.02 else 0.5 * out[j]
    return out


def _join(graph: BezierTrajectory, first: int, last: int,
          mid: BezierTrajectory) -> BezierTrajectory:
    """The graph edges before node ``first``, the re-timed middle, the edges after ``last``."""
    cps = [graph.control_points[:first], mid.control_points, graph.control_points[last:]]
    dus = [graph.durations_s[:first], mid.durations_s, graph.durations_s[last:]]
    return BezierTrajectory(np.concatenate(cps), np.concatenate(dus))
