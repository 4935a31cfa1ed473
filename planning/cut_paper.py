"""The paper's cut heuristic (Algorithm "cutHeuristic") with a batched Cut-QP: ``method="paper"``.

Per (edge, obstacle) pair whose bounding boxes overlap (same grid broad phase as the exact method):

1. any control point inside the inflated polygon ``Q`` (``A P_j <= b``, boundary included) → hit;
2. "adjacent hyperplane": the point ``v°`` of ``Q`` closest to the control points' centroid ``c``
   and the supporting line of ``Q`` with normal ``u = c - v°``; every control point strictly
   beyond it → clear. (A centroid inside ``Q`` is itself a hull point in ``Q`` → hit.) The line's
   offset is ``Q``'s exact support ``h_Q(u)``, so the test is sound whatever ``v°``'s rounding;
3. the rest: the paper's Cut-QP ``min δᵀδ s.t. A P λ <= b + δ, λ >= 0, Σλ = 1`` with ``A``'s rows
   normalised (so ``δ`` is in metres), all pairs in one block-diagonal OSQP problem per cut.

Tolerance and soundness of stage 3. A pair is clear only if ``‖δ*‖ > qp_tol_m`` (default 1e-6 m)
**and** a certificate checks out in float64: some direction ``g`` with ``min_j g·P_j > h_Q(g)``
(exact support), tried along the violation gradient ``Aᵀ δ*`` and along ``x - v°`` for a few
alternating projections started at the QP's hull point ``x* = P λ*``. A colliding edge is
therefore never kept, whatever the solver's accuracy. The price is the solver's accuracy: ADMM
converges slowly on this degenerate, LP-like QP (no curvature in ``λ``; a flat valley when a hull
edge runs nearly parallel to an edge of ``Q``), and an inexact ``δ*`` near a corner of ``Q`` puts
the violation on one row and misses the separating direction. Measured on random forests
(5,000 edges × 500 obstacles, 4 seeds), with the defaults (``eps=1e-5``, ``max_iter=400``) 0.3 %
of the clear edges were cut, all with clearance below 13 mm (median 3.4 mm); with the paper's 50
iterations 1.4 %, with 4000 iterations 0.06 % (below 2 mm). Everywhere else the answer equals
the exact method's.
"""

from __future__ import annotations

import logging
import time
from typing import TypedDict, Unpack

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from polyhop.planning.cut import CutResult, EdgeGeometry, obstacle_records
from polyhop.planning.obstacles import ObstacleSet

__all__ = ["PaperCutter", "cut_qp"]

logger = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_SQUARE = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])


def _support(gx: _F64, gy: _F64, vx: _F64, vy: _F64, margin: float) -> _F64:
    """``h_Q(g)`` for ``(P,)`` directions and ``(K, P)`` vertices (metres)."""
    h: _F64 = (vx * gx + vy * gy).max(axis=0) + margin * (np.abs(gx) + np.abs(gy))
    return h


def _beyond(gx: _F64, gy: _F64, px: _F64, py: _F64, level: _F64) -> NDArray[np.bool_]:
    """Every control point (``(4, P)`` rows) strictly beyond ``g·x = level``."""
    beyond: NDArray[np.bool_] = (px * gx + py * gy).min(axis=0) > level
    return beyond


def _boundary_segments(
    vx: _F64, vy: _F64, nx: _F64, ny: _F64, margin: float
) -> tuple[_F64, _F64, _F64, _F64]:
    """Segments covering ``∂Q`` and lying in ``Q``: each edge of ``O`` shifted to the square corner
    extreme along its normal, and the square's four sides around every vertex.

    Args:
        vx, vy, nx, ny: ``(K, m)`` vertices and outward normals (metres).

    Returns:
        ``(ax, ay, bx, by)``: ``(5K, m)`` segment endpoints, metres.
    """
    k = vx.shape[0]
    nxt = np.r_[1:k, 0]  # next slot; the wrap of a padded polygon is a zero-length repeat
    sx = margin * np.where(nx >= 0.0, 1.0, -1.0)
    sy = margin * np.where(ny >= 0.0, 1.0, -1.0)
    ax, ay = [vx + sx], [vy + sy]
    bx, by = [vx[nxt] + sx], [vy[nxt] + sy]
    for c in range(4):
        d = (c + 1) % 4
        ax.append(vx + margin * _SQUARE[c, 0])
        ay.append(vy + margin * _SQUARE[c, 1])
        bx.append(vx + margin * _SQUARE[d, 0])
        by.append(vy + margin * _SQUARE[d, 1])
    return np.concatenate(ax), np.concatenate(ay), np.concatenate(bx), np.concatenate(by)


def _closest_on(cx: _F64, cy: _F64, seg: tuple[_F64, _F64, _F64, _F64]) -> tuple[_F64, _F64]:
    """Point of the union of ``(S, P)`` segments closest to each of ``(P,)`` points (metres)."""
    ax, ay, bx, by = seg
    dx, dy = bx - ax, by - ay
    d2 = dx * dx + dy * dy
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(((cx - ax) * dx + (cy - ay) * dy) / d2, 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.0)
    qx, qy = ax + t * dx, ay + t * dy
    best = ((cx - qx) ** 2 + (cy - qy) ** 2).argmin(axis=0)[None]
    return np.take_along_axis(qx, best, axis=0)[0], np.take_along_axis(qy, best, axis=0)[0]


def _away_from_q(cx: _F64, cy: _F64, seg: tuple[_F64, _F64, _F64, _F64]) -> tuple[_F64, _F64]:
    """``c - v°`` with ``v°`` the point of ``∂Q`` (covered by ``seg``) closest to ``c``."""
    qx, qy = _closest_on(cx, cy, seg)
    return cx - qx, cy - qy


def _hull_segments(px: _F64, py: _F64) -> tuple[_F64, _F64, _F64, _F64]:
    """The six segments between ``(4, P)`` control points: they cover the hull's boundary."""
    i, j = np.array([0, 0, 0, 1, 1, 2]), np.array([1, 2, 3, 2, 3, 3])
    return px[i], py[i], px[j], py[j]


def cut_qp(
    px: _F64,
    py: _F64,
    a: _F64,
    b: _F64,
    *,
    eps: float = 1e-5,
    max_iter: int = 400,
    polishing: bool = True,
) -> tuple[_F64, _F64, str]:
    """Solve ``P`` Cut-QPs as one block-diagonal OSQP problem.

    Args:
        px, py: ``(4, P)`` float64, metres: the control points of each pair.
        a: ``(P, n, 2)`` float64: unit normals of each pair's inflated polygon (H-rep rows).
        b: ``(P, n)`` float64, metres: the matching offsets.
        eps: OSQP absolute and relative tolerances.
        max_iter: OSQP iteration cap (the paper used 50).
        polishing: OSQP solution polishing.

    Returns:
        ``(lam, delta, status)``: ``(P, 4)`` convex weights and ``(P, n)`` slacks (metres) of
        OSQP's last iterate (NaN if it returned none), and OSQP's status text. The caller
        certifies every pair it keeps, so an unconverged iterate is safe to use.
    """
    import osqp  # only the paper method needs it

    p, n = b.shape
    nv, nc = 4 + n, n + 5  # variables [λ(4), δ(n)]; rows [A P λ - δ <= b (n), Σλ = 1, λ >= 0 (4)]
    coef = np.einsum("pic,cjp->pij", a, np.stack([px, py]))  # (P, n, 4): a_i · P_j
    var0 = (np.arange(p) * nv)[:, None, None]
    row0 = (np.arange(p) * nc)[:, None, None]
    ri = np.arange(n)[None, :, None]
    # Block entries: coef (n x 4), -I (n x n), ones (1 x 4), I (4 x 4).
    rows = [
        np.broadcast_to(row0 + ri, (p, n, 4)),
        row0[:, :, 0] + np.arange(n)[None],
        np.broadcast_to(row0 + n, (p, 1, 4)),
        row0[:, :, 0] + n + 1 + np.arange(4)[None],
    ]
    cols = [
        np.broadcast_to(var0 + np.arange(4)[None, None], (p, n, 4)),
        var0[:, :, 0] + 4 + np.arange(n)[None],
        np.broadcast_to(var0 + np.arange(4)[None, None], (p, 1, 4)),
        var0[:, :, 0] + np.arange(4)[None],
    ]
    vals = [coef, -np.ones((p, n)), np.ones((p, 1, 4)), np.ones((p, 4))]
    amat = sp.csc_matrix(
        (
            np.concatenate([v.ravel() for v in vals]),
            (np.concatenate([r.ravel() for r in rows]), np.concatenate([c.ravel() for c in cols])),
        ),
        shape=(p * nc, p * nv),
    )
    pdiag = np.tile(np.r_[np.zeros(4), np.ones(n)], p)
    pmat = sp.diags(pdiag, format="csc")
    lower = np.tile(np.r_[np.full(n, -np.inf), 1.0, np.zeros(4)], (p, 1))
    upper = np.concatenate([b, np.ones((p, 1)), np.full((p, 4), np.inf)], axis=1)
    solver = osqp.OSQP()
    solver.setup(
        pmat,
        np.zeros(p * nv),
        amat,
        lower.ravel(),
        upper.ravel(),
        verbose=False,
        eps_abs=eps,
        eps_rel=eps,
        max_iter=max_iter,
        polishing=polishing,
    )
    res = solver.solve(raise_error=False)
    status = str(getattr(res.info, "status", ""))
    x = res.x if res.x is not None else np.full(p * nv, np.nan)
    x = np.asarray(x, dtype=np.float64).reshape(p, nv)
    logger.debug(
        "Cut-QP: %d pairs, OSQP status %r after %s iterations",
        p,
        status,
        getattr(res.info, "iter", "?"),
    )
    return x[:, :4], x[:, 4:], status


class CutQpSettings(TypedDict, total=False):
    """The keyword arguments of :func:`cut_qp` that :class:`PaperCutter` passes on."""

    eps: float
    max_iter: int
    polishing: bool


class PaperCutter:
    """The paper's three-stage heuristic; see the module docstring.

    Args:
        geometry: edge geometry built with ``build_index=True``.
        qp_tol_m: ``‖δ*‖`` above which a QP pair may be kept (metres), default 1e-6.
        block_pairs: pairs per vectorised block in stages 1-2.
        refine_steps: alternating-projection steps used to certify a QP pair (see
            :meth:`_qp_clear`).
        **qp_settings: passed to :func:`cut_qp` (``eps``, ``max_iter``, ``polishing``).
    """

    def __init__(
        self,
        geometry: EdgeGeometry,
        qp_tol_m: float = 1e-6,
        block_pairs: int = 4096,
        refine_steps: int = 4,
        **qp_settings: Unpack[CutQpSettings],
    ):
        if not np.isfinite(qp_tol_m) or qp_tol_m <= 0.0:
            raise ValueError(f"qp_tol_m must be finite and > 0, got {qp_tol_m!r}")
        self.geometry = geometry
        self.qp_settings = qp_settings
        self.refine_steps = int(refine_steps)
        self.last_qp_status = ""
        self.qp_tol_m = float(qp_tol_m)
        self.block_pairs = int(block_pairs)

    def cut(self, obstacles: ObstacleSet) -> CutResult:
        """Decide every edge against this tick's obstacles (see :meth:`Cutter.cut`)."""
        t0 = time.perf_counter()
        geom, m, k = self.geometry, len(obstacles), obstacles.num_slots
        e, margin = geom.num_edges, obstacles.margin_m
        if m == 0 or e == 0:
            return CutResult(
                keep=np.ones(e, dtype=bool),
                n_candidates=0,
                n_certain_edges=0,
                n_narrow=0,
                n_qp=0,
                stage_ms={"total": (time.perf_counter() - t0) * 1e3},
                method="paper",
                backend="numpy",
            )
        box, orec = obstacle_records(obstacles)
        assert geom.grid is not None  # the Cutter refuses a geometry with edges but no index
        rows = geom.grid.candidate_rows(box)
        ie, io = geom.grid.block_pairs(rows, 0, m, box, np.zeros(e, dtype=bool))
        t1 = time.perf_counter()
        seg = _boundary_segments(obstacles.vx, obstacles.vy, obstacles.nx, obstacles.ny, margin)
        hit = np.zeros(ie.size, dtype=bool)
        todo = np.zeros(ie.size, dtype=bool)
        ms12 = [0.0, 0.0]
        for s in range(0, ie.size, self.block_pairs):
            sl = slice(s, s + self.block_pairs)
            h1, h2, und, dt = self._stages12(ie[sl], io[sl], orec, box, seg, k, margin)
            hit[sl], todo[sl] = h1 | h2, und
            ms12[0] += dt[0]
            ms12[1] += dt[1]
        t2 = time.perf_counter()
        q = np.flatnonzero(todo)
        if q.size:
            hit[q] = ~self._qp_clear(ie[q], io[q], obstacles, seg)
        t3 = time.perf_counter()
        cut = np.zeros(e, dtype=bool)
        cut[ie[hit]] = True
        ms = {
            "broad": (t1 - t0) * 1e3,
            "inside": ms12[0],
            "hyperplane": ms12[1],
            "qp": (t3 - t2) * 1e3,
            "total": (time.perf_counter() - t0) * 1e3,
        }
        return CutResult(
            keep=~cut,
            n_candidates=int(rows.per_obstacle.sum()),
            n_certain_edges=0,
            n_narrow=int(ie.size),
            n_qp=int(q.size),
            stage_ms=ms,
            method="paper",
            backend="numpy",
        )

    def _stages12(
        self,
        ie: NDArray[np.int64],
        io: NDArray[np.int64],
        orec: _F64,
        box: _F64,
        seg: tuple[_F64, _F64, _F64, _F64],
        k: int,
        margin: float,
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_], tuple[float, float]]:
        """Stages 1 and 2 on one block: ``(hit1, hit2, undecided, (ms1, ms2))``."""
        ta = time.perf_counter()
        pts = np.take(self.geometry.point_record, ie, axis=0).T  # (8, P)
        px, py = pts[:4], pts[4:]
        o = np.take(orec, io, axis=1)
        nx, ny, h, vx, vy = (o[i * k : (i + 1) * k] for i in range(5))
        bx = np.take(box, io, axis=1)

        def inside(x: _F64, y: _F64) -> NDArray[np.bool_]:
            within: NDArray[np.bool_] = (
                ((nx * x + ny * y) <= h).all(axis=0)
                & (x >= bx[0])
                & (x <= bx[2])
                & (y >= bx[1])
                & (y <= bx[3])
            )
            return within

        hit1 = np.zeros(ie.size, dtype=bool)
        for j in range(4):
            hit1 |= inside(px[j], py[j])
        tb = time.perf_counter()
        cx, cy = px.mean(axis=0), py.mean(axis=0)
        hit2 = ~hit1 & inside(cx, cy)
        sx, sy, tx, ty = (np.take(s_, io, axis=1) for s_ in seg)
        ux, uy = _away_from_q(cx, cy, (sx, sy, tx, ty))
        clear = _beyond(ux, uy, px, py, _support(ux, uy, vx, vy, margin))
        undecided = ~(hit1 | hit2 | clear)
        tc = time.perf_counter()
        return hit1, hit2, undecided, ((tb - ta) * 1e3, (tc - tb) * 1e3)

    def _qp_clear(
        self,
        ie: NDArray[np.int64],
        io: NDArray[np.int64],
        obs: ObstacleSet,
        seg: tuple[_F64, _F64, _F64, _F64],
    ) -> NDArray[np.bool_]:
        """Stage 3 for ``(P,)`` pairs: True where the Cut-QP's solution certifies a clear pair.

        Each certificate is an exact support-function test along one direction: the gradient
        ``Aᵀ δ*`` of the violation at the optimum, and ``x - v°`` for the points of a few
        alternating projections started at the QP's hull point ``x* = P λ*`` (needed because
        ADMM converges slowly and inexactly on this degenerate, LP-like QP: near a corner of
        ``Q`` an inexact ``δ*`` can put all the violation on one row and miss the direction).
        """
        a_all, b_all = obs.halfplanes()
        norm = np.linalg.norm(a_all, axis=2)
        norm = np.where(norm > 0.0, norm, 1.0)
        a = (a_all / norm[:, :, None])[io]
        b = (b_all / norm)[io]
        pts = self.geometry.control_points[ie]  # (P, 4, 2)
        px, py = pts[:, :, 0].T.copy(), pts[:, :, 1].T.copy()
        lam, delta, self.last_qp_status = cut_qp(px, py, a, b, **self.qp_settings)
        dpos = np.maximum(np.nan_to_num(delta, nan=0.0), 0.0)
        vx, vy, margin = obs.vx[:, io], obs.vy[:, io], obs.margin_m
        g = np.einsum("pi,pic->pc", dpos, a)  # Aᵀ δ*
        gx, gy = g[:, 0].copy(), g[:, 1].copy()
        ok = _beyond(gx, gy, px, py, _support(gx, gy, vx, vy, margin))
        # Alternating projections between ∂Q and the hull, from the QP's hull point x* = P λ*:
        # for disjoint convex sets they converge to the closest pair, whose difference is the
        # separating direction; a few steps repair an inexact QP solution.
        lam = np.clip(np.nan_to_num(lam, nan=0.25), 0.0, None)
        lam /= np.maximum(lam.sum(axis=1, keepdims=True), 1e-300)
        xs, ys = np.einsum("pj,jp->p", lam, px), np.einsum("pj,jp->p", lam, py)
        sx, sy, tx, ty = (np.take(s_, io, axis=1) for s_ in seg)
        qseg = (sx, sy, tx, ty)
        hseg = _hull_segments(px, py)
        for _ in range(self.refine_steps):
            vx_, vy_ = _closest_on(xs, ys, qseg)
            ux, uy = xs - vx_, ys - vy_
            ok |= _beyond(ux, uy, px, py, _support(ux, uy, vx, vy, margin))
            xs, ys = _closest_on(vx_, vy_, hseg)
        big: NDArray[np.bool_] = np.linalg.norm(dpos, axis=1) > self.qp_tol_m
        return big & ok
