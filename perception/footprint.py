"""Masks → obstacles: instance mask → world-frame convex polygon, never smaller than the object.

For each :class:`~polyhop.perception.segmenter.Instance`:

1. **Contour → pixel hull.** The outer contours of the mask (every fragment) are taken, lens
   distortion is removed, and the convex hull of the *pixel squares* (each boundary pixel's
   four corners, ±0.5 px) is formed, so every pixel of the mask is inside it.
2. **Pixel → world.** The hull's vertices go through the floor homography. A homography maps
   segments to segments, so the image of the hull is the hull of the image: still convex and
   still covering the mask's floor-plane image ``S``.
3. **Height-aware footprint** (``obstacle_min_height_m = h > 0``, needs the camera centre
   ``C = (n, c)``, nadir ``n``, height ``c``). A vertical prism with footprint ``P`` and height
   ``H`` appears on the floor plane as ``S = hull(P ∪ (n + K (P − n)))``, ``K = c / (c − H)``
   (its top face is seen farther from the nadir than its base). The footprint is recovered as
   ``Q = S ∩ (n + (S − n) / k)`` with ``k = c / (c − h)``: comparing support functions,
   ``Q = P`` exactly when ``h = H`` and ``Q ⊇ P`` whenever ``h <= H`` — so ``h`` must be a
   *lower bound* of the obstacles' heights (``0``: the whole silhouette, conservative for any
   height, but larger than the footprint by the lean of the sides).
4. **Conservative simplification** to at most ``max_vertices`` vertices: an edge is removed by
   extending its two neighbours to their intersection, which only ever *adds* area; edges are
   removed cheapest first (added triangle height), always while there are too many vertices
   and otherwise while the added height is at most ``simplify_tol_m``.
5. **Filtering.** Specks below ``min_area_px`` (mask) or ``min_area_m2`` (polygon) are dropped.

Non-convex objects are **covered by their convex hull** (conservative: the planner never
enters the hull's concavities). Splitting into convex parts is not done: a segmentation
boundary carries pixel noise, and a decomposition of a noisy outline produces many slivers
that each cost the planner a cut; a hull is one polygon and is safe.

Without a calibration the same steps run in pixel coordinates (``(u, v)``, v down) with the
tolerance read as pixels and no height correction (``polyhop perception detect`` without
``--calib``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from polyhop.perception.calibration import Calibration
from polyhop.perception.errors import CalibrationError
from polyhop.perception.geometry import area, clip_convex, ensure_ccw
from polyhop.perception.segmenter import Instance

__all__ = [
    "GeometryConfig",
    "pixel_hull",
    "height_aware",
    "simplify_conservative",
    "instance_polygon",
    "instances_to_polygons",
]


@dataclass(frozen=True, kw_only=True)
class GeometryConfig:
    """Masks → polygons settings."""

    min_area_px: int = 30  # drop masks smaller than this, pixels
    min_area_m2: float = 0.002  # drop polygons smaller than this, m² (pixels² without calib)
    max_vertices: int = 16  # at most this many vertices per polygon (3..64)
    simplify_tol_m: float = 0.004  # remove vertices while that grows the polygon by <= this, m
    obstacle_min_height_m: float = 0.0  # lower bound of obstacle heights (0: whole silhouette)

    def __post_init__(self) -> None:
        if self.min_area_px < 0:
            raise ValueError(f"min_area_px must be >= 0, got {self.min_area_px!r}")
        if not (math.isfinite(self.min_area_m2) and self.min_area_m2 >= 0):
            raise ValueError(f"min_area_m2 must be >= 0, got {self.min_area_m2!r}")
        if not 3 <= self.max_vertices <= 64:
            raise ValueError(f"max_vertices must be in 3..64, got {self.max_vertices!r}")
        if not (math.isfinite(self.simplify_tol_m) and self.simplify_tol_m >= 0):
            raise ValueError(f"simplify_tol_m must be >= 0, got {self.simplify_tol_m!r}")
        if not (math.isfinite(self.obstacle_min_height_m) and self.obstacle_min_height_m >= 0):
            raise ValueError(
                f"obstacle_min_height_m must be >= 0, got {self.obstacle_min_height_m!r}"
            )


_CORNERS = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])


def pixel_hull(inst: Instance, calib: Calibration | None = None) -> np.ndarray | None:
    """Convex hull of the pixel squares of an instance's mask.

    Args:
        inst: The instance.
        calib: With lens distortion, contour points are undistorted first.

    Returns:
        ``(k, 2)`` float64 pixel ``(u, v)`` hull vertices (image frame, undistorted), or
        ``None`` for an empty mask.
    """
    import cv2

    m = inst.mask.astype(np.uint8)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    pts = np.concatenate([c.reshape(-1, 2) for c in contours]).astype(np.float64)
    pts += (inst.bbox[0], inst.bbox[1])
    pts = (pts[:, None, :] + _CORNERS[None]).reshape(-1, 2)
    if calib is not None and calib.distortion:
        pts = calib.undistort(pts)
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    return hull if len(hull) >= 3 else None


def height_aware(
    polygon: np.ndarray,
    camera_m: np.ndarray,
    height_m: float,
    open_sides: Sequence[tuple[np.ndarray, np.ndarray]] = (),
) -> np.ndarray:
    """Footprint of a prism of height >= ``height_m`` from its floor-plane silhouette.

    Args:
        polygon: ``(k, 2)`` silhouette on the floor, m, world frame, convex.
        camera_m: ``(3,)`` camera centre, m, world frame.
        height_m: Lower bound of the object's height, m (``< camera height``).
        open_sides: Where the silhouette is cut by the image border: ``(a, b)`` floor points
            (m) of that border line, the unseen side to the *right* of ``a → b``. Beyond it
            the silhouette is unknown, so the shrunk copy is taken as unbounded there.

    Returns:
        ``(j, 2)`` CCW footprint ``S ∩ (n + (S − n) / k)`` (module docstring, step 3); with
        open sides, the hull of that and of ``S ∩ (n + (H − n) / k)`` for each unseen
        half-plane ``H`` — so the visible part of the footprint is still covered.

    Raises:
        CalibrationError: The camera is not above ``height_m``.
    """
    c = float(camera_m[2])
    if not c > height_m:
        raise CalibrationError(
            f"obstacle_min_height_m {height_m:g} m is not below the camera "
            f"({c:.3f} m above the floor)"
        )
    s = ensure_ccw(polygon)
    if height_m <= 0:
        return s
    n = np.asarray(camera_m[:2], dtype=float)
    k = c / (c - height_m)
    shrunk = n + (s - n) / k
    parts = [clip_convex(s, shrunk)]
    far = 1e3 * (1.0 + float(np.ptp(s, axis=0).max()))
    for a, b in open_sides:
        a2, b2 = n + (np.asarray(a) - n) / k, n + (np.asarray(b) - n) / k
        d = (b2 - a2) / max(np.hypot(*(b2 - a2)), 1e-300)
        right = np.array([d[1], -d[0]])  # unseen side
        half = np.array(
            [a2 - far * d, b2 + far * d, b2 + far * d + far * right, a2 - far * d + far * right]
        )
        parts.append(clip_convex(s, ensure_ccw(half)))
    pts = np.concatenate([p for p in parts if len(p)] or [s])
    if len(parts) == 1:
        q = parts[0]
    else:
        import cv2

        q = cv2.convexHull(pts.astype(np.float64).astype(np.float32)).reshape(-1, 2)
        q = ensure_ccw(q.astype(np.float64))
    return q if len(q) >= 3 else s


def _open_sides(inst: Instance, calib: Calibration) -> list[tuple[np.ndarray, np.ndarray]]:
    """The image borders an instance touches, as floor lines with the unseen side right."""
    w, h = calib.image_size
    x0, y0, x1, y1 = inst.bbox
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    sides = []
    # Image borders walked clockwise on screen (v down): top, right, bottom, left; the
    # outside is on the left of each in pixel space.
    for touch, (i, j) in (
        (y0 <= 0, (0, 1)),
        (x1 >= w, (1, 2)),
        (y1 >= h, (2, 3)),
        (x0 <= 0, (3, 0)),
    ):
        if touch:
            a, b = calib.pixel_to_world(corners[[i, j]])
            centre = calib.pixel_to_world(np.array([[w / 2.0, h / 2.0]]))[0]
            d = b - a
            side = d[0] * (centre[1] - a[1]) - d[1] * (centre[0] - a[0])
            # unseen side must be to the right of a → b, i.e. the centre on the left
            sides.append((a, b) if side > 0 else (b, a))
    return sides


def simplify_conservative(poly: np.ndarray, max_vertices: int, tol: float) -> np.ndarray:
    """Fewer vertices, never less area: edges removed by extending their neighbours.

    Removing edge ``i`` (from vertex ``i`` to ``i + 1``) replaces its two vertices by the
    intersection of the lines of edges ``i − 1`` and ``i + 1``; possible when those lines meet
    beyond the edge (the two turns add up to less than 180°). The polygon grows by the triangle
    over the edge. Non-adjacent removals do not interact, so each round removes an independent
    set of the cheapest edges.

    Args:
        poly: ``(k, 2)`` convex polygon, CCW.
        max_vertices: Target bound (>= 3); removal is forced while above it.
        tol: Also remove edges whose triangle is at most this high (same unit as ``poly``).

    Returns:
        ``(j, 2)`` CCW convex polygon containing ``poly``; ``j <= max(max_vertices, 3)``
        unless no edge can be removed (then as close as possible).
    """
    p = ensure_ccw(np.asarray(poly, dtype=float))
    # Drop repeated and collinear vertices first (they carry no area).
    p = _clean(p)
    while len(p) > 3:
        n = len(p)
        i = np.arange(n)
        a, b, c, d = p[i - 1], p, p[(i + 1) % n], p[(i + 2) % n]  # vertices i-1 .. i+2
        d1 = b - a
        d2 = c - d  # edge i+1 reversed: from i+2 back towards i+1
        e = c - b
        den = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
        # X = b + s d1 = c + t d2  →  s = cross(c - b, d2) / cross(d1, d2); den < 0: in a CCW
        # ring the neighbours' lines meet beyond the edge (the two turns sum to < 180°).
        ok = den < 0
        s = np.where(ok, (e[:, 0] * d2[:, 1] - e[:, 1] * d2[:, 0]) / np.where(ok, den, -1.0), 0.0)
        ok &= s > 0
        x = b + s[:, None] * d1
        elen = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-300)
        tri_h = np.abs(e[:, 0] * (x[:, 1] - b[:, 1]) - e[:, 1] * (x[:, 0] - b[:, 0])) / elen
        cost = np.where(ok, tri_h, np.inf)
        excess = n - max_vertices
        if not (cost <= tol).any() and excess <= 0:
            break
        order = np.argsort(cost, kind="stable")
        chosen: list[int] = []
        blocked = np.zeros(n, dtype=bool)
        for k in order.tolist():
            ck = cost[k]
            if not np.isfinite(ck) or (ck > tol and len(chosen) >= excess):
                break
            if blocked[k]:
                continue
            chosen.append(k)
            blocked[k] = blocked[k - 1] = blocked[(k + 1) % n] = True
            if n - len(chosen) <= 3:
                break
        if not chosen:
            break
        keep = np.ones(n, dtype=bool)
        newp = p.copy()
        ch = np.array(chosen)
        newp[ch] = x[ch]
        keep[(ch + 1) % n] = False
        p = _clean(newp[keep])
    return p


def _clean(p: np.ndarray) -> np.ndarray:
    """Removes consecutive duplicates and (numerically) collinear vertices of a convex ring."""
    if len(p) < 3:
        return p
    scale = max(float(np.ptp(p, axis=0).max()), 1e-300)
    while len(p) > 3:
        n = len(p)
        i = np.arange(n)
        nxt = p[(i + 1) % n]
        e2 = nxt - p
        l2 = np.hypot(e2[:, 0], e2[:, 1])
        dup = l2 <= 1e-9 * scale
        if dup.any():
            p = p[~dup]
            continue
        e1 = e2[i - 1]
        cr = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        flat = cr <= 1e-7 * l2[i - 1] * l2  # collinear (or a numerically reflex hull vertex)
        if not flat.any():
            break
        p = p[~flat]
    return p


def instance_polygon(
    inst: Instance, calib: Calibration | None, cfg: GeometryConfig
) -> np.ndarray | None:
    """One instance → its obstacle polygon (module docstring), or ``None`` if filtered out.

    Returns:
        ``(k, 2)`` float64 CCW vertices: metres in the world frame with ``calib``, pixel
        ``(u, v)`` without (counter-clockwise as drawn with v up).
    """
    if inst.area_px < cfg.min_area_px:
        return None
    hull = pixel_hull(inst, calib)
    if hull is None:
        return None
    # A first conservative pass in pixels (a quarter pixel) makes the rest cheap.
    hull = simplify_conservative(hull, 64, 0.25)
    if calib is None:
        poly, tol, min_area = ensure_ccw(hull), max(cfg.simplify_tol_m, 0.5), cfg.min_area_m2
    else:
        poly = ensure_ccw(calib.pixel_to_world(hull))
        if cfg.obstacle_min_height_m > 0:
            if calib.camera_position_m is None:
                raise CalibrationError(
                    "obstacle_min_height_m > 0 needs the camera position: calibrate with camera "
                    "intrinsics (camera: {fovy_deg: ...} or matrix in the marker file)"
                )
            poly = height_aware(
                poly, calib.camera_position_m, cfg.obstacle_min_height_m, _open_sides(inst, calib)
            )
        tol, min_area = cfg.simplify_tol_m, cfg.min_area_m2
    poly = simplify_conservative(poly, cfg.max_vertices, tol)
    if len(poly) < 3 or abs(area(poly)) < max(min_area, 1e-12):
        return None
    return poly


def instances_to_polygons(
    instances: list[Instance], calib: Calibration | None, cfg: GeometryConfig
) -> tuple[list[int], list[np.ndarray]]:
    """Every instance's polygon; returns ``(ids, polygons)`` of those that pass the filters."""
    ids, polys = [], []
    for inst in instances:
        p = instance_polygon(inst, calib, cfg)
        if p is not None:
            ids.append(inst.id)
            polys.append(p)
    return ids, polys
