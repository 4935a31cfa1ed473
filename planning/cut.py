"""Graph cut (paper §III-B): which fixed cubic Bézier edges stay clear of this tick's obstacles.

An edge is kept iff the convex hull of its four position control points does not meet any obstacle
inflated by the margin (``Q = O ⊕ [-margin, margin]²``); touching counts as a hit. The exact method
decides each (edge, obstacle) pair with the separating-axis theorem: hull and ``Q`` are disjoint iff
one of these axes separates them strictly,

* an outward edge normal ``n`` of ``O``: ``min_j n·P_j > h_Q(n)`` (hull beyond ``Q``'s edge line),
* ``±x``/``±y`` (``Q``'s other edge normals): the bounding boxes are disjoint,
* an outward hull-edge normal ``a`` with ``c = max_j a·P_j``: ``min_k a·v_k - margin·‖a‖₁ > c``.

Pipeline per tick (everything edge-only is precomputed in :class:`EdgeGeometry`):

1. broad phase: a uniform grid over the edge boxes (CSR, each cell's entries sorted into four
   classes so that every (edge, obstacle) pair is produced once, in the cell holding the lower
   corner of the two boxes' overlap, with no de-duplication pass), then the exact box test.
   This is per pair; the other stages are per edge or per obstacle.
2. certain hits (per edge): a fixed raster marks, each tick, the cells lying entirely inside some
   inflated obstacle; an edge whose control points or curve midpoint fall in such a cell is cut
   and its pairs are dropped (5 lookups per edge);
3. exact narrow phase on the pairs left: obstacle normals first, hull normals on the survivors.

Stage 2 is a sound filter (it only ever declares true hits, with a clearance far above float
rounding), so the answer is the exact separating-axis answer. With integer or dyadic coordinates and margin
every product is exact, so touching configurations are decided exactly.

Array layout: small fixed dimensions (control points, vertex slots, x/y) are leading axes of
C-contiguous arrays, pairs are the long trailing axis (see DESIGN.md §5).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from polyhop.planning.obstacles import ObstacleSet

__all__ = ["CoverRaster", "CutResult", "Cutter", "EdgeGeometry", "EdgeGrid", "hit_matrix",
           "segments_hit"]

logger = logging.getLogger(__name__)

Method = Literal["exact", "paper"]
Backend = Literal["numpy", "torch"]

_F64 = NDArray[np.float64]
_I64 = NDArray[np.int64]


# ---------------------------------------------------------------------- edge-only precomputation
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_MAX_CELLS = 1 << 22


def _hull_axes(px: _F64, py: _F64) -> tuple[_F64, _F64]:
    """Outward normals of the control-point hulls' edges, at most four per edge.

    A pair ``(i, j)`` of distinct points (a point equal to an earlier one is ignored) gives a hull
    edge iff the other two points lie on one closed side of line ``P_i P_j`` and any of them on the
    line lies within the segment (so the pair is the maximal one on that line). A hull that is a
    segment gets both normals; a single point gets none. Unused slots hold ``(0, 0)``, which never
    separates (``0 > 0`` is false).

    Args:
        px, py: ``(4, E)`` float64, metres: control point coordinates.

    Returns:
        ``(ax, ay)``, each ``(4, E)`` float64, metres (not unit): the normals' components.
    """
    e = px.shape[1]
    dup = np.zeros((4, e), dtype=bool)
    for j in range(1, 4):
        for i in range(j):
            dup[j] |= (px[i] == px[j]) & (py[i] == py[j])
    cand_x = np.zeros((6, e))
    cand_y = np.zeros((6, e))
    valid = np.zeros((6, e), dtype=bool)
    flat = np.zeros((6, e), dtype=bool)
    for p, (i, j) in enumerate(_PAIRS):
        dx, dy = px[j] - px[i], py[j] - py[i]
        ok = ~dup[i] & ~dup[j] & ((dx != 0.0) | (dy != 0.0))
        side = []
        for kk in (q for q in range(4) if q not in (i, j)):
            rx, ry = px[kk] - px[i], py[kk] - py[i]
            s = dy * rx - dx * ry  # a·(P_k - P_i) with a = (dy, -dx)
            t = dx * rx + dy * ry
            ok &= (s != 0.0) | ((t >= 0.0) & (t <= dx * dx + dy * dy))
            side.append(s)
        s1, s2 = side
        ok &= ((s1 <= 0.0) & (s2 <= 0.0)) | ((s1 >= 0.0) & (s2 >= 0.0))
        sign = np.where((s1 > 0.0) | (s2 > 0.0), -1.0, 1.0)
        cand_x[p], cand_y[p] = sign * dy, -sign * dx
        valid[p] = ok
        flat[p] = ok & (s1 == 0.0) & (s2 == 0.0)
    # Compact the valid pairs into the first slots (at most 4 in exact arithmetic; a rounding
    # artefact beyond that only drops an axis, which is conservative: cut, never a false keep).
    order = np.argsort(~valid, axis=0, kind="stable")[:4]
    take = lambda a: np.take_along_axis(a, order, axis=0)  # noqa: E731
    vmask = take(valid)
    ax, ay = np.where(vmask, take(cand_x), 0.0), np.where(vmask, take(cand_y), 0.0)
    seg = flat.any(axis=0)  # the hull is a segment: its single edge needs both normals
    ax[1] = np.where(seg, -ax[0], ax[1])
    ay[1] = np.where(seg, -ay[0], ay[1])
    if np.count_nonzero(valid.sum(axis=0) > 4):
        logger.debug("hull axes: %d edges with more than 4 candidate edges (rounding)",
                     int(np.count_nonzero(valid.sum(axis=0) > 4)))
    return np.ascontiguousarray(ax), np.ascontiguousarray(ay)


@dataclasses.dataclass(frozen=True, eq=False)
class EdgeGrid:
    """Uniform grid over the edge boxes, CSR by cell, each cell's entries in four classes.

    Entry classes inside a cell (in this order): the cell is the edge's first column only; its
    first column and first row; its first row only; neither. The pair (edge, obstacle) is
    produced only in the cell ``(max(first columns), max(first rows))``, which is a contiguous
    class range for every obstacle cell, so no pair is produced twice.

    Attributes:
        x0_m, y0_m: grid origin, metres, world frame.
        cell_m: cell side, metres.
        nx, ny: cells per axis.
        bounds: ``(4 * nx * ny + 1,)`` int64: class ``c`` of cell ``i`` is entries
            ``bounds[4i + c] : bounds[4i + c + 1]``.
        entry_edge: ``(N,)`` int64 edge index of each entry.
        entry_box: ``(4, N)`` float64, metres: that edge's xmin, ymin, xmax, ymax.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int
    bounds: _I64
    entry_edge: _I64
    entry_box: _F64

    @classmethod
    def build(cls, box: _F64, cell_m: float | None) -> EdgeGrid:
        """Index ``(4, E)`` edge boxes; ``cell_m`` defaults to the median box side."""
        x0, y0 = float(box[0].min()), float(box[1].min())
        wx, wy = float(box[2].max()) - x0, float(box[3].max()) - y0
        if cell_m is None:
            side = np.maximum(box[2] - box[0], box[3] - box[1])
            cell_m = float(np.median(side)) if side.size else 1.0
        if not np.isfinite(cell_m) or cell_m <= 0.0:
            cell_m = max(wx, wy, 1.0)
        cell = float(max(cell_m, np.sqrt(max(wx * wy, 1e-300) / _MAX_CELLS), 1e-9 * max(wx, wy)))
        nx, ny = int(wx // cell) + 1, int(wy // cell) + 1
        cx0 = ((box[0] - x0) // cell).astype(np.int64)
        cy0 = ((box[1] - y0) // cell).astype(np.int64)
        ncx = np.minimum(((box[2] - x0) // cell).astype(np.int64), nx - 1) - cx0 + 1
        ncy = np.minimum(((box[3] - y0) // cell).astype(np.int64), ny - 1) - cy0 + 1
        n = ncx * ncy
        edge = np.repeat(np.arange(box.shape[1]), n)
        local = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
        lx, ly = local % ncx[edge], local // ncx[edge]
        fc, fr = lx == 0, ly == 0
        cls_id = np.where(fc, np.where(fr, 1, 0), np.where(fr, 2, 3))
        key = ((cy0[edge] + ly) * nx + cx0[edge] + lx) * 4 + cls_id
        order = np.argsort(key, kind="stable")
        bounds = np.searchsorted(key[order], np.arange(4 * nx * ny + 1)).astype(np.int64)
        entry_edge = edge[order]
        return cls(x0, y0, cell, nx, ny, bounds, entry_edge,
                   np.ascontiguousarray(box[:, entry_edge]))

    def pairs(self, obox: _F64) -> tuple[_I64, _I64, int]:
        """All (edge, obstacle) pairs whose boxes overlap (touching included), once each.

        Args:
            obox: ``(4, m)`` float64, metres: obstacle boxes (xmin, ymin, xmax, ymax rows).

        Returns:
            ``(ie, io, n_candidates)``: ``(P,)`` int64 edge and obstacle indices sorted by
            obstacle, and the number of grid candidates before the exact box test.
        """
        m = obox.shape[1]
        empty = np.zeros(0, dtype=np.int64)
        s = self.cell_m
        gx0 = np.clip((obox[0] - self.x0_m) // s, 0, self.nx).astype(np.int64)
        gy0 = np.clip((obox[1] - self.y0_m) // s, 0, self.ny).astype(np.int64)
        gx1 = np.clip((obox[2] - self.x0_m) // s, -1, self.nx - 1).astype(np.int64)
        gy1 = np.clip((obox[3] - self.y0_m) // s, -1, self.ny - 1).astype(np.int64)
        ncx = np.maximum(gx1 - gx0 + 1, 0)
        ncy = np.maximum(gy1 - gy0 + 1, 0)
        ncell = ncx * ncy
        if not ncell.any():
            return empty, empty, 0
        # One row per (obstacle, cell), obstacle-major.
        ends = np.cumsum(ncell)
        local = np.arange(int(ends[-1])) - np.repeat(ends - ncell, ncell)
        rx = np.repeat(ncx, ncell)
        lx, ly = local % rx, local // rx
        base = ((np.repeat(gy0, ncell) + ly) * self.nx + np.repeat(gx0, ncell) + lx) * 4
        fx, fy = lx == 0, ly == 0
        start = self.bounds[base + (~fy)]
        stop = self.bounds[base + np.where(fx, np.where(fy, 4, 3), 2)]
        length = stop - start
        csum = np.concatenate([[0], np.cumsum(length)])
        n_cand = int(csum[-1])
        if n_cand == 0:
            return empty, empty, 0
        per_obs = csum[ends] - csum[ends - ncell]
        entry = np.arange(n_cand) + np.repeat(start - csum[:-1], length)
        eb = np.take(self.entry_box, entry, axis=1)
        ob = np.repeat(obox, per_obs, axis=1)
        sel = np.flatnonzero((eb[2] >= ob[0]) & (eb[0] <= ob[2]) & (eb[3] >= ob[1])
                             & (eb[1] <= ob[3]))
        io = np.repeat(np.arange(m), per_obs)[sel]
        return self.entry_edge[entry[sel]], io, n_cand


# ---------------------------------------------------------------------- certain hits: a raster
@dataclasses.dataclass(frozen=True, eq=False)
class CoverRaster:
    """Fixed raster over the edges; per tick, the cells lying entirely inside some inflated obstacle.

    A point in such a cell is inside that obstacle, so an edge with a hull point there is in
    collision. Each edge samples five hull points: its four control points and the curve's
    midpoint ``B(1/2)``; their cells are fixed and precomputed, so the per-tick test is five
    lookups per edge. Cells are accepted with a clearance of ``tol_m`` inside ``Q``, far above
    float rounding, so the test never declares a false hit.

    Attributes:
        x0_m, y0_m: origin of cell (0, 0), metres, world frame.
        cell_m: cell side, metres.
        nx, ny: cells per axis; the flat index ``row * nx + col``, and ``nx * ny`` is a cell that
            is never full.
        point_cells: ``(5, E)`` int64 flat cell of each edge's sample points.
        tol_m: clearance a cell must keep inside ``Q``, metres.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    nx: int
    ny: int
    point_cells: _I64
    tol_m: float

    @classmethod
    def build(cls, pxy: _F64, box: _F64, cell_m: float | None, scale_m: float) -> CoverRaster:
        """Raster over ``(4, E)`` edge boxes for ``(8, E)`` control points; default cell is a
        tenth of the median edge box side."""
        x0, y0 = float(box[0].min()), float(box[1].min())
        wx, wy = float(box[2].max()) - x0, float(box[3].max()) - y0
        if cell_m is None:
            side = np.maximum(box[2] - box[0], box[3] - box[1])
            cell_m = 0.1 * float(np.median(side))
        if not np.isfinite(cell_m) or cell_m <= 0.0:
            cell_m = max(wx, wy, 1.0)
        cell = float(max(cell_m, np.sqrt(max(wx * wy, 1e-300) / _MAX_CELLS), 1e-9 * max(wx, wy)))
        nx, ny = int(wx // cell) + 1, int(wy // cell) + 1
        px, py = pxy[:4], pxy[4:]
        mid_x = (px[0] + 3.0 * (px[1] + px[2]) + px[3]) * 0.125
        mid_y = (py[0] + 3.0 * (py[1] + py[2]) + py[3]) * 0.125
        sx = np.concatenate([px, mid_x[None]])
        sy = np.concatenate([py, mid_y[None]])
        col = np.clip((sx - x0) // cell, 0, nx - 1).astype(np.int64)
        row = np.clip((sy - y0) // cell, 0, ny - 1).astype(np.int64)
        return cls(x0, y0, cell, nx, ny, np.ascontiguousarray(row * nx + col),
                   1e-9 * max(1.0, scale_m))

    def full_cells(self, obs: ObstacleSet) -> NDArray[np.bool_]:
        """``(nx * ny + 1,)`` bool: cells entirely inside some inflated obstacle (with ``tol_m``)."""
        r, tol, k = self.cell_m, self.tol_m, obs.num_slots
        full = np.zeros(self.nx * self.ny + 1, dtype=bool)
        half = 0.5 * r
        # Rows whose cells fit in the obstacle box in y: y0 + j r >= ymin + tol, y0 + (j+1) r <=
        # ymax - tol.
        j0 = np.maximum(-((self.y0_m - obs.ymin - tol) // r), 0).astype(np.int64)
        j1 = np.minimum((obs.ymax - tol - self.y0_m) // r - 1, self.ny - 1).astype(np.int64)
        nrow = np.maximum(j1 - j0 + 1, 0)
        if not nrow.any():
            return full
        ends = np.cumsum(nrow)
        o = np.repeat(np.arange(len(obs)), nrow)
        row = np.arange(int(ends[-1])) + np.repeat(j0 - (ends - nrow), nrow)
        cy = self.y0_m + (row + 0.5) * r
        # Column-centre interval [lo, hi] from the box and each edge half-plane n·c ≤ h - r/2‖n‖₁.
        lo = obs.xmin[o] + (half + tol)
        hi = obs.xmax[o] - (half + tol)
        nx, ny = obs.nx[:, o], obs.ny[:, o]
        rhs = obs.h[:, o] - (half * (np.abs(nx) + np.abs(ny)) + tol * (1.0 + np.abs(nx) + np.abs(ny))) - ny * cy
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / nx
        hi = np.minimum(hi, np.where(nx > 0.0, bound, np.inf).min(axis=0))
        lo = np.maximum(lo, np.where(nx < 0.0, bound, -np.inf).max(axis=0))
        blocked = ((nx == 0.0) & (rhs < 0.0)).any(axis=0)
        # Cells whose centre x0 + (i + 1/2) r lies in [lo, hi].
        i0 = np.maximum(-((self.x0_m + half - lo) // r), 0)
        i1 = np.minimum((hi - self.x0_m - half) // r, self.nx - 1)
        ncol = np.where(blocked, 0, np.maximum(i1 - i0 + 1, 0)).astype(np.int64)
        if ncol.any():
            cs = np.cumsum(ncol)
            first = row * self.nx + i0.astype(np.int64)
            full[np.arange(int(cs[-1])) + np.repeat(first - (cs - ncol), ncol)] = True
        full[-1] = False
        return full

    def certain_hits(self, obs: ObstacleSet) -> NDArray[np.bool_]:
        """``(E,)`` bool: edges with a sample point in a full cell (certainly in collision)."""
        full = self.full_cells(obs)
        pc = self.point_cells
        hit = np.take(full, pc[0], mode="clip")
        for p in range(1, pc.shape[0]):
            hit |= np.take(full, pc[p], mode="clip")
        return hit


@dataclasses.dataclass(frozen=True, eq=False)
class EdgeGeometry:
    """Everything the cut needs about a fixed set of cubic Bézier edges, computed once.

    Attributes:
        control_points: ``(E, 4, 2)`` float64, metres, world frame.
        pxy: ``(8, E)`` float64, metres: control point x (rows 0-3) then y (rows 4-7).
        box: ``(4, E)`` float64, metres: xmin, ymin, xmax, ymax of the control points.
        hull_ax, hull_ay: ``(4, E)`` float64, metres: outward hull-edge normals (zero = unused).
        hull_c: ``(4, E)`` float64, m²: ``max_j a·P_j`` over all four control points.
        hull_l1: ``(4, E)`` float64, metres: ``‖a‖₁``.
        scale_m: largest absolute coordinate, metres (for rounding guards).
        grid: the broad-phase index, or None when built with ``build_index=False``.
        raster: the certain-hit raster, or None when built with ``build_index=False``.
    """

    control_points: _F64
    pxy: _F64
    box: _F64
    hull_ax: _F64
    hull_ay: _F64
    hull_c: _F64
    hull_l1: _F64
    scale_m: float
    grid: EdgeGrid | None
    raster: CoverRaster | None
    _axes_cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @classmethod
    def from_control_points(cls, control_points: ArrayLike, *, cell_m: float | None = None,
                            raster_m: float | None = None, build_index: bool = True
                            ) -> EdgeGeometry:
        """Precompute boxes, hull axes, the grid and the raster.

        Args:
            control_points: ``(E, 4, 2)`` float64, metres, world frame, finite.
            cell_m: grid cell side, metres; default the median edge box side.
            raster_m: certain-hit raster cell side, metres; default a tenth of ``cell_m``'s
                default. Both are capped to about 4 million cells.
            build_index: build the grid and the raster (not needed for brute-force checks).

        Raises:
            ValueError: wrong shape or non-finite values.
        """
        cp = np.ascontiguousarray(control_points, dtype=np.float64)
        if cp.ndim != 3 or cp.shape[1:] != (4, 2):
            raise ValueError(f"control_points must have shape (E, 4, 2), got shape {cp.shape}")
        if not np.isfinite(cp).all():
            raise ValueError("control_points must be finite, got NaN or inf")
        px = np.ascontiguousarray(cp[:, :, 0].T)
        py = np.ascontiguousarray(cp[:, :, 1].T)
        box = np.stack([np.minimum(np.minimum(px[0], px[1]), np.minimum(px[2], px[3])),
                        np.minimum(np.minimum(py[0], py[1]), np.minimum(py[2], py[3])),
                        np.maximum(np.maximum(px[0], px[1]), np.maximum(px[2], px[3])),
                        np.maximum(np.maximum(py[0], py[1]), np.maximum(py[2], py[3]))])
        ax, ay = _hull_axes(px, py)
        c = ax * px[0] + ay * py[0]
        for j in range(1, 4):
            np.maximum(c, ax * px[j] + ay * py[j], out=c)
        pxy = np.ascontiguousarray(np.concatenate([px, py]))
        scale = float(np.abs(cp).max()) if cp.size else 0.0
        index = build_index and cp.shape[0] > 0
        return cls(control_points=cp, pxy=pxy, box=np.ascontiguousarray(box), hull_ax=ax,
                   hull_ay=ay, hull_c=c, hull_l1=np.abs(ax) + np.abs(ay), scale_m=scale,
                   grid=EdgeGrid.build(box, cell_m) if index else None,
                   raster=CoverRaster.build(pxy, box, raster_m, scale) if index else None)

    @property
    def num_edges(self) -> int:
        return int(self.control_points.shape[0])

    def axes_for_margin(self, margin_m: float) -> _F64:
        """``(12, E)`` rows ``ax, ay, c + margin·‖a‖₁`` for the hull-axis test (cached)."""
        key = float(margin_m)
        out = self._axes_cache.get(key)
        if out is None:
            out = np.ascontiguousarray(np.concatenate(
                [self.hull_ax, self.hull_ay, self.hull_c + key * self.hull_l1]))
            if len(self._axes_cache) > 8:
                self._axes_cache.clear()
            self._axes_cache[key] = out
        return out


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class CutResult:
    """Outcome of one cut.

    Attributes:
        keep: ``(E,)`` bool, True where the edge's control-point hull meets no inflated obstacle.
        n_candidates: pairs the grid produced (before the exact box test).
        n_pairs: (edge, obstacle) pairs whose bounding boxes overlap.
        n_certain_edges: edges cut by the certain-hit stage without any pair test.
        n_narrow: pairs that went through the full narrow-phase test.
        n_qp: pairs decided by the Cut-QP (paper method only, else 0).
        stage_ms: wall time per stage, milliseconds (keys depend on the method; ``total`` is
            always there); with several threads a stage's time is the slowest thread's.
        method: ``"exact"`` or ``"paper"``.
        backend: ``"numpy"`` or ``"torch"``.
    """

    keep: NDArray[np.bool_]
    n_candidates: int
    n_pairs: int
    n_certain_edges: int
    n_narrow: int
    n_qp: int
    stage_ms: dict[str, float]
    method: str
    backend: str

    @property
    def num_kept(self) -> int:
        return int(np.count_nonzero(self.keep))


# ---------------------------------------------------------------------- narrow-phase kernels
def obstacle_records(obs: ObstacleSet) -> tuple[_F64, _F64, _F64]:
    """Per-tick obstacle rows for the kernels below.

    Returns:
        ``(box, normals, verts)``: ``(4, M)`` inflated xmin, ymin, xmax, ymax (metres);
        ``(3K, M)`` normal x, normal y (metres) and inflated support ``h`` (m²);
        ``(2K, M)`` vertex x then y (metres). All C-contiguous float64.
    """
    box = np.stack([obs.xmin, obs.ymin, obs.xmax, obs.ymax])
    return box, np.concatenate([obs.nx, obs.ny, obs.h]), np.concatenate([obs.vx, obs.vy])


def obstacle_axes_separate(pxy: _F64, nrm: _F64, k: int) -> NDArray[np.bool_]:
    """Separation along the obstacles' outward edge normals.

    Args:
        pxy: ``(8, P)`` float64, metres: control point x (rows 0-3) and y (rows 4-7) per pair.
        nrm: ``(3K, P)`` float64: normal x, normal y (metres) and inflated support ``h`` (m²).
        k: ``K``, vertex slots.

    Returns:
        ``(P,)`` bool, True where some normal has every control point strictly beyond ``h``.
    """
    nx, ny, h = nrm[:k], nrm[k : 2 * k], nrm[2 * k :]
    lo = nx * pxy[0]
    lo += ny * pxy[4]
    tmp = np.empty_like(lo)
    for j in range(1, 4):
        np.multiply(nx, pxy[j], out=tmp)
        tmp += ny * pxy[4 + j]
        np.minimum(lo, tmp, out=lo)
    return (lo > h).any(axis=0)


def hull_axes_separate(axes: _F64, vrt: _F64, k: int) -> NDArray[np.bool_]:
    """Separation along the hulls' outward edge normals.

    Args:
        axes: ``(12, P)`` float64: hull normal x (rows 0-3), y (rows 4-7), metres, and the
            inflated offset ``max_j a·P_j + margin·‖a‖₁`` (rows 8-11), m².
        vrt: ``(2K, P)`` float64, metres: obstacle vertex x (rows ``0..K-1``) then y.
        k: ``K``, vertex slots.

    Returns:
        ``(P,)`` bool, True where the inflated obstacle lies strictly beyond some hull edge.
    """
    vx, vy = vrt[:k], vrt[k:]
    sep = np.zeros(axes.shape[1], dtype=bool)
    tmp = np.empty_like(vx)
    for a in range(4):
        np.multiply(vx, axes[a], out=tmp)
        tmp += vy * axes[4 + a]
        sep |= tmp.min(axis=0) > axes[8 + a]
    return sep


def boxes_separate(ebox: _F64, obox: _F64) -> NDArray[np.bool_]:
    """Strict separation of ``(4, P)`` boxes (xmin, ymin, xmax, ymax rows, metres)."""
    return (ebox[2] < obox[0]) | (ebox[0] > obox[2]) | (ebox[3] < obox[1]) | (ebox[1] > obox[3])


def _sat_hit(geom: EdgeGeometry, margin_m: float, ie: _I64, pxy: _F64, nrm: _F64,
             verts: Callable[[_I64], _F64], k: int) -> NDArray[np.bool_]:
    """Exact hit of pairs whose boxes overlap: obstacle normals, then hull normals on survivors.

    ``verts(idx)`` returns the ``(2K, len(idx))`` vertex rows of the pairs ``idx``.
    """
    hit = ~obstacle_axes_separate(pxy, nrm, k)
    idx = np.flatnonzero(hit)
    if idx.size:
        axes = np.take(geom.axes_for_margin(margin_m), ie[idx], axis=1)
        hit[idx] = ~hull_axes_separate(axes, verts(idx), k)
    return hit


def _group_repeat(arr: _F64, io: _I64, m: int) -> _F64:
    """``arr[:, io]`` for sorted ``io`` via ``np.repeat`` (several times cheaper than a gather)."""
    counts = np.diff(np.searchsorted(io, np.arange(m + 1)))
    return np.repeat(arr, counts, axis=1)


# ---------------------------------------------------------------------- the numpy exact cut
def _cut_part(geom: EdgeGeometry, margin_m: float, k: int, box: _F64, nrm: _F64, vrt: _F64,
              certain: NDArray[np.bool_]
              ) -> tuple[NDArray[np.bool_], dict[str, float], tuple[int, int, int]]:
    """Exact cut of all edges against one block of obstacles (rows of ``(F, m)`` records)."""
    t0 = time.perf_counter()
    m = box.shape[1]
    assert geom.grid is not None
    ie, io, n_cand = geom.grid.pairs(box)
    rest = np.flatnonzero(~np.take(certain, ie))
    ie, io = ie[rest], io[rest]
    t1 = time.perf_counter()
    cut = np.zeros(geom.num_edges, dtype=bool)
    if ie.size:
        hit = _sat_hit(geom, margin_m, ie, np.take(geom.pxy, ie, axis=1),
                       _group_repeat(nrm, io, m), lambda i: np.take(vrt, io[i], axis=1), k)
        cut[ie[hit]] = True
    t2 = time.perf_counter()
    ms = {"broad": (t1 - t0) * 1e3, "narrow": (t2 - t1) * 1e3}
    return cut, ms, (n_cand, int(rest.size + 0), int(ie.size))


class Cutter:
    """Set up once for a fixed graph, then :meth:`cut` every tick.

    Args:
        geometry: the precomputed edge geometry (built with ``build_index=True``).
        method: ``"exact"`` (separating axes) or ``"paper"`` (the paper's heuristic + Cut-QP,
            numpy only; see :mod:`polyhop.planning.cut_paper`).
        backend: ``"numpy"`` or ``"torch"`` (torch needs the optional dependency).
        device: torch device for ``backend="torch"`` (``"cpu"``, ``"cuda"``, …); default CPU.
        n_threads: numpy exact method: split the obstacles over this many threads (numpy
            releases the GIL inside its kernels); 1 runs on the calling thread.

    Raises:
        ValueError: unknown ``method``/``backend``, a bad combination, ``n_threads < 1`` or a
            geometry without index.
        ImportError: ``backend="torch"`` without torch installed.
    """

    def __init__(self, geometry: EdgeGeometry, method: Method = "exact",
                 backend: Backend = "numpy", device: str | None = None, n_threads: int = 1):
        if method not in ("exact", "paper"):
            raise ValueError(f"method must be 'exact' or 'paper', got {method!r}")
        if backend not in ("numpy", "torch"):
            raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        if method == "paper" and backend != "numpy":
            raise ValueError(f"method='paper' runs on backend='numpy' only, got {backend!r}")
        if device is not None and backend != "torch":
            raise ValueError(f"device is for backend='torch', got device={device!r} with "
                             f"backend={backend!r}")
        if int(n_threads) < 1:
            raise ValueError(f"n_threads must be >= 1, got {n_threads!r}")
        if geometry.num_edges and (geometry.grid is None or geometry.raster is None):
            raise ValueError("geometry has no index: build it with build_index=True")
        self.geometry = geometry
        self.method = method
        self.backend = backend
        self.n_threads = int(n_threads)
        self._impl = None
        self._pool: ThreadPoolExecutor | None = None
        if backend == "torch":
            from polyhop.planning.cut_torch import TorchExactCutter

            self._impl = TorchExactCutter(geometry, device=device)
        elif method == "paper":
            from polyhop.planning.cut_paper import PaperCutter

            self._impl = PaperCutter(geometry)
        elif self.n_threads > 1:
            self._pool = ThreadPoolExecutor(self.n_threads, thread_name_prefix="polyhop-cut")

    def close(self) -> None:
        """Stop the worker threads (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def __enter__(self) -> Cutter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def cut(self, obstacles: ObstacleSet) -> CutResult:
        """Decide every edge against this tick's obstacles.

        Args:
            obstacles: the inflated obstacles (world frame, metres).

        Returns:
            The :class:`CutResult`; ``keep`` is ``(E,)`` bool.
        """
        if self._impl is not None:
            return self._impl.cut(obstacles)
        t0 = time.perf_counter()
        geom, m = self.geometry, len(obstacles)
        if m == 0 or geom.num_edges == 0:
            return CutResult(keep=np.ones(geom.num_edges, dtype=bool), n_candidates=0,
                             n_pairs=0, n_certain_edges=0, n_narrow=0, n_qp=0,
                             stage_ms={"total": (time.perf_counter() - t0) * 1e3},
                             method="exact", backend="numpy")
        certain = geom.raster.certain_hits(obstacles)
        box, nrm, vrt = obstacle_records(obstacles)
        t1 = time.perf_counter()
        args = (geom, obstacles.margin_m, obstacles.num_slots)
        parts = min(self.n_threads, m) if self._pool is not None else 1
        if parts == 1:
            results = [_cut_part(*args, box, nrm, vrt, certain)]
        else:
            b = np.linspace(0, m, parts + 1).astype(int)
            futs = [self._pool.submit(_cut_part, *args, box[:, lo:hi], nrm[:, lo:hi],
                                      vrt[:, lo:hi], certain) for lo, hi in zip(b[:-1], b[1:])]
            results = [f.result() for f in futs]
        cut = certain.copy()
        for r in results:
            cut |= r[0]
        counts = np.sum([r[2] for r in results], axis=0)
        ms = {"certain": (t1 - t0) * 1e3}
        for key in ("broad", "narrow"):
            ms[key] = max(r[1][key] for r in results)
        ms["total"] = (time.perf_counter() - t0) * 1e3
        return CutResult(keep=~cut, n_candidates=int(counts[0]), n_pairs=int(counts[1]),
                         n_certain_edges=int(np.count_nonzero(certain)),
                         n_narrow=int(counts[2]), n_qp=0, stage_ms=ms, method="exact",
                         backend="numpy")


# ---------------------------------------------------------------------- brute force
def hit_matrix(control_points: ArrayLike, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """Exact hit of every segment against every obstacle, no index (for a handful of segments).

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles.

    Returns:
        ``(S, M)`` bool, True where segment ``s``'s control-point hull meets inflated obstacle
        ``m`` (touching included).
    """
    geom = EdgeGeometry.from_control_points(control_points, build_index=False)
    s, m = geom.num_edges, len(obstacles)
    out = np.zeros((s, m), dtype=bool)
    if s == 0 or m == 0:
        return out
    box, nrm, vrt = obstacle_records(obstacles)
    ie = np.repeat(np.arange(s), m)
    io = np.tile(np.arange(m), s)
    sel = np.flatnonzero(~boxes_separate(np.take(geom.box, ie, axis=1), np.take(box, io, axis=1)))
    ie, io = ie[sel], io[sel]
    hit = _sat_hit(geom, obstacles.margin_m, ie, np.take(geom.pxy, ie, axis=1),
                   np.take(nrm, io, axis=1), lambda i: np.take(vrt, io[i], axis=1),
                   obstacles.num_slots)
    out[ie[hit], io[hit]] = True
    return out


def segments_hit(control_points: ArrayLike, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """Whether each segment's control-point hull meets any inflated obstacle (no index).

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles.

    Returns:
        ``(S,)`` bool, True = in collision (the edge would be cut).
    """
    return hit_matrix(control_points, obstacles).any(axis=1)
