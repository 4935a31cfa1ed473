"""Bézier reachable polytopes ``F [x0; xT] <= G`` (paper Theorem 1).

For the double integrator (γ = 2, cubic curves) the control points of position, velocity and
acceleration are linear in the boundary states (Lemma 1 plus the hodograph matrix ``H``), so any
bound imposed on *every control point* is a linear row in ``z = [x0; xT]``, and by the convex-hull
property (Property 1) it bounds the whole continuous curve. Rows built here:

* position control points inside the workspace shrunk by the position tube;
* velocity control points ``|v| <= vmax`` (state bound minus the velocity tube);
* acceleration control points ``|a| <= amax`` where ``amax = (u_max - max_e |K_fb e|) / K_ff``,
  so the tracker's command stays in ``U`` for every error in the tube.

The paper-compatibility rows (``paper_compat``) reproduce how the authors' code built ``F, G``
("diamond" rows ``±c1 (q_j - q̄) ± c2 q̈_j <= 1``) for regression against their edge counts.

State layout everywhere: ``x = [p_x, p_y, v_x, v_y]`` (positions of all axes, then velocities).

The mathematics and what differs from the paper: docs/design.md §2.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from math import sqrt

import numpy as np

from polyhop.planning import bezier

__all__ = ["ReachablePolytope", "axis_selection", "control_point_maps", "max_rest_step"]


def axis_selection(axis: int, dims: int, relative_degree: int) -> np.ndarray:
    """Selection ``S_i`` with ``β_i = S_i z`` (boundary derivatives of output ``axis``).

    Returns:
        ``(2γ, 2γm)`` 0/1 matrix; ``z = [x0; xT]`` with ``x = [q (m), q' (m), ...]``.
    """
    g, m = relative_degree, dims
    n = g * m
    s = np.zeros((2 * g, 2 * n))
    for k in range(g):
        s[k, k * m + axis] = 1.0
        s[g + k, n + k * m + axis] = 1.0
    return s


def control_point_maps(duration_s: float, dims: int = 2, relative_degree: int = 2) -> np.ndarray:
    """Linear maps from ``z = [x0; xT]`` to every derivative's control points.

    Returns:
        ``(γ + 1, dims, p + 1, 2γm)``: entry ``[k, i]`` maps ``z`` to the control points of the
        ``k``-th derivative of output ``i`` (degree-elevated to ``p = 2γ - 1``), i.e.
        ``H^k D S_i``.
    """
    g = relative_degree
    p = 2 * g - 1
    d = bezier.boundary_matrix(g, duration_s)
    maps = np.empty((g + 1, dims, p + 1, 2 * g * dims))
    for k in range(g + 1):
        hk = bezier.hodograph_matrix(p, duration_s, order=k)
        for i in range(dims):
            maps[k, i] = hk @ d @ axis_selection(i, dims, g)
    return maps


@dataclass(frozen=True)
class ReachablePolytope:
    """``F z <= G`` over pairs of boundary states ``z = [x0; xT]``.

    Attributes:
        F: ``(R, 2n)`` float64 with ``n = γ m`` (``(R, 8)`` for the planar double integrator).
        G: ``(R,)`` float64.
        duration_s: segment duration ``T`` the rows were built for.
        relative_degree: γ.
        dims: number of output axes ``m``.
        kind: ``"robot"`` (Theorem 1 from the robot config) or ``"paper"`` (compatibility).
    """

    F: np.ndarray
    G: np.ndarray
    duration_s: float
    relative_degree: int = 2
    dims: int = 2
    kind: str = "robot"

    def __post_init__(self) -> None:
        n = self.relative_degree * self.dims
        if self.F.ndim != 2 or self.F.shape[1] != 2 * n or self.G.shape != (self.F.shape[0],):
            raise ValueError(f"F {self.F.shape} / G {self.G.shape} do not match state size {n}")
        for a in (self.F, self.G):
            a.setflags(write=False)

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_bounds(
        cls,
        *,
        duration_s: float,
        position_box: tuple[float, float, float, float],
        vmax_mps: float,
        amax_mps2: float,
    ) -> "ReachablePolytope":
        """Theorem 1 rows for the planar double integrator.

        Args:
            duration_s: segment duration ``T`` (s).
            position_box: ``(xmin, ymin, xmax, ymax)`` metres that every *position control point*
                must lie in (the workspace already shrunk by the position tube).
            vmax_mps: bound on every velocity control point, per axis.
            amax_mps2: bound on every acceleration control point, per axis.

        Raises:
            ValueError: empty box or non-positive bounds (names the argument).
        """
        xmin, ymin, xmax, ymax = (float(v) for v in position_box)
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(
                f"position_box {position_box!r} is empty (tube larger than workspace?)"
            )
        if not vmax_mps > 0 or not amax_mps2 > 0:
            raise ValueError(f"vmax_mps={vmax_mps!r} and amax_mps2={amax_mps2!r} must be > 0")
        maps = control_point_maps(duration_s)  # (3, 2, 4, 8)
        lo = np.array([xmin, ymin])
        hi = np.array([xmax, ymax])
        rows, rhs = [], []
        for i in range(2):
            pos, vel, acc = maps[0, i], maps[1, i], maps[2, i]
            rows += [pos, -pos, vel, -vel, acc, -acc]
            rhs += [
                np.full(4, hi[i]),
                np.full(4, -lo[i]),
                np.full(4, vmax_mps),
                np.full(4, vmax_mps),
                np.full(4, amax_mps2),
                np.full(4, amax_mps2),
            ]
        f, g = _drop_redundant(np.vstack(rows), np.concatenate(rhs))
        return cls(f, g, float(duration_s), kind="robot")

    @classmethod
    def paper_compat(
        cls,
        *,
        duration_s: float = 0.5,
        u_max: float = 5.0,
        qmax_m: float = 4.0,
        vmax_mps: float = 4.0,
    ) -> "ReachablePolytope":
        """The authors' code's rows (the paper's construction), kept for regression.

        Per axis ``i`` and control point ``j``: ``±c1 (q_ij - q̄_i) ± c2 q̈_ij <= 1`` with ``q̄`` the
        source node, ``c1 = 1/sqrt(4 u_max)`` (= 1/√20), ``c2 = 1/σ2`` with
        ``0.25 σ2² + σ2 = u_max``; plus ``|q_ij| <= qmax`` and ``|q̇_ij| <= vmax``. With the
        defaults the largest rest-to-rest step is ``1 / (c1 + 24 c2) ≈ 0.117614`` m.
        """
        c1 = 1.0 / sqrt(4.0 * u_max)
        sigma2 = 2.0 * (sqrt(1.0 + u_max) - 1.0)
        c2 = 1.0 / sigma2
        maps = control_point_maps(duration_s)
        rows, rhs = [], []
        for i in range(2):
            pos, vel, acc = maps[0, i], maps[1, i], maps[2, i]
            src = np.zeros_like(pos)
            src[:, i] = 1.0  # q̄_i = x0[i]
            rel = pos - src
            for s1 in (1.0, -1.0):
                for s2 in (1.0, -1.0):
                    rows.append(s1 * c1 * rel + s2 * c2 * acc)
                    rhs.append(np.ones(4))
            rows += [pos, -pos, vel, -vel]
            rhs += [np.full(4, qmax_m)] * 2 + [np.full(4, vmax_mps)] * 2
        f, g = _drop_redundant(np.vstack(rows), np.concatenate(rhs))
        return cls(f, g, float(duration_s), kind="paper")

    # -- queries ------------------------------------------------------------------------------
    def contains(self, x0: np.ndarray, x1: np.ndarray, *, chunk: int = 200_000) -> np.ndarray:
        """Which state pairs satisfy every row (no tolerance: a row at equality passes).

        Args:
            x0: ``(N, n)`` start states.
            x1: ``(N, n)`` end states.

        Returns:
            ``(N,)`` bool.
        """
        x0 = np.asarray(x0, dtype=float)
        x1 = np.asarray(x1, dtype=float)
        n = self.F.shape[1] // 2
        f0 = np.ascontiguousarray(self.F[:, :n].T)
        f1 = np.ascontiguousarray(self.F[:, n:].T)
        out = np.empty(x0.shape[0], dtype=bool)
        for a in range(0, x0.shape[0], chunk):
            b = min(a + chunk, x0.shape[0])
            lhs = x0[a:b] @ f0
            lhs += x1[a:b] @ f1
            out[a:b] = (lhs <= self.G).all(axis=1)
        return out

    def search_radii(self) -> tuple[np.ndarray, np.ndarray]:
        """Cached :meth:`_search_radii` (the rows never change): ``(r_key, r_vel)``."""
        return self._radii

    @cached_property
    def _radii(self) -> tuple[np.ndarray, np.ndarray]:
        # cached_property writes the instance's __dict__ itself, so the frozen dataclass's
        # __setattr__ does not refuse it
        return self._search_radii()

    def _search_radii(self) -> tuple[np.ndarray, np.ndarray]:
        """Bounds that every feasible pair obeys, for a KD-tree candidate search.

        For the double integrator ``Δq - (v0 + v1) T / 2 = T² (a(0) - a(T)) / 12`` is small when
        the acceleration is bounded, so with the *source key* ``q0 + v0 T/2`` and the *target key*
        ``qT - vT T/2`` every feasible pair satisfies, per axis,
        ``|target key - source key| <= r_key`` and ``|vT - v0| <= r_vel``. Both radii are the
        exact maxima over ``F z <= G`` (an LP per axis and sign), so no feasible pair is missed.

        Returns:
            ``(r_key (m,), r_vel (m,))`` metres and m/s.

        Raises:
            ValueError: the LP is infeasible or unbounded (an empty or open polytope).
        """
        from scipy.optimize import linprog  # only for a graph build: services start sooner

        if self.relative_degree != 2:
            raise ValueError("search_radii is derived for relative degree 2 only")
        m = self.dims
        n = 2 * m
        half_t = 0.5 * self.duration_s
        r_key, r_vel = np.zeros(m), np.zeros(m)
        for i in range(m):
            key = np.zeros(2 * n)
            key[n + i], key[i] = 1.0, -1.0
            key[m + i] = key[n + m + i] = -half_t
            vel = np.zeros(2 * n)
            vel[n + m + i], vel[m + i] = 1.0, -1.0
            for target, c in ((r_key, key), (r_vel, vel)):
                for sign in (1.0, -1.0):
                    res = linprog(
                        -sign * c,
                        A_ub=self.F,
                        b_ub=self.G,
                        bounds=[(None, None)] * (2 * n),
                        method="highs",
                    )
                    if res.status != 0:
                        raise ValueError(f"search-radius LP (axis {i}) failed: {res.message}")
                    target[i] = max(target[i], -res.fun)
        # relative slack so LP round-off can never drop a feasible pair from the search
        pad = 1e-9 * (1.0 + np.abs(self.G).max())
        return r_key + pad, r_vel + pad


def _rest_state_pair(centre: np.ndarray, d: float, axis: int) -> tuple[np.ndarray, np.ndarray]:
    x0 = np.zeros((1, 4))
    x0[0, :2] = centre
    x1 = x0.copy()
    x1[0, axis] += d
    return x0, x1


def max_rest_step(
    polytope: "ReachablePolytope",
    centre: tuple[float, float],
    axis: int = 0,
    upper_m: float = 100.0,
) -> float:
    """Largest rest-to-rest displacement along ``axis`` from ``centre`` the rows allow, metres.

    Found by bisection on :meth:`ReachablePolytope.contains` (whatever rows bind: acceleration
    ``amax T²/6``, velocity ``vmax T/2``, or the paper's diamond rows).

    Raises:
        ValueError: not even a zero step is feasible (``centre`` outside the position box).
    """
    c = np.asarray(centre, dtype=float)
    if not polytope.contains(*_rest_state_pair(c, 0.0, axis))[0]:
        raise ValueError(f"a rest state at {tuple(c)} violates the polytope")
    lo, hi = 0.0, upper_m
    for _ in range(80):
        mid = 0.5 * (lo + hi)
        if polytope.contains(*_rest_state_pair(c, mid, axis))[0]:
            lo = mid
        else:
            hi = mid
    return lo


def _drop_redundant(f: np.ndarray, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Remove all-zero rows (checking they are satisfied) and exact duplicates."""
    zero = ~np.any(f != 0.0, axis=1)
    if np.any(g[zero] < 0):
        raise ValueError("an all-zero row has a negative right-hand side: the polytope is empty")
    f, g = f[~zero], g[~zero]
    key = np.concatenate([f, g[:, None]], axis=1)
    _, idx = np.unique(np.round(key, 12), axis=0, return_index=True)
    idx.sort()
    return np.ascontiguousarray(f[idx]), np.ascontiguousarray(g[idx])
