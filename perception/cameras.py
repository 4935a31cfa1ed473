"""Camera sources: a device, a video file, a folder of images, the sim's ``camera`` topic.

Each is a :class:`~polyhop.perception.camera.Camera` with its typed config (registered in
:mod:`polyhop.perception.registry` by ``type``). Constructors store the config only; ``open()``
opens the device, file or subscription and raises :class:`CameraError` quoting the path or index
when it cannot (a missing file, a file OpenCV cannot decode, an empty folder, no such device).

Timestamps (``Frame.t_s``): a video's own clock (frame index / fps, or the recording's
``frames.jsonl`` when it sits next to the video); a folder's ``index / fps``; the sim time for the
topic; monotonic seconds since ``open()`` for a device. ``realtime: true`` paces file sources to
their frame rate (replay as it happened); otherwise they are read as fast as they are asked for.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from polyhop.perception.camera import Camera, CameraConfig, as_bgr
from polyhop.perception.errors import CameraError

if TYPE_CHECKING:
    import cv2

__all__ = [
    "DeviceCameraConfig",
    "DeviceCamera",
    "VideoCameraConfig",
    "VideoCamera",
    "FolderCameraConfig",
    "FolderCamera",
    "IMAGE_SUFFIXES",
    "camera_for_source",
]

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


def _positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")


# ----------------------------------------------------------------------------- device


@dataclass(frozen=True, kw_only=True)
class DeviceCameraConfig(CameraConfig):
    """A live camera through ``cv2.VideoCapture``."""

    type: Literal["device"] = "device"
    index: int = 0  # device index (ignored when `path` is set)
    path: str | None = None  # device file or stream URL (e.g. /dev/video2, rtsp://...)
    width_px: int | None = None  # requested size (None: the device's default)
    height_px: int | None = None
    fps: float | None = None  # requested frame rate
    max_failures: int = 30  # consecutive failed reads before the device counts as lost
    # a lost device is reopened, first after this long, then twice as long each failed try
    reconnect_s: float = 0.5
    reconnect_max_s: float = 5.0  # ... up to this long between tries


class DeviceCamera(Camera):
    """A live camera. A failed read returns ``None`` and counts ``lost`` (never raises).

    After ``max_failures`` failed reads in a row the device is lost (:attr:`connected` false,
    counted as ``disconnects``): it is released and reopened on later reads, ``reconnect_s``
    after the loss, then with the wait doubled after each failed try up to ``reconnect_max_s``
    (never blocking a read longer than one open); a successful reopen counts ``reconnects``.
    """

    CONFIG = DeviceCameraConfig

    def __init__(self, config: DeviceCameraConfig) -> None:
        super().__init__(config)
        self._cap: cv2.VideoCapture | None = None
        self._t0 = 0.0
        self._failures = 0
        self.connected = True
        self._retry_at = 0.0
        self._retry_s = 0.0

    def _open(self) -> None:
        self._cap = self._capture()
        self._t0 = time.monotonic()
        self._failures = 0
        self.connected = True

    def _capture(self) -> "cv2.VideoCapture":
        import cv2

        c = self.config
        target: Any = c.path if c.path is not None else int(c.index)
        cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            what = f"path {c.path!r}" if c.path is not None else f"index {c.index}"
            raise CameraError(f"cannot open camera device {what}")
        if c.width_px:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, c.width_px)
        if c.height_px:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, c.height_px)
        if c.fps:
            cap.set(cv2.CAP_PROP_FPS, c.fps)
        return cap

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def _read(self) -> tuple[np.ndarray, float] | None:
        if not self.connected and not self._reconnect():
            self.counters["lost"] += 1
            return None
        assert self._cap is not None  # read() only reads an open camera
        ok, img = self._cap.read()
        if not ok or img is None:
            self.counters["lost"] += 1
            self._failures += 1
            if self._failures >= self.config.max_failures:
                log.error(
                    "camera device %s: %d reads failed in a row; reconnecting",
                    self.config.path or self.config.index,
                    self._failures,
                )
                self.counters["disconnects"] += 1
                self._cap.release()
                self._cap, self.connected = None, False
                self._retry_s = self.config.reconnect_s
                self._retry_at = time.monotonic() + self._retry_s
            return None
        self._failures = 0
        return as_bgr(img), time.monotonic() - self._t0

    def _reconnect(self) -> bool:
        """One reopen try when its time has come; whether the device is back."""
        now = time.monotonic()
        if now < self._retry_at:
            return False
        try:
            self._cap = self._capture()
        except CameraError as e:
            self._retry_s = min(2 * self._retry_s, self.config.reconnect_max_s)
            self._retry_at = now + self._retry_s
            log.warning("camera device: %s; next try in %.1f s", e, self._retry_s)
            return False
        self.connected, self._failures = True, 0
        self.counters["reconnects"] += 1
        log.warning("camera device %s reconnected", self.config.path or self.config.index)
        return True


# ----------------------------------------------------------------------------- video file


@dataclass(frozen=True, kw_only=True)
class VideoCameraConfig(CameraConfig):
    """A video file (``polyhop record`` writes FFV1 ``.mkv``; MJPG ``.avi`` and ``.mp4`` work)."""

    type: Literal["video"] = "video"
    path: Path = Path("video.mkv")  # the video file
    realtime: bool = False  # pace frames to the video's clock
    loop: bool = False  # start again at the end
    fps: float | None = None  # override the file's frame rate for timestamps


class VideoCamera(Camera):
    """Frames of a video file with their timestamps.

    Raises (``open``):
        CameraError: Missing file, or a file OpenCV cannot open or whose first frame cannot be
            decoded (corrupt or truncated video).
    """

    CONFIG = VideoCameraConfig

    def __init__(self, config: VideoCameraConfig) -> None:
        super().__init__(config)
        self._cap: cv2.VideoCapture | None = None
        self._first: np.ndarray | None = None
        self._times: list[float] | None = None
        self._fps = 0.0
        self._wall0 = 0.0
        self.frame_count = 0

    def _open(self) -> None:
        import cv2

        c = self.config
        p = Path(c.path)
        if not p.is_file():
            raise CameraError(f"video file {str(p)!r} does not exist")
        cap = cv2.VideoCapture(str(p))
        if not cap.isOpened():
            raise CameraError(
                f"cannot open video {str(p)!r}: not a video OpenCV can decode "
                f"(corrupt, truncated or an unsupported codec)"
            )
        ok, first = cap.read()
        if not ok or first is None:
            cap.release()
            raise CameraError(f"video {str(p)!r} has no decodable frame (corrupt or empty)")
        fps = c.fps or cap.get(cv2.CAP_PROP_FPS)
        self._fps = float(fps) if fps and math.isfinite(fps) and fps > 0 else 30.0
        self.frame_count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self._cap, self._first = cap, first
        self._times = _sidecar_times(p)
        self._wall0 = time.monotonic()

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    @property
    def fps(self) -> float:
        return self._fps

    def _read(self) -> tuple[np.ndarray, float] | None:
        if self._first is not None:
            img, self._first = self._first, None
        else:
            assert self._cap is not None  # read() only reads an open video
            ok, img = self._cap.read()
            if not ok or img is None:
                if self.config.loop and self._index > 0:
                    import cv2

                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    ok, img = self._cap.read()
                if not ok or img is None:
                    self.finished = True
                    return None
        i = self._index
        t = self._times[i] if self._times is not None and i < len(self._times) else i / self._fps
        if self.config.realtime:
            t0 = self._times[0] if self._times else 0.0
            wait = self._wall0 + (t - t0) - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        return as_bgr(img), t


def _sidecar_times(video: Path) -> list[float] | None:
    """Per-frame times from ``frames.jsonl`` next to a recording (``{"t_s": ...}`` per line)."""
    side = video.parent / "frames.jsonl"
    if not side.is_file():
        return None
    try:
        times = [
            float(json.loads(line)["t_s"]) for line in side.read_text().splitlines() if line.strip()
        ]
    except (ValueError, KeyError, TypeError) as e:
        log.warning("ignoring %s: %s", side, e)
        return None
    return times


# ----------------------------------------------------------------------------- folder


@dataclass(frozen=True, kw_only=True)
class FolderCameraConfig(CameraConfig):
    """A folder of images, read in name order."""

    type: Literal["folder"] = "folder"
    path: Path = Path("frames")  # the folder
    pattern: str = "*"  # glob; only image suffixes are read (png, jpg, bmp, tif)
    fps: float = 10.0  # t_s = index / fps
    realtime: bool = False  # pace frames to fps
    loop: bool = False

    def __post_init__(self) -> None:
        _positive("fps", self.fps)


class FolderCamera(Camera):
    """Images of a folder as frames.

    Raises (``open``):
        CameraError: Missing folder or no image in it; (``read``) an unreadable image file.
    """

    CONFIG = FolderCameraConfig

    def __init__(self, config: FolderCameraConfig) -> None:
        super().__init__(config)
        self._files: list[Path] = []
        self._wall0 = 0.0
        self._k = 0

    def _open(self) -> None:
        p = Path(self.config.path)
        if not p.is_dir():
            raise CameraError(f"image folder {str(p)!r} does not exist")
        files = sorted(
            f
            for f in p.glob(self.config.pattern)
            if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file()
        )
        if not files:
            raise CameraError(
                f"image folder {str(p)!r} has no images matching "
                f"{self.config.pattern!r} ({', '.join(IMAGE_SUFFIXES)})"
            )
        self._files = files
        self._wall0 = time.monotonic()
        self._k = 0

    def _close(self) -> None:
        self._files = []

    def _read(self) -> tuple[np.ndarray, float] | None:
        import cv2

        if self._k >= len(self._files):
            if not self.config.loop:
                self.finished = True
                return None
            self._k = 0
        f = self._files[self._k]
        self._k += 1
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"cannot read image {str(f)!r} (corrupt or not an image)")
        t = self._index / self.config.fps
        if self.config.realtime:
            wait = self._wall0 + t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        return as_bgr(img), t


def camera_for_source(source: str | Path, *, realtime: bool = False) -> Camera:
    """A camera for a command-line ``SOURCE``: a device index (``0``), an image file, a folder
    of images, or a video file (anything else). Not opened.

    Raises:
        CameraError: A path that does not exist (a device index needs no path).
    """
    text = str(source)
    if text.isdigit():
        return DeviceCamera(DeviceCameraConfig(index=int(text)))
    p = Path(text)
    if p.is_dir():
        return FolderCamera(FolderCameraConfig(path=p, realtime=realtime))
    if not p.exists():
        raise CameraError(
            f"source {text!r} does not exist (give an image, a video, a folder of "
            f"images or a device index)"
        )
    if p.suffix.lower() in IMAGE_SUFFIXES:
        return FolderCamera(FolderCameraConfig(path=p.parent, pattern=p.name))
    return VideoCamera(VideoCameraConfig(path=p, realtime=realtime))
