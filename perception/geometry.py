"""Small exact geometry of convex polygons: clipping, area, centroid, distance, IoU.

Everything here takes ``(k, 2)`` float64 vertex arrays (any consistent unit and frame;
perception uses metres in the world frame or pixels), counter-clockwise unless stated, ring
not closed. Used by the footprint builder and by the accuracy metrics.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "area",
    "centroid",
    "clip_convex",
    "convex_iou",
    "point_polygon_distance",
    "hausdorff_convex",
    "convex_hull",
    "ensure_ccw",
]


def area(p: np.ndarray) -> float:
    """Signed area (positive CCW) by the shoelace formula; 0 for fewer than 3 vertices."""
    if len(p) < 3:
        return 0.0
    x, y = p[:, 0] - p[0, 0], p[:, 1] - p[0, 1]
    return 0.5 * float(np.dot(x[:-1], y[1:]) - np.dot(x[1:], y[:-1]))  # x[-1]·y[0] = 0 (shifted)


def ensure_ccw(p: np.ndarray) -> np.ndarray:
    """The same ring, counter-clockwise."""
    p = np.asarray(p, dtype=float)
    return p[::-1].copy() if area(p) < 0 else p


def centroid(p: np.ndarray) -> np.ndarray:
    """``(2,)`` area centroid of a simple polygon (vertex mean if degenerate)."""
    p = np.asarray(p, dtype=float)
    o = p[0]
    q = p - o
    x, y = q[:, 0], q[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cr = x * yn - xn * y
    a = cr.sum() / 2.0
    if abs(a) < 1e-15:
        return p.mean(axis=0)
    return o + np.array([((x + xn) * cr).sum(), ((y + yn) * cr).sum()]) / (6.0 * a)


def clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Intersection of a convex polygon with a convex CCW polygon (Sutherland–Hodgman).

    Args:
        subject: ``(k, 2)`` convex polygon, either orientation.
        clip: ``(m, 2)`` convex polygon, counter-clockwise.

    Returns:
        ``(j, 2)`` intersection (``j = 0`` if empty), the subject's orientation.
    """
    # Plain floats: for the small polygons of perception (<= ~64 vertices) this is several
    # times faster than numpy's per-call overhead.
    out = [(float(x), float(y)) for x, y in np.asarray(subject, dtype=float)]
    c = [(float(x), float(y)) for x, y in np.asarray(clip, dtype=float)]
    m = len(c)
    for i in range(m):
        if not out:
            break
        ax, ay = c[i]
        bx, by = c[(i + 1) % m]
        ex, ey = bx - ax, by - ay
        s = [ex * (y - ay) - ey * (x - ax) for x, y in out]
        if min(s) >= 0:
            continue
        if max(s) < 0:
            return np.zeros((0, 2))
        n = len(out)
        pts = []
        for j in range(n):
            sj, sk = s[j], s[(j + 1) % n]
            if sj >= 0:
                pts.append(out[j])
            if (sj >= 0) != (sk >= 0):
                t = sj / (sj - sk)
                (x0, y0), (x1, y1) = out[j], out[(j + 1) % n]
                pts.append((x0 + t * (x1 - x0), y0 + t * (y1 - y0)))
        out = pts
    return np.array(out, dtype=float).reshape(-1, 2)


def convex_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two convex polygons (either orientation)."""
    a, b = ensure_ccw(a), ensure_ccw(b)
    inter = clip_convex(a, b)
    ai = abs(area(inter)) if len(inter) >= 3 else 0.0
    union = abs(area(a)) + abs(area(b)) - ai
    return ai / union if union > 0 else 0.0


def point_polygon_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point to a convex polygon (0 inside).

    Args:
        points: ``(n, 2)``.
        poly: ``(k, 2)`` convex, either orientation.

    Returns:
        ``(n,)`` float64 distances.
    """
    p = ensure_ccw(poly)
    q = np.asarray(points, dtype=float).reshape(-1, 2)
    a = p
    b = np.roll(p, -1, axis=0)
    e = b - a  # (k, 2)
    rel = q[:, None, :] - a[None, :, :]  # (n, k, 2)
    ee = np.maximum((e * e).sum(axis=1), 1e-300)
    t = np.clip((rel * e[None]).sum(axis=2) / ee, 0.0, 1.0)
    closest = a[None] + t[..., None] * e[None]
    d = np.hypot(*(q[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)
    side = e[None, :, 0] * rel[..., 1] - e[None, :, 1] * rel[..., 0]
    inside = (side >= 0).all(axis=1)
    return np.where(inside, 0.0, d)


def hausdorff_convex(a: np.ndarray, b: np.ndarray) -> float:
    """Hausdorff distance between two convex polygons (as filled sets).

    For convex sets the distance function is convex, so the largest distance is attained at a
    vertex: ``max(max_a d(a, B), max_b d(b, A))`` over the vertices.
    """
    return float(max(point_polygon_distance(a, b).max(), point_polygon_distance(b, a).max()))


def convex_hull(points: np.ndarray) -> np.ndarray:
    """``(k, 2)`` CCW convex hull (Andrew's monotone chain, float64, collinear points dropped)."""
    pts = np.unique(np.asarray(points, dtype=float).reshape(-1, 2), axis=0)
    if len(pts) < 3:
        return pts

    def half(seq: np.ndarray) -> list:
        h: list = []
        for p in seq:
            while len(h) >= 2:
                o, a = h[-2], h[-1]
                if (a[0] - o[0]) * (p[1] - o[1]) - (a[1] - o[1]) * (p[0] - o[0]) <= 0:
                    h.pop()
                else:
                    break
            h.append(p)
        return h

    lower = half(pts)
    upper = half(pts[::-1])
    return np.array(lower[:-1] + upper[:-1])
