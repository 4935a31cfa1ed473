"""Errors of the perception package: one base class, one subclass per kind of problem.

Every message quotes the offending argument and its value (a path, a pixel, a marker id), so
that a person reading ``polyhop calibrate: error: ...`` knows what to change.
"""

from __future__ import annotations

__all__ = [
    "PerceptionError",
    "CameraError",
    "CalibrationError",
    "PromptError",
    "SegmenterError",
    "NotOpenError",
]


class PerceptionError(ValueError):
    """Base of every perception error (a ``ValueError``: bad input, not a bug)."""


class CameraError(PerceptionError):
    """A camera source that cannot be opened or read (missing or corrupt video, no device)."""


class CalibrationError(PerceptionError):
    """A calibration that cannot be computed, loaded or trusted (no markers, error too large)."""


class PromptError(PerceptionError):
    """A click prompt that is not usable (outside the image, not finite, bad label)."""


class SegmenterError(PerceptionError):
    """A segmenter that cannot run (missing weights, optional package not installed)."""


class NotOpenError(RuntimeError):
    """A device used before ``open()`` or after ``close()``.

    The message follows the house style: ``"VideoCamera is not open. Call .open() first."``
    """

    def __init__(self, owner: object) -> None:
        name = owner if isinstance(owner, str) else type(owner).__name__
        super().__init__(f"{name} is not open. Call .open() first.")
