"""Broad-phase indexes of the cut: the uniform edge grid and the obstacle cover raster.

Both are built once from the fixed edges (:class:`polyhop.planning.cut.EdgeGeometry` holds
them); per tick they turn an :class:`ObstacleSet` into candidate (edge, obstacle) rows and
certain hits. See :mod:`polyhop.planning.cut` for the pipeline.
"""

from __future__ import annotations

import dataclasses
import logging

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.obstacles import ObstacleSet

__all__ = ["CandidateRows", "CoverRaster", "EdgeGrid"]

logger = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_I64 = NDArray[np.int64]

_MAX_GRID_CELLS = 1 << 20  # the grid keeps 4 int64 bounds per cell: at most 32 MB
_MAX_RASTER_CELLS = 1 << 22  # one byte per cell


def _aligned_rows(a: _F64) -> _F64:
    """Copy of a 2-D float64 array whose base is 64-byte aligned (rows of 8 fill one line)."""
    buf = np.empty(a.size + 8, dtype=np.float64)
    off = (-buf.ctypes.data % 64) // 8
    out = buf[off : off + a.size].reshape(a.shape)
    out[...] = a
    return out


@dataclasses.dataclass(frozen=True)
class CandidateRows:
    """One tick's grid rows: for each (obstacle, cell) the range of grid entries to test.

    Attributes:
        start, length: ``(R,)`` int64, first entry and entry count of each row (obstacle-major).
        per_obstacle: ``(m,)`` int64, candidate count of each obstacle.
        row_end: ``(m,)`` int64, cumulative row count up to and including each obstacle.
    """

    start: _I64
    length: _I64
    per_obstacle: _I64
    row_end: _I64


@dataclasses.dataclass(frozen=True, eq=False)
class EdgeGrid:
    """Uniform grid over the edge boxes, CSR by cell, each cell's entries in four classes.

    Entry classes inside a cell (in this order): the cell is the edge's first column only; its
    first column and first row; its first row only; neither. The pair (edge, obstacle) is
    produced only in the cell ``(max(first columns), max(first rows))`` of the two boxes, which
    is a contiguous class range for every obstacle cell, so no pair is produced twice.

    Attributes:
        x0_m, y0_m: grid origin, metres, world frame.
        cell_m: cell side, metres.
        inv_cell: ``1 / cell_m``, 1/m; a coordinate's cell is ``floor((x - x0_m) * inv_cell)``
            for edges and obstacles alike (monotone, so overlapping boxes share that cell).
        nx, ny: cells per axis.
        bounds: ``(4 * nx * ny + 1,)`` int64: class ``c`` of cell ``i`` is entries
            ``bounds[4i + c] : bounds[4i + c + 1]``.
        entry_edge: ``(N,)`` int64 edge index of each entry.
        entry_box: ``(N, 4)`` float64, metres, row-major: that edge's xmin, ymin, xmax, ymax.
    """

    x0_m: float
    y0_m: float
    cell_m: float
    inv_cell: float
    nx: int
    ny: int
    bounds: _I64
    entry_edge: _I64
    entry_box: _F64

    @classmethod
    def build(cls, box: _F64, cell_m: float | None) -> EdgeGrid:
        """Index ``(4, E)`` edge boxes (metres); ``cell_m`` defaults to half the median box side."""
        x0, y0 = float(box[0].min()), float(box[1].min())
        wx, wy = float(box[2].max()) - x0, float(box[3].max()) - y0
        if cell_m is None:
            cell_m = 0.5 * float(np.median(np.maximum(box[2] - box[0], box[3] - box[1])))
        if not np.isfinite(cell_m) or cell_m <= 0.0:
            cell_m = max(wx, wy, 1.0)
        cell = float(
            max(
                cell_m,
                np.sqrt(max(wx * wy, 1e-300) / _MAX_GRID_CELLS),
                1e-9 * max(wx, wy),
                2.0 * max(wx, wy) / _MAX_GRID_CELLS,
            )
        )
        inv = 1.0 / cell
        nx, ny = int(np.floor(wx * inv)) + 1, int(np.floor(wy * inv)) + 1
        cx0 = np.floor((box[0] - x0) * inv).astype(np.int64)
        cy0 = np.floor((box[1] - y0) * inv).astype(np.int64)
        ncx = np.minimum(np.floor((box[2] - x0) * inv).astype(np.int64), nx - 1) - cx0 + 1
        ncy = np.minimum(np.floor((box[3] - y0) * inv).astype(np.int64), ny - 1) - cy0 + 1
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
        return cls(
            x0, y0, cell, inv, nx, ny, bounds, entry_edge, _aligned_rows(box[:, entry_edge].T)
        )

    def candidate_rows(self, obox: _F64) -> CandidateRows:
        """The entry ranges to test for ``(4, m)`` obstacle boxes (metres, xmin..ymax rows)."""
        inv = self.inv_cell
        gx0 = np.clip(np.floor((obox[0] - self.x0_m) * inv), 0, self.nx).astype(np.int64)
        gy0 = np.clip(np.floor((obox[1] - self.y0_m) * inv), 0, self.ny).astype(np.int64)
        gx1 = np.clip(np.floor((obox[2] - self.x0_m) * inv), -1, self.nx - 1).astype(np.int64)
        gy1 = np.clip(np.floor((obox[3] - self.y0_m) * inv), -1, self.ny - 1).astype(np.int64)
        ncx = np.maximum(gx1 - gx0 + 1, 0)
        ncell = ncx * np.maximum(gy1 - gy0 + 1, 0)
        ends = np.cumsum(ncell)
        local = np.arange(int(ends[-1]) if ends.size else 0) - np.repeat(ends - ncell, ncell)
        rx = np.repeat(ncx, ncell)
        ly = local // rx
        lx = local - ly * rx
        base = ((np.repeat(gy0, ncell) + ly) * self.nx + np.repeat(gx0, ncell) + lx) * 4
        fx, fy = lx == 0, ly == 0
        # First obstacle column/row: every class (w.r.t. that axis); else only the edges whose
        # first column/row this is.
        start = self.bounds[base + 1 - fy]
        length = self.bounds[base + 2 + fx * (1 + fy)] - start
        csum = np.concatenate([[0], np.cumsum(length)])
        per_obs = csum[ends] - csum[ends - ncell]
        return CandidateRows(start, length, per_obs, ends)

    def block_pairs(
        self, rows: CandidateRows, o0: int, o1: int, obox: _F64, skip: NDArray[np.bool_]
    ) -> tuple[_I64, _I64]:
        """Pairs of obstacles ``o0..o1-1`` with edges not in ``skip`` whose boxes overlap.

        Args:
            rows: this tick's :meth:`candidate_rows`.
            o0, o1: the obstacle block.
            obox: ``(4, o1 - o0)`` float64, metres: the block's obstacle boxes.
            skip: ``(E,)`` bool, edges already decided.

        Returns:
            ``(ie, io)``: ``(P,)`` int64 edge indices and block-local obstacle indices (sorted)
            of the pairs whose boxes overlap or touch.
        """
        r0 = int(rows.row_end[o0 - 1]) if o0 else 0
        r1 = int(rows.row_end[o1 - 1]) if o1 else 0
        length = rows.length[r0:r1]
        csum = np.cumsum(length)
        n = int(csum[-1]) if csum.size else 0
        entry = np.arange(n) + np.repeat(rows.start[r0:r1] - (csum - length), length)
        obs = np.repeat(np.arange(o1 - o0), rows.per_obstacle[o0:o1])
        edge = self.entry_edge[entry]
        alive = np.flatnonzero(~np.take(skip, edge))
        entry, edge, obs = entry[alive], edge[alive], obs[alive]
        eb = np.take(self.entry_box, entry, axis=0)
        ob = np.repeat(obox, np.bincount(obs, minlength=o1 - o0), axis=1)
        ok = np.flatnonzero(
            (eb[:, 2] >= ob[0]) & (eb[:, 0] <= ob[2]) & (eb[:, 3] >= ob[1]) & (eb[:, 1] <= ob[3])
        )
        return edge[ok], obs[ok]


# ---------------------------------------------------------------------- certain hits: a raster
@dataclasses.dataclass(frozen=True, eq=False)
class CoverRaster:
    """Fixed raster over the edges; per tick, the cells lying entirely inside an inflated obstacle.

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
        tol_m: clearance a cell must keep inside ``Q``, metres (``1e-9`` times the largest edge
            coordinate, at least 1e-9 m; see :meth:`guard_m`).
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
        cell = float(
            max(
                cell_m,
                np.sqrt(max(wx * wy, 1e-300) / _MAX_RASTER_CELLS),
                1e-9 * max(wx, wy),
                2.0 * max(wx, wy) / _MAX_RASTER_CELLS,
            )
        )
        inv = 1.0 / cell
        nx, ny = int(np.floor(wx * inv)) + 1, int(np.floor(wy * inv)) + 1
        px, py = pxy[:4], pxy[4:]
        mid_x = (px[0] + 3.0 * (px[1] + px[2]) + px[3]) * 0.125
        mid_y = (py[0] + 3.0 * (py[1] + py[2]) + py[3]) * 0.125
        sx = np.concatenate([px, mid_x[None]])
        sy = np.concatenate([py, mid_y[None]])
        col = np.clip(np.floor((sx - x0) * inv), 0, nx - 1).astype(np.int64)
        row = np.clip(np.floor((sy - y0) * inv), 0, ny - 1).astype(np.int64)
        return cls(
            x0, y0, cell, nx, ny, np.ascontiguousarray(row * nx + col), 1e-9 * max(1.0, scale_m)
        )

    def full_cells(self, obs: ObstacleSet) -> NDArray[np.bool_]:
        """``(nx * ny + 1,)`` bool: cells inside some inflated obstacle with ``tol_m`` to spare.

        Per (obstacle, raster row) the accepted cells form one interval of columns: a cell is
        inside ``Q`` iff it is inside ``Q``'s box and, for every normal, ``n·c + (r/2)‖n‖₁ <= h``
        at its centre ``c``, a bound on ``c_x`` whose side depends on the sign of ``n_x``. The
        bounds are combined with ±inf penalty rows and ``fmin``/``fmax`` (masked selects cost
        ten times more here).
        """
        r, inv = self.cell_m, 1.0 / self.cell_m
        tol = self.guard_m(obs)
        half = 0.5 * r
        full = np.zeros(self.nx * self.ny + 1, dtype=bool)
        # Rows j with y0 + j r >= ymin + tol and y0 + (j + 1) r <= ymax - tol.
        j0 = np.clip(np.ceil((obs.ymin + tol - self.y0_m) * inv), 0, self.ny)
        j1 = np.clip(np.floor((obs.ymax - tol - self.y0_m) * inv) - 1.0, -1, self.ny - 1)
        nrow = np.maximum(j1 - j0 + 1.0, 0.0).astype(np.int64)
        if not nrow.any():
            return full
        k = obs.num_slots
        l1 = np.abs(obs.nx) + np.abs(obs.ny)
        rec = np.concatenate(
            [
                obs.nx + 0.0,  # canonical +0.0, so that rhs / nx has the sign of rhs
                obs.ny,
                obs.h - (half + tol) * l1 - tol,
                np.where(obs.nx < 0.0, np.inf, 0.0),
                np.where(obs.nx >= 0.0, np.inf, 0.0),
                (obs.xmin + (half + tol))[None],
                (obs.xmax - (half + tol))[None],
            ]
        )
        ends = np.cumsum(nrow)
        rows = np.repeat(rec, nrow, axis=1)
        row = np.arange(int(ends[-1])) + np.repeat(j0.astype(np.int64) - (ends - nrow), nrow)
        rhs = rows[2 * k : 3 * k] - rows[k : 2 * k] * (self.y0_m + (row + 0.5) * r)
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / rows[:k]
            hi = np.fmin(rows[5 * k + 1], np.fmin.reduce(bound + rows[3 * k : 4 * k], axis=0))
            lo = np.fmax(rows[5 * k], np.fmax.reduce(bound - rows[4 * k : 5 * k], axis=0))
        # Columns whose centre x0 + (i + 1/2) r lies in [lo, hi].
        i0 = np.clip(np.ceil((lo - self.x0_m - half) * inv), 0, self.nx)
        i1 = np.clip(np.floor((hi - self.x0_m - half) * inv), -1, self.nx - 1)
        ncol = np.maximum(i1 - i0 + 1.0, 0.0).astype(np.int64)
        if ncol.any():
            cs = np.cumsum(ncol)
            first = row * self.nx + i0.astype(np.int64)
            full[np.arange(int(cs[-1])) + np.repeat(first - (cs - ncol), ncol)] = True
        return full

    def guard_m(self, obs: ObstacleSet) -> float:
        """Clearance a full cell keeps inside ``Q``, metres: ``tol_m`` scaled by the largest
        obstacle coordinate too (products of coordinates ``~s`` carry errors ``~1e-16 s``)."""
        s = float(np.abs(obs.vertices).max()) if len(obs) else 0.0
        return max(self.tol_m, 1e-9 * s)

    def certain_hits(self, obs: ObstacleSet) -> NDArray[np.bool_]:
        """``(E,)`` bool: edges with a sample point in a full cell (certainly in collision)."""
        full = self.full_cells(obs)
        pc = self.point_cells
        hit: NDArray[np.bool_] = np.take(full, pc[0], mode="clip")
        for p in range(1, pc.shape[0]):
            hit |= np.take(full, pc[p], mode="clip")
        return hit
