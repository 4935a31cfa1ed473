"""Is this frame fit to make obstacles from? Camera faults, frame by frame.

:class:`FrameHealth` looks at every frame before it is segmented, on a grey image subsampled by
``stride`` (640x480 at stride 8: 80x60 samples; vectorised numpy, well under a millisecond),
and names what is wrong with it (:data:`FRAME_STATUSES`):

``black``
    at least ``dark_fraction`` of the samples at or below ``dark_level`` (lens cap, lights off,
    a dead sensor).
``saturated``
    at least ``bright_fraction`` of the samples at or above ``bright_level`` (sun on the lens,
    auto-exposure gone).
``frozen``
    the frame differs from the previous one by less than ``frozen_tol`` grey levels on average
    for ``frozen_frames`` frames in a row: a driver that hands out the same buffer again. A real
    sensor's noise alone moves the mean absolute difference by more (about 1-3 levels); a
    rendered or recorded scene that does not move does not, so ``frozen: auto`` checks device
    cameras only (``always``: every source, ``never``: none).
``lighting_change``
    the mean brightness jumped by more than ``lighting_jump`` (relative) from its running mean:
    a light switched on or off, a door opened. The frame and the next ``lighting_hold_frames``
    are held (a background model needs frames to adapt); slow drifts follow the running mean.
``dropped_frames``
    the gap to the previous frame's time is more than ``gap_factor`` times the usual one (the
    median of the last gaps): frames were lost. The frame itself is good and is used.

A frame whose status is not ``ok`` or ``dropped_frames`` must not make obstacles
(:attr:`FrameCheck.usable` false): the service then publishes nothing for it, so the last good
obstacle set ages and the planner, the MPC and control stop on it (docs/perception.md, "Camera
faults"). Faults of the source itself (``disconnected``, ``no_frame``, ``reconnected``) are the
service's, which sees the camera return nothing, and so is ``obstacle_on_robot`` (an obstacle
left over the robot's position after the robot mask: published, and said) and
``goal_blocked`` (one over the planner's goal: the same).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

__all__ = ["FrameHealthConfig", "FrameHealth", "FrameCheck", "FRAME_STATUSES", "USABLE"]

FRAME_STATUSES = (
    "ok",
    "dropped_frames",
    "lighting_change",
    "frozen",
    "saturated",
    "black",
    "no_frame",
    "disconnected",
    "reconnected",
    "obstacle_on_robot",
    "goal_blocked",
)
"""Every camera / perception status; its index is the ``camera_status`` metric's value."""

USABLE = frozenset({"ok", "dropped_frames", "reconnected"})
"""Statuses of a frame that obstacles are made from."""


@dataclass(frozen=True, kw_only=True)
class FrameHealthConfig:
    """``health:`` of the perception config: the frame checks (polyhop.perception.frame_health)."""

    enabled: bool = True  # check every frame before it is segmented
    stride: int = 8  # subsample the frame by this in both axes (640x480 -> 80x60 samples)
    dark_level: float = 16.0  # grey level (0-255) at or below which a sample is dark
    dark_fraction: float = 0.98  # ... this many dark samples: a black frame
    bright_level: float = 250.0  # grey level at or above which a sample is saturated
    bright_fraction: float = 0.9  # ... this many saturated samples: a saturated frame
    # the frozen check: auto = device cameras only (a still rendered/recorded scene repeats)
    frozen: Literal["auto", "always", "never"] = "auto"
    frozen_tol: float = 0.3  # mean absolute difference (grey levels) below which frames repeat
    frozen_frames: int = 5  # ... for this many frames in a row: frozen
    lighting_jump: float = 0.3  # relative jump of the mean brightness: a lighting change
    lighting_hold_frames: int = 5  # frames held after a lighting change
    lighting_smoothing: float = 0.1  # weight of a new frame in the running mean brightness
    gap_factor: float = 2.5  # a frame gap above this x the usual gap: dropped frames

    def __post_init__(self) -> None:
        if self.stride < 1:
            raise ValueError(f"health.stride must be >= 1, got {self.stride!r}")
        for name in ("dark_fraction", "bright_fraction", "lighting_smoothing"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 < v <= 1):
                raise ValueError(f"health.{name} must be in (0, 1], got {v!r}")
        for name in ("dark_level", "bright_level", "frozen_tol", "lighting_jump"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"health.{name} must be finite and >= 0, got {v!r}")
        if self.frozen_frames < 1:
            raise ValueError(f"health.frozen_frames must be >= 1, got {self.frozen_frames!r}")
        if self.lighting_hold_frames < 0:
            raise ValueError(
                f"health.lighting_hold_frames must be >= 0, got {self.lighting_hold_frames!r}"
            )
        if not (math.isfinite(self.gap_factor) and self.gap_factor > 1):
            raise ValueError(f"health.gap_factor must be > 1, got {self.gap_factor!r}")


@dataclass(frozen=True)
class FrameCheck:
    """The verdict on one frame.

    Attributes:
        status: One of :data:`FRAME_STATUSES` (``ok``, ``black``, ...).
        detail: Why, with the numbers, for ``last_error`` and the log.
        dropped: Frames lost before this one (``dropped_frames``; else 0).
        stats: ``mean`` brightness, ``dark`` and ``bright`` fractions, ``diff`` to the previous
            frame (grey levels; NaN for the first).
    """

    status: str
    detail: str = ""
    dropped: int = 0
    stats: dict = field(default_factory=dict)

    @property
    def usable(self) -> bool:
        """Whether obstacles may be made from the frame."""
        return self.status in USABLE


class FrameHealth:
    """The checks of the module docstring, with the history they need (one per camera).

    Args:
        config: The thresholds.
        check_frozen: Whether to run the frozen check (the caller resolves ``frozen: auto``;
            ``None``: ``frozen == "always"``).
    """

    def __init__(self, config: FrameHealthConfig, *, check_frozen: bool | None = None) -> None:
        self.config = config
        self.check_frozen = config.frozen == "always" if check_frozen is None else check_frozen
        self.reset()

    def reset(self) -> None:
        """Forget the history (after a reconnect: a new stream)."""
        self._prev: np.ndarray | None = None
        self._same = 0
        self._mean: float | None = None
        self._hold = 0
        self._t: float | None = None
        self._gaps: deque[float] = deque(maxlen=30)

    def grey(self, image: np.ndarray) -> np.ndarray:
        """The subsampled grey image, float32 (mean of the channels)."""
        s = self.config.stride
        small = np.ascontiguousarray(image[::s, ::s])  # a copy of 1/s^2 of it: fast to sum
        if small.ndim == 3:
            return small.sum(axis=2, dtype=np.uint16).astype(np.float32) * np.float32(
                1.0 / small.shape[2]
            )
        return small.astype(np.float32)

    def check(self, image: np.ndarray, t_s: float | None = None) -> FrameCheck:
        """The verdict on ``image`` (``(H, W, 3)`` or ``(H, W)`` uint8), taken at ``t_s``."""
        c = self.config
        g = self.grey(image)
        n = g.size
        mean = float(g.mean())
        dark = float(np.count_nonzero(g <= c.dark_level)) / n
        bright = float(np.count_nonzero(g >= c.bright_level)) / n
        diff = math.nan
        if self._prev is not None and self._prev.shape == g.shape:
            diff = float(np.abs(g - self._prev).mean())
        self._prev = g
        self._same = self._same + 1 if diff <= c.frozen_tol else 0  # NaN: not the same
        stats = {"mean": mean, "dark": dark, "bright": bright, "diff": diff}
        dropped = self._gap(t_s)

        if dark >= c.dark_fraction:
            return FrameCheck(
                "black",
                f"black frame: {dark:.0%} of it at or below level {c.dark_level:g}",
                stats=stats,
            )
        if bright >= c.bright_fraction:
            return FrameCheck(
                "saturated",
                f"saturated frame: {bright:.0%} of it at or above level {c.bright_level:g}",
                stats=stats,
            )
        if self.check_frozen and self._same >= c.frozen_frames:
            return FrameCheck(
                "frozen",
                f"frozen camera: {self._same} frames in a row within {c.frozen_tol:g} grey "
                f"levels of the previous one (last {diff:.3g})",
                stats=stats,
            )
        lit = self._lighting(mean)
        if lit is not None:
            return FrameCheck("lighting_change", lit, stats=stats)
        if dropped:
            return FrameCheck(
                "dropped_frames",
                f"{dropped} frame(s) dropped before the frame at t={t_s:.3f} s",
                dropped=dropped,
                stats=stats,
            )
        return FrameCheck("ok", stats=stats)

    def _lighting(self, mean: float) -> str | None:
        """A lighting change's detail, or ``None``; keeps the running mean (black and
        saturated frames never reach it)."""
        c = self.config
        if self._mean is None:
            self._mean = mean
            return None
        ref = self._mean
        jump = abs(mean - ref) / max(ref, 1.0)
        if jump > c.lighting_jump:
            self._mean = mean  # the new lighting is the reference from now on
            self._hold = c.lighting_hold_frames
            return (
                f"sudden lighting change: mean brightness {ref:.0f} -> {mean:.0f} "
                f"({jump:.0%} > {c.lighting_jump:.0%})"
            )
        self._mean = ref + c.lighting_smoothing * (mean - ref)
        if self._hold > 0:
            self._hold -= 1
            return f"lighting change: holding {self._hold + 1} more frame(s) while it settles"
        return None

    def _gap(self, t_s: float | None) -> int:
        """Frames lost before one at ``t_s`` (0 without a usual gap yet)."""
        if t_s is None or not math.isfinite(t_s):
            return 0
        prev, self._t = self._t, t_s
        if prev is None:
            return 0
        dt = t_s - prev
        if dt <= 0:  # a clock reset (a looped video): a new baseline
            self._gaps.clear()
            return 0
        lost = 0
        if len(self._gaps) >= 3:
            usual = float(np.median(self._gaps))
            if dt > self.config.gap_factor * usual:
                lost = max(int(round(dt / usual)) - 1, 1)
        if not lost:
            self._gaps.append(dt)
        return lost
