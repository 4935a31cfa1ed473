"""The robot itself, masked out of the overhead camera's view (hardware mode).

The camera sees the hopper like any other object; segmented, it would become an obstacle on
the robot's own position (the planner then reports ``start_in_collision`` and the robot holds
for ever). The perception service knows where the robot is from control's ``state``, so it
drops every instance that lies (almost) wholly inside the robot's *silhouette*.

Only whole instances are dropped, never pixels: erasing the silhouette from every mask would
also shave the side of a real obstacle next to the robot (measured on the sim camera: an
obstacle 0.15 m from the robot's axis was reported 0.29 m away). An instance that merges the
robot with an obstacle is kept whole, robot included, which is safe (the planner reports the
start in collision and the robot holds) rather than optimistic. The cost of dropping: an
object small enough to fit inside the silhouette and touching the robot is not seen, which is
why the default cylinder is the hopper's own size (wheels 0.123 m from the torso axis, top at
0.55 m at the nominal apex), not a generous one.

Silhouette on the floor plane. The robot is bounded by a vertical cylinder of radius ``r``
(torso, wheels and the lean of a tilted body) from the floor to height ``H`` (the top at the
highest hop). The overhead camera's centre is ``C = (n, c)``: nadir ``n`` on the floor,
height ``c > H``. A point at height ``z`` is seen where its ray from ``C`` meets the floor,
``n + (p − n) c / (c − z)``, so the cylinder appears on the floor plane as the convex hull of
its base disc and its top disc scaled by ``k = c / (c − H)`` about ``n`` — the same formula as
the height-aware obstacle footprint (:mod:`polyhop.perception.footprint`). That region is
filled in the image through the calibration's homography and removed from every instance.

Without a camera centre in the calibration (a manual calibration without K), the lean is not
known: the silhouette is the base disc grown by ``lean_m``, which the config must then give.

An obstacle that the robot partly hides is reported from its visible part only, with or
without the mask (occlusion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from polyhop.perception.calibration import Calibration
from polyhop.perception.geometry import convex_hull

__all__ = ["RobotMaskConfig", "robot_silhouette", "robot_pixel_mask", "robot_instances_dropped"]

_DISC_VERTICES = 32


@dataclass(frozen=True, kw_only=True)
class RobotMaskConfig:
    """The robot's bounding cylinder, as the camera sees it (metres)."""

    # the hopper's horizontal extent about its torso axis: wheels 0.123 m (sim/model.py); a
    # 0.3 rad tilt swings the thin leg and foot 0.126 m out
    radius_m: float = 0.13
    height_m: float = 0.65  # top of the robot above the floor at the highest hop
    # motion between the camera frame and the state used, and calibration error
    pad_m: float = 0.03
    # silhouette growth used instead of the lean when the calibration has no camera centre
    lean_m: float = 0.0
    # an instance with at least this fraction of its pixels inside the silhouette is the robot
    min_inside: float = 0.9

    def __post_init__(self) -> None:
        for name in ("radius_m", "height_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"robot_mask.{name} must be finite and > 0, got {v!r}")
        for name in ("pad_m", "lean_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"robot_mask.{name} must be finite and >= 0, got {v!r}")
        if not 0 < self.min_inside <= 1:
            raise ValueError(f"robot_mask.min_inside must be in (0, 1], got {self.min_inside!r}")


def _disc(centre: np.ndarray, radius: float) -> np.ndarray:
    """``(32, 2)`` polygon *containing* the disc (its vertices at ``radius / cos(π/32)``)."""
    a = np.linspace(0.0, 2.0 * math.pi, _DISC_VERTICES, endpoint=False)
    r = radius / math.cos(math.pi / _DISC_VERTICES)
    return centre + r * np.stack([np.cos(a), np.sin(a)], axis=1)


def robot_silhouette(xy_m, config: RobotMaskConfig,
                     camera_position_m: np.ndarray | None) -> np.ndarray:
    """Floor-plane region that the robot at ``xy_m`` covers in the overhead view.

    Args:
        xy_m: ``(2,)`` robot position (torso axis), m, world frame.
        config: the bounding cylinder.
        camera_position_m: ``(3,)`` camera centre, m, world (``None``: unknown, use ``lean_m``).

    Returns:
        ``(K, 2)`` float64 convex polygon, CCW, m, world frame, containing the silhouette.

    Raises:
        ValueError: non-finite position; camera not above the robot's top; no camera centre
            and ``lean_m`` 0 (the lean cannot be bounded).
    """
    p = np.asarray(xy_m, dtype=float).reshape(2)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"robot position must be finite, got {p.tolist()!r}")
    r = config.radius_m + config.pad_m
    if camera_position_m is None:
        if config.lean_m <= 0:
            raise ValueError("robot_mask: the calibration has no camera centre (no camera "
                             "matrix), so the robot's lean in the image is unknown; set "
                             "robot_mask.lean_m or calibrate with ArUco markers and K")
        return _disc(p, r + config.lean_m)
    cam = np.asarray(camera_position_m, dtype=float).reshape(3)
    n, c = cam[:2], float(cam[2])
    if not c > config.height_m:
        raise ValueError(f"robot_mask: the camera ({c:.2f} m) must be above the robot's top "
                         f"({config.height_m:.2f} m)")
    k = c / (c - config.height_m)
    base = _disc(p, r)
    return convex_hull(np.concatenate([base, n + k * (base - n)]))


def robot_pixel_mask(xy_m, config: RobotMaskConfig, calibration: Calibration,
                     size: tuple[int, int], dilate_px: int = 2) -> np.ndarray:
    """``(H, W)`` bool: the pixels of the robot's silhouette (dilated by ``dilate_px``)."""
    import cv2

    poly = robot_silhouette(xy_m, config, calibration.camera_position_m)
    w, h = size
    m = np.zeros((h, w), np.uint8)
    px = calibration.world_to_pixel(poly)
    cv2.fillPoly(m, [np.round(px * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    if dilate_px > 0:
        m = cv2.dilate(m, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8))
    return m.astype(bool)


def robot_instances_dropped(instances: list, robot_px: np.ndarray, min_inside: float) -> list:
    """``instances`` without those that are the robot: at least ``min_inside`` of their pixels
    inside ``robot_px`` (``(H, W)`` bool, :func:`robot_pixel_mask`). The others are returned
    unchanged, whole."""
    out = []
    for inst in instances:
        x0, y0, x1, y1 = inst.bbox
        n = int(inst.mask.sum())
        inside = int((inst.mask & robot_px[y0:y1, x0:x1]).sum())
        if n == 0 or inside < min_inside * n:
            out.append(inst)
    return out
