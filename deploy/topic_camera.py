"""The perception camera that reads the bus: the sim's ``camera`` topic in sim mode.

A camera like those of :mod:`polyhop.perception.cameras` (the perception config's
``camera: {type: topic}``, found through :mod:`polyhop.perception.registry`), but it lives with
the bus it subscribes to: perception itself knows nothing of the bus.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import dataclass
from typing import Literal

import numpy as np

from polyhop.deploy.bus import Inbox
from polyhop.perception.camera import Camera, CameraConfig, as_bgr
from polyhop.perception.errors import CameraError

__all__ = ["TopicCameraConfig", "TopicCamera", "decode_camera_message"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class TopicCameraConfig(CameraConfig):
    """The sim's ``camera`` topic (``polyhop/<robot>/camera``, :class:`Camera` messages)."""

    type: Literal["topic"] = "topic"
    wait_s: float = 0.1  # read() waits at most this long for a new frame (then None)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.wait_s) and self.wait_s >= 0):
            raise ValueError(f"wait_s must be >= 0, got {self.wait_s!r}")


def decode_camera_message(msg) -> np.ndarray:
    """A :class:`~polyhop.deploy.messages.Camera` message as a BGR image.

    Raises:
        CameraError: An encoded frame OpenCV cannot decode.
    """
    import cv2

    if msg.format in ("jpeg", "png"):
        img = cv2.imdecode(np.frombuffer(msg.data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise CameraError(f"cannot decode a {msg.format} camera frame of {len(msg.data)} bytes")
        return img
    img = msg.image()
    if msg.format == "rgb8":
        return cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    return as_bgr(img)


class TopicCamera(Camera):
    """Frames from the bus. A frame that cannot be decoded is counted (``bad``) and skipped.

    Args:
        config: Settings.
        bus: An open :class:`~polyhop.deploy.bus.Bus` (the camera subscribes in ``open``).
        inbox: Optional inbox to subscribe into (default: a private one).
    """

    CONFIG = TopicCameraConfig

    def __init__(self, config: TopicCameraConfig, *, bus=None, inbox=None) -> None:
        super().__init__(config)
        self._bus = bus
        self._inbox = inbox
        self._event = threading.Event()

    def _open(self) -> None:
        if self._bus is None:
            raise CameraError("the topic camera needs a bus (TopicCamera(config, bus=...))")
        if self._inbox is None:
            self._inbox = Inbox("perception-camera")
        self._bus.subscribe(
            self._inbox,
            "camera",
            "camera",
            timeout_s=math.inf,
            on_message=lambda *_: self._event.set(),
        )

    def _close(self) -> None:
        pass

    def _ensure_inbox(self):
        if self._inbox is None:
            self._inbox = Inbox("perception-camera")
            self._inbox.declare(
                "camera", "camera", math.inf, on_message=lambda *_: self._event.set()
            )
        return self._inbox

    def feed(self, payload: bytes) -> None:
        """Hands one encoded message to the camera (what the zenoh callback does; tests)."""
        self._ensure_inbox().feed("camera", payload)

    def _read(self) -> tuple[np.ndarray, float] | None:
        got = self._ensure_inbox().get("camera")
        if not got.new:
            self._event.clear()
            if not self._event.wait(self.config.wait_s):
                return None
            got = self._inbox.get("camera")
            if not got.new:
                return None
        try:
            img = decode_camera_message(got.msg)
        except CameraError as e:
            self.counters["bad"] += 1
            log.warning("%s", e)
            return None
        return img, float(got.msg.t_s)
