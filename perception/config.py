"""The perception config: camera, segmenter, masks → polygons, calibration, loaded strictly.

A file (``configs/perception/default.yaml``) looks like::

    camera: {type: device, index: 0}            # device | video | folder | topic | fake
    segmenter: {type: opencv}                   # opencv | promptable | sam2 | fake
    geometry: {max_vertices: 16, obstacle_min_height_m: 0.0}
    calibration: calib.yaml                     # null: pixel coordinates (detect only)
    rate_hz: 10.0

``camera`` and ``segmenter`` are typed by their ``type`` through
:mod:`polyhop.perception.registry`; everything else by :class:`PerceptionConfig`. Unknown keys
are errors naming the file, the dotted path and the closest valid key; ``--set`` overrides such
as ``segmenter.min_chroma=12`` or ``camera.path=run/video.mkv`` apply before typing.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from polyhop.config import ConfigError, apply_overrides, load_dataclass, load_yaml
from polyhop.perception.camera import CameraConfig, FakeCameraConfig
from polyhop.perception.footprint import GeometryConfig
from polyhop.perception.frame_health import FrameHealthConfig
from polyhop.perception.registry import config_from_dict
from polyhop.perception.robot_mask import RobotMaskConfig
from polyhop.perception.segmenter import SegmenterConfig
from polyhop.resources import shipped_config

__all__ = ["PerceptionConfig", "load_perception_config", "DEFAULT_CONFIG", "perception_from_dict"]

DEFAULT_CONFIG = shipped_config("perception", "default.yaml")  # package data


def _default_segmenter() -> SegmenterConfig:
    from polyhop.perception.opencv_segmenter import OpenCVSegmenterConfig

    return OpenCVSegmenterConfig()


@dataclass(frozen=True, kw_only=True)
class PerceptionConfig:
    """Everything the perception pipeline and service read."""

    camera: CameraConfig = field(default_factory=FakeCameraConfig)  # frame source (typed by `type`)
    segmenter: SegmenterConfig = field(default_factory=_default_segmenter)  # typed by `type`
    geometry: GeometryConfig = field(default_factory=GeometryConfig)  # masks → polygons
    calibration: Path | None = None  # calibration YAML (None: pixel coordinates, no service)
    rate_hz: float = 10.0  # service loop rate (frames are processed as they come, at most this)
    source: str = "perception"  # the Obstacles message's `source`
    ignore_markers: bool = True  # mask the calibration markers out of every frame
    marker_margin: float = 0.35  # ... enlarged by this fraction of their side on each side
    roi_m: tuple[float, float, float, float] | None = None  # keep obstacles whose centroid is in
    prompts_px: tuple[tuple[float, float], ...] = ()  # clicks (u, v) applied on the first frame
    # the robot's own silhouette, removed where the caller gives its position (the service
    # does in hardware mode, from control's state: polyhop.perception.robot_mask)
    robot_mask: RobotMaskConfig = field(default_factory=RobotMaskConfig)
    # the frame checks (black, saturated, frozen, lighting change, dropped frames) run before
    # a frame is segmented: polyhop.perception.frame_health
    health: FrameHealthConfig = field(default_factory=FrameHealthConfig)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if not (math.isfinite(self.marker_margin) and 0 <= self.marker_margin <= 2):
            raise ValueError(f"marker_margin must be in [0, 2], got {self.marker_margin!r}")
        if self.roi_m is not None:
            x0, y0, x1, y1 = self.roi_m
            if not (x0 < x1 and y0 < y1):
                raise ValueError(
                    f"roi_m must be [xmin, ymin, xmax, ymax] with min < max, got "
                    f"{list(self.roi_m)!r}"
                )


_TYPED = ("camera", "segmenter")


def perception_from_dict(data: dict[str, Any], *, source: str = "<dict>") -> PerceptionConfig:
    """Builds the config from plain data (sections ``camera``/``segmenter`` typed by ``type``).

    Raises:
        ConfigError: Unknown key, unknown ``type``, bad value.
    """
    data = dict(data or {})
    typed: dict[str, Any] = {}
    for key, default in (("camera", "fake"), ("segmenter", "opencv")):
        if key in data:
            section = data.pop(key)
            if section is not None and not isinstance(section, dict):
                raise ConfigError(
                    f"{key}: expected a mapping with a type, got {section!r}",
                    source=source,
                    path=key,
                )
            typed[key] = config_from_dict(
                key, section, source=source, path=key, default_type=default
            )
    cfg = load_dataclass(PerceptionConfig, data, source=source)
    return dataclasses.replace(cfg, **typed) if typed else cfg


def load_perception_config(
    path: str | Path | None = None, *, overrides: Sequence[str] = ()
) -> PerceptionConfig:
    """Loads a perception config file (default :data:`DEFAULT_CONFIG`) with ``--set`` overrides.

    A relative ``calibration`` or ``camera.path`` in the file is taken relative to the file.

    Raises:
        ConfigError: See :func:`perception_from_dict`; an override is named as the source of
            an error at its key.
    """
    p = Path(path) if path is not None else DEFAULT_CONFIG
    data = load_yaml(p) if p.exists() or path is not None else {}
    data = _relative_paths(data, p.parent)
    data = apply_overrides(data, list(overrides), source="--set")
    try:
        return perception_from_dict(data, source=str(p))
    except ConfigError as e:
        for text in reversed(list(overrides)):
            key = text.partition("=")[0].strip()
            if e.path and (
                e.path == key or e.path.startswith(key + ".") or key.startswith(e.path + ".")
            ):
                raise ConfigError(e.detail, source=f"--set {text}", path=e.path) from e
        raise


def _relative_paths(data: dict[str, Any], base: Path) -> dict[str, Any]:
    out = dict(data)
    cal = out.get("calibration")
    if isinstance(cal, str) and not Path(cal).is_absolute():
        out["calibration"] = str(base / cal)
    for sec, key in (
        ("camera", "path"),
        ("segmenter", "weights"),
        ("segmenter", "checkpoint"),
        ("segmenter", "background"),
    ):
        s = out.get(sec)
        if (
            isinstance(s, dict)
            and isinstance(s.get(key), str)
            and not Path(s[key]).is_absolute()
            and (base / s[key]).exists()
        ):
            out[sec] = dict(s, **{key: str(base / s[key])})
    return out
