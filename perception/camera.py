"""The camera interface: :class:`Frame`, the abstract :class:`Camera` and its :class:`FakeCamera`.

Every source (a camera device, a video file, a folder of images, the sim's ``camera`` topic,
the fake) is a :class:`Camera`: the constructor only stores its typed config, :meth:`Camera.open`
touches the device or file, :meth:`Camera.close` is idempotent, and both work as a context
manager. :meth:`Camera.read` returns the next :class:`Frame`, or ``None`` when there is none:
the end of a video or folder (then :attr:`Camera.finished` is true) or, for live sources, no
new frame yet / a frame lost (counted in :attr:`Camera.counters`) — in a real-time loop a lost
frame is a value, never an exception.

Implementations register in :mod:`polyhop.perception.registry` under their config's ``type``.
"""

from __future__ import annotations

import abc
import collections
import dataclasses
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, Literal

import numpy as np

from polyhop.perception.errors import CameraError, NotOpenError

if TYPE_CHECKING:
    from polyhop.perception.synthetic import SyntheticScene

__all__ = ["Frame", "Camera", "CameraConfig", "FakeCameraConfig", "FakeCamera", "as_bgr"]


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera image with its timestamps.

    Attributes:
        image: ``(H, W, 3)`` uint8, **BGR** (OpenCV order), row 0 at the top; pixel ``(u, v)``
            is column ``u``, row ``v``, with integer coordinates at pixel centres.
        t_s: Source clock of the exposure, seconds: video time for files (from the recording's
            timestamps when present), sim time for the topic, monotonic seconds since
            ``open()`` for a device.
        index: Frame number since ``open()`` (0 first).
        stamp_ns: Wall clock (``time.time_ns()``) when the frame was acquired; the start of
            the camera-frame → obstacles-published latency.
    """

    image: np.ndarray
    t_s: float
    index: int
    stamp_ns: int = dataclasses.field(default_factory=time.time_ns)

    @property
    def size(self) -> tuple[int, int]:
        """``(width, height)`` in pixels."""
        return int(self.image.shape[1]), int(self.image.shape[0])


def as_bgr(image: np.ndarray, *, what: str = "image") -> np.ndarray:
    """Checks an image and returns it as a contiguous ``(H, W, 3)`` uint8 BGR array.

    Args:
        image: ``(H, W)`` grey, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA, uint8.
        what: Name for messages.

    Raises:
        CameraError: Wrong dtype or shape.
    """
    import cv2

    a = np.asarray(image)
    if a.dtype != np.uint8:
        raise CameraError(f"{what} must be uint8, got {a.dtype}")
    if a.ndim == 2:
        return cv2.cvtColor(a, cv2.COLOR_GRAY2BGR)
    if a.ndim == 3 and a.shape[2] == 4:
        return cv2.cvtColor(a, cv2.COLOR_BGRA2BGR)
    if a.ndim != 3 or a.shape[2] != 3 or a.shape[0] < 8 or a.shape[1] < 8:
        raise CameraError(f"{what} must have shape (H, W, 3) with H, W >= 8, got {a.shape}")
    return np.ascontiguousarray(a)


@dataclass(frozen=True, kw_only=True)
class CameraConfig:
    """Fields every camera config has (implementations subclass this)."""

    type: str = ""  # registry key: device | video | folder | topic | fake


class Camera(abc.ABC):
    """Abstract frame source; see the module docstring.

    Args:
        config: The implementation's typed config (``CONFIG``).
    """

    CONFIG: ClassVar[type] = CameraConfig

    def __init__(self, config: Any) -> None:
        self.config = config
        self._is_open = False
        self._index = 0
        self.finished = False
        self.counters: collections.Counter = collections.Counter()

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> "Camera":
        """Opens the source (idempotent). Raises :class:`CameraError` if it cannot."""
        if not self._is_open:
            self._open()
            self._is_open = True
            self._index = 0
            self.finished = False
        return self

    def close(self) -> None:
        """Releases the source (idempotent)."""
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> "Camera":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # -- reading ------------------------------------------------------------------------------
    def read(self) -> Frame | None:
        """The next frame, or ``None`` (end of stream: :attr:`finished`; or no frame now).

        Raises:
            NotOpenError: Called before :meth:`open` or after :meth:`close`.
            CameraError: A file source that turns out to be unreadable part-way.
        """
        if not self._is_open:
            raise NotOpenError(self)
        got = self._read()
        if got is None:
            return None
        image, t_s = got
        frame = Frame(image=image, t_s=float(t_s), index=self._index)
        self._index += 1
        self.counters["frames"] += 1
        return frame

    def __iter__(self) -> Iterator[Frame]:
        """Frames until the end of the stream (file sources) — live sources never end."""
        while not self.finished:
            frame = self.read()
            if frame is not None:
                yield frame

    # -- for implementations ------------------------------------------------------------------
    @abc.abstractmethod
    def _open(self) -> None:
        """Open the device or file; raise :class:`CameraError` with the path or index."""

    @abc.abstractmethod
    def _close(self) -> None:
        """Release it (called once per successful open)."""

    @abc.abstractmethod
    def _read(self) -> tuple[np.ndarray, float] | None:
        """``(BGR image, t_s)`` or ``None``; set ``self.finished`` at the end of a file."""


@dataclass(frozen=True, kw_only=True)
class FakeCameraConfig(CameraConfig):
    """A synthetic overhead view drawn with OpenCV (no files, no devices)."""

    type: Literal["fake"] = "fake"
    width_px: int = 640  # image width
    height_px: int = 480  # image height
    n_frames: int = 10  # frames before the stream ends (0: endless)
    fps: float = 10.0  # frame rate of t_s = index / fps
    n_obstacles: int = 4  # random convex polygons drawn on a textured, unevenly lit floor
    seed: int = 0  # scene seed (every frame shows the same scene, with small lighting drift)

    def __post_init__(self) -> None:
        if self.width_px < 64 or self.height_px < 64:
            raise ValueError(
                f"fake camera size must be >= 64x64, got {self.width_px}x{self.height_px}"
            )
        if self.n_frames < 0 or self.n_obstacles < 0:
            raise ValueError(
                f"n_frames and n_obstacles must be >= 0, got {self.n_frames}, {self.n_obstacles}"
            )
        if not self.fps > 0:
            raise ValueError(f"fps must be > 0, got {self.fps!r}")


class FakeCamera(Camera):
    """Frames of a synthetic scene (:func:`polyhop.perception.synthetic.draw_scene`).

    Attributes:
        polygons_px: The drawn obstacles, ``(k, 2)`` float64 pixel ``(u, v)`` vertices each,
            available after :meth:`open` (the ground truth of the fake).
    """

    CONFIG = FakeCameraConfig

    def __init__(self, config: FakeCameraConfig) -> None:
        super().__init__(config)
        self.polygons_px: list[np.ndarray] = []
        self._scene: SyntheticScene | None = None

    def _open(self) -> None:
        from polyhop.perception.synthetic import SyntheticScene

        c = self.config
        scene = self._scene = SyntheticScene.random(
            (c.width_px, c.height_px), c.n_obstacles, seed=c.seed
        )
        self.polygons_px = list(scene.polygons_px)

    def _close(self) -> None:
        self._scene = None

    def _read(self) -> tuple[np.ndarray, float] | None:
        c = self.config
        if c.n_frames and self._index >= c.n_frames:
            self.finished = True
            return None
        assert self._scene is not None  # read() only reads an open camera
        image = self._scene.draw(light_phase=0.05 * self._index)
        return image, self._index / c.fps
