"""Convex obstacles inflated by an axis-aligned square margin, laid out for the graph cut.

An obstacle ``O`` is a convex polygon in the world frame (metres). The planner keeps the robot's
reference at least ``margin_m`` away from it in the L-infinity sense, i.e. it avoids the exact
polygon ``Q = O ⊕ S`` where ``S = [-margin_m, margin_m]²``. ``Q``'s edge normals are the normals of
``O`` plus ``±x`` and ``±y``, and its support function along any direction ``n`` is exactly

    h_Q(n) = max_i n·v_i + margin_m · ‖n‖₁,

so the hot path never needs ``Q``'s vertices: :class:`ObstacleSet` stores ``O``'s vertices and
outward edge normals together with ``h_Q`` along each normal and ``Q``'s bounding box.

Normals are deliberately *not* normalised: with integer or dyadic input coordinates and a dyadic
margin every product and sum below is exact in float64, so touching cases are decided exactly.

Layout: every per-vertex quantity is stored twice, ``(M, K, ...)`` for readability and as separate
C-contiguous ``(K, M)`` arrays (``vx``, ``vy``, ``nx``, ``ny``, ``h``) for the vectorised cut, where
``K`` is the largest vertex count; shorter polygons are padded by repeating their last vertex (and
therefore the closing edge's normal and offset), which never changes a support value or a
separating-axis answer.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["ObstacleSet"]

logger = logging.getLogger(__name__)

_MIN_SLOTS = 3  # K used for an empty set, so array shapes stay meaningful


def _signed_area2(vx: NDArray[np.float64], vy: NDArray[np.float64]) -> NDArray[np.float64]:
    """Twice the signed area of padded polygons (positive for counter-clockwise).

    Args:
        vx: ``(M, K)`` float64 vertex x, metres, padded by repeating the last vertex.
        vy: ``(M, K)`` float64 vertex y, metres.

    Returns:
        ``(M,)`` float64, m². Padding slots contribute exactly zero (a repeated vertex's cross
        product with itself), and the cyclic wrap from slot ``K-1`` (= last vertex) to slot 0 is
        the polygon's real closing edge.
    """
    area2: NDArray[np.float64] = np.sum(
        vx * np.roll(vy, -1, axis=1) - np.roll(vx, -1, axis=1) * vy, axis=1
    )
    return area2


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class ObstacleSet:
    """``M`` convex obstacles, oriented counter-clockwise and padded to ``K`` vertex slots.

    Build with :meth:`from_polygons` (ragged input) or :meth:`from_padded`; the fields are derived
    data and are not re-validated.

    Attributes:
        margin_m: inflation half-width of the axis-aligned square, metres (``>= 0``).
        vertices: ``(M, K, 2)`` float64, metres, world frame; counter-clockwise, slots
            ``counts[m]..K-1`` repeat the last vertex.
        counts: ``(M,)`` int64, real vertex count of each polygon (``>= 3``).
        normals: ``(M, K, 2)`` float64, metres (edge length, not unit): outward normal of edge
            ``k`` (vertex ``k`` to the next vertex); padding slots repeat the closing edge.
        offsets: ``(M, K)`` float64, m²: ``h_Q(normals[m, k])``, the inflated support.
        aabb: ``(M, 4)`` float64, metres: ``xmin, ymin, xmax, ymax`` of the inflated polygon.
        vx, vy: ``(K, M)`` C-contiguous copies of the vertex coordinates, metres.
        nx, ny: ``(K, M)`` C-contiguous copies of the normal components, metres.
        h: ``(K, M)`` C-contiguous copy of ``offsets``, m².
        xmin, ymin, xmax, ymax: ``(M,)`` C-contiguous columns of ``aabb``, metres.
    """

    margin_m: float
    vertices: NDArray[np.float64]
    counts: NDArray[np.int64]
    normals: NDArray[np.float64]
    offsets: NDArray[np.float64]
    aabb: NDArray[np.float64]
    vx: NDArray[np.float64] = dataclasses.field(repr=False)
    vy: NDArray[np.float64] = dataclasses.field(repr=False)
    nx: NDArray[np.float64] = dataclasses.field(repr=False)
    ny: NDArray[np.float64] = dataclasses.field(repr=False)
    h: NDArray[np.float64] = dataclasses.field(repr=False)
    xmin: NDArray[np.float64] = dataclasses.field(repr=False)
    ymin: NDArray[np.float64] = dataclasses.field(repr=False)
    xmax: NDArray[np.float64] = dataclasses.field(repr=False)
    ymax: NDArray[np.float64] = dataclasses.field(repr=False)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_polygons(cls, polygons: Sequence[ArrayLike], margin_m: float) -> ObstacleSet:
        """Build from ragged convex polygons of either orientation.

        Args:
            polygons: ``M`` array-likes of shape ``(k_i, 2)``, ``k_i >= 3``, metres, world frame.
                They are assumed convex and non-degenerate (validated upstream); only shapes
                are checked here.
            margin_m: inflation half-width, metres, finite and ``>= 0``.

        Returns:
            The obstacle set.

        Raises:
            ValueError: a polygon is not ``(k, 2)`` with ``k >= 3``, or ``margin_m`` is invalid.
        """
        arrays = [np.asarray(p, dtype=np.float64) for p in polygons]
        for i, a in enumerate(arrays):
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
                raise ValueError(
                    f"polygons[{i}] must have shape (k, 2) with k >= 3, got shape {a.shape}"
                )
        counts = np.array([a.shape[0] for a in arrays], dtype=np.int64)
        flat = np.concatenate(arrays, axis=0) if arrays else np.zeros((0, 2))
        return cls.from_flat(flat, counts, margin_m)

    @classmethod
    def from_flat(cls, vertices: ArrayLike, counts: ArrayLike, margin_m: float) -> ObstacleSet:
        """Build from the flat layout of the ``obstacles`` bus message (no list of polygons).

        Args:
            vertices: ``(V, 2)`` float64, metres, world frame: every polygon's vertices, polygon
                after polygon, either orientation.
            counts: ``(M,)`` integer vertex count of each polygon (``>= 3``, sum ``V``).
            margin_m: inflation half-width, metres, finite and ``>= 0``.

        Returns:
            The obstacle set, equal field by field to :meth:`from_polygons` of the same polygons.

        Raises:
            ValueError: ``counts`` do not add up to ``V``, a count below 3, or a bad margin.
        """
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
        c = np.asarray(counts, dtype=np.int64).reshape(-1)
        if int(c.sum()) != v.shape[0] or (c.size and int(c.min()) < 3):
            raise ValueError(
                f"counts (sum {int(c.sum())}, min {int(c.min()) if c.size else 0}) "
                f"do not describe {v.shape[0]} vertices of polygons with >= 3 each"
            )
        k = max(int(c.max()) if c.size else _MIN_SLOTS, _MIN_SLOTS)
        if c.size == 0:
            return cls.from_padded(np.zeros((0, k, 2)), c, margin_m)
        starts = np.cumsum(c) - c
        slot = np.minimum(np.arange(k)[None, :], c[:, None] - 1)  # (M, K)
        return cls.from_padded(v[starts[:, None] + slot], c, margin_m)

    def with_replaced(self, idx: ArrayLike, vertices: ArrayLike, counts: ArrayLike) -> ObstacleSet:
        """This set with obstacles ``idx`` re-built from the flat layout of a whole new message
        whose vertex counts equal this set's (a few obstacles moved): every field of an obstacle
        depends on that obstacle alone, so the result equals :meth:`from_flat` of the message
        bit for bit, at the cost of the changed obstacles only.

        Args:
            idx: ``(n,)`` indices of the obstacles that changed.
            vertices, counts: the new message's flat vertices ``(V, 2)`` and counts ``(M,)``.

        Raises:
            ValueError: the counts are not this set's.
        """
        i = np.asarray(idx, dtype=np.int64).reshape(-1)
        c = np.asarray(counts, dtype=np.int64).reshape(-1)
        if not np.array_equal(c, self.counts):
            raise ValueError("with_replaced needs the same vertex counts as the set it changes")
        if i.size == 0:
            return self
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 2)
        k = self.num_slots
        starts = (np.cumsum(c) - c)[i]
        slot = np.minimum(np.arange(k)[None, :], c[i, None] - 1)
        part = ObstacleSet.from_padded(v[starts[:, None] + slot], c[i], self.margin_m)
        fields = {}
        for name in ("vertices", "normals", "offsets", "aabb", "xmin", "ymin", "xmax", "ymax"):
            a = getattr(self, name).copy()  # obstacle-major: (M, ...)
            a[i] = getattr(part, name)
            fields[name] = a
        for name in ("vx", "vy", "nx", "ny", "h"):
            a = getattr(self, name).copy()  # slot-major: (K, M)
            a[:, i] = getattr(part, name)
            fields[name] = a
        return dataclasses.replace(self, **fields)

    @classmethod
    def from_padded(cls, vertices: ArrayLike, counts: ArrayLike, margin_m: float) -> ObstacleSet:
        """Build from polygons already padded to a common slot count.

        Args:
            vertices: ``(M, K, 2)`` float64, metres, world frame, either orientation; slot ``k``
                for ``k >= counts[m]`` is ignored (overwritten by the last real vertex).
            counts: ``(M,)`` integer, real vertex counts, ``3 <= counts[m] <= K``.
            margin_m: inflation half-width, metres, finite and ``>= 0``.

        Returns:
            The obstacle set, counter-clockwise, normals and inflated supports computed.

        Raises:
            ValueError: on a bad shape, count or margin (the message quotes the value).
        """
        margin = float(margin_m)
        if not np.isfinite(margin) or margin < 0.0:
            raise ValueError(f"margin_m must be finite and >= 0, got {margin_m!r}")
        v = np.asarray(vertices, dtype=np.float64)
        c = np.asarray(counts, dtype=np.int64).reshape(-1)
        if v.ndim != 3 or v.shape[2] != 2 or v.shape[1] < 1:
            raise ValueError(f"vertices must have shape (M, K, 2), got shape {v.shape}")
        m, k = v.shape[0], v.shape[1]
        if c.shape != (m,):
            raise ValueError(f"counts must have shape ({m},), got shape {c.shape}")
        if m and (c.min() < 3 or c.max() > k):
            raise ValueError(f"counts must lie in [3, {k}], got min {c.min()} and max {c.max()}")

        slots = np.arange(k)[None, :]
        last = c[:, None] - 1
        # Canonical padding (repeat the last real vertex), then flip clockwise polygons by
        # reversing their real vertices; the reversed polygon's last vertex is the old first.
        fwd = np.minimum(slots, last)
        vx0 = np.take_along_axis(v[:, :, 0], fwd, axis=1)
        vy0 = np.take_along_axis(v[:, :, 1], fwd, axis=1)
        cw = _signed_area2(vx0, vy0) < 0.0
        rev = np.where(slots <= last, last - slots, 0)
        order = np.where(cw[:, None], rev, fwd)
        vx = np.ascontiguousarray(np.take_along_axis(v[:, :, 0], order, axis=1))
        vy = np.ascontiguousarray(np.take_along_axis(v[:, :, 1], order, axis=1))

        # Edge k runs from vertex k to vertex k+1 (cyclic over the real vertices); padding slots
        # behave like the closing edge. Outward normal of a CCW edge d is (d_y, -d_x).
        cur = np.minimum(slots, last)
        nxt = np.where(cur + 1 <= last, cur + 1, 0)
        dx = np.take_along_axis(vx, nxt, axis=1) - np.take_along_axis(vx, cur, axis=1)
        dy = np.take_along_axis(vy, nxt, axis=1) - np.take_along_axis(vy, cur, axis=1)
        nx_mk, ny_mk = dy, -dx

        # Inflated support along each normal: max over all slots (robust to rounding and to
        # slight non-convexity) plus the square's support margin·‖n‖₁.
        h_mk = np.full((m, k), -np.inf)
        for i in range(k):  # K is small; the loop is over vertex slots, vectorised over (M, K)
            np.maximum(h_mk, nx_mk * vx[:, i : i + 1] + ny_mk * vy[:, i : i + 1], out=h_mk)
        h_mk += margin * (np.abs(nx_mk) + np.abs(ny_mk))

        if m:
            aabb = np.stack(
                [
                    vx.min(axis=1) - margin,
                    vy.min(axis=1) - margin,
                    vx.max(axis=1) + margin,
                    vy.max(axis=1) + margin,
                ],
                axis=1,
            )
        else:
            aabb = np.zeros((0, 4))
        return cls(
            margin_m=margin,
            vertices=np.stack([vx, vy], axis=2),
            counts=c,
            normals=np.stack([nx_mk, ny_mk], axis=2),
            offsets=h_mk,
            aabb=aabb,
            vx=np.ascontiguousarray(vx.T),
            vy=np.ascontiguousarray(vy.T),
            nx=np.ascontiguousarray(nx_mk.T),
            ny=np.ascontiguousarray(ny_mk.T),
            h=np.ascontiguousarray(h_mk.T),
            xmin=np.ascontiguousarray(aabb[:, 0]),
            ymin=np.ascontiguousarray(aabb[:, 1]),
            xmax=np.ascontiguousarray(aabb[:, 2]),
            ymax=np.ascontiguousarray(aabb[:, 3]),
        )

    # ------------------------------------------------------------------ views
    def __len__(self) -> int:
        return int(self.counts.shape[0])

    @property
    def num_slots(self) -> int:
        """``K``, the padded vertex slot count."""
        return int(self.vertices.shape[1])

    @functools.cached_property
    def axes(self) -> NDArray[np.float64]:
        """Unit separating-axis candidates of every inflated polygon ``Q`` (computed once).

        Returns:
            ``(M, K + 4, 3)`` float64: rows ``[a_x, a_y, min_Q a·q]`` (unit ``a``, metres) for
            ``a = -n/|n|`` over the ``K`` edge normals of ``O`` (padding slots repeat the closing
            edge), then ``+x, -x, +y, -y`` (``Q``'s box sides). Along ``a`` the gap between a
            point set ``P`` and ``Q`` is ``min_Q a·q - max_P a·p`` (``> 0`` separates).
        """
        m, k = self.offsets.shape
        out = np.empty((m, k + 4, 3))
        norm = np.hypot(self.normals[:, :, 0], self.normals[:, :, 1])
        inv = np.divide(-1.0, norm, out=np.zeros_like(norm), where=norm > 0.0)
        out[:, :k, 0] = self.normals[:, :, 0] * inv
        out[:, :k, 1] = self.normals[:, :, 1] * inv
        out[:, :k, 2] = np.where(norm > 0.0, self.offsets * inv, -np.inf)  # degenerate edge: never
        out[:, k:, 0] = [1.0, -1.0, 0.0, 0.0]
        out[:, k:, 1] = [0.0, 0.0, 1.0, -1.0]
        out[:, k:, 2] = np.stack([self.xmin, -self.xmax, self.ymin, -self.ymax], axis=1)
        return out

    def halfplanes(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Exact H-representation of every inflated polygon ``Q``.

        Returns:
            ``(A, b)``: ``A`` is ``(M, K + 4, 2)`` float64 (metres, not unit: the ``K`` edge
            normals of ``O`` then ``+x, +y, -x, -y``), ``b`` is ``(M, K + 4)`` float64 (m² for
            the first ``K`` rows, metres for the box rows). ``Q = {p : A[m] @ p <= b[m]}``.
            Padding rows duplicate the closing edge's row.
        """
        m, k = self.offsets.shape
        box_a = np.broadcast_to(
            np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]]), (m, 4, 2)
        )
        a = np.concatenate([self.normals, box_a], axis=1)
        box_b = np.stack([self.xmax, self.ymax, -self.xmin, -self.ymin], axis=1)
        b = np.concatenate([self.offsets, box_b.reshape(m, 4)], axis=1)
        return a, b

    def inflated_polygons(self) -> list[NDArray[np.float64]]:
        """Vertices of every inflated polygon ``Q = O ⊕ square`` (for plotting and tests).

        Returns:
            ``M`` arrays of shape ``(n_i, 2)`` float64, metres, world frame, counter-clockwise,
            ``n_i <= counts[i] + 4``: the convex hull of the real vertices shifted to the four
            corners of the square (exact up to the rounding of ``v ± margin``).
        """
        from scipy.spatial import ConvexHull  # plotting path only

        corners = self.margin_m * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
        out: list[NDArray[np.float64]] = []
        for verts, n in zip(self.vertices, self.counts):  # plotting helper, not the hot path
            pts = (verts[:n, None, :] + corners[None, :, :]).reshape(-1, 2)
            hull = ConvexHull(pts)
            out.append(pts[hull.vertices])  # scipy returns 2-D hulls counter-clockwise
        return out
