"""Separating lines between an MPC warm start and the obstacles near it (paper §III-D).

The MPC keeps each step's segment collision-free with linear constraints only. For step ``k`` with
warm-start position control points ``P_0..P_3`` (the cubic Bézier through ``(x_k, x_{k+1})``), this
module chooses

* a **trust box** ``B_k``: the control points' bounding box grown by ``ρ_k`` (``near_m``, or less
  where more than ``max_lines`` obstacle boxes would meet it: then ``ρ_k`` is shrunk so that at
  most ``max_lines`` do). The MPC keeps all four control points of step ``k`` in ``B_k``;
* for **every** inflated obstacle ``Q`` whose bounding box meets ``B_k``, one unit line
  ``n·p <= c`` with ``Q ⊂ {n·p >= c + buffer}`` (a supporting line of ``Q`` moved ``buffer``
  towards the segment) and the warm start on the free side. A line that the whole of ``B_k``
  satisfies is dropped: the box rows imply it.

Any solution whose control points satisfy the lines and stay in ``B_k`` is collision-free against
*all* obstacles: the hull of the control points (which contains the curve, Property 1) lies on the
free side of the line of every obstacle whose box meets ``B_k`` (or in ``B_k``, which misses
it), and the other obstacles' boxes are disjoint from ``B_k``. Keeping only the nearest obstacle,
as the authors' code did, is unsafe between two obstacles; here every obstacle in the box counts.

The direction ``n`` is the best of the separating-axis candidates (``Q``'s edge normals, i.e.
``O``'s normals and ``±x, ±y``, and, where those leave little room, the normals of all six lines
through pairs of control points): the one with the largest gap between the control points and
``Q``. Those axes decide separation exactly (separating-axis theorem), so a pair with no positive
gap is a warm start in collision (:attr:`SeparatingLines.collided`). The line sits on ``Q``'s side
(tangent to ``Q`` up to ``buffer``), which leaves the solution the whole half-plane up to it.

:func:`collisions` is the cut's exact test (:func:`polyhop.planning.cut.pair_hits`) run per
(segment, obstacle) pair after a box broad phase, for the MPC's checks. Everything is vectorised over pairs; the only
Python loops run over the four control points and the obstacles' vertex slots (small
fixed dimensions as separate arrays).
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.cut import pair_hits
from polyhop.planning.cut_index import EdgeGrid
from polyhop.planning.obstacles import ObstacleSet

_GRID_MIN_SEGMENTS = 512  # batches this large take the grid broad phase in collisions()
__all__ = ["SeparatingLines", "separating_lines", "aabb_gaps", "near_pairs", "collisions"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_PI = np.array([i for i, _ in _PAIRS])
_PJ = np.array([j for _, j in _PAIRS])
_REFINE_M = 0.05  # pairs closer than this along Q's normals also try the hull's edge normals


@dataclasses.dataclass(frozen=True, eq=False)
class SeparatingLines:
    """Lines and trust boxes for ``S`` steps, at most ``K`` lines per step.

    Attributes:
        normals: ``(S, K, 2)`` float64, unit, world frame; ``(0, 0)`` in unused slots.
        offsets: ``(S, K)`` float64, metres: the constraint is
            ``normals[s, i] · P_j <= offsets[s, i]`` for the four control points ``P_j`` of
            step ``s``; ``+inf`` in unused slots.
        active: ``(S, K)`` bool, slot in use.
        obstacle: ``(S, K)`` int64, index of the obstacle the line separates (``-1`` unused).
        slack_m: ``(S, K)`` float64, metres: ``offsets - max_j normals·P_j`` on the warm start
            (``> 0`` for active slots unless the warm start collides).
        gap_m: ``(S, K)`` float64, metres: the warm start's clearance from the inflated
            obstacle along the line's normal (``slack_m`` plus the buffer; ``> 0`` separates).
        box_lo: ``(S, 2)`` float64, metres: trust box ``B_s`` lower corner (x, y).
        box_hi: ``(S, 2)`` float64, metres: trust box upper corner.
        trust_m: ``(S,)`` float64, metres: ``ρ_s``, how far ``B_s`` extends beyond the warm
            start's control-point box.
        collided: ``(S,)`` bool: the warm-start segment meets an inflated obstacle in its box
            (no separating axis); such a warm start is not feasible.
        uncovered: ``(S,)`` int64: obstacles meeting the warm start's own control-point box that
            got no line because more than ``K`` did (``ρ_s = 0``); the exact check decides those.
        n_pairs: (step, obstacle) pairs that got a line.
        n_implied: pairs whose line the trust box implies (dropped: the box alone misses the
            obstacle).
    """

    normals: _F64
    offsets: _F64
    active: NDArray[np.bool_]
    obstacle: NDArray[np.int64]
    slack_m: _F64
    gap_m: _F64
    box_lo: _F64
    box_hi: _F64
    trust_m: _F64
    collided: NDArray[np.bool_]
    uncovered: NDArray[np.int64]
    n_pairs: int
    n_implied: int = 0

    @property
    def num_steps(self) -> int:
        return int(self.offsets.shape[0])

    @property
    def max_lines(self) -> int:
        return int(self.offsets.shape[1])

    def violation(self, control_points: _F64) -> tuple[float, float]:
        """Largest violation of the lines and of the trust boxes by other control points.

        Args:
            control_points: ``(S, 4, 2)`` float64, metres.

        Returns:
            ``(line_m, box_m)``: ``max(n·P_j - c)`` over active lines and the largest distance of a
            control point outside its box, metres (``<= 0`` / ``0`` when satisfied).
        """
        cp = np.asarray(control_points, dtype=float)
        nx, ny = self.normals[:, :, 0], self.normals[:, :, 1]
        worst = np.full(self.offsets.shape, -np.inf)
        for j in range(4):
            worst = np.maximum(worst, nx * cp[:, j, 0:1] + ny * cp[:, j, 1:2])
        line = np.where(self.active, worst - self.offsets, -np.inf)
        line_m = float(line.max()) if line.size else -np.inf
        out = np.maximum(self.box_lo[:, None, :] - cp, cp - self.box_hi[:, None, :])
        return line_m, float(max(out.max(), 0.0)) if out.size else 0.0


def aabb_gaps(
    lo: _F64, hi: _F64, obstacles: ObstacleSet, index: NDArray[np.int64] | None = None
) -> _F64:
    """Chebyshev gap between boxes and the obstacles' inflated bounding boxes.

    Args:
        lo: ``(S, 2)`` float64, metres, box lower corners.
        hi: ``(S, 2)`` float64, metres, box upper corners.
        obstacles: the inflated obstacle set.
        index: ``(M',)`` obstacle indices to compare with (default: all ``M``).

    Returns:
        ``(S, M')`` float64, metres: ``max(dx, dy)`` with ``dx`` the signed x gap between the
        intervals (negative when they overlap). Box ``s`` grown by ``r`` meets obstacle ``m``'s
        box (touching included) iff ``gap[s, m] <= r``.
    """
    if index is None:
        xmin, ymin, xmax, ymax = obstacles.xmin, obstacles.ymin, obstacles.xmax, obstacles.ymax
    else:
        xmin, ymin = obstacles.xmin[index], obstacles.ymin[index]
        xmax, ymax = obstacles.xmax[index], obstacles.ymax[index]
    dx = np.maximum(xmin[None, :] - hi[:, 0:1], lo[:, 0:1] - xmax[None, :])
    dy = np.maximum(ymin[None, :] - hi[:, 1:2], lo[:, 1:2] - ymax[None, :])
    return np.maximum(dx, dy)


def near_pairs(
    lo: _F64, hi: _F64, obstacles: ObstacleSet, reach_m: float, *, chunk: int = 64
) -> tuple[NDArray[np.int64], NDArray[np.int64], _F64]:
    """(box, obstacle) pairs whose boxes come within ``reach_m`` (broad phase).

    Steps are taken in chunks; each chunk first keeps the obstacles whose box meets the chunk's
    union box grown by ``reach_m`` (an ``M``-vector test), so the dense gap matrix is only
    ``chunk × M'``.

    Args:
        lo, hi: ``(S, 2)`` float64, metres: box corners.
        obstacles: the inflated obstacle set.
        reach_m: metres, ``>= 0``.
        chunk: boxes per chunk.

    Returns:
        ``(box, obs, gap)``: ``(P,)`` int64 indices sorted by box and ``(P,)`` Chebyshev gaps
        ``<= reach_m``.
    """
    out_s, out_o, out_g = [], [], []
    for a in range(0, lo.shape[0], chunk):
        b = min(a + chunk, lo.shape[0])
        ulo = lo[a:b].min(axis=0) - reach_m
        uhi = hi[a:b].max(axis=0) + reach_m
        idx = np.flatnonzero(
            (obstacles.xmin <= uhi[0])
            & (obstacles.xmax >= ulo[0])
            & (obstacles.ymin <= uhi[1])
            & (obstacles.ymax >= ulo[1])
        )
        if idx.size == 0:
            continue
        gap = aabb_gaps(lo[a:b], hi[a:b], obstacles, idx)
        s, o = np.nonzero(gap <= reach_m)
        out_s.append(s + a)
        out_o.append(idx[o])
        out_g.append(gap[s, o])
    if not out_s:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
    if len(out_s) == 1:  # one chunk (an MPC horizon): no concatenation
        return out_s[0].astype(np.int64, copy=False), out_o[0], out_g[0]
    return (
        np.concatenate(out_s).astype(np.int64),
        np.concatenate(out_o).astype(np.int64),
        np.concatenate(out_g),
    )


def _select(
    step: NDArray[np.int64], obs: NDArray[np.int64], gap: _F64, s_count: int, near_m: float, k: int
) -> tuple[NDArray[np.int64], NDArray[np.int64], _F64, NDArray[np.int64]]:
    """Keep at most ``k`` pairs per step, shrinking that step's ``ρ`` to exclude the rest.

    Args:
        step, obs, gap: ``(P,)`` pairs within ``near_m``, sorted by step.

    Returns:
        ``(step, obs, trust_m, uncovered)``: the kept pairs (sorted by step), ``(S,)`` radii
        ``ρ_s`` and ``(S,)`` counts of box-overlapping obstacles left without a line.
    """
    trust = np.full(s_count, float(near_m))
    uncovered = np.zeros(s_count, dtype=np.int64)
    counts = np.bincount(step, minlength=s_count)
    if counts.max(initial=0) <= k:
        return step, obs, trust, uncovered
    keep = np.ones(step.size, dtype=bool)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for s in np.flatnonzero(counts > k):  # crowded steps only (dense clutter)
        a, b = starts[s], starts[s + 1]
        order = np.argsort(gap[a:b], kind="stable")
        g = gap[a:b][order]
        if g[k] > 0.0:
            # ρ just below the (k+1)-th smallest gap: at most k obstacle boxes remain in B_s.
            rho = 0.5 * (g[k - 1] + g[k]) if g[k - 1] < g[k] else g[k] * (1.0 - 1e-9)
            trust[s] = max(rho, 0.0)
            keep[a:b] = gap[a:b] <= trust[s]
        else:
            # The warm start's own box meets more than k obstacles: the k nearest get lines.
            trust[s] = 0.0
            kk = np.zeros(b - a, dtype=bool)
            kk[order[:k]] = True
            keep[a:b] = kk
            uncovered[s] = int(np.count_nonzero(g[k:] <= 0.0))
    if uncovered.any():
        log.debug(
            "separating lines: %d steps whose warm-start box meets more than %d obstacles",
            int(np.count_nonzero(uncovered)),
            k,
        )
    return step[keep], obs[keep], trust, uncovered


def _best_axes(
    px: _F64, py: _F64, obstacles: ObstacleSet, obs: NDArray[np.int64]
) -> tuple[_F64, _F64, _F64, _F64]:
    """Max-gap separating axis per (segment, obstacle) pair.

    Candidate axes ``a`` (unit) and their gap ``min_Q a·q - max_j a·P_j``:

    * ``Q``'s own edge normals (:attr:`ObstacleSet.axes`, computed once per obstacle set):
      ``-n/|n|`` for each outward edge normal ``n`` of ``O`` and ``±x``, ``±y`` (``Q``'s box);
    * both normals of the line through each pair of control points (all hull edges among them):
      projections of the control points and of ``O``'s vertices, ``Q``'s support adding
      ``margin (|a_x| + |a_y|)`` — only for pairs whose best gap so far is below ``_REFINE_M``
      (the others are already well separated; for the rest this keeps the test complete).

    Args:
        px, py: ``(P, 4)`` control points of each pair's segment, metres.
        obstacles: the inflated obstacle set.
        obs: ``(P,)`` obstacle of each pair.

    Returns:
        ``(ax, ay, gap, s_q)``, each ``(P,)``: the unit axis, its gap (metres, ``> 0`` iff it
        separates) and ``min_Q a·q`` (metres).
    """
    tab = obstacles.axes[obs]  # (P, C, 3): a_x, a_y, min_Q a·q
    tx, ty = tab[:, :, 0], tab[:, :, 1]
    top = tx * px[:, 0:1]
    top += ty * py[:, 0:1]
    for j in range(1, 4):  # max_j a·P_j, (P, C)
        t = tx * px[:, j : j + 1]
        t += ty * py[:, j : j + 1]
        np.maximum(top, t, out=top)
    gaps = tab[:, :, 2] - top  # (P, C)
    col = np.arange(obs.size)
    best = gaps.argmax(axis=1)
    win = tab[col, best]  # (P, 3)
    out = [win[:, 0].copy(), win[:, 1].copy(), gaps[col, best], win[:, 2].copy()]
    px, py = px.T, py.T  # (4, P) for the hull normals below
    # The hull's own edge normals only matter when Q's normals leave a small (or no) gap:
    # evaluate the normals u = (dy, -dx) of the six pairs, both orientations, for those pairs.
    close = np.flatnonzero(out[2] < _REFINE_M)
    if close.size:
        pxc, pyc = px[:, close], py[:, close]
        ux = pyc[_PJ] - pyc[_PI]  # (6, Pc)
        uy = pxc[_PI] - pxc[_PJ]
        norm = np.sqrt(ux * ux + uy * uy)
        np.divide(1.0, norm, out=norm, where=norm > 0.0)
        ux *= norm
        uy *= norm
        p_min = pxc[0] * ux + pyc[0] * uy
        p_max = p_min.copy()
        for j in range(1, 4):
            pr = pxc[j] * ux + pyc[j] * uy
            np.minimum(p_min, pr, out=p_min)
            np.maximum(p_max, pr, out=p_max)
        oc = obs[close]
        vx, vy = obstacles.vx[:, oc], obstacles.vy[:, oc]
        q_min = vx[0] * ux + vy[0] * uy
        q_max = q_min.copy()
        for i in range(1, vx.shape[0]):
            pr = vx[i] * ux + vy[i] * uy
            np.minimum(q_min, pr, out=q_min)
            np.maximum(q_max, pr, out=q_max)
        l1 = obstacles.margin_m * (np.abs(ux) + np.abs(uy))
        q_min -= l1  # min_Q u·q
        q_max += l1  # max_Q u·q
        # a = u: gap = min_Q u·q - max_j u·P_j;  a = -u: gap = min_j u·P_j - max_Q u·q
        g2 = np.concatenate([q_min - p_max, p_min - q_max])  # (12, Pc)
        b2 = np.argmax(g2, axis=0)
        cc = np.arange(close.size)
        better = g2[b2, cc] > out[2][close]
        sel, pick = close[better], b2[better]
        sign = np.where(pick < 6, 1.0, -1.0)
        r6, cb = pick % 6, cc[better]
        out[0][sel] = sign * ux[r6, cb]
        out[1][sel] = sign * uy[r6, cb]
        out[2][sel] = g2[pick, cb]
        out[3][sel] = np.where(pick < 6, q_min[r6, cb], -q_max[r6, cb])
    return out[0], out[1], out[2], out[3]


def separating_lines(
    control_points: _F64,
    obstacles: ObstacleSet,
    *,
    near_m: float,
    max_lines: int,
    buffer_m: float = 1e-6,
) -> SeparatingLines:
    """Trust boxes and one separating line per (step, nearby obstacle) for a warm start.

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame: the warm start's segments.
        obstacles: inflated obstacle set (``margin_m`` is the inflation).
        near_m: trust-box growth ``ρ`` (metres, ``>= 0``) before crowding shrinks it.
        max_lines: ``K >= 1``, line slots per step.
        buffer_m: distance kept between a line and its obstacle (metres, ``> 0``) so that a
            control point on the line is strictly outside ``Q``; halved where the warm start is
            closer than twice that.

    Returns:
        The :class:`SeparatingLines`.

    Raises:
        ValueError: bad shapes or parameters (the message quotes them).
    """
    cp = np.asarray(control_points, dtype=float)
    if cp.ndim != 3 or cp.shape[1:] != (4, 2):
        raise ValueError(f"control_points must be (S, 4, 2), got shape {cp.shape}")
    if not (np.isfinite(near_m) and near_m >= 0.0):
        raise ValueError(f"near_m must be finite and >= 0, got {near_m!r}")
    if int(max_lines) < 1:
        raise ValueError(f"max_lines must be >= 1, got {max_lines!r}")
    if not buffer_m > 0.0:
        raise ValueError(f"buffer_m must be > 0, got {buffer_m!r}")
    s_count, k = cp.shape[0], int(max_lines)
    lo, hi = cp.min(axis=1), cp.max(axis=1)  # (S, 2) control-point boxes

    normals = np.zeros((s_count * k, 2))
    rest = np.full((3, s_count * k), np.inf)  # offsets, slack, gap
    active = np.zeros(s_count * k, dtype=bool)
    obstacle = np.full(s_count * k, -1, dtype=np.int64)
    collided = np.zeros(s_count, dtype=bool)
    n_pairs = n_implied = 0
    if len(obstacles) == 0 or s_count == 0:
        trust = np.full(s_count, float(near_m))
        uncovered = np.zeros(s_count, dtype=np.int64)
    else:
        step, obs, gap0 = near_pairs(lo, hi, obstacles, near_m)
        step, obs, trust, uncovered = _select(step, obs, gap0, s_count, near_m, k)
    box_lo, box_hi = lo - trust[:, None], hi + trust[:, None]
    if len(obstacles) and step.size:
        sel = cp[step]  # (P, 4, 2)
        ax, ay, gap, s_q = _best_axes(sel[:, :, 0], sel[:, :, 1], obstacles, obs)
        buf = np.clip(0.5 * gap, 0.0, buffer_m)
        off = s_q - buf
        # A line that the whole trust box satisfies is implied by the box rows: drop it (the
        # box then lies in the free half-plane, so it misses the obstacle by itself).
        centre = 0.5 * (box_lo + box_hi)[step]
        half = 0.5 * (box_hi - box_lo)[step]
        top = (
            ax * centre[:, 0]
            + ay * centre[:, 1]
            + np.abs(ax) * half[:, 0]
            + np.abs(ay) * half[:, 1]
        )
        keep = np.flatnonzero((top > off) | (gap <= 0.0))
        n_implied = int(step.size - keep.size)
        step, obs = step[keep], obs[keep]
        vals = np.stack([ax, ay, off, gap - buf, gap])[:, keep]
        # Slot of each pair within its step: rank among the step's pairs (pairs are step-sorted).
        flat = step * k + (np.arange(step.size) - np.searchsorted(step, step, side="left"))
        normals[flat] = vals[:2].T
        rest[:, flat] = vals[2:]
        active[flat] = True
        obstacle[flat] = obs
        collided = np.bincount(step[vals[4] <= 0.0], minlength=s_count) > 0
        n_pairs = int(step.size)
    shape = (s_count, k)
    return SeparatingLines(
        normals.reshape(s_count, k, 2),
        rest[0].reshape(shape),
        active.reshape(shape),
        obstacle.reshape(shape),
        rest[1].reshape(shape),
        rest[2].reshape(shape),
        box_lo,
        box_hi,
        trust,
        collided,
        uncovered,
        n_pairs,
        n_implied,
    )


def collisions(
    control_points: _F64, obstacles: ObstacleSet, only: NDArray[np.bool_] | None = None
) -> NDArray[np.bool_]:
    """Exact cut test of segments against all obstacles, with a box broad phase.

    Every (segment, obstacle) pair whose boxes meet goes through the cut's exact
    separating-axis test (:func:`polyhop.planning.cut.pair_hits`: the planner's own kernel, run
    per pair); pairs whose boxes are disjoint cannot meet.

    Args:
        control_points: ``(S, 4, 2)`` float64, metres.
        obstacles: inflated obstacle set.
        only: ``(S,)`` bool, test only these segments (others are reported free).

    Returns:
        ``(S,)`` bool, True where the segment's control-point hull meets an inflated obstacle
        (touching counts).
    """
    cp = np.asarray(control_points, dtype=float)
    out = np.zeros(cp.shape[0], dtype=bool)
    sel = np.arange(cp.shape[0]) if only is None else np.flatnonzero(only)
    if len(obstacles) == 0 or sel.size == 0:
        return out
    c = cp[sel]
    lo, hi = c.min(axis=1), c.max(axis=1)
    if sel.size >= _GRID_MIN_SEGMENTS:
        # many segments spread over the map (a shortcut's chords): the cut's uniform grid,
        # one vectorised pass; a few segments (an MPC horizon) keep the chunked scan
        # cells the size of a typical obstacle (or segment, if larger): few cells per pair
        obox = np.stack([obstacles.xmin, obstacles.ymin, obstacles.xmax, obstacles.ymax])
        cell = max(
            float(np.median(np.maximum(obox[2] - obox[0], obox[3] - obox[1]))),
            float(np.median((hi - lo).max(axis=1))),
        )
        grid = EdgeGrid.build(np.stack([lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]]), cell)
        seg, obs = grid.block_pairs(
            grid.candidate_rows(obox), 0, len(obstacles), obox, np.zeros(sel.size, dtype=bool)
        )
    else:
        seg, obs, _ = near_pairs(lo, hi, obstacles, 0.0)
    if seg.size:
        hit = pair_hits(c, obstacles, seg, obs)
        out[sel[seg[hit]]] = True
    return out
