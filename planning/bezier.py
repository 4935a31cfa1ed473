"""Bézier curve algebra: Bernstein basis, derivative and elevation matrices, boundary matrix D.

Conventions (the paper §II-B):

* A curve of degree ``p`` on ``[0, T]`` has control points stored as **rows**,
  ``P: (p + 1, dim)``, and is ``b(t) = z(t / T) @ P`` with ``z`` the Bernstein basis.
* ``H`` maps control points to the control points of the derivative, expressed again in
  degree ``p`` (derivative, then degree elevation): ``P_dot = H @ P``. The paper writes the
  same operator acting on columns (``P H z``); we use rows so arrays stay C-contiguous.
* ``D`` (Lemma 1) maps the boundary states of a relative-degree-``γ`` output to the ``2γ``
  control points of the unique curve of minimal degree ``p = 2γ - 1`` that meets them:
  ``P[:, i] = D @ [q_i(0), q_i'(0), ..., q_i^(γ-1)(0), q_i(T), ..., q_i^(γ-1)(T)]``.

All matrices are built for any degree from the Bernstein definitions; the cubic closed forms
in the paper are what the tests compare against.

The mathematics and what differs from the paper: docs/design.md §1.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction
from functools import lru_cache
from math import comb

import numpy as np
from numpy.typing import NDArray

_F64 = NDArray[np.float64]
_INT = NDArray[np.int_]

__all__ = [
    "bernstein",
    "derivative_matrix",
    "elevation_matrix",
    "hodograph_matrix",
    "boundary_matrix",
    "evaluate",
    "de_casteljau_split",
    "subdivide_uniform",
    "path_length_bound",
]


def _check_degree(p: int) -> None:
    if not isinstance(p, (int, np.integer)) or p < 0:
        raise ValueError(f"degree must be a non-negative integer, got {p!r}")


def _check_duration(duration_s: float) -> None:
    if not np.isfinite(duration_s) or duration_s <= 0.0:
        raise ValueError(f"duration_s must be finite and > 0, got {duration_s!r}")


def bernstein(p: int, s: np.ndarray | float) -> np.ndarray:
    """Bernstein basis of degree ``p`` at normalised times ``s``.

    Args:
        p: degree (>= 0).
        s: normalised time(s) ``t / T``; any shape ``S``, usually in ``[0, 1]``.

    Returns:
        ``(*S, p + 1)`` float64, ``z_i(s) = C(p, i) s^i (1 - s)^(p - i)``.
    """
    if isinstance(s, float) and p in _SCALAR:  # one time, low degree: the 1 kHz loop's case
        return np.array(_SCALAR[p](s, 1.0 - s))
    coeff, i, j = _basis_terms(p)
    sa = np.asarray(s, dtype=np.float64)[..., None]
    return coeff * sa**i * (1.0 - sa) ** j


# The same basis written out for one time and degree <= 3: the control loop samples its
# reference every tick, where the general form's array arithmetic costs 14 µs and this 1 µs.
_SCALAR: dict[int, Callable[[float, float], tuple[float, ...]]] = {
    0: lambda s, u: (1.0,),
    1: lambda s, u: (u, s),
    2: lambda s, u: (u * u, 2.0 * u * s, s * s),
    3: lambda s, u: (u * u * u, 3.0 * u * u * s, 3.0 * u * s * s, s * s * s),
}


@lru_cache(maxsize=16)
def _basis_terms(p: int) -> tuple[_F64, _INT, _INT]:
    """``C(p, i)``, ``i`` and ``p - i`` of the degree-``p`` basis (computed once per degree: the
    1 kHz control loop evaluates the basis every tick)."""
    _check_degree(p)
    i = np.arange(p + 1)
    coeff = np.array([comb(p, k) for k in range(p + 1)], dtype=float)
    for a in (coeff, i):
        a.setflags(write=False)
    j = p - i
    j.setflags(write=False)
    return coeff, i, j


@lru_cache(maxsize=64)
def _derivative_matrix(p: int, duration_s: float) -> np.ndarray:
    d = np.zeros((p, p + 1))
    idx = np.arange(p)
    d[idx, idx] = -1.0
    d[idx, idx + 1] = 1.0
    d *= p / duration_s
    d.setflags(write=False)
    return d


def derivative_matrix(p: int, duration_s: float = 1.0) -> np.ndarray:
    """Control points of the derivative in its natural degree ``p - 1``.

    Args:
        p: degree of the curve (>= 1).
        duration_s: segment duration ``T`` in seconds.

    Returns:
        ``(p, p + 1)`` read-only matrix ``Δ`` with ``Q = Δ @ P``, ``Q_i = p / T (P_{i+1} - P_i)``.
    """
    _check_degree(p)
    if p < 1:
        raise ValueError(f"a degree-0 curve has no derivative control points, got p={p}")
    _check_duration(duration_s)
    return _derivative_matrix(int(p), float(duration_s))


@lru_cache(maxsize=64)
def _elevation_matrix(p: int) -> np.ndarray:
    e = np.zeros((p + 2, p + 1))
    for i in range(p + 2):
        a = i / (p + 1)
        if i >= 1:
            e[i, i - 1] = a
        if i <= p:
            e[i, i] = 1.0 - a
    e.setflags(write=False)
    return e


def elevation_matrix(p: int) -> np.ndarray:
    """Degree elevation ``p -> p + 1`` (the same curve, one more control point).

    Returns:
        ``(p + 2, p + 1)`` read-only matrix ``E`` with
        ``R_i = i/(p+1) P_{i-1} + (1 - i/(p+1)) P_i``.
    """
    _check_degree(p)
    return _elevation_matrix(int(p))


def hodograph_matrix(p: int, duration_s: float = 1.0, order: int = 1) -> np.ndarray:
    """The paper's ``H`` (raised to ``order``): derivative control points kept in degree ``p``.

    ``H = E_{p-1 -> p} Δ_p``; ``H^k @ P`` are the control points of the ``k``-th derivative,
    degree-elevated back to ``p`` so that every state component shares the Bernstein basis of
    degree ``p`` (the paper's matrix ``P`` in eq. (3)).

    Args:
        p: degree (>= 1).
        duration_s: segment duration ``T`` in seconds.
        order: derivative order ``k >= 0``; ``order = 0`` gives the identity.

    Returns:
        ``(p + 1, p + 1)`` float64.
    """
    if order < 0:
        raise ValueError(f"order must be >= 0, got {order!r}")
    h = elevation_matrix(p - 1) @ derivative_matrix(p, duration_s)
    return np.linalg.matrix_power(h, order)


def _exact_inverse(m: list[list[Fraction]]) -> list[list[Fraction]]:
    """Gauss-Jordan inverse in rational arithmetic (tiny matrices only)."""
    n = len(m)
    a = [row[:] + [Fraction(int(i == j)) for j in range(n)] for i, row in enumerate(m)]
    for c in range(n):
        piv = next(r for r in range(c, n) if a[r][c] != 0)
        a[c], a[piv] = a[piv], a[c]
        inv = 1 / a[c][c]
        a[c] = [v * inv for v in a[c]]
        for r in range(n):
            if r != c and a[r][c] != 0:
                f = a[r][c]
                a[r] = [v - f * w for v, w in zip(a[r], a[c])]
    return [row[n:] for row in a]


@lru_cache(maxsize=64)
def _boundary_matrix(gamma: int, duration_s: float) -> np.ndarray:
    p = 2 * gamma - 1
    # Row k of M evaluates the k-th derivative at t = 0 (first control point of Δ^k P) and at
    # t = T (last control point); M P = [x0; xT] is square and invertible for p = 2γ - 1.
    # M = diag(s) M_int with integer M_int (finite differences) and s_k = p!/(p-k)! / T^k, so
    # D = M_int^{-1} diag(1/s) is computed exactly: D maps q0 to P_0 = q0 bit for bit.
    m_int: list[list[Fraction]] = [[Fraction(0)] * (p + 1) for _ in range(2 * gamma)]
    scale: _F64 = np.ones(2 * gamma)
    for k in range(gamma):
        diff = [Fraction((-1) ** (k - j) * comb(k, j)) for j in range(k + 1)]  # Δ^k stencil
        for j, c in enumerate(diff):
            m_int[k][j] = c
            m_int[gamma + k][p - k + j] = c
        falling = float(np.prod(np.arange(p - k + 1, p + 1))) if k else 1.0
        scale[k] = scale[gamma + k] = falling / duration_s**k
    inv = _exact_inverse(m_int)
    d: _F64 = np.array([[float(v) for v in row] for row in inv]) / scale[None, :]
    d.setflags(write=False)
    return d


def boundary_matrix(relative_degree: int, duration_s: float) -> np.ndarray:
    """Lemma 1's ``D``: boundary derivatives → control points of the minimal-degree curve.

    Args:
        relative_degree: ``γ >= 1``; the curve degree is ``p = 2γ - 1``.
        duration_s: segment duration ``T`` in seconds.

    Returns:
        ``(2γ, 2γ)`` read-only matrix with ``P = D @ β`` per output axis, where
        ``β = [q(0), q'(0), ..., q^(γ-1)(0), q(T), q'(T), ..., q^(γ-1)(T)]``.
        For γ = 2: ``P = [q0, q0 + v0 T/3, q1 - v1 T/3, q1]``.
    """
    if not isinstance(relative_degree, (int, np.integer)) or relative_degree < 1:
        raise ValueError(f"relative_degree must be an integer >= 1, got {relative_degree!r}")
    _check_duration(duration_s)
    return _boundary_matrix(int(relative_degree), float(duration_s))


def evaluate(
    control_points: np.ndarray, t: np.ndarray | float, duration_s: float, derivative: int = 0
) -> np.ndarray:
    """Evaluate a Bézier curve (or a batch of curves) or one of its derivatives.

    Args:
        control_points: ``(..., p + 1, dim)`` float64.
        t: times in seconds, shape ``(S,)`` or scalar, within ``[0, duration_s]``.
        duration_s: segment duration ``T``.
        derivative: derivative order ``k >= 0``.

    Returns:
        ``(..., S, dim)`` (``(..., dim)`` for scalar ``t``): value of ``d^k b / dt^k``.
    """
    cp = np.asarray(control_points, dtype=float)
    p = cp.shape[-2] - 1
    _check_duration(duration_s)
    for k in range(derivative):
        if p - k < 1:
            return np.zeros(cp.shape[:-2] + np.shape(t) + cp.shape[-1:])
        cp = np.einsum("ij,...jd->...id", derivative_matrix(p - k, duration_s), cp)
    z = bernstein(cp.shape[-2] - 1, np.asarray(t, dtype=float) / duration_s)
    value: _F64 = (
        np.einsum("j,...jd->...d", z, cp)
        if z.ndim == 1
        else np.matmul(z, cp)  # (S, p+1) @ (..., p+1, dim) -> (..., S, dim)
    )
    return value


def de_casteljau_split(
    control_points: np.ndarray, s: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Split curves at normalised time ``s`` by de Casteljau's algorithm.

    Args:
        control_points: ``(..., p + 1, dim)``.
        s: split point in ``(0, 1)``: a scalar, or an array of the leading shape ``(...)``
            (one split point per curve).

    Returns:
        ``(left, right)``, each ``(..., p + 1, dim)``: the pieces on ``[0, s]`` and ``[s, 1]``
        (each re-parameterised over its own duration ``s T`` resp. ``(1 - s) T``).
    """
    sa = np.asarray(s, dtype=float)
    if not np.all((sa > 0.0) & (sa < 1.0)):
        raise ValueError(f"split point s must lie in (0, 1), got {s!r}")
    pts = np.asarray(control_points, dtype=float)
    if sa.ndim:
        if sa.shape != pts.shape[:-2]:
            raise ValueError(
                f"split points of shape {sa.shape} for curves of leading shape {pts.shape[:-2]}"
            )
        sa = sa[..., None, None]
    n = pts.shape[-2]
    left = [pts[..., 0, :]]
    right = [pts[..., -1, :]]
    level = pts
    for _ in range(n - 1):
        level = (1.0 - sa) * level[..., :-1, :] + sa * level[..., 1:, :]
        left.append(level[..., 0, :])
        right.append(level[..., -1, :])
    return np.stack(left, axis=-2), np.stack(right[::-1], axis=-2)


def subdivide_uniform(control_points: np.ndarray, pieces: int) -> np.ndarray:
    """Subdivide each curve into ``pieces`` equal-duration curves of the same degree.

    Args:
        control_points: ``(..., p + 1, dim)``.
        pieces: number of pieces ``>= 1``.

    Returns:
        ``(..., pieces, p + 1, dim)``; piece ``k`` covers normalised time ``[k, k+1] / pieces``.
    """
    if pieces < 1:
        raise ValueError(f"pieces must be >= 1, got {pieces!r}")
    out = []
    rest = np.asarray(control_points, dtype=float)
    for k in range(pieces - 1):
        left, rest = de_casteljau_split(rest, 1.0 / (pieces - k))
        out.append(left)
    out.append(rest)
    return np.stack(out, axis=-3)


def path_length_bound(control_points: np.ndarray) -> np.ndarray:
    """Property 2's bound on arc length: ``Σ_j ‖P_{j+1} - P_j‖₂``.

    Args:
        control_points: ``(..., p + 1, dim)`` metres.

    Returns:
        ``(...)`` metres, >= the true arc length of each curve.
    """
    cp = np.asarray(control_points, dtype=float)
    lengths: _F64 = np.linalg.norm(np.diff(cp, axis=-2), axis=-1).sum(axis=-1)
    return lengths
