"""One frame → obstacles: segment, mask out markers, polygons, filters.

:class:`Perception` owns a segmenter and a calibration (either may be given ready-made); the
camera is the caller's (the service, ``replay``, ``detect`` each read frames their own way).
:meth:`Perception.process` returns a :class:`PerceptionResult` with the polygons (world frame,
metres; pixel coordinates without a calibration), the instances they came from, and timings;
:class:`polyhop.deploy.perception_service.PerceptionService` packs it as the ``obstacles``
message with the frame's timestamp (:func:`~polyhop.deploy.perception_service.obstacles_message`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from polyhop.perception.calibration import Calibration, load_calibration
from polyhop.perception.camera import Frame
from polyhop.perception.config import PerceptionConfig
from polyhop.perception.errors import CalibrationError
from polyhop.perception.footprint import instance_polygon
from polyhop.perception.geometry import centroid
from polyhop.perception.registry import create
from polyhop.perception.robot_mask import robot_instances_dropped, robot_pixel_mask
from polyhop.perception.segmenter import Instance, Prompt, Segmenter

__all__ = ["Perception", "PerceptionResult", "draw_overlay"]

log = logging.getLogger(__name__)


@dataclass(eq=False)
class PerceptionResult:
    """Obstacles found in one frame.

    Attributes:
        frame_index: The frame's index.
        t_s: The frame's source time, s.
        stamp_ns: Wall clock when the frame was acquired (latency start).
        ids: Stable id of each polygon.
        polygons: ``(k, 2)`` float64 CCW vertices each — metres, world frame, with a
            calibration; pixel ``(u, v)`` without one (see ``frame``).
        frame: ``"world"`` or ``"pixel"``.
        instances: The segmenter's instances (after marker masking).
        timings_ms: ``segment``, ``polygons``, ``total``.
        image_size: ``(width, height)``.
        robot_instances: Instances dropped as the robot itself (``robot_pose`` given).
    """

    frame_index: int
    t_s: float
    stamp_ns: int
    ids: list[int]
    polygons: list[np.ndarray]
    frame: str
    instances: list[Instance]
    timings_ms: dict[str, float]
    image_size: tuple[int, int]
    robot_instances: int = 0

    def to_json(self) -> dict[str, Any]:
        unit = "m" if self.frame == "world" else "px"
        return {
            "frame": self.frame,
            "unit": unit,
            "frame_index": self.frame_index,
            "t_s": self.t_s,
            "image_size": list(self.image_size),
            "obstacles": [
                {
                    "id": int(i),
                    "polygon": np.round(p, 6).tolist(),
                    "centroid": np.round(centroid(p), 6).tolist(),
                }
                for i, p in zip(self.ids, self.polygons)
            ],
            "timings_ms": {k: round(v, 3) for k, v in self.timings_ms.items()},
        }

    def save_json(self, path: str | Path, **extra: Any) -> Path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps({**self.to_json(), **extra}, indent=1) + "\n")
        return p


class Perception:
    """Segmenter + calibration + geometry settings.

    Args:
        config: The perception config.
        calibration: Overrides ``config.calibration`` (``None``: load it from the config if
            set, else pixel coordinates).
        segmenter: A ready segmenter (default: built from ``config.segmenter``).
    """

    def __init__(
        self,
        config: PerceptionConfig,
        *,
        calibration: Calibration | None = None,
        segmenter: Segmenter | None = None,
    ) -> None:
        self.config = config
        self.calibration = calibration
        self.segmenter = segmenter
        self._ignore: np.ndarray | None = None
        self._prompted = False
        self._opened = False

    def open(self) -> "Perception":
        """Loads the calibration (if a path is configured) and opens the segmenter."""
        if self._opened:
            return self
        if self.calibration is None and self.config.calibration is not None:
            self.calibration = load_calibration(self.config.calibration)
        if self.segmenter is None:
            self.segmenter = create("segmenter", self.config.segmenter)
        self.segmenter.open()
        self._opened = True
        return self

    def close(self) -> None:
        if self._opened:
            self._opened = False
            if self.segmenter is not None:
                self.segmenter.close()

    def __enter__(self) -> "Perception":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def reset(self) -> None:
        """Forget tracks and prompts (a new video)."""
        if self.segmenter is not None:
            self.segmenter.reset()
        self._prompted = False

    # -- per frame ----------------------------------------------------------------------------
    def process(
        self,
        frame: Frame,
        prompts: list[Prompt] | None = None,
        *,
        robot_pose: tuple[ArrayLike, ArrayLike] | None = None,
    ) -> PerceptionResult:
        """Obstacles of one frame.

        Args:
            frame: The camera frame.
            prompts: New clicks on this frame; ``None`` uses ``config.prompts_px`` on the first
                frame only.
            robot_pose: ``(pos_m (3,), quat_wxyz (4,))``, the robot's torso pose when the frame
                was taken (m, world): an instance lying wholly inside the robot's silhouette
                (``config.robot_mask``) is the robot and is dropped; every other instance is
                kept whole (see :mod:`polyhop.perception.robot_mask`). ``None``: none dropped.

        Raises:
            CalibrationError: The frame size differs from the calibration's, or a robot
                position is given without a calibration.
            PromptError: A prompt outside the image.
            ValueError: The robot mask cannot be formed (see :func:`robot_silhouette`).
        """
        if not self._opened:
            self.open()
        t0 = time.perf_counter()
        size = frame.size
        cal = self.calibration
        if cal is not None:
            cal.check_image(size, f"frame {frame.index}")
        if prompts is None:
            prompts = []
            if not self._prompted and self.config.prompts_px:
                prompts = [Prompt(float(u), float(v)) for u, v in self.config.prompts_px]
        if prompts:
            self._prompted = True
        assert self.segmenter is not None  # open() made one
        instances = self.segmenter.segment(frame, prompts)
        t1 = time.perf_counter()
        instances = self._mask_markers(instances, size)
        n_robot = 0
        if robot_pose is not None:
            if cal is None:
                raise CalibrationError("the robot mask needs a calibration (world positions)")
            robot = robot_pixel_mask(*robot_pose, self.config.robot_mask, cal, size)
            kept = robot_instances_dropped(instances, robot, self.config.robot_mask.max_outside_px)
            n_robot, instances = len(instances) - len(kept), kept
        ids, polys = [], []
        g = self.config.geometry
        for inst in instances:
            p = instance_polygon(inst, cal, g)
            if p is None:
                continue
            if self.config.roi_m is not None and cal is not None:
                cx, cy = centroid(p)
                x0, y0, x1, y1 = self.config.roi_m
                if not (x0 <= cx <= x1 and y0 <= cy <= y1):
                    continue
            ids.append(inst.id)
            polys.append(p)
        t2 = time.perf_counter()
        return PerceptionResult(
            frame.index,
            frame.t_s,
            frame.stamp_ns,
            ids,
            polys,
            "world" if cal is not None else "pixel",
            instances,
            {"segment": 1e3 * (t1 - t0), "polygons": 1e3 * (t2 - t1), "total": 1e3 * (t2 - t0)},
            size,
            n_robot,
        )

    def _mask_markers(self, instances: list[Instance], size: tuple[int, int]) -> list[Instance]:
        cal = self.calibration
        if not (self.config.ignore_markers and cal is not None and cal.marker_corners_m):
            return instances
        if self._ignore is None or self._ignore.shape != (size[1], size[0]):
            self._ignore = _marker_mask(cal, size, self.config.marker_margin)
        out = []
        ign = self._ignore
        for inst in instances:
            x0, y0, x1, y1 = inst.bbox
            crop = ign[y0:y1, x0:x1]
            if not crop.any():
                out.append(inst)
                continue
            kept = inst.mask & ~crop
            if kept.sum() < self.config.geometry.min_area_px:
                continue
            sub = Instance.from_full_mask(inst.id, kept, inst.score)
            if sub is not None:
                bx0, by0, bx1, by1 = sub.bbox
                out.append(dataclasses.replace(sub, bbox=(bx0 + x0, by0 + y0, bx1 + x0, by1 + y0)))
        return out


def _marker_mask(cal: Calibration, size: tuple[int, int], margin: float) -> np.ndarray:
    """``(H, W)`` bool: the markers (enlarged by ``margin`` of their side each way), dilated."""
    import cv2

    w, h = size
    m = np.zeros((h, w), np.uint8)
    for corners in cal.marker_corners_m.values():
        c = corners.mean(axis=0)
        big = c + (corners - c) * (1.0 + 2.0 * margin)
        px = cal.world_to_pixel(big)
        cv2.fillPoly(m, [np.round(px * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return cv2.dilate(m, np.ones((5, 5), np.uint8)).astype(bool)


def draw_overlay(
    image_bgr: np.ndarray, result: PerceptionResult, calibration: Calibration | None = None
) -> np.ndarray:
    """The frame with masks (tinted), polygons (outlined) and ids, for people tuning it.

    Returns:
        ``(H, W, 3)`` uint8 BGR image.
    """
    import cv2

    out = image_bgr.copy()
    rng = np.random.default_rng(7)
    colours = rng.integers(60, 255, (256, 3))
    for inst in result.instances:
        col = colours[inst.id % 256]
        x0, y0, x1, y1 = inst.bbox
        roi = out[y0:y1, x0:x1]
        roi[inst.mask] = (0.55 * roi[inst.mask] + 0.45 * col).astype(np.uint8)
    for i, p in zip(result.ids, result.polygons):
        if result.frame == "pixel":
            px = p
        elif calibration is None:
            raise ValueError("drawing world-frame polygons needs the calibration")
        else:
            px = calibration.world_to_pixel(p)
        cv2.polylines(
            out, [np.round(px * 16).astype(np.int32)], True, (255, 255, 255), 1, cv2.LINE_AA, 4
        )
        c = px.mean(axis=0)
        cv2.putText(
            out,
            str(i),
            (int(c[0]) - 6, int(c[1]) + 5),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.45,
            (255, 255, 255),
            1,
            cv2.LINE_AA,
        )
    return out
