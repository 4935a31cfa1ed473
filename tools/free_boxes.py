"""Axis-aligned free boxes: the workspace minus the margin-inflated obstacles, as overlapping
rectangles that box-based planners (Drake's GCS, fastpathplanning) take as their safe set.

A box is *free* when every point of it is at Euclidean distance ``>= margin_m`` from every
obstacle, i.e. it misses the round inflation ``O ⊕ disc(margin_m)`` of each original convex
polygon ``O`` — the same criterion as :mod:`polyhop.tools.judge` (which measures distances
to the original obstacles). polyhop's own planner avoids the larger square inflation
``O ⊕ [-margin, margin]²`` (:mod:`polyhop.planning.obstacles`), so peers planning in these
boxes get slightly more room at obstacle corners than polyhop does, never less.

Method (:func:`free_boxes`):

1. **Grid.** The workspace is cut into ``nx × ny`` cells of about ``resolution_m`` (exactly
   ``W / nx`` by ``H / ny``, so the grid covers the workspace). A cell is free when its exact
   distance to every obstacle is at least the margin (:func:`box_polygon_distance`: a
   separating-axis overlap test, then the smallest vertex-to-edge distance either way, exact for
   convex polygons); only obstacles whose inflated bounding box meets the cell are tested.
2. **Cover.** Free cells are taken in decreasing clearance (a Euclidean distance transform of
   the free mask), and from each cell not covered yet a maximal rectangle of free cells is
   grown (x first then y, and y first then x; the one covering more new cells is kept). Growth
   uses a summed-area table, so each extension is a binary search. Rectangles may overlap.
3. **Bridges.** Every pair of edge-adjacent free cells must lie in one common box; where none
   does, a box is grown from the two cells. Then any two boxes that share a cell overlap with
   positive area, and a chain of adjacent free cells gives a chain of boxes each overlapping
   the next: the boxes' overlap graph is connected wherever the free cells are
   (4-connectivity).
4. **Prune and snap.** Boxes inside another box are dropped (the container overlaps all that
   they overlapped). Each side of each box is then pushed outward to the exact free limit by
   bisection — at most one cell, since the next column of cells was blocked — so corridors are
   not narrowed by the grid. Snapping only enlarges boxes, so step 3's property survives.
5. **Seeds.** A point the caller needs covered (start, goal) that no box contains gets the
   smallest box spanning it and a nearby free cell, if that box is free, snapped likewise.
6. **Touching boxes.** Snapped boxes can meet along a segment through cells the grid had
   blocked (a passage the grid missed) with no overlap between them; each such pair not
   already linked through overlaps gets a bridge box around the shared segment, half inside
   each of the two (so inside their union, hence free). Afterwards boxes that touch along a
   segment are always linked by a chain of positive-area overlaps.

No library was used: the peers' own tools decompose differently (Drake's IRIS grows one convex
region from a seed by optimisation and needs its solvers; fastpathplanning takes boxes as
input), shapely has no rectangle decomposition, and the cover must be exact with respect to a
*round* margin, which the polygon-difference-then-partition route would only approximate. Only
numpy and scipy (the distance transform) are used.

Units: metres throughout; arrays are float64 ``(n, 2)`` ``(x, y)`` unless said otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from typing import Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["FreeBoxes", "free_boxes", "box_polygon_distance", "MIN_OVERLAP_M"]

_F64 = NDArray[np.float64]
_EPS_M = 1e-9  # a box must clear the margin by this much (rounding), metres
_CHUNK = 200_000  # (box, obstacle) pairs per vectorised distance evaluation
#: boxes "overlap" when their intersection is thicker than this on both axes, metres (thinner
#: contacts are numerically a touch: step 6 bridges them)
MIN_OVERLAP_M = 1e-6


@dataclasses.dataclass(frozen=True)
class FreeBoxes:
    """Overlapping axis-aligned free boxes.

    Attributes:
        lower: ``(B, 2)`` lower-left corners, metres.
        upper: ``(B, 2)`` upper-right corners, metres (``upper > lower`` componentwise).
        resolution_m: ``(hx, hy)``, the grid cell size used, metres.
        grid_shape: ``(ny, nx)``, cells of the grid.
        free_cells: how many grid cells were free.
        uncovered: the requested points (``points`` of :func:`free_boxes`) that no box
            contains, ``(k, 2)``.
        build_ms: wall time of :func:`free_boxes`, milliseconds.
    """

    lower: _F64
    upper: _F64
    resolution_m: tuple[float, float]
    grid_shape: tuple[int, int]
    free_cells: int
    uncovered: _F64
    build_ms: float

    def __len__(self) -> int:
        return int(self.lower.shape[0])

    def containing(self, point: ArrayLike, tol: float = 0.0) -> NDArray[np.int64]:
        """Indices of the boxes containing ``point`` ``(2,)`` (closed boxes, ``tol`` metres)."""
        p = np.asarray(point, dtype=float)
        inside = np.all((self.lower - tol <= p) & (p <= self.upper + tol), axis=1)
        return np.flatnonzero(inside)

    def overlaps(self, min_side_m: float = MIN_OVERLAP_M) -> NDArray[np.int64]:
        """``(E, 2)`` index pairs ``i < j`` of boxes whose intersection has both sides longer
        than ``min_side_m`` (metres)."""
        n = len(self)
        if n < 2:
            return np.empty((0, 2), dtype=np.int64)
        pairs = []
        for i0, side in _pair_sides(self.lower, self.upper):
            ok = np.all(side > min_side_m, axis=2)
            i, j = np.nonzero(ok)
            i = i + i0
            keep = i < j
            pairs.append(np.column_stack([i[keep], j[keep]]))
        return np.concatenate(pairs).astype(np.int64)


# ----------------------------------------------------------------------------- geometry


def _pad_polygons(obstacles: Sequence[ArrayLike]) -> _F64:
    """``(M, K, 2)`` CCW convex polygons padded to ``K`` vertices by repeating the last one (a
    zero-length edge: it never separates and its distance is a vertex distance)."""
    polys = []
    for o in obstacles:
        p = np.asarray(o, dtype=float).reshape(-1, 2)
        x, y = p[:, 0] - p[0, 0], p[:, 1] - p[0, 1]
        if np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y) < 0:
            p = p[::-1]
        polys.append(p)
    k = max((len(p) for p in polys), default=3)
    out = np.empty((len(polys), k, 2))
    for i, p in enumerate(polys):
        out[i, : len(p)] = p
        out[i, len(p) :] = p[-1]
    return out


def box_polygon_distance(lower: ArrayLike, upper: ArrayLike, polygons: ArrayLike) -> _F64:
    """Exact Euclidean distance between axis-aligned boxes and convex polygons, pairwise.

    Args:
        lower, upper: ``(P, 2)`` box corners, metres (``lower <= upper``).
        polygons: ``(P, K, 2)`` convex polygons, vertices in order (either orientation; padded
            by repeating the last vertex is allowed).

    Returns:
        ``(P,)`` distances, metres; 0 where a box and its polygon intersect (touching included).
    """
    lo = np.asarray(lower, dtype=float)
    hi = np.asarray(upper, dtype=float)
    poly = np.asarray(polygons, dtype=float)
    vx, vy = poly[..., 0], poly[..., 1]  # (P, K)
    # separating axes: x, y, and every polygon edge normal
    sep = (
        (vx.max(1) < lo[:, 0])
        | (vx.min(1) > hi[:, 0])
        | (vy.max(1) < lo[:, 1])
        | (vy.min(1) > hi[:, 1])
    )
    ex = np.roll(vx, -1, axis=1) - vx
    ey = np.roll(vy, -1, axis=1) - vy
    nx, ny = ey, -ex  # a normal of each edge (sign irrelevant: both sides are tested)
    cx = np.stack([lo[:, 0], hi[:, 0], hi[:, 0], lo[:, 0]], axis=1)  # (P, 4) box corners
    cy = np.stack([lo[:, 1], lo[:, 1], hi[:, 1], hi[:, 1]], axis=1)
    pv = nx[:, :, None] * vx[:, None, :] + ny[:, :, None] * vy[:, None, :]  # (P, K, K)
    pb = nx[:, :, None] * cx[:, None, :] + ny[:, :, None] * cy[:, None, :]  # (P, K, 4)
    sep |= np.any((pv.max(2) < pb.min(2)) | (pv.min(2) > pb.max(2)), axis=1)
    # polygon vertices to the boxes
    dx = np.maximum(np.maximum(lo[:, 0:1] - vx, vx - hi[:, 0:1]), 0.0)
    dy = np.maximum(np.maximum(lo[:, 1:2] - vy, vy - hi[:, 1:2]), 0.0)
    d_vert = np.hypot(dx, dy).min(1)
    # box corners to the polygon edges
    qx = cx[:, None, :] - vx[:, :, None]  # (P, K, 4)
    qy = cy[:, None, :] - vy[:, :, None]
    ll = (ex * ex + ey * ey)[:, :, None]
    t = np.clip((qx * ex[:, :, None] + qy * ey[:, :, None]) / np.where(ll > 0, ll, 1.0), 0.0, 1.0)
    d_edge = np.hypot(qx - t * ex[:, :, None], qy - t * ey[:, :, None]).min(axis=(1, 2))
    return np.where(sep, np.minimum(d_vert, d_edge), 0.0)


def _pairs_free(
    lower: _F64, upper: _F64, polys: _F64, bb_lo: _F64, bb_hi: _F64, margin: float
) -> NDArray[np.bool_]:
    """``(n,)`` True where box ``i`` is at least ``margin`` (+ a rounding guard) from every
    polygon. ``bb_lo``/``bb_hi``: the polygons' bounding boxes grown by ``margin``."""
    n = lower.shape[0]
    ok = np.ones(n, dtype=bool)
    if n == 0 or polys.shape[0] == 0:
        return ok
    step = max(1, _CHUNK // max(1, polys.shape[0]))
    for i0 in range(0, n, step):
        lo, hi = lower[i0 : i0 + step], upper[i0 : i0 + step]
        near = np.all((lo[:, None, :] <= bb_hi[None]) & (hi[:, None, :] >= bb_lo[None]), axis=2)
        b, o = np.nonzero(near)
        if b.size:
            d = box_polygon_distance(lo[b], hi[b], polys[o])
            bad = np.zeros(lo.shape[0], dtype=bool)
            bad[b[d < margin + _EPS_M]] = True
            ok[i0 : i0 + step] = ~bad
    return ok


# ----------------------------------------------------------------------------- grid


class _Grid:
    """Cells ``[iy, ix]`` (iy from the bottom) with a summed-area table of blocked cells."""

    def __init__(self, blocked: NDArray[np.bool_]) -> None:
        self.blocked = blocked
        self.ny, self.nx = blocked.shape
        s = np.zeros((self.ny + 1, self.nx + 1), dtype=np.int64)
        s[1:, 1:] = blocked.astype(np.int64).cumsum(0).cumsum(1)
        self.s = s

    def grow(self, r: list[int], order: str) -> list[int]:
        """Maximal free rectangle ``[x0, y0, x1, y1]`` (half-open cell indices) containing
        ``r``, extending along x first (``order="xy"``) or y first (``"yx"``)."""
        x0, y0, x1, y1 = r
        s = self.s
        for axis in order:
            if axis == "x":
                # blocked cells in rows [y0, y1) left of column x: non-decreasing in x
                p = s[y1, :] - s[y0, :]
                x1 = int(np.searchsorted(p, p[x1], side="right")) - 1
                x0 = int(np.searchsorted(p, p[x0], side="left"))
            else:
                p = s[:, x1] - s[:, x0]
                y1 = int(np.searchsorted(p, p[y1], side="right")) - 1
                y0 = int(np.searchsorted(p, p[y0], side="left"))
        return [x0, y0, x1, y1]


def _blocked_cells(
    xs: _F64, ys: _F64, polys: _F64, bb_lo: _F64, bb_hi: _F64, margin: float
) -> NDArray[np.bool_]:
    """``(ny, nx)`` True where the cell ``[xs[i], xs[i+1]] x [ys[j], ys[j+1]]`` is closer than
    the margin to some polygon."""
    nx, ny = len(xs) - 1, len(ys) - 1
    blocked = np.zeros((ny, nx), dtype=bool)
    cb, ob = [], []
    for o in range(polys.shape[0]):
        ix0 = max(0, int(np.searchsorted(xs, bb_lo[o, 0], side="right")) - 1)
        ix1 = min(nx, int(np.searchsorted(xs, bb_hi[o, 0], side="left")))
        iy0 = max(0, int(np.searchsorted(ys, bb_lo[o, 1], side="right")) - 1)
        iy1 = min(ny, int(np.searchsorted(ys, bb_hi[o, 1], side="left")))
        if ix1 <= ix0 or iy1 <= iy0:
            continue
        jj, ii = np.meshgrid(np.arange(iy0, iy1), np.arange(ix0, ix1), indexing="ij")
        cb.append(jj.ravel() * nx + ii.ravel())
        ob.append(np.full(jj.size, o))
    if not cb:
        return blocked
    cells = np.concatenate(cb)
    owner = np.concatenate(ob)
    for i0 in range(0, cells.size, _CHUNK):
        c, own = cells[i0 : i0 + _CHUNK], owner[i0 : i0 + _CHUNK]
        iy, ix = np.divmod(c, nx)
        lo = np.column_stack([xs[ix], ys[iy]])
        hi = np.column_stack([xs[ix + 1], ys[iy + 1]])
        d = box_polygon_distance(lo, hi, polys[own])
        blocked.ravel()[c[d < margin + _EPS_M]] = True
    return blocked


def _near_pairs(
    lower: _F64, upper: _F64, bb_lo: _F64, bb_hi: _F64
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(box, polygon) index pairs whose bounding boxes meet (``bb_*``: grown by the margin)."""
    bs, os_ = [], []
    if lower.shape[0] == 0 or bb_lo.shape[0] == 0:
        return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
    step = max(1, _CHUNK // bb_lo.shape[0])
    for i0 in range(0, lower.shape[0], step):
        lo, hi = lower[i0 : i0 + step], upper[i0 : i0 + step]
        near = np.all((lo[:, None, :] <= bb_hi[None]) & (hi[:, None, :] >= bb_lo[None]), axis=2)
        b, o = np.nonzero(near)
        bs.append(b + i0)
        os_.append(o)
    return np.concatenate(bs), np.concatenate(os_)


def _snap(
    lower: _F64,
    upper: _F64,
    polys: _F64,
    bb_lo: _F64,
    bb_hi: _F64,
    margin: float,
    workspace: tuple[float, float, float, float],
    reach: _F64,
    iterations: int = 32,
) -> tuple[_F64, _F64]:
    """Push each side of each box outward by the largest free amount, at most ``reach``
    ``(2,)`` metres (x, y), by bisection (to ``reach / 2**iterations``); returns the new
    corners. Only the strip swept by a side is tested: the box itself is free."""
    lower, upper = lower.copy(), upper.copy()
    ws_lo = np.array(workspace[:2], dtype=float)
    ws_hi = np.array(workspace[2:], dtype=float)
    for axis in (0, 1):
        for side in (+1, -1):
            edge = (upper[:, axis] if side > 0 else lower[:, axis]).copy()
            room = (ws_hi[axis] - edge) if side > 0 else (edge - ws_lo[axis])
            t_max = np.clip(np.minimum(room, reach[axis]), 0.0, None)

            def strip(t: _F64, idx: NDArray[np.int64]) -> tuple[_F64, _F64]:
                slo, shi = lower[idx].copy(), upper[idx].copy()
                slo[:, axis] = edge[idx] if side > 0 else edge[idx] - t
                shi[:, axis] = edge[idx] + t if side > 0 else edge[idx]
                return slo, shi

            every = np.arange(lower.shape[0])
            slo, shi = strip(t_max, every)
            pb, po = _near_pairs(slo, shi, bb_lo, bb_hi)
            # only the polygons that block the widest strip can block a narrower one
            hit = np.zeros(pb.size, dtype=bool)
            for i0 in range(0, pb.size, _CHUNK):
                bb, oo = pb[i0 : i0 + _CHUNK], po[i0 : i0 + _CHUNK]
                hit[i0 : i0 + _CHUNK] = (
                    box_polygon_distance(slo[bb], shi[bb], polys[oo]) < margin + _EPS_M
                )
            pb, po = pb[hit], po[hit]

            def free_at(t: _F64, active: NDArray[np.bool_]) -> NDArray[np.bool_]:
                """Per box: the strip of width ``t`` is free (only ``active`` boxes tested)."""
                ok = np.ones(lower.shape[0], dtype=bool)
                sel = active[pb]
                b, o = pb[sel], po[sel]
                for i0 in range(0, b.size, _CHUNK):
                    bb, oo = b[i0 : i0 + _CHUNK], o[i0 : i0 + _CHUNK]
                    slo, shi = strip(t[bb], bb)
                    d = box_polygon_distance(slo, shi, polys[oo])
                    ok[bb[d < margin + _EPS_M]] = False
                return ok

            a = np.zeros_like(t_max)
            b = t_max.copy()
            done = (t_max <= 0) | ~np.isin(every, pb)
            a[done] = t_max[done]
            for _ in range(iterations):
                if done.all():
                    break
                mid = np.where(done, a, 0.5 * (a + b))
                ok = free_at(mid, ~done)
                a = np.where(~done & ok, mid, a)
                b = np.where(~done & ~ok, mid, b)
            if side > 0:
                upper[:, axis] = edge + a
            else:
                lower[:, axis] = edge - a
    return lower, upper


def _pair_sides(lower: _F64, upper: _F64):
    """Yield ``(i0, side)`` blocks: ``side[a, j]`` ``(.., B, 2)`` is the extent of box
    ``i0 + a`` intersected with box ``j`` per axis (negative: a gap)."""
    for i0 in range(0, lower.shape[0], 512):
        lo = np.maximum(lower[i0 : i0 + 512, None, :], lower[None, :, :])
        hi = np.minimum(upper[i0 : i0 + 512, None, :], upper[None, :, :])
        yield i0, hi - lo


def _link_touching(lower: _F64, upper: _F64) -> tuple[_F64, _F64]:
    """Step 6: boxes that touch along a segment longer than :data:`MIN_OVERLAP_M` (their
    intersection thinner than that across it) but are not linked by overlaps get a bridge: a
    box around the shared segment, half into each (inside their union, so free)."""
    n = lower.shape[0]
    if n < 2:
        return lower, upper
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = int(parent[i])
        return i

    touching: list[tuple[int, int]] = []
    for i0, side in _pair_sides(lower, upper):
        over = np.all(side > MIN_OVERLAP_M, axis=2)
        for a, j in zip(*np.nonzero(over)):
            ra, rj = find(i0 + int(a)), find(int(j))
            if ra != rj:
                parent[ra] = rj
        thin = (side >= 0) & (side <= MIN_OVERLAP_M)
        long_ = side > MIN_OVERLAP_M
        t = (thin[..., 0] & long_[..., 1]) | (thin[..., 1] & long_[..., 0])
        a, j = np.nonzero(t)
        keep = (i0 + a) < j
        touching.extend(zip((i0 + a[keep]).tolist(), j[keep].tolist()))
    new_lo, new_hi = [], []
    for i, j in touching:
        ri, rj = find(i), find(j)
        if ri == rj:
            continue
        lo = np.maximum(lower[i], lower[j])
        hi = np.minimum(upper[i], upper[j])
        ax = 0 if hi[0] - lo[0] <= MIN_OVERLAP_M else 1  # the thin axis
        depth = 0.5 * min(upper[i, ax] - lower[i, ax], upper[j, ax] - lower[j, ax])
        lo[ax] -= depth
        hi[ax] += depth
        new_lo.append(np.maximum(lo, np.minimum(lower[i], lower[j])))
        new_hi.append(np.minimum(hi, np.maximum(upper[i], upper[j])))
        parent[ri] = rj
    if new_lo:
        lower = np.vstack([lower, new_lo])
        upper = np.vstack([upper, new_hi])
    return lower, upper


# ----------------------------------------------------------------------------- decomposition


def free_boxes(
    workspace: Sequence[float],
    obstacles: Sequence[ArrayLike],
    margin_m: float,
    *,
    resolution_m: Optional[float] = None,
    max_cells: int = 400_000,
    points: Sequence[ArrayLike] = (),
    snap: bool = True,
) -> FreeBoxes:
    """Cover the free space with overlapping axis-aligned boxes (module docstring).

    Args:
        workspace: ``(xmin, ymin, xmax, ymax)``, metres.
        obstacles: original convex polygons ``(k_i, 2)``, metres (either orientation).
        margin_m: distance every box keeps from every obstacle, metres, ``>= 0``.
        resolution_m: grid cell side, metres; default ``margin_m / 2`` (0.05 m for a 0.1 m
            margin; at least 1/400 of the workspace's longer side), raised until the grid has
            at most ``max_cells`` cells.
        max_cells: the largest grid.
        points: ``(2,)`` points (start, goal) that must lie in a box; see step 5.
        snap: push the boxes to the exact free limit (step 4); False keeps the grid's boxes.

    Returns:
        :class:`FreeBoxes`; every box lies in the workspace and is at least ``margin_m`` from
        every obstacle (plus 1e-9 m).
    """
    t_start = time.perf_counter()
    xmin, ymin, xmax, ymax = (float(v) for v in workspace)
    w, h = xmax - xmin, ymax - ymin
    if not (w > 0 and h > 0):
        raise ValueError(f"free_boxes: empty workspace {tuple(workspace)!r}")
    margin = float(margin_m)
    if not (margin >= 0 and math.isfinite(margin)):
        raise ValueError(f"free_boxes: margin_m must be >= 0, got {margin_m!r}")
    res = float(resolution_m) if resolution_m is not None else max(margin / 2, max(w, h) / 400)
    if not res > 0:
        raise ValueError(f"free_boxes: resolution_m must be > 0, got {resolution_m!r}")
    while math.ceil(w / res) * math.ceil(h / res) > max_cells:
        res *= 1.25
    nx, ny = max(1, math.ceil(w / res - 1e-9)), max(1, math.ceil(h / res - 1e-9))
    xs = np.linspace(xmin, xmax, nx + 1)
    ys = np.linspace(ymin, ymax, ny + 1)
    hx, hy = w / nx, h / ny

    polys = _pad_polygons(obstacles) if len(obstacles) else np.empty((0, 3, 2))
    bb_lo = polys.min(axis=1) - margin if len(polys) else np.empty((0, 2))
    bb_hi = polys.max(axis=1) + margin if len(polys) else np.empty((0, 2))

    # 1. grid
    blocked = _blocked_cells(xs, ys, polys, bb_lo, bb_hi, margin)
    grid = _Grid(blocked)
    free = ~blocked

    # 2. cover, biggest clearance first
    rects: list[list[int]] = []
    covered = np.zeros_like(blocked)
    if free.any():
        from scipy.ndimage import distance_transform_edt

        clearance = distance_transform_edt(np.pad(free, 1))[1:-1, 1:-1]
        flat = np.flatnonzero(free.ravel())
        order = flat[np.argsort(-clearance.ravel()[flat], kind="stable")]
        cov = covered.ravel()
        for c in order.tolist():
            if cov[c]:
                continue
            iy, ix = divmod(c, nx)
            best, gain = [ix, iy, ix + 1, iy + 1], -1
            for how in ("xy", "yx"):
                r = grid.grow([ix, iy, ix + 1, iy + 1], how)
                g = (r[2] - r[0]) * (r[3] - r[1]) - int(covered[r[1] : r[3], r[0] : r[2]].sum())
                if g > gain:
                    best, gain = r, g
            rects.append(best)
            covered[best[1] : best[3], best[0] : best[2]] = True

    # 3. bridges: every pair of edge-adjacent free cells inside one box
    def pair_cover(rs: list[list[int]]) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """(ny, nx-1) horizontal and (ny-1, nx) vertical cell pairs inside some box."""
        dh = np.zeros((ny + 1, nx + 1), dtype=np.int64)
        dv = np.zeros((ny + 1, nx + 1), dtype=np.int64)
        if rs:
            r = np.asarray(rs)
            x0, y0, x1, y1 = r.T
            for d, ax1, ay1 in ((dh, x1 - 1, y1), (dv, x1, y1 - 1)):
                ok = (ax1 > x0) & (ay1 > y0)
                for xx, yy, sgn in ((x0, y0, 1), (ax1, y0, -1), (x0, ay1, -1), (ax1, ay1, 1)):
                    np.add.at(d, (yy[ok], xx[ok]), sgn)
        h_cov = dh.cumsum(0).cumsum(1)[:ny, : nx - 1] > 0
        v_cov = dv.cumsum(0).cumsum(1)[: ny - 1, :nx] > 0
        return h_cov, v_cov

    h_cov, v_cov = pair_cover(rects)
    need_h = free[:, :-1] & free[:, 1:] & ~h_cov
    need_v = free[:-1, :] & free[1:, :] & ~v_cov
    for iy, ix in zip(*np.nonzero(need_h)):
        if need_h[iy, ix]:
            r = grid.grow([int(ix), int(iy), int(ix) + 2, int(iy) + 1], "yx")
            rects.append(r)
            need_h[r[1] : r[3], r[0] : r[2] - 1] = False
            need_v[r[1] : r[3] - 1, r[0] : r[2]] = False
    for iy, ix in zip(*np.nonzero(need_v)):
        if need_v[iy, ix]:
            r = grid.grow([int(ix), int(iy), int(ix) + 1, int(iy) + 2], "xy")
            rects.append(r)
            need_v[r[1] : r[3] - 1, r[0] : r[2]] = False

    # 4. prune contained boxes, snap to the exact free limit
    if rects:
        rb = np.unique(np.asarray(rects, dtype=np.int64), axis=0)
        keep = np.ones(len(rb), dtype=bool)
        for i0 in range(0, len(rb), 512):
            a = rb[i0 : i0 + 512, None, :]
            inside = (
                (rb[None, :, 0] <= a[..., 0])
                & (rb[None, :, 1] <= a[..., 1])
                & (rb[None, :, 2] >= a[..., 2])
                & (rb[None, :, 3] >= a[..., 3])
            )
            inside[np.arange(a.shape[0]), np.arange(i0, i0 + a.shape[0])] = False
            keep[i0 : i0 + 512] = ~inside.any(axis=1)
        rb = rb[keep]
        lower = np.column_stack([xs[rb[:, 0]], ys[rb[:, 1]]])
        upper = np.column_stack([xs[rb[:, 2]], ys[rb[:, 3]]])
    else:
        lower = upper = np.empty((0, 2))
    reach = np.array([hx, hy])
    if snap and len(lower):
        lower, upper = _snap(
            lower, upper, polys, bb_lo, bb_hi, margin, (xmin, ymin, xmax, ymax), reach
        )

    # 5. seeds
    extra_lo, extra_hi, uncovered = [], [], []
    for p in points:
        p = np.asarray(p, dtype=float)[:2]
        if np.any(np.all((lower <= p) & (p <= upper), axis=1)):
            continue
        ix = int(np.clip((p[0] - xmin) // hx, 0, nx - 1))
        iy = int(np.clip((p[1] - ymin) // hy, 0, ny - 1))
        cand = []
        for jy in range(max(0, iy - 3), min(ny, iy + 4)):
            for jx in range(max(0, ix - 3), min(nx, ix + 4)):
                if free[jy, jx]:
                    lo = np.minimum(p, [xs[jx], ys[jy]])
                    hi = np.maximum(p, [xs[jx + 1], ys[jy + 1]])
                    cand.append((float(np.prod(hi - lo)), lo, hi))
        cand.sort(key=lambda c: c[0])
        for _, lo, hi in cand:
            if _pairs_free(lo[None], hi[None], polys, bb_lo, bb_hi, margin)[0]:
                if snap:
                    lo2, hi2 = _snap(
                        lo[None],
                        hi[None],
                        polys,
                        bb_lo,
                        bb_hi,
                        margin,
                        (xmin, ymin, xmax, ymax),
                        4 * reach,
                    )
                    lo, hi = lo2[0], hi2[0]
                extra_lo.append(lo)
                extra_hi.append(hi)
                break
        else:
            uncovered.append(p)
    if extra_lo:
        lower = np.vstack([lower, extra_lo])
        upper = np.vstack([upper, extra_hi])
    lower, upper = _link_touching(lower, upper)
    return FreeBoxes(
        lower=lower,
        upper=upper,
        resolution_m=(hx, hy),
        grid_shape=(ny, nx),
        free_cells=int(free.sum()),
        uncovered=np.asarray(uncovered, dtype=float).reshape(-1, 2),
        build_ms=1e3 * (time.perf_counter() - t_start),
    )
