"""Validation and small helpers for convex obstacle polygons (README, "Scenario file").

Every obstacle in polyhop is a convex polygon given as its vertex list, in metres, in the world
frame. Files may list the vertices in either orientation; everything downstream receives them
counter-clockwise (CCW) as a ``(k, 2) float64`` array with no repeated or collinear vertices.

:func:`validate_convex_polygon` is the single gate. It rejects, with a :class:`PolygonError` that
names the polygon (``where``) and the problem:

=====================  ==================================================================
``reason``             problem
=====================  ==================================================================
``"type"``             not a list of ``[x, y]`` pairs of real numbers (strings, booleans)
``"shape"``            not of shape ``(k, 2)``
``"too_few"``          fewer than 3 vertices
``"not_finite"``       a NaN or infinite coordinate
``"repeated"``         two consecutive vertices coincide (including a closed ring whose last
                       vertex repeats the first: do not close the ring)
``"collinear"``        a vertex lies on the straight line through its two neighbours. Such a
                       vertex is **rejected, not dropped**: nothing is changed silently
``"degenerate"``       zero or near-zero area: all vertices on one line, or a sliver whose area
                       is below ``MIN_AREA_RTOL * L**2`` (``L`` = larger side of the bounding box)
``"self_intersecting"``two non-adjacent edges cross or touch, adjacent edges fold back onto
                       each other, or the boundary winds around more than once (a pentagram)
``"non_convex"``       a simple (non-self-intersecting) polygon with a reflex vertex
=====================  ==================================================================

Tolerances are relative to the polygon's size, so the same rules hold in millimetres or
kilometres: vertices closer than ``REPEAT_RTOL * L`` count as repeated, and a vertex whose turn
angle has ``|sin| <= COLLINEAR_SIN_TOL`` counts as collinear (or, turning back by 180°, as a fold).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "COLLINEAR_SIN_TOL",
    "MIN_AREA_RTOL",
    "REPEAT_RTOL",
    "PolygonError",
    "orient_ccw",
    "polygon_from_rect",
    "signed_area",
    "validate_convex_polygon",
]

REPEAT_RTOL = 1e-9
"""Consecutive vertices closer than ``REPEAT_RTOL * L`` are repeated (``L``: bounding-box size)."""

COLLINEAR_SIN_TOL = 1e-9
"""A vertex turning by an angle with ``|sin| <= COLLINEAR_SIN_TOL`` is collinear (or folds back)."""

MIN_AREA_RTOL = 1e-6
"""A convex polygon with area ``<= MIN_AREA_RTOL * L**2`` is a degenerate sliver.

For a long thin rectangle of length ``L`` this rejects widths below ``1e-6 * L`` (1 µm per metre);
a 5 cm maze wall 12 m long (ratio 4e-3) is far above it.
"""


class PolygonError(ValueError):
    """A vertex list that is not a valid convex polygon.

    Attributes:
        where: Name of the polygon in the caller's terms, e.g. ``"obstacles[3]"``.
        reason: Machine-readable category, one of the ``reason`` values in the module docstring.
        problem: The message without the ``where`` prefix.
    """

    def __init__(self, where: str, reason: str, problem: str) -> None:
        self.where = where
        self.reason = reason
        self.problem = problem
        super().__init__(f"{where}: {problem}")


def _fmt_point(p: np.ndarray) -> str:
    return f"({p[0]:.6g}, {p[1]:.6g})"


def _as_points(points: object, where: str) -> np.ndarray:
    """Converts ``points`` to a ``(k, 2)`` float64 array, checking types strictly."""
    if isinstance(points, np.ndarray):
        if points.dtype.kind not in "iuf":
            raise PolygonError(
                where, "type", f"vertices must be real numbers, got an array of {points.dtype}"
            )
        arr = np.array(points, dtype=np.float64)
    else:
        if isinstance(points, (str, bytes)) or not isinstance(points, Sequence):
            raise PolygonError(
                where, "type", f"must be a list of [x, y] vertices, got {type(points).__name__}"
            )
        for j, vertex in enumerate(points):
            ok = (
                isinstance(vertex, (Sequence, np.ndarray))
                and not isinstance(vertex, (str, bytes))
                and len(vertex) == 2
                and all(isinstance(c, numbers.Real) and not isinstance(c, bool) for c in vertex)
            )
            if not ok:
                raise PolygonError(
                    where, "type", f"vertex {j} must be a pair of numbers [x, y], got {vertex!r}"
                )
        arr = np.array(points, dtype=np.float64).reshape(len(points), 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise PolygonError(where, "shape", f"vertices must have shape (k, 2), got {arr.shape}")
    return np.ascontiguousarray(arr)


def signed_area(points: np.ndarray) -> float:
    """Signed area by the shoelace formula.

    Args:
        points: ``(k, 2)`` float64 vertices, metres, any frame; the ring is implicitly closed.

    Returns:
        Area in m², positive for a counter-clockwise ring, negative for clockwise.
    """
    p = np.asarray(points, dtype=np.float64)
    x, y = p[:, 0], p[:, 1]
    # Shift to the first vertex: same value, less cancellation far from the origin.
    x = x - x[0]
    y = y - y[0]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def orient_ccw(points: np.ndarray) -> np.ndarray:
    """Returns the vertices counter-clockwise, reversing them if they are clockwise.

    Args:
        points: ``(k, 2)`` vertices, metres.

    Returns:
        ``(k, 2)`` float64 copy, CCW (non-negative :func:`signed_area`). The first vertex is kept
        first, so reversing twice gives the input back.
    """
    p = np.array(points, dtype=np.float64)
    if signed_area(p) < 0.0:
        p = np.concatenate([p[:1], p[:0:-1]])
    return p


def polygon_from_rect(xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
    """An axis-aligned rectangle as a CCW polygon.

    Args:
        xmin, ymin, xmax, ymax: Corners in metres, world frame.

    Returns:
        ``(4, 2)`` float64 vertices ``(xmin, ymin), (xmax, ymin), (xmax, ymax), (xmin, ymax)``.

    Raises:
        PolygonError: A non-finite bound, ``xmin >= xmax`` or ``ymin >= ymax``.
    """
    where = f"rect({xmin!r}, {ymin!r}, {xmax!r}, {ymax!r})"
    if not all(math.isfinite(v) for v in (xmin, ymin, xmax, ymax)):
        raise PolygonError(where, "not_finite", "bounds must be finite")
    if not (xmin < xmax and ymin < ymax):
        raise PolygonError(where, "degenerate", "needs xmin < xmax and ymin < ymax")
    return np.array([[xmin, ymin], [xmax, ymin], [xmax, ymax], [xmin, ymax]], dtype=np.float64)


def _first_crossing(p: np.ndarray, scale: float) -> tuple[int, int] | None:
    """First pair of non-adjacent edges that cross or touch, or ``None`` if the ring is simple.

    Edge ``i`` runs from ``p[i]`` to ``p[i + 1]`` (cyclically). Touching (a vertex on another
    edge, or collinear overlap) counts as crossing.
    """
    k = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    tol = COLLINEAR_SIN_TOL * scale * scale

    def orient(o: np.ndarray, d: np.ndarray, q: np.ndarray) -> np.ndarray:
        # Sign of cross(d - o, q - o) for every (edge i of o/d, point j of q): shape (k, k).
        dx = (d - o)[:, None, :]
        qx = q[None, :, :] - o[:, None, :]
        c = dx[..., 0] * qx[..., 1] - dx[..., 1] * qx[..., 0]
        return np.where(np.abs(c) <= tol, 0, np.sign(c)).astype(np.int8)

    o1 = orient(a, b, a)  # o1[i, j]: side of a_j relative to edge i
    o2 = orient(a, b, b)  # side of b_j relative to edge i

    lo, hi = np.minimum(a, b)[:, None, :], np.maximum(a, b)[:, None, :]
    slack = REPEAT_RTOL * scale

    def within(q: np.ndarray) -> np.ndarray:
        # within(q)[i, j]: point q_j lies in the bounding box of edge i.
        qq = q[None, :, :]
        inside: NDArray[np.bool_] = np.all((qq >= lo - slack) & (qq <= hi + slack), axis=2)
        return inside

    in_a, in_b = within(a), within(b)
    proper = (o1 * o2 < 0) & (o1.T * o2.T < 0)
    touch = ((o1 == 0) & in_a) | ((o2 == 0) & in_b)  # a_j or b_j lies on edge i
    touch |= ((o1.T == 0) & in_a.T) | ((o2.T == 0) & in_b.T)  # a_i or b_i lies on edge j
    hit = proper | touch
    i, j = np.triu_indices(k, 2)
    keep = ~((i == 0) & (j == k - 1))  # edges 0 and k-1 share vertex 0
    i, j = i[keep], j[keep]
    bad = np.flatnonzero(hit[i, j])
    if bad.size == 0:
        return None
    return int(i[bad[0]]), int(j[bad[0]])


#: Input bounds shared by the scenario loader, the sim, the bus messages and the planner (one
#: place, so a polygon the scenario check accepts is one every process can carry): vertices per
#: polygon, polygons per scenario or obstacle message.
MAX_VERTICES = 64
MAX_OBSTACLES = 2_000


def validate_convex_polygon(points: object, *, where: str) -> np.ndarray:
    """Checks a vertex list and returns it as a CCW convex polygon.

    Args:
        points: Vertices as a sequence of ``[x, y]`` pairs or a ``(k, 2)`` array, metres, world
            frame, in either orientation, the ring implicitly closed (do not repeat the first
            vertex at the end).
        where: Name of the polygon for messages, e.g. ``"obstacles[3]"``.

    Returns:
        ``(k, 2)`` float64 C-contiguous new array of the same vertices, counter-clockwise; the
        first vertex stays first.

    Raises:
        PolygonError: See the module docstring for every ``reason``; the message starts with
            ``where`` and quotes the offending vertex indices and coordinates.
    """
    if hasattr(points, "__len__") and len(points) > MAX_VERTICES:  # before any conversion
        raise PolygonError(where, "too_many", f"{len(points)} vertices, at most {MAX_VERTICES}")
    p = _as_points(points, where)
    k = len(p)
    if k < 3:
        raise PolygonError(where, "too_few", f"a polygon needs at least 3 vertices, got {k}")
    bad = np.flatnonzero(~np.isfinite(p).all(axis=1))
    if bad.size:
        j = int(bad[0])
        raise PolygonError(
            where, "not_finite", f"vertex {j} is {p[j].tolist()!r}; coordinates must be finite"
        )

    scale = float(np.max(p.max(axis=0) - p.min(axis=0)))
    e_next = np.roll(p, -1, axis=0) - p  # edge i: p[i] -> p[i+1]
    length = np.hypot(e_next[:, 0], e_next[:, 1])
    rep = np.flatnonzero(length <= REPEAT_RTOL * scale)
    if rep.size:
        j = int(rep[0])
        j1 = (j + 1) % k
        what = (
            "the last vertex repeats the first; do not close the ring"
            if j1 == 0
            else f"vertices {j} and {j1} coincide at {_fmt_point(p[j])}"
        )
        raise PolygonError(where, "repeated", f"repeated consecutive vertices: {what}")

    e_prev = np.roll(e_next, 1, axis=0)  # edge into vertex i: p[i-1] -> p[i]
    cross = e_prev[:, 0] * e_next[:, 1] - e_prev[:, 1] * e_next[:, 0]
    dot = np.einsum("ij,ij->i", e_prev, e_next)
    sin = cross / (np.roll(length, 1) * length)
    flat = np.abs(sin) <= COLLINEAR_SIN_TOL
    if flat.all():
        raise PolygonError(where, "degenerate", "zero area: all vertices lie on one straight line")
    col = np.flatnonzero(flat & (dot > 0))
    if col.size:
        j = int(col[0])
        raise PolygonError(
            where,
            "collinear",
            f"vertex {j} at {_fmt_point(p[j])} is collinear with its neighbours {(j - 1) % k} and "
            f"{(j + 1) % k}; remove it (collinear vertices are rejected, not dropped)",
        )
    fold = np.flatnonzero(flat)
    if fold.size:
        j = int(fold[0])
        raise PolygonError(
            where,
            "self_intersecting",
            f"self-intersecting: the boundary doubles back on itself at vertex {j} "
            f"{_fmt_point(p[j])}",
        )

    turn = np.sign(cross)
    winding = round(float(np.sum(np.arctan2(cross, dot))) / (2.0 * math.pi))
    if (turn == turn[0]).all():
        if abs(winding) != 1:
            raise PolygonError(
                where,
                "self_intersecting",
                f"self-intersecting: the boundary winds around {abs(winding)} times",
            )
        area = signed_area(p)
        if abs(area) <= MIN_AREA_RTOL * scale * scale:
            raise PolygonError(
                where,
                "degenerate",
                f"degenerate sliver: area {abs(area):.3g} m² is below {MIN_AREA_RTOL:g} × "
                f"(size {scale:.6g} m)²",
            )
        return orient_ccw(p) if area < 0 else p

    crossing = _first_crossing(p, scale)
    if crossing is not None:
        i, j = crossing
        raise PolygonError(
            where,
            "self_intersecting",
            f"self-intersecting: edge {i}-{(i + 1) % k} meets edge {j}-{(j + 1) % k}",
        )
    # Simple ring: its signed area gives the orientation; a reflex vertex turns the other way.
    reflex = np.flatnonzero(turn != (1 if signed_area(p) > 0 else -1))
    j = int(reflex[0])
    raise PolygonError(
        where,
        "non_convex",
        f"not convex: vertex {j} at {_fmt_point(p[j])} is reflex "
        f"({reflex.size} of {k} vertices reflex)",
    )
