"""The sparse QP behind :mod:`polyhop.planning.mpc`: dynamics, cost and constraint structure.

Decision vector ``z = [x_0; ...; x_N]`` with ``x = [p_x, p_y, v_x, v_y]`` (m, m/s, world frame);
step ``k`` is the cubic Bézier through ``w_k = [x_k; x_{k+1}] = z[4k : 4k + 8]`` (Lemma 1),
which is the exact motion of the double integrator under an input linear in time over the step
(:func:`transition_matrices`), so no dynamics rows are needed: the inputs follow from the states
(:func:`inputs_from_states`).

Row blocks of ``l <= A z <= u`` (fixed sparsity for a given ``(N, K)``; OSQP is set up once):

* ``init`` (4): ``x_0``;  ``term`` (4): ``x_N``;
* ``poly``: the velocity and acceleration rows of ``F_dt`` (non-redundant, two-sided; a row on
  ``x_k`` alone that repeats the previous step's row on ``x_{k+1}`` is skipped for ``k >= 1``);
* ``box`` (8 per step): each position control point per axis, bounded by the workspace box of
  ``F_dt`` intersected with the step's trust box (this carries ``F_dt``'s position rows);
* ``line`` (``4K`` per step): ``n·P_j`` for the step's ``K`` line slots and four control points;
  these entries of ``A`` are the only matrix values updated between solves.

Unused line slots keep their structural entries and get ``(-BIG, BIG)`` bounds, and ``BIG`` is
finite on purpose: OSQP refactors its KKT matrix when a row changes type (loose ↔ inequality),
so every non-equality row stays an inequality.
"""

from __future__ import annotations

import logging
import os
import signal
from functools import lru_cache
from typing import Any, Optional

import numpy as np
import osqp
from numpy.typing import NDArray
from scipy import sparse

from polyhop.planning.polytope import ReachablePolytope, control_point_maps
from polyhop.robot import MpcConfig

log = logging.getLogger(__name__)

__all__ = [
    "NX",
    "BIG",
    "transition_matrices",
    "input_maps",
    "inputs_from_states",
    "qp_rows",
    "cost_matrix",
    "QpStructure",
]

_F64 = NDArray[np.float64]
# OSQP's solve info (``status``, ``iter``, ...): osqp has no type information
OsqpInfo = Any
# OSQP's settings by name (floats, ints and flags)
OsqpSettings = dict[str, float | int | bool]
NX = 4  # state size [p_x, p_y, v_x, v_y]
BIG = 1e9  # "unbounded" that OSQP still treats as an inequality (see module docstring)
TIGHTEN_Z = 2e-5  # inequality rows are tightened by what this error on every variable can cost


@lru_cache(maxsize=16)
def transition_matrices(dt_s: float) -> tuple[_F64, _F64, _F64]:
    """Exact discretisation of the planar double integrator with a linearly varying input.

    Returns:
        ``(A (4, 4), B_0 (4, 2), B_1 (4, 2))``, read-only, with
        ``x_{k+1} = A x_k + B_0 u(0) + B_1 u(dt)`` for ``u(t) = u(0) + (u(dt) - u(0)) t/dt``.
    """
    i2 = np.eye(2)
    a = np.block([[i2, dt_s * i2], [np.zeros((2, 2)), i2]])
    b0 = np.vstack([dt_s**2 / 3.0 * i2, dt_s / 2.0 * i2])
    b1 = np.vstack([dt_s**2 / 6.0 * i2, dt_s / 2.0 * i2])
    for m in (a, b0, b1):
        m.setflags(write=False)
    return a, b0, b1


@lru_cache(maxsize=16)
def input_maps(dt_s: float) -> _F64:
    """``(2, 2, 8)`` read-only: ``[end, axis]`` row mapping ``w_k`` to ``u_k(0)`` / ``u_k(dt)``."""
    acc = control_point_maps(dt_s)[2]  # (axis, cp, 8): acceleration control points
    m = np.ascontiguousarray(np.stack([acc[:, 0], acc[:, -1]]))
    m.setflags(write=False)
    return m


def inputs_from_states(states: _F64, dt_s: float) -> _F64:
    """The per-step inputs that drive the double integrator exactly through ``states``.

    Args:
        states: ``(N + 1, 4)`` float64 ``[x, y, vx, vy]``.
        dt_s: step duration, seconds.

    Returns:
        ``(N, 2, 2)`` float64, m/s²: ``[step, end (0: start, 1: end of the step), axis]``.
    """
    x = np.asarray(states, dtype=np.float64)
    m = input_maps(dt_s)  # (end, axis, 8)
    # u = M [x_k; x_{k+1}] = M[:, :, :4] x_k + M[:, :, 4:] x_{k+1}, as two small matmuls
    u = x[:-1] @ m[:, :, :NX].reshape(4, NX).T + x[1:] @ m[:, :, NX:].reshape(4, NX).T
    return u.reshape(-1, 2, 2)


@lru_cache(maxsize=16)
def qp_rows(
    dt_s: float, box: tuple[float, float, float, float], vmax: float, amax: float
) -> tuple[_F64, _F64, _F64, NDArray[np.bool_]]:
    """The velocity and acceleration rows of ``F_dt`` as the QP uses them.

    ``F z <= G`` is reduced without changing the polytope: rows implied by the others (one LP
    each; e.g. the middle acceleration control points, convex combinations of the end ones) are
    dropped, and a row ``f`` paired with ``-f`` becomes one two-sided row. Position rows are
    left out (the ``box`` block carries them).

    Returns:
        ``(F (R, 8), lo (R,), hi (R,), shared (R,) bool)``, read-only; ``shared`` marks rows on
        ``x_k`` alone that repeat a row on ``x_{k+1}`` alone (skipped for steps ``k >= 1``).
    """
    poly = ReachablePolytope.from_bounds(
        duration_s=dt_s, position_box=box, vmax_mps=vmax, amax_mps2=amax
    )
    f, g = poly.F, poly.G
    keep = _irredundant_rows(f, g)
    f, g = f[keep], g[keep]
    pm = control_point_maps(dt_s)[0].reshape(-1, 2 * NX)  # every position control point row
    is_pos = np.array([any(np.array_equal(r, s * p) for p in pm for s in (1.0, -1.0)) for r in f])
    f, g = f[~is_pos], g[~is_pos]
    rows, lo, hi, used = [], [], [], np.zeros(len(g), dtype=bool)
    for i in range(len(g)):
        if used[i]:
            continue
        used[i] = True
        pair = [j for j in range(len(g)) if not used[j] and np.array_equal(f[j], -f[i])]
        rows.append(f[i])
        hi.append(g[i])
        if pair:
            used[pair[0]] = True
            lo.append(-g[pair[0]])
        else:
            lo.append(-BIG)
    fr, lo_a, hi_a = np.array(rows), np.array(lo), np.array(hi)
    shared = np.zeros(len(fr), dtype=bool)
    for i in range(len(fr)):
        if np.any(fr[i, NX:] != 0.0):
            continue
        shared[i] = any(
            np.all(fr[j, :NX] == 0.0)
            and np.array_equal(fr[j, NX:], fr[i, :NX])
            and lo_a[j] == lo_a[i]
            and hi_a[j] == hi_a[i]
            for j in range(len(fr))
        )
    for a in (fr, lo_a, hi_a, shared):
        a.setflags(write=False)
    return fr, lo_a, hi_a, shared


def _irredundant_rows(f: _F64, g: _F64) -> list[int]:
    """Indices of the rows of ``f z <= g`` that no combination of the others implies (one LP
    each). The answer depends only on the rows, so it is kept on disk beside the graph cache
    (``.../polyhop/qp_rows``): a service that restarts then skips scipy.optimize (0.35 s of
    imports) and the LPs. Deleting the cache is always safe."""
    import hashlib
    import json

    from polyhop.planning.graph import default_cache_dir

    key = hashlib.sha256(
        np.ascontiguousarray(f).tobytes() + np.ascontiguousarray(g).tobytes()
    ).hexdigest()[:32]
    path = default_cache_dir().parent / "qp_rows" / f"{key}.json"
    try:
        keep = json.loads(path.read_text())
        if isinstance(keep, list) and all(isinstance(i, int) and 0 <= i < len(g) for i in keep):
            return keep
    except (OSError, ValueError):
        pass
    from scipy.optimize import linprog  # here, not at import: a service starts 0.3 s sooner

    keep = list(range(len(g)))
    for i in range(len(g)):
        others = [j for j in keep if j != i]
        res = linprog(
            -f[i],
            A_ub=f[others],
            b_ub=g[others],
            bounds=[(None, None)] * f.shape[1],
            method="highs",
        )
        if res.status == 0 and -res.fun <= g[i] + 1e-12 * (1.0 + abs(g[i])):
            keep = others
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(keep))
        tmp.replace(path)  # atomic: a reader sees the whole list or none
    except OSError as e:  # a read-only home: compute again next time
        log.debug("qp_rows: cannot cache %s: %s", path, e)
    return keep


def cost_matrix(config: MpcConfig, n: int) -> tuple[sparse.csc_matrix, _F64, _F64]:
    """The Hessian of the MPC cost in OSQP form ``½ zᵀ P z + qᵀ z``.

    ``Σ_{k<N} |x_k - r_k|²_Q + |p_{k+1} - p_k|²_W + R ∫_k |u|² dt + |x_N - r_N|²_V``; for an
    input linear over the step, ``∫ |u|² dt = dt/3 (|u(0)|² + u(0)·u(dt) + |u(dt)|²)``.

    Returns:
        ``(P, Q, V)``: ``P`` ``(4(N+1), 4(N+1))`` CSC (full, symmetric), ``Q`` and ``V`` the
        ``(4, 4)`` tracking and terminal weights (``q = -2 [Q r_0; ...; Q r_{N-1}; V r_N]``).
    """
    c, dt = config, config.dt_s
    q = np.diag([c.tracking_position_weight] * 2 + [c.tracking_velocity_weight] * 2)
    v = c.terminal_weight * np.eye(NX)
    w = np.diag([c.path_length_weight] * 2 + [0.0, 0.0])
    step = np.block([[w, -w], [-w, w]])
    m = input_maps(dt)
    for ax in range(2):
        m0, m1 = m[0, ax], m[1, ax]
        step = step + c.input_weight * dt / 3.0 * (
            np.outer(m0, m0) + np.outer(m1, m1) + 0.5 * (np.outer(m0, m1) + np.outer(m1, m0))
        )
    step = step.copy()
    step[:NX, :NX] += q
    nv = NX * (n + 1)
    # block-tridiagonal assembly: every step's 8x8 block at offset 4k
    rr, cc = np.meshgrid(np.arange(2 * NX), np.arange(2 * NX), indexing="ij")
    off = NX * np.arange(n)[:, None, None]
    rows = np.concatenate([(off + rr).ravel(), NX * n + np.repeat(np.arange(NX), NX)])
    cols = np.concatenate([(off + cc).ravel(), NX * n + np.tile(np.arange(NX), NX)])
    vals = np.concatenate([np.broadcast_to(step, (n, 2 * NX, 2 * NX)).ravel(), v.ravel()])
    hess = sparse.coo_matrix((2.0 * vals, (rows, cols)), shape=(nv, nv)).tocsc()
    hess.sum_duplicates()
    return hess, q, v


def _pass_on_interrupt(info: object) -> None:
    """Re-deliver a SIGINT that OSQP swallowed.

    OSQP's solve installs its own SIGINT handler (to stop its iterations) and restores the
    previous one afterwards, so a Ctrl-C or a launcher's SIGINT that lands during a solve never
    reaches Python's handler: a service kept running until SIGTERM. The solve then reports
    ``interrupted``; raising the signal again hands it to whoever handles it in Python (the
    service runner's clean stop, or ``KeyboardInterrupt`` by default).
    """
    if str(getattr(info, "status", "")) == "interrupted":
        signal.raise_signal(signal.SIGINT)


class QpStructure:
    """One horizon structure ``(N, K)``: the constraint matrix pattern and its OSQP instance.

    Args:
        n: horizon steps ``N``.
        k: line slots per step ``K``.
        dt_s: step duration.
        p_full: the cost Hessian from :func:`cost_matrix`.
        poly: ``(F, lo, hi, shared)`` from :func:`qp_rows`.
        settings: OSQP settings.
    """

    def __init__(
        self,
        n: int,
        k: int,
        dt_s: float,
        p_full: sparse.csc_matrix,
        poly: tuple[_F64, _F64, _F64, NDArray[np.bool_]],
        settings: OsqpSettings,
    ) -> None:
        self.n, self.k = n, k
        fr, flo, fhi, shared = poly
        pm = control_point_maps(dt_s)[0]  # (axis, cp, 8)
        rows: list[NDArray[np.intp]] = []
        cols: list[NDArray[np.intp]] = []
        vals: list[_F64] = []
        lo: list[_F64] = []
        hi: list[_F64] = []
        r = 0

        def add(block: _F64, col0: int, l: _F64, u: _F64) -> int:
            nonlocal r
            rr, cc = np.nonzero(block)
            rows.append(rr + r)
            cols.append(cc + col0)
            vals.append(block[rr, cc])
            lo.append(np.asarray(l, dtype=float))
            hi.append(np.asarray(u, dtype=float))
            r += block.shape[0]
            return int(r - block.shape[0])

        eye = np.eye(NX)
        self.r_init = add(eye, 0, np.zeros(NX), np.zeros(NX))
        self.r_term = add(eye, NX * n, np.zeros(NX), np.zeros(NX))
        rest = np.flatnonzero(~shared)
        poly_k, poly_r = [], []
        self.r_poly = r
        for s in range(n):
            idx = np.arange(len(fr)) if s == 0 else rest
            add(fr[idx], NX * s, flo[idx], fhi[idx])
            poly_k.append(np.full(len(idx), s))
            poly_r.append(idx)
        self.poly_k, self.poly_r = np.concatenate(poly_k), np.concatenate(poly_r)
        self.n_poly = self.poly_k.size
        # box rows in (step, control point, axis) order
        box_block = np.stack([pm[ax, j] for j in range(4) for ax in range(2)])
        self.r_box = r
        for s in range(n):
            add(box_block, NX * s, np.full(8, -BIG), np.full(8, BIG))
        # line rows in (step, slot, control point) order; entries of nx·P_j,x + ny·P_j,y
        self.r_line = r
        ent_row, ent_col, ent_cx, ent_cy = [], [], [], []
        for j in range(4):
            cc = np.flatnonzero((pm[0, j] != 0.0) | (pm[1, j] != 0.0))
            ent_row += [j] * len(cc)
            ent_col += list(cc)
            ent_cx += list(pm[0, j, cc])
            ent_cy += list(pm[1, j, cc])
        self.ent_cx, self.ent_cy = np.array(ent_cx), np.array(ent_cy)
        kk, ss = np.meshgrid(np.arange(n), np.arange(k), indexing="ij")
        line_rows = r + (kk[..., None] * k + ss[..., None]) * 4 + np.array(ent_row)
        line_cols = NX * kk[..., None] + np.array(ent_col)
        n_line = 4 * n * k
        rows.append(line_rows.ravel())
        cols.append(line_cols.ravel())
        vals.append(np.broadcast_to(self.ent_cx, line_rows.shape).ravel())  # n = (1, 0)
        lo.append(np.full(n_line, -BIG))
        hi.append(np.full(n_line, BIG))
        r += n_line

        rows_a, cols_a, vals_a = (np.concatenate(a) for a in (rows, cols, vals))
        ids = np.arange(1, rows_a.size + 1, dtype=float)
        a_ids = sparse.coo_matrix((ids, (rows_a, cols_a)), shape=(r, NX * (n + 1))).tocsc()
        a_ids.sort_indices()
        if a_ids.nnz != rows_a.size:
            raise AssertionError("duplicate constraint entries")  # a construction bug
        pos_of = np.empty(rows_a.size, dtype=np.int64)
        pos_of[a_ids.data.astype(np.int64) - 1] = np.arange(rows_a.size)
        data = np.empty(rows_a.size)
        data[pos_of] = vals_a
        self.A = sparse.csc_matrix((data, a_ids.indices, a_ids.indptr), shape=a_ids.shape)
        line_pos = pos_of[rows_a.size - line_rows.size :]
        self._line_order = np.argsort(line_pos, kind="stable")
        self._line_pos = np.ascontiguousarray(line_pos[self._line_order])
        self.l0, self.u0 = np.concatenate(lo), np.concatenate(hi)
        self.m = r
        # row L1 norms (poly rows, box rows, line rows per control point and normal component)
        # Tightening (see Mpc._bounds): by about what OSQP's tolerance can violate a row by, but
        # never on rows of the pinned x_0 or x_N alone: those are constants of the QP, and
        # tightening them could make it infeasible (x_0 a little closer to a bound than that).
        tol = 2.0 * float(settings.get("eps_abs", 1e-3))
        self.tighten_poly = np.maximum(TIGHTEN_Z * np.abs(fr[self.poly_r]).sum(axis=1), tol)
        f_sel = fr[self.poly_r]
        pinned = ((self.poly_k == 0) & ~np.any(f_sel[:, NX:] != 0.0, axis=1)) | (
            (self.poly_k == n - 1) & ~np.any(f_sel[:, :NX] != 0.0, axis=1)
        )
        self.tighten_poly[pinned] = 0.0
        box_t = np.maximum(TIGHTEN_Z * np.abs(box_block).sum(axis=1), tol).reshape(4, 2)
        self.tighten_box = np.broadcast_to(box_t, (n, 4, 2)).copy()  # (step, cp, axis)
        self.tighten_box[0, 0] = self.tighten_box[-1, 3] = 0.0
        self.tighten_line = np.full((n, 1, 4), tol)  # (step, slot, cp)
        self.tighten_line[0, :, 0] = self.tighten_line[-1, :, 3] = 0.0
        self.line_l1 = np.array([[np.abs(pm[ax, j]).sum() for j in range(4)] for ax in range(2)])
        self.P = p_full
        self.solver = osqp.OSQP()
        self.solver.setup(
            sparse.triu(p_full, format="csc"),
            np.zeros(NX * (n + 1)),
            self.A,
            self.l0,
            self.u0,
            **settings,
        )

    def line_values(self, normals: _F64) -> _F64:
        """``A`` values of the line entries for ``(N, K, 2)`` unit normals, in CSC order."""
        nx, ny = normals[:, :, 0:1], normals[:, :, 1:2]
        values: _F64 = (nx * self.ent_cx + ny * self.ent_cy).ravel()[self._line_order]
        return values

    def split_dual(self, y: _F64, n_poly_rows: int) -> dict[str, _F64]:
        """OSQP's ``y`` by block: ``init (4,)``, ``term (4,)``, ``poly (N, R)`` (zeros where a
        step has no row), ``box (N, 8)``, ``line (N, K, 4)``."""
        poly = np.zeros((self.n, n_poly_rows))
        poly[self.poly_k, self.poly_r] = y[self.r_poly : self.r_poly + self.n_poly]
        return {
            "init": y[self.r_init : self.r_init + NX].copy(),
            "term": y[self.r_term : self.r_term + NX].copy(),
            "poly": poly,
            "box": y[self.r_box : self.r_box + 8 * self.n].reshape(self.n, 8).copy(),
            "line": y[self.r_line :].reshape(self.n, self.k, 4).copy(),
        }

    def join_dual(self, parts: dict[str, _F64]) -> _F64:
        """Inverse of :meth:`split_dual` (``line`` given as ``(N, K, 4)`` for this ``K``)."""
        y = np.zeros(self.m)
        y[self.r_init : self.r_init + NX] = parts["init"]
        y[self.r_term : self.r_term + NX] = parts["term"]
        y[self.r_poly : self.r_poly + self.n_poly] = parts["poly"][self.poly_k, self.poly_r]
        y[self.r_box : self.r_box + 8 * self.n] = parts["box"].ravel()
        y[self.r_line :] = parts["line"].ravel()
        return y

    def shifted_dual(
        self,
        old: dict[str, _F64],
        old_obstacles: NDArray[np.int64],
        obstacles: NDArray[np.int64],
        shift: int,
    ) -> _F64:
        """A dual warm start from the blocks of an earlier solve, moved ``shift`` steps.

        Rows of step ``k`` take the duals of old step ``k + shift``; a line takes the duals of
        the old line of the same obstacle (``obstacles`` / ``old_obstacles``: ``(N, K)`` ids,
        ``-1`` unused); the last ``shift`` steps and new lines start at zero.
        """
        n, k = self.n, self.k
        parts = {"init": old["init"], "term": old["term"]}
        for name in ("poly", "box"):
            a = np.zeros_like(old[name])
            a[: n - shift] = old[name][shift:]
            parts[name] = a
        line = np.zeros((n, k, 4))
        new = obstacles[: n - shift]
        match = (new[:, :, None] == old_obstacles[shift:, None, :]) & (new[:, :, None] >= 0)
        kk = np.nonzero(match.any(axis=2))
        src = np.argmax(match, axis=2)
        line[kk] = old["line"][kk[0] + shift, src[kk]]
        parts["line"] = line
        return self.join_dual(parts)

    def solve(
        self, q: _F64, l: _F64, u: _F64, normals: _F64, z_warm: _F64, y_warm: Optional[_F64] = None
    ) -> tuple[_F64, _F64, OsqpInfo]:
        """Update the values and solve for the step ``δz = z - z_warm`` away from the warm start.

        The QP is posed in deviations from the warm start, ``l - A z_w <= A δz <= u - A z_w``
        with cost ``½ δzᵀ P δz + (P z_w + q)ᵀ δz``: the same problem, but OSQP's relative
        tolerances then scale with the deviation instead of the absolute coordinates, so its
        accuracy on a row does not depend on where the workspace sits.

        Args:
            q: ``(n,)`` linear cost of ``z``.
            l, u: ``(m,)`` bounds on ``A z``.
            normals: ``(N, K, 2)`` unit line normals (the line entries of ``A``).
            z_warm: ``(n,)`` the warm start.
            y_warm: ``(m,)`` dual warm start (default zeros).

        Returns:
            ``(z, y, info)``: the solution ``z``, the duals ``y`` (new arrays) and OSQP's info.
        """
        vals = self.line_values(normals)
        self.A.data[self._line_pos] = vals
        az = self.A @ z_warm
        self.solver.update(
            q=self.P @ z_warm + q, l=l - az, u=u - az, Ax=vals, Ax_idx=self._line_pos
        )
        self.solver.warm_start(
            x=np.zeros_like(z_warm), y=np.zeros(self.m) if y_warm is None else y_warm
        )
        res = self.solver.solve(raise_error=False)
        _pass_on_interrupt(res.info)
        self._z_warm = z_warm
        return z_warm + np.array(res.x), np.array(res.y), res.info

    def resume(self) -> tuple[_F64, _F64, OsqpInfo]:
        """Run OSQP on from its last iterate (same data): another ``max_iter`` iterations.

        Returns:
            ``(z, y, info)`` as :meth:`solve`.
        """
        res = self.solver.solve(raise_error=False)
        _pass_on_interrupt(res.info)
        return self._z_warm + np.array(res.x), np.array(res.y), res.info
