"""The robot itself, masked out of the overhead camera's view (hardware mode).

The camera sees the hopper like any other object. Segmented, it would become an obstacle on
the robot's own position: the planner then reports ``start_in_collision`` and the robot holds
for ever. The perception service knows the robot's pose from control's ``state``, so it drops
every instance that lies wholly inside the robot's *silhouette*.

Silhouette. The robot is two convex parts in its body frame (``z_b`` along the leg, up):

* the body, torso and wheels: a cylinder of radius ``body_radius_m`` about ``z_b``, from
  ``body_below_m`` below the torso centre to ``body_above_m`` above it;
* the leg and foot: a cylinder of radius ``leg_radius_m`` from the torso centre down to
  ``leg_length_m``.

Each part is posed by the state (position and quaternion, so a tilted hopper's leg is where it
is), grown by ``pad_m``, and projected along the rays from the camera centre ``C = (n, c)`` to
the floor: a point at height ``z`` lands at ``n + (p − n) c / (c − z)``. The central projection
of a convex body is the convex hull of its projected points, here the two end rings of each
cylinder (polygons circumscribing the circles). Both hulls are filled in the image through the
calibration's homography. Without a camera centre (a manual calibration without K) the lean of
tall parts is not known: the parts are projected straight down and grown by ``lean_m``, which
the config must then give.

Only whole instances are dropped, never pixels, and only those with at most
``max_outside_px`` pixels outside the silhouette:

* Erasing the silhouette's pixels from every mask would also shave a real obstacle next to
  the robot. Measured on the sim camera, an obstacle 0.15 m from the robot's axis was then
  reported 0.29 m away.
* A count, not a fraction: an instance that merges the robot with an obstacle it touches in
  the image is kept whole, robot included, however small that obstacle is. The planner then
  reports the start in collision and the robot holds, which is safe rather than optimistic.

What can still go unseen is an object whose image lies wholly inside the silhouette, that is,
on or against the robot's own image.

An obstacle that the robot partly hides is reported from its visible part only, with or
without the mask (occlusion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from polyhop.control.attitude import quat_rotate
from polyhop.perception.calibration import Calibration
from polyhop.perception.geometry import convex_hull

__all__ = ["RobotMaskConfig", "robot_silhouettes", "robot_pixel_mask", "robot_instances_dropped"]

_RING = 32  # vertices of the polygon that circumscribes each circle


@dataclass(frozen=True, kw_only=True)
class RobotMaskConfig:
    """The robot's two parts, body frame, metres (defaults: the hopper of sim/model.py)."""

    body_radius_m: float = 0.125  # torso and wheels about the torso axis (wheel rims 0.123 m)
    body_below_m: float = 0.05  # torso bottom below the torso centre
    body_above_m: float = 0.10  # wheel tops above the torso centre
    leg_length_m: float = 0.38  # torso centre to the foot's bottom, leg extended
    leg_radius_m: float = 0.02  # foot sphere (the leg itself is 8 mm)
    pad_m: float = 0.03  # motion between frame and state, calibration error
    lean_m: float = 0.0  # without a camera centre in the calibration: growth for the lean
    max_outside_px: int = 12  # an instance with at most this many pixels outside is the robot

    def __post_init__(self) -> None:
        for name in ("body_radius_m", "body_above_m", "leg_length_m", "leg_radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"robot_mask.{name} must be finite and > 0, got {v!r}")
        for name in ("body_below_m", "pad_m", "lean_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"robot_mask.{name} must be finite and >= 0, got {v!r}")
        if (
            isinstance(self.max_outside_px, bool)
            or not isinstance(self.max_outside_px, int)
            or self.max_outside_px < 0
        ):
            raise ValueError(
                f"robot_mask.max_outside_px must be an integer >= 0, got {self.max_outside_px!r}"
            )


def _cylinder_rings(
    centre: np.ndarray, axis: np.ndarray, radius: float, z0: float, z1: float
) -> np.ndarray:
    """``(2 * 32, 3)`` world points: two polygons circumscribing the end circles of the
    cylinder ``{centre + s axis + r u : z0 <= s <= z1, |r| <= radius, u ⊥ axis}``."""
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    t = np.linspace(0.0, 2.0 * math.pi, _RING, endpoint=False)
    r = radius / math.cos(math.pi / _RING)
    ring = r * (np.cos(t)[:, None] * u + np.sin(t)[:, None] * v)
    return np.concatenate([centre + z0 * a + ring, centre + z1 * a + ring])


def robot_silhouettes(
    pos_m, quat_wxyz, config: RobotMaskConfig, camera_position_m: np.ndarray | None
) -> list[np.ndarray]:
    """Floor-plane regions that the robot covers in the overhead view.

    Args:
        pos_m: ``(3,)`` torso centre, m, world frame.
        quat_wxyz: ``(4,)`` torso orientation, world-from-body (``z_b`` along the leg, up).
        config: the robot's parts.
        camera_position_m: ``(3,)`` camera centre, m, world (``None``: unknown, use ``lean_m``).

    Returns:
        ``[body, leg]``: ``(K, 2)`` float64 convex polygons, CCW, m, world frame, each
        containing the floor image of that part.

    Raises:
        ValueError: non-finite pose; the camera not above the robot; no camera centre and
            ``lean_m`` 0 (the lean cannot be bounded).
    """
    p = np.asarray(pos_m, dtype=float).reshape(3)
    q = np.asarray(quat_wxyz, dtype=float).reshape(4)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 0.5):
        raise ValueError(
            f"robot pose must be finite with a unit quaternion, got {p.tolist()!r}, {q.tolist()!r}"
        )
    c = config
    axis = quat_rotate(q / np.linalg.norm(q), np.array([0.0, 0.0, 1.0]))  # body z, world
    grow = c.pad_m + (c.lean_m if camera_position_m is None else 0.0)
    parts = [
        _cylinder_rings(
            p, axis, c.body_radius_m + grow, -c.body_below_m - c.pad_m, c.body_above_m + c.pad_m
        ),
        _cylinder_rings(p, axis, c.leg_radius_m + grow, -c.leg_length_m - c.pad_m, 0.0),
    ]
    if camera_position_m is None:
        if c.lean_m <= 0:
            raise ValueError(
                "robot_mask: the calibration has no camera centre (no camera "
                "matrix), so the robot's lean in the image is unknown; set "
                "robot_mask.lean_m or calibrate with ArUco markers and K"
            )
        return [convex_hull(pts[:, :2]) for pts in parts]
    cam = np.asarray(camera_position_m, dtype=float).reshape(3)
    top = max(float(pts[:, 2].max()) for pts in parts)
    if not cam[2] > top:
        raise ValueError(
            f"robot_mask: the camera ({cam[2]:.2f} m) must be above the robot's top ({top:.2f} m)"
        )
    out = []
    for pts in parts:
        k = cam[2] / (cam[2] - pts[:, 2])
        out.append(convex_hull(cam[:2] + (pts[:, :2] - cam[:2]) * k[:, None]))
    return out


def robot_pixel_mask(
    pos_m,
    quat_wxyz,
    config: RobotMaskConfig,
    calibration: Calibration,
    size: tuple[int, int],
    dilate_px: int = 2,
) -> np.ndarray:
    """``(H, W)`` bool: the pixels of the robot's silhouettes (dilated by ``dilate_px``)."""
    import cv2

    w, h = size
    m = np.zeros((h, w), np.uint8)
    for poly in robot_silhouettes(pos_m, quat_wxyz, config, calibration.camera_position_m):
        px = calibration.world_to_pixel(poly)
        cv2.fillPoly(m, [np.round(px * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    if dilate_px > 0:
        return cv2.dilate(m, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8)).astype(bool)
    return m.astype(bool)


def robot_instances_dropped(instances: list, robot_px: np.ndarray, max_outside_px: int) -> list:
    """``instances`` without those that are the robot: at most ``max_outside_px`` of their
    pixels outside ``robot_px`` (``(H, W)`` bool, :func:`robot_pixel_mask`). The others are
    returned unchanged, whole."""
    out = []
    for inst in instances:
        x0, y0, x1, y1 = inst.bbox
        outside = int((inst.mask & ~robot_px[y0:y1, x0:x1]).sum())
        if not inst.mask.any() or outside > max_outside_px:
            out.append(inst)
    return out
