"""Graph cut (paper §III-B): which fixed cubic Bézier edges stay clear of this tick's obstacles.

An edge is kept iff the convex hull of its four position control points does not meet any obstacle
inflated by the margin (``Q = O ⊕ [-margin, margin]²``); touching counts as a hit. The exact method
decides each (edge, obstacle) pair with the separating-axis theorem: hull and ``Q`` are disjoint iff
one of these axes separates them strictly,

* an outward edge normal ``n`` of ``O``: ``min_j n·P_j > h_Q(n)`` (hull beyond ``Q``'s edge line),
* ``±x``/``±y`` (``Q``'s other edge normals): the bounding boxes are disjoint,
* an outward hull-edge normal ``a`` with ``c = max_j a·P_j``: ``min_k a·v_k - margin·‖a‖₁ > c``.

Pipeline per tick (everything edge-only is precomputed in :class:`EdgeGeometry`):

1. certain hits, per edge: a fixed raster marks the cells lying entirely inside some inflated
   obstacle; an edge whose control points or curve midpoint fall in such a cell is cut without
   any pair test (five lookups per edge). Cells must keep a clearance far above float rounding,
   so this stage never declares a false hit.
2. broad phase: a uniform grid over the edge boxes (CSR; each cell's entries sorted into four
   classes so that every (edge, obstacle) pair is produced once, in the cell holding the lower
   corner of the two boxes' overlap, with no de-duplication pass); pairs of edges already cut
   are dropped, then the exact box test (the x/y axes).
3. exact narrow phase on the remaining pairs: obstacle normals and hull normals.

The answer is therefore exactly the separating-axis answer. With integer or dyadic coordinates
and margin every product and sum is exact in float64, so touching cases are decided exactly.

Obstacles are sorted by vertex count and processed in blocks, each with its own slot count and
small enough for its temporaries to stay in the L2 cache (measured: past that, every numpy kernel
runs several times slower per element), optionally on several threads.

Array layout: small fixed dimensions (control points, vertex slots, x/y) are leading axes of
C-contiguous arrays with pairs as the long trailing axis, except the per-edge
records gathered per pair, which are row-major and 64-byte aligned: one cache line for the
control points, two for the hull normals (gathered only for pairs the obstacle normals did not
separate), instead of one miss per field.

The mathematics and what differs from the paper: docs/design.md §3.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Literal, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from polyhop.planning.cut_index import CandidateRows, CoverRaster, EdgeGrid, _aligned_rows
from polyhop.planning.obstacles import ObstacleSet

__all__ = [
    "CandidateRows",
    "CoverRaster",
    "CutResult",
    "Cutter",
    "EdgeGeometry",
    "EdgeGrid",
    "boxes_separate",
    "hit_matrix",
    "line_axes_record",
    "obstacle_records",
    "pair_hits",
    "points_hit",
    "sat_hit",
    "segments_hit",
]

logger = logging.getLogger(__name__)

Method = Literal["exact", "paper"]
Backend = Literal["numpy", "torch"]

_F64 = NDArray[np.float64]
_I64 = NDArray[np.int64]
_S = TypeVar("_S", bound=np.generic)


# ---------------------------------------------------------------------- edge-only precomputation
_PAIRS = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
_PAIR_I = np.array([p[0] for p in _PAIRS])
_PAIR_J = np.array([p[1] for p in _PAIRS])
_PAIR_OTHERS = np.array([[q for q in range(4) if q not in p] for p in _PAIRS]).T  # (2, 6)
_AXES_CHUNK = 4096
_SMALL_SAT = 4096  # sat_hit tests (pairs x hull axes) up to this many in one broadcast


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
    if e > _AXES_CHUNK:  # chunks keep the (2, 6, chunk) temporaries in the cache
        parts = [
            _hull_axes(px[:, a : a + _AXES_CHUNK], py[:, a : a + _AXES_CHUNK])
            for a in range(0, e, _AXES_CHUNK)
        ]
        return (
            np.ascontiguousarray(np.concatenate([p[0] for p in parts], axis=1)),
            np.ascontiguousarray(np.concatenate([p[1] for p in parts], axis=1)),
        )
    # The six pairs at once, as (6, E) arrays (elementwise the same arithmetic as pair by pair).
    i, j, others = _PAIR_I, _PAIR_J, _PAIR_OTHERS
    eq = (px[i] == px[j]) & (py[i] == py[j])  # (6, E): P_j repeats P_i
    dup = np.zeros((4, e), dtype=bool)  # a point equal to an earlier one
    dup[1], dup[2], dup[3] = eq[0], eq[1] | eq[3], eq[2] | eq[4] | eq[5]
    xi, yi = px[i], py[i]
    dx, dy = px[j] - xi, py[j] - yi
    ok = ~dup[i] & ~dup[j] & ((dx != 0.0) | (dy != 0.0))
    rx, ry = px[others] - xi, py[others] - yi  # (2, 6, E): the other two points
    side = dy * rx - dx * ry  # a·(P_k - P_i) with a = (dy, -dx)
    t = dx * rx + dy * ry
    ok &= ((side != 0.0) | ((t >= 0.0) & (t <= dx * dx + dy * dy))).all(axis=0)
    s1, s2 = side[0], side[1]
    ok &= ((s1 <= 0.0) & (s2 <= 0.0)) | ((s1 >= 0.0) & (s2 >= 0.0))
    sign = np.where((s1 > 0.0) | (s2 > 0.0), -1.0, 1.0)
    cand_x, cand_y = sign * dy, -sign * dx
    valid = ok
    flat = ok & (s1 == 0.0) & (s2 == 0.0)
    # Compact the valid pairs into the first slots (at most 4 in exact arithmetic; a rounding
    # artefact beyond that only drops an axis, which is conservative: cut, never a false keep).
    order = np.argsort(~valid, axis=0, kind="stable")[:4]

    def take(a: NDArray[_S]) -> NDArray[_S]:
        return np.take_along_axis(a, order, axis=0)

    vmask = take(valid)
    ax, ay = np.where(vmask, take(cand_x), 0.0), np.where(vmask, take(cand_y), 0.0)
    seg = flat.any(axis=0)  # the hull is a segment: its single edge needs both normals
    ax[1] = np.where(seg, -ax[0], ax[1])
    ay[1] = np.where(seg, -ay[0], ay[1])
    n_over = int(np.count_nonzero(valid.sum(axis=0) > 4))
    if n_over:
        logger.debug("hull axes: %d edges with more than 4 candidate edges (rounding)", n_over)
    return np.ascontiguousarray(ax), np.ascontiguousarray(ay)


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
    # "points" -> point_record, a margin -> hull_record(margin)
    _records: dict[str | float, _F64] = dataclasses.field(default_factory=dict, repr=False)

    @classmethod
    def from_control_points(
        cls,
        control_points: ArrayLike,
        *,
        cell_m: float | None = None,
        raster_m: float | None = None,
        build_index: bool = True,
    ) -> EdgeGeometry:
        """Precompute boxes, hull axes, the grid and the raster.

        Args:
            control_points: ``(E, 4, 2)`` float64, metres, world frame, finite.
            cell_m: grid cell side, metres; default half the median edge box side.
            raster_m: certain-hit raster cell side, metres; default a tenth of the median edge
                box side. Both are enlarged if they would need more than about 4 million cells.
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
        box = np.stack(
            [
                np.minimum(np.minimum(px[0], px[1]), np.minimum(px[2], px[3])),
                np.minimum(np.minimum(py[0], py[1]), np.minimum(py[2], py[3])),
                np.maximum(np.maximum(px[0], px[1]), np.maximum(px[2], px[3])),
                np.maximum(np.maximum(py[0], py[1]), np.maximum(py[2], py[3])),
            ]
        )
        ax, ay = _hull_axes(px, py)
        c = ax * px[0] + ay * py[0]
        for j in range(1, 4):
            np.maximum(c, ax * px[j] + ay * py[j], out=c)
        pxy = np.ascontiguousarray(np.concatenate([px, py]))
        scale = float(np.abs(cp).max()) if cp.size else 0.0
        index = build_index and cp.shape[0] > 0
        return cls(
            control_points=cp,
            pxy=pxy,
            box=np.ascontiguousarray(box),
            hull_ax=ax,
            hull_ay=ay,
            hull_c=c,
            hull_l1=np.abs(ax) + np.abs(ay),
            scale_m=scale,
            grid=EdgeGrid.build(box, cell_m) if index else None,
            raster=CoverRaster.build(pxy, box, raster_m, scale) if index else None,
        )

    @property
    def num_edges(self) -> int:
        return int(self.control_points.shape[0])

    @property
    def point_record(self) -> _F64:
        """``(E, 8)`` float64, metres, row-major and 64-byte aligned: control point x (0-3)
        then y (4-7); gathering one pair's row touches one cache line."""
        rec = self._records.get("points")
        if rec is None:
            rec = self._records["points"] = _aligned_rows(self.pxy.T)
        return rec

    def hull_record(self, margin_m: float) -> _F64:
        """``(E, 16)`` float64, row-major, 64-byte aligned, cached per margin: hull normal x
        (0-3) and y (4-7), metres; inflated offset ``max_j a·P_j + margin·‖a‖₁`` (8-11), m²;
        columns 12-15 are padding (two cache lines per row)."""
        key = float(margin_m)
        rec = self._records.get(key)
        if rec is None:
            if len(self._records) > 4:
                self._records.clear()
            pad = np.zeros_like(self.hull_ax)
            rec = self._records[key] = _aligned_rows(
                np.concatenate(
                    [self.hull_ax, self.hull_ay, self.hull_c + key * self.hull_l1, pad]
                ).T
            )
        return rec


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class CutResult:
    """Outcome of one cut.

    Attributes:
        keep: ``(E,)`` bool, True where the edge's control-point hull meets no inflated obstacle.
        n_candidates: (edge, obstacle) pairs the grid produced, before any filter.
        n_certain_edges: edges cut by the certain-hit stage without any pair test.
        n_narrow: pairs that went through the narrow phase (exact test, or the paper's stages).
        n_qp: pairs decided by the Cut-QP (paper method only, else 0).
        stage_ms: time per stage, milliseconds (keys depend on the method; ``total`` is the
            wall time). With several threads a stage's time is its summed thread time divided
            by the thread count.
        method: ``"exact"`` or ``"paper"``.
        backend: ``"numpy"`` or ``"torch"``.
        update: ``"full"`` (every edge decided), ``"incremental"`` (the previous answer updated
            for the changed obstacles) or ``"unchanged"`` (same obstacles: no cut at all); see
            :mod:`polyhop.planning.cut_incremental`.
        n_changed: obstacles removed plus added since the previous answer (incremental only).
    """

    keep: NDArray[np.bool_]
    n_candidates: int
    n_certain_edges: int
    n_narrow: int
    n_qp: int
    stage_ms: dict[str, float]
    method: str
    backend: str
    update: str = "full"
    n_changed: int = 0

    @property
    def num_kept(self) -> int:
        return int(np.count_nonzero(self.keep))


# ---------------------------------------------------------------------- narrow phase
def obstacle_records(
    obs: ObstacleSet, order: _I64 | None = None, k: int | None = None
) -> tuple[_F64, _F64]:
    """Per-tick obstacle rows for :func:`sat_hit`.

    Args:
        obs: the obstacles.
        order: optional ``(m,)`` int64 obstacle indices to take (default all, in order).
        k: vertex slots to keep (default ``K``); must be ``>=`` the largest count taken.

    Returns:
        ``(box, rec)``: ``(4, m)`` inflated xmin, ymin, xmax, ymax (metres) and ``(5k, m)``
        rows normal x, normal y (metres), inflated support ``h`` (m²), vertex x, vertex y
        (metres), ``k`` rows each. C-contiguous float64.
    """
    k = obs.num_slots if k is None else k
    box = np.stack([obs.xmin, obs.ymin, obs.xmax, obs.ymax])
    rec = np.concatenate([obs.nx[:k], obs.ny[:k], obs.h[:k], obs.vx[:k], obs.vy[:k]])
    if order is not None:
        box, rec = np.take(box, order, axis=1), np.take(rec, order, axis=1)
    return box, rec


def sat_hit(
    ie: _I64, io: _I64, points: _F64, hull: _F64, nrm: _F64, vrt: _F64, k: int, n_axes: int = 4
) -> NDArray[np.bool_]:
    """Exact hit of (edge, obstacle) pairs whose bounding boxes overlap (separating axes).

    The one implementation of the collision test: the graph cut, its incremental form, the
    shortcut and speed-profile checks and the MPC's checks all call it (the torch twin in
    :mod:`polyhop.planning.cut_torch` is tested bit-identical to it).

    Args:
        ie: ``(P,)`` int64 edge index of each pair.
        io: ``(P,)`` int64 obstacle index of each pair (a column of ``vrt``).
        points: ``(E, 8)`` :attr:`EdgeGeometry.point_record`.
        hull: ``(E, >= 3 n_axes)`` per edge, the hull-side axes: normal x (``n_axes`` columns),
            normal y, inflated offset ``max_j a·P_j + margin·‖a‖₁``: the hull's own edge
            normals (:meth:`EdgeGeometry.hull_record`, 4 axes) or the normals of all six lines
            through pairs of control points, both orientations (:func:`line_axes_record`, 12
            axes: the hull's edges are among them, so the answer is the same).
        nrm: ``(3k, P)`` float64, each pair's obstacle normal x, y (metres) and inflated
            support (m²), ``k`` rows each.
        vrt: ``(2k, m)`` float64, metres: the obstacles' vertex x then y rows.
        k: vertex slots.
        n_axes: hull-side axes per edge in ``hull``.

    Returns:
        ``(P,)`` bool: True unless an obstacle normal has every control point strictly beyond
        the inflated support, or a hull normal has every obstacle vertex strictly beyond the
        hull's inflated offset. (The x/y axes are the box test, done by the caller.)
    """
    p = np.take(points, ie, axis=0).T.copy()  # (8, P): gather rows, then contiguous fields
    nx, ny, h = nrm[:k], nrm[k : 2 * k], nrm[2 * k :]
    lo = nx * p[0]
    lo += ny * p[4]
    tmp = np.empty_like(lo)
    for j in range(1, 4):
        np.multiply(nx, p[j], out=tmp)
        tmp += ny * p[4 + j]
        np.minimum(lo, tmp, out=lo)
    hit: NDArray[np.bool_] = ~(lo > h).any(axis=0)
    # Hull normals only where no obstacle normal separated (about half the pairs).
    idx = np.flatnonzero(hit)
    if idx.size:
        a = np.take(hull, np.take(ie, idx), axis=0).T.copy()  # (16, P')
        v = np.take(vrt, np.take(io, idx), axis=1)
        vx, vy = v[:k], v[k:]
        if idx.size * n_axes <= _SMALL_SAT:  # a few pairs: all axes at once (fewer numpy calls)
            proj = vx[None] * a[:n_axes, None] + vy[None] * a[n_axes : 2 * n_axes, None]
            sep = (proj.min(axis=1) > a[2 * n_axes : 3 * n_axes]).any(axis=0)
        else:  # many: one axis at a time, in place (the temporaries stay in the cache)
            tmp = np.empty_like(vx)
            sep = np.zeros(idx.size, dtype=bool)
            for i in range(n_axes):
                np.multiply(vx, a[i], out=tmp)
                tmp += vy * a[n_axes + i]
                sep |= tmp.min(axis=0) > a[2 * n_axes + i]
        hit[idx] = ~sep
    return hit


def line_axes_record(control_points: _F64, margin_m: float) -> tuple[_F64, _F64]:
    """``(points, hull)`` records of :func:`sat_hit` for a few edges, without the hull-edge
    search of :class:`EdgeGeometry` (which pays off only for a graph's many edges): the
    normals ``(dy, -dx)`` of the six lines through pairs of control points and their
    opposites, 12 axes (a repeated point gives a zero normal, which never separates).

    Args:
        control_points: ``(E, 4, 2)`` float64, metres.
        margin_m: the obstacles' margin.

    Returns:
        ``(E, 8)`` control point x then y; ``(E, 36)`` normal x (12), normal y (12), inflated
        offset (12).
    """
    px = np.ascontiguousarray(control_points[:, :, 0].T)  # (4, E)
    py = np.ascontiguousarray(control_points[:, :, 1].T)
    ux = py[_PAIR_J] - py[_PAIR_I]  # (6, E)
    uy = px[_PAIR_I] - px[_PAIR_J]
    hi = ux * px[0] + uy * py[0]
    lo = hi.copy()
    for j in range(1, 4):
        pr = ux * px[j] + uy * py[j]
        np.maximum(hi, pr, out=hi)
        np.minimum(lo, pr, out=lo)
    l1 = margin_m * (np.abs(ux) + np.abs(uy))
    hull = np.concatenate([ux, -ux, uy, -uy, hi + l1, l1 - lo]).T
    return np.concatenate([px, py]).T.copy(), np.ascontiguousarray(hull)


def boxes_separate(ebox: _F64, obox: _F64) -> NDArray[np.bool_]:
    """Strict separation of ``(4, P)`` boxes (xmin, ymin, xmax, ymax rows, metres)."""
    apart: NDArray[np.bool_] = (
        (ebox[2] < obox[0]) | (ebox[0] > obox[2]) | (ebox[3] < obox[1]) | (ebox[1] > obox[3])
    )
    return apart


_Block = tuple[_I64, float, float, int]


def _cut_block(
    geom: EdgeGeometry,
    hull: _F64,
    orec: _F64,
    box: _F64,
    k: int,
    rows: CandidateRows,
    o0: int,
    o1: int,
    certain: NDArray[np.bool_],
) -> _Block:
    """Exact cut of the undecided edges against obstacles ``o0..o1-1``.

    ``orec`` holds ``K`` slots per field; the block uses only the first ``k`` (its obstacles
    have at most ``k`` vertices, the rest are padding).

    Returns:
        ``(hit_edges, broad_ms, narrow_ms, n_narrow)``; ``hit_edges`` is ``(H,)`` int64.
    """
    t0 = time.perf_counter()
    assert geom.grid is not None
    ie, io = geom.grid.block_pairs(rows, o0, o1, box[:, o0:o1], certain)
    t1 = time.perf_counter()
    if ie.size == 0:
        return ie, (t1 - t0) * 1e3, 0.0, 0
    kk = orec.shape[0] // 5
    slots = (np.arange(5)[:, None] * kk + np.arange(k)).ravel()
    block = orec[slots, o0:o1]  # (5k, m_block): this block's slot count only
    nrm = np.repeat(block[: 3 * k], np.bincount(io, minlength=o1 - o0), axis=1)
    hit = sat_hit(ie, io, geom.point_record, hull, nrm, block[3 * k :], k)
    t2 = time.perf_counter()
    return ie[hit], (t1 - t0) * 1e3, (t2 - t1) * 1e3, int(ie.size)


class _CutBackend(Protocol):
    """What :class:`Cutter` hands a whole cut to (the torch and the paper's cutters)."""

    def cut(self, obstacles: ObstacleSet) -> CutResult: ...


class Cutter:
    """Set up once for a fixed graph, then :meth:`cut` every tick.

    Args:
        geometry: the precomputed edge geometry (built with ``build_index=True``).
        method: ``"exact"`` (separating axes) or ``"paper"`` (the paper's heuristic + Cut-QP,
            numpy only; see :mod:`polyhop.planning.cut_paper`).
        backend: ``"numpy"`` or ``"torch"`` (torch needs the optional dependency).
        device: torch device for ``backend="torch"`` (``"cpu"``, ``"cuda"``, …); default CPU.
            The numpy backend accepts only ``None`` or ``"cpu"``.
        n_threads: numpy exact method: blocks of obstacles run on this many threads (numpy
            releases the GIL inside its kernels); 1 runs on the calling thread. Measured on the
            2-vCPU VM: 2 threads halve the narrow phase but lose more in GIL hand-offs around
            the many 5-20 µs kernels (50k edges: 5.2 ms against 4.7 ms), hence the default 1.
        block_candidates: numpy exact method: grid candidates per block of obstacles, sized
            so that a block's temporaries stay in the L2 cache.

    Raises:
        ValueError: unknown ``method``/``backend``, a bad combination or count, or a geometry
            built without index.
        ImportError: ``backend="torch"`` without torch installed.
    """

    def __init__(
        self,
        geometry: EdgeGeometry,
        method: Method = "exact",
        backend: Backend = "numpy",
        device: str | None = None,
        n_threads: int = 1,
        block_candidates: int = 65536,
    ):
        if method not in ("exact", "paper"):
            raise ValueError(f"method must be 'exact' or 'paper', got {method!r}")
        if backend not in ("numpy", "torch"):
            raise ValueError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        if method == "paper" and backend != "numpy":
            raise ValueError(f"method='paper' runs on backend='numpy' only, got {backend!r}")
        if device not in (None, "cpu") and backend != "torch":
            raise ValueError(f"device {device!r} needs backend='torch', got backend={backend!r}")
        if int(n_threads) < 1:
            raise ValueError(f"n_threads must be >= 1, got {n_threads!r}")
        if int(block_candidates) < 1:
            raise ValueError(f"block_candidates must be >= 1, got {block_candidates!r}")
        if geometry.num_edges and (geometry.grid is None or geometry.raster is None):
            raise ValueError("geometry has no index: build it with build_index=True")
        self.geometry = geometry
        self.method = method
        self.backend = backend
        self.n_threads = int(n_threads)
        self.block_candidates = int(block_candidates)
        self._impl: _CutBackend | None = None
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
            return CutResult(
                keep=np.ones(geom.num_edges, dtype=bool),
                n_candidates=0,
                n_certain_edges=0,
                n_narrow=0,
                n_qp=0,
                stage_ms={"total": (time.perf_counter() - t0) * 1e3},
                method="exact",
                backend="numpy",
            )
        # the constructor refused a geometry with edges but no index
        assert geom.raster is not None and geom.grid is not None
        certain = geom.raster.certain_hits(obstacles)
        t1 = time.perf_counter()
        # Obstacles sorted by vertex count, so that each block runs with its own slot count.
        order = np.argsort(obstacles.counts, kind="stable")
        counts = obstacles.counts[order]
        box, orec = obstacle_records(obstacles, order)
        rows = geom.grid.candidate_rows(box)
        # Blocks of about block_candidates candidates, also split where the count changes.
        cum = np.cumsum(rows.per_obstacle)
        n_cand = int(cum[-1])
        n_blocks = max(
            self.n_threads if self._pool is not None else 1, -(-n_cand // self.block_candidates)
        )
        cuts = np.searchsorted(cum, np.linspace(0, n_cand, n_blocks + 1)[1:-1])
        changes = np.flatnonzero(np.diff(counts)) + 1
        edges = np.unique(np.concatenate([[0], cuts, changes, [m]]))
        hull = geom.hull_record(obstacles.margin_m)
        jobs = [
            (geom, hull, orec, box, int(counts[hi - 1]), rows, int(lo), int(hi), certain)
            for lo, hi in zip(edges[:-1], edges[1:])
        ]
        t2 = time.perf_counter()
        if self._pool is None:
            results = [_cut_block(*job) for job in jobs]
        else:
            results = [f.result() for f in [self._pool.submit(_cut_block, *j) for j in jobs]]
        cut = certain.copy()
        for r in results:
            cut[r[0]] = True
        share = 1.0 / (self.n_threads if self._pool is not None else 1)
        ms = {
            "certain": (t1 - t0) * 1e3,
            "rows": (t2 - t1) * 1e3,
            "broad": sum(r[1] for r in results) * share,
            "narrow": sum(r[2] for r in results) * share,
            "total": (time.perf_counter() - t0) * 1e3,
        }
        return CutResult(
            keep=~cut,
            n_candidates=n_cand,
            n_certain_edges=int(np.count_nonzero(certain)),
            n_narrow=sum(r[3] for r in results),
            n_qp=0,
            stage_ms=ms,
            method="exact",
            backend="numpy",
        )


# ---------------------------------------------------------------------- brute force
def pair_hits(
    control_points: ArrayLike, obstacles: ObstacleSet, step: ArrayLike, obs: ArrayLike
) -> NDArray[np.bool_]:
    """Exact hit of given (segment, obstacle) pairs: the cut's test (boxes, then separating
    axes: :func:`sat_hit`), for callers with their own broad phase (the MPC's checks).

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles.
        step: ``(P,)`` int, the segment of each pair.
        obs: ``(P,)`` int, the obstacle of each pair.

    Returns:
        ``(P,)`` bool, True where the pair's control-point hull meets the inflated obstacle
        (touching included).
    """
    cp = np.asarray(control_points, dtype=np.float64)
    if cp.ndim != 3 or cp.shape[1:] != (4, 2):
        raise ValueError(f"control_points must have shape (S, 4, 2), got shape {cp.shape}")
    ie = np.asarray(step, dtype=np.int64).reshape(-1)
    io = np.asarray(obs, dtype=np.int64).reshape(-1)
    out = np.zeros(ie.size, dtype=bool)
    if ie.size == 0:
        return out
    lo, hi = cp.min(axis=1), cp.max(axis=1)  # (S, 2): the segments' boxes
    meet = np.flatnonzero(
        (hi[ie, 0] >= obstacles.xmin[io])
        & (lo[ie, 0] <= obstacles.xmax[io])
        & (hi[ie, 1] >= obstacles.ymin[io])
        & (lo[ie, 1] <= obstacles.ymax[io])
    )
    if meet.size:
        out[meet] = _sat_pairs(cp, obstacles, ie[meet], io[meet])
    return out


def _sat_pairs(cp: _F64, obstacles: ObstacleSet, ie: _I64, io: _I64) -> NDArray[np.bool_]:
    """:func:`sat_hit` of pairs whose boxes meet, with the line axes of just their segments."""
    if ie.size >= cp.shape[0]:  # the axes of every segment: cheaper than finding the used ones
        local, seg = ie, cp
    else:
        used, local = np.unique(ie, return_inverse=True)
        seg = cp[used]
    points, hull = line_axes_record(seg, obstacles.margin_m)
    o = obstacles
    k = o.num_slots
    nrm = np.concatenate([o.nx[:k, io], o.ny[:k, io], o.h[:k, io]])
    return sat_hit(
        local.reshape(-1), io, points, hull, nrm, np.concatenate([o.vx[:k], o.vy[:k]]), k, n_axes=12
    )


def hit_matrix(control_points: ArrayLike, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """Exact hit of every segment against every obstacle, no index (for a handful of segments).

    The box test runs on all ``(S, M)`` pairs at once; hull axes are computed only for the
    segments whose box meets some obstacle's (often none: then no per-segment work at all).

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles.

    Returns:
        ``(S, M)`` bool, True where segment ``s``'s control-point hull meets inflated obstacle
        ``m`` (touching included).
    """
    cp = np.asarray(control_points, dtype=np.float64)
    if cp.ndim != 3 or cp.shape[1:] != (4, 2):
        raise ValueError(f"control_points must have shape (S, 4, 2), got shape {cp.shape}")
    s, m = cp.shape[0], len(obstacles)
    out = np.zeros((s, m), dtype=bool)
    if s == 0 or m == 0:
        return out
    lo, hi = cp.min(axis=1), cp.max(axis=1)  # (S, 2): the segments' boxes
    ie, io = np.nonzero(
        (hi[:, 0, None] >= obstacles.xmin)
        & (lo[:, 0, None] <= obstacles.xmax)
        & (hi[:, 1, None] >= obstacles.ymin)
        & (lo[:, 1, None] <= obstacles.ymax)
    )
    if ie.size == 0:
        return out
    hit = _sat_pairs(cp, obstacles, ie, io)
    out[ie[hit], io[hit]] = True
    return out


def points_hit(points: ArrayLike, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """Whether each point is inside (or on) an inflated obstacle: :func:`segments_hit` of the
    segment that stays at the point, so a start, goal or robot position is judged by the same
    test as every edge.

    Args:
        points: ``(N, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles (none: nothing is hit).

    Returns:
        ``(N,)`` bool.
    """
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    if len(obstacles) == 0:
        return np.zeros(len(p), dtype=bool)
    return segments_hit(np.repeat(p[:, None, :], 4, axis=1), obstacles)


def segments_hit(control_points: ArrayLike, obstacles: ObstacleSet) -> NDArray[np.bool_]:
    """Whether each segment's control-point hull meets any inflated obstacle (no index).

    Args:
        control_points: ``(S, 4, 2)`` float64, metres, world frame.
        obstacles: the inflated obstacles.

    Returns:
        ``(S,)`` bool, True = in collision (the edge would be cut).
    """
    hits: NDArray[np.bool_] = np.any(hit_matrix(control_points, obstacles), axis=1)
    return hits
