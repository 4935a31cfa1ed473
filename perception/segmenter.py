"""The segmenter interface: frame + optional click prompts → instance masks with stable ids.

A :class:`Segmenter` (``opencv`` | ``promptable`` | ``sam2`` | ``fake``) is constructed from its
typed config without touching files or models; :meth:`Segmenter.open` loads what it needs
(weights, the optional ``sam2`` package), :meth:`Segmenter.close` is idempotent, and both work as
a context manager. :meth:`Segmenter.segment` takes one :class:`~polyhop.perception.camera.Frame`
(or a BGR image) and, optionally, new :class:`Prompt` clicks made on that frame, and returns
:class:`Instance` masks whose ``id`` stays the same for the same object from frame to frame.

Prompts: a positive click (``label=1``) selects the object under it; a negative one (``0``)
excludes the object under it. Once a segmenter has received positive prompts it is in
*prompted* mode: only the selected objects are reported, on that frame and the following ones,
until :meth:`Segmenter.reset`. A click outside the image is a :class:`PromptError`.
"""

from __future__ import annotations

import abc
import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from polyhop.perception.camera import Frame, as_bgr
from polyhop.perception.errors import NotOpenError, PromptError

__all__ = [
    "Prompt",
    "Instance",
    "Segmenter",
    "SegmenterConfig",
    "FakeSegmenterConfig",
    "FakeSegmenter",
    "check_prompts",
    "parse_prompt",
]


@dataclass(frozen=True)
class Prompt:
    """A click on the image.

    Attributes:
        u_px: Column of the click, pixels (0 = centre of the left column).
        v_px: Row of the click, pixels (0 = centre of the top row).
        label: 1 = this is an obstacle, 0 = this is not.
        obj_id: Id to give the selected object (``None``: the segmenter chooses).
    """

    u_px: float
    v_px: float
    label: int = 1
    obj_id: int | None = None


def parse_prompt(text: str) -> Prompt:
    """Parses ``"U,V"`` or ``"U,V,LABEL"`` (pixels) as given on the command line.

    Raises:
        PromptError: Not two or three numbers, or a label other than 0/1.
    """
    parts = [p.strip() for p in str(text).split(",")]
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        raise PromptError(f"prompt {text!r} must be 'U,V' or 'U,V,LABEL' in pixels") from None
    if len(nums) not in (2, 3):
        raise PromptError(f"prompt {text!r} must be 'U,V' or 'U,V,LABEL' in pixels")
    label = int(nums[2]) if len(nums) == 3 else 1
    if len(nums) == 3 and nums[2] not in (0.0, 1.0):
        raise PromptError(f"prompt {text!r}: label must be 1 (obstacle) or 0 (not), got {parts[2]}")
    return Prompt(nums[0], nums[1], label)


def check_prompts(prompts: Sequence[Prompt], size: tuple[int, int]) -> list[Prompt]:
    """Validates prompts against an image of ``size = (width, height)`` pixels.

    Raises:
        PromptError: A coordinate that is not finite or lies outside the image (the message
            quotes the prompt and the image size), or a label other than 0/1.
    """
    w, h = size
    out = []
    for i, p in enumerate(prompts):
        if not isinstance(p, Prompt):
            raise PromptError(f"prompts[{i}] must be a Prompt, got {p!r}")
        if not (math.isfinite(p.u_px) and math.isfinite(p.v_px)):
            raise PromptError(f"prompts[{i}] = ({p.u_px}, {p.v_px}) is not finite")
        if not (-0.5 <= p.u_px < w - 0.5 and -0.5 <= p.v_px < h - 0.5):
            raise PromptError(
                f"prompts[{i}] = ({p.u_px:g}, {p.v_px:g}) px is outside the "
                f"{w}x{h} image (u in [0, {w - 1}], v in [0, {h - 1}])"
            )
        if p.label not in (0, 1):
            raise PromptError(f"prompts[{i}].label must be 1 or 0, got {p.label!r}")
        out.append(p)
    return out


@dataclass(frozen=True, eq=False)
class Instance:
    """One segmented object in one frame.

    Attributes:
        id: Stable id of the object across frames (>= 0).
        mask: ``(h, w)`` bool crop of the object's pixels; the crop's top-left pixel is
            ``(x0, y0)`` of ``bbox``.
        bbox: ``(x0, y0, x1, y1)`` int pixel box, ``x1``/``y1`` exclusive, image frame.
        score: Confidence in ``[0, 1]`` (1 for the rule-based opencv segmenter).
    """

    id: int
    mask: np.ndarray
    bbox: tuple[int, int, int, int]
    score: float = 1.0

    @functools.cached_property
    def area_px(self) -> int:
        return int(np.count_nonzero(self.mask))

    @functools.cached_property
    def centroid_px(self) -> np.ndarray:
        """``(2,)`` float64 mean pixel ``(u, v)`` of the mask."""
        import cv2

        m = cv2.moments(self.mask.view(np.uint8), binaryImage=True)
        if m["m00"] == 0:
            return np.array([np.nan, np.nan])
        return np.array([m["m10"] / m["m00"] + self.bbox[0], m["m01"] / m["m00"] + self.bbox[1]])

    def full_mask(self, size: tuple[int, int]) -> np.ndarray:
        """``(H, W)`` bool mask in an image of ``size = (width, height)``."""
        out = np.zeros((size[1], size[0]), dtype=bool)
        x0, y0, x1, y1 = self.bbox
        out[y0:y1, x0:x1] = self.mask
        return out

    @classmethod
    def from_full_mask(cls, obj_id: int, mask: np.ndarray, score: float = 1.0) -> "Instance | None":
        """Crops an ``(H, W)`` bool mask to its bounding box; ``None`` if it is empty."""
        rows = np.flatnonzero(mask.any(axis=1))
        if rows.size == 0:
            return None
        cols = np.flatnonzero(mask.any(axis=0))
        y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        return cls(obj_id, np.ascontiguousarray(mask[y0:y1, x0:x1]), (x0, y0, x1, y1), score)


@dataclass(frozen=True, kw_only=True)
class SegmenterConfig:
    """Fields every segmenter config has (implementations subclass this)."""

    type: str = ""  # registry key: opencv | promptable | sam2 | fake


class Segmenter(abc.ABC):
    """Abstract segmenter; see the module docstring."""

    CONFIG: ClassVar[type] = SegmenterConfig

    def __init__(self, config: Any) -> None:
        self.config = config
        self._is_open = False
        self.frame_index = -1  # index of the frame being segmented (Frame.index, else a count)

    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> "Segmenter":
        """Loads models or packages (idempotent); :class:`SegmenterError` if it cannot."""
        if not self._is_open:
            self._open()
            self._is_open = True
        return self

    def close(self) -> None:
        """Frees them (idempotent)."""
        if self._is_open:
            self._is_open = False
            self._close()

    def __enter__(self) -> "Segmenter":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def segment(self, frame: Frame | np.ndarray, prompts: Sequence[Prompt] = ()) -> list[Instance]:
        """Instance masks of one frame.

        Args:
            frame: A :class:`Frame` or a ``(H, W, 3)`` uint8 BGR image.
            prompts: New clicks made on this frame (see the module docstring).

        Returns:
            Instances with stable ids, sorted by id.

        Raises:
            NotOpenError: Before :meth:`open`.
            PromptError: A prompt outside the image.
        """
        if not self._is_open:
            raise NotOpenError(self)
        image = frame.image if isinstance(frame, Frame) else as_bgr(frame)
        self.frame_index = frame.index if isinstance(frame, Frame) else self.frame_index + 1
        prompts = check_prompts(list(prompts), (image.shape[1], image.shape[0]))
        return sorted(self._segment(image, prompts), key=lambda inst: inst.id)

    def reset(self) -> None:
        """Forgets tracks and prompts (a new video)."""

    @abc.abstractmethod
    def _open(self) -> None: ...

    def _close(self) -> None:
        """Default: nothing to free."""

    @abc.abstractmethod
    def _segment(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]: ...


@dataclass(frozen=True, kw_only=True)
class FakeSegmenterConfig(SegmenterConfig):
    """Reports fixed pixel polygons as instances (tests of the pipeline without vision)."""

    type: Literal["fake"] = "fake"
    polygons_px: tuple[tuple[tuple[float, float], ...], ...] = ()  # (u, v) vertices each


class FakeSegmenter(Segmenter):
    """Rasterises ``config.polygons_px`` on every frame; ids are the polygon indices."""

    CONFIG = FakeSegmenterConfig

    def _open(self) -> None:
        pass

    def _segment(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        import cv2

        out = []
        for i, poly in enumerate(self.config.polygons_px):
            mask = np.zeros(image.shape[:2], np.uint8)
            cv2.fillPoly(
                mask,
                [np.round(np.asarray(poly) * 16).astype(np.int32)],
                1,
                lineType=cv2.LINE_8,
                shift=4,
            )
            inst = Instance.from_full_mask(i, mask.astype(bool))
            if inst is not None:
                out.append(inst)
        return out
