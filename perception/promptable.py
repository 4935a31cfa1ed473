"""``promptable``: polyhop's own small SAM-style model as a segmenter (CPU, CUDA when present).

The network (:mod:`polyhop.perception.promptable_model`) takes the frame scaled to fit its
``320 × 240`` input with the aspect ratio kept (half resolution for a 640×480 camera; other
shapes padded, never stretched) and one set of clicks per object, and returns each object's
mask logits; the masks are brought back to full resolution and their edges re-decided by colour
mix (the same sub-pixel edge step as the opencv segmenter) — a cheap, prompt-free post-process
that the network would need four times the pixels to match.

Video: each object keeps its id; on the next frame it is prompted again with the most interior
point of its previous mask (the distance-transform maximum), so a slowly moving object is
followed without new clicks. Objects come from the user's clicks (``segment(frame, prompts)``,
a positive click per object, negatives to exclude) or, when no click has been given and
``auto_prompt`` is ``"opencv"``, from the floor-model segmenter's blobs (a prompt at each new
blob's interior point) — a detector proposing, the promptable model delineating.

Weights: ``perception/weights/promptable.pt`` (trained by ``polyhop perception train`` on
rendered sim scenes and composites over real-texture floors, through a camera model; a few
hundred kB). A missing or unreadable weights file is a
:class:`SegmenterError` at ``open()``; torch is imported only then.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from polyhop.perception.errors import NotOpenError, SegmenterError
from polyhop.perception.segmenter import Instance, Prompt, Segmenter, SegmenterConfig
from polyhop.resources import package_file

if TYPE_CHECKING:
    import torch

    from polyhop.perception.promptable_model import PromptableNet

__all__ = ["PromptableSegmenterConfig", "PromptableSegmenter", "DEFAULT_WEIGHTS", "interior_point"]

log = logging.getLogger(__name__)

DEFAULT_WEIGHTS = package_file("polyhop.perception", "weights", "promptable.pt")  # package data


@dataclass(frozen=True, kw_only=True)
class PromptableSegmenterConfig(SegmenterConfig):
    """Settings of the promptable segmenter."""

    type: Literal["promptable"] = "promptable"
    weights: Path | None = None  # weights file (None: perception/weights/promptable.pt)
    device: str = "auto"  # auto (cuda when present) | cpu | cuda
    threads: int = 2  # torch CPU threads
    threshold: float = 0.0  # logit threshold of a mask pixel
    refine_edges: bool = True  # re-decide edge pixels by colour mix at full resolution
    auto_prompt: Literal["opencv", "none"] = "opencv"  # where objects come from without clicks
    min_area_px: int = 30  # smaller masks count as lost
    max_missed: int = 5  # frames an object survives without a mask

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")
        if self.threads < 1:
            raise ValueError(f"threads must be >= 1, got {self.threads!r}")


def interior_point(mask: np.ndarray) -> tuple[float, float]:
    """``(u, v)`` of the pixel of ``mask (h, w) bool`` farthest from its edge."""
    import cv2

    d = cv2.distanceTransform(np.pad(mask.astype(np.uint8), 1), cv2.DIST_L2, 3)
    v, u = np.unravel_index(int(np.argmax(d)), d.shape)
    return float(u - 1), float(v - 1)


@dataclass
class _Object:
    id: int
    positive: list[tuple[float, float]]
    negative: list[tuple[float, float]] = field(default_factory=list)
    missed: int = 0


class PromptableSegmenter(Segmenter):
    """The promptable model behind the :class:`Segmenter` interface (module docstring)."""

    CONFIG = PromptableSegmenterConfig

    def __init__(self, config: PromptableSegmenterConfig) -> None:
        super().__init__(config)
        self._net: PromptableNet | None = None
        self._torch: Any = None  # the torch module, imported by open()
        self._device: torch.device | None = None
        self._objects: list[_Object] = []
        self._negative: list[tuple[float, float]] = []
        self._next_id = 0
        self._prompted = False
        self._proposer: Segmenter | None = None
        self.input_size = (320, 240)

    # -- lifecycle ----------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            import torch
        except ImportError as e:  # pragma: no cover - torch is a stack dependency
            raise SegmenterError(f"the promptable segmenter needs torch: {e}") from None
        from polyhop.perception.promptable_model import PromptableNet

        c = self.config
        path = Path(c.weights) if c.weights is not None else DEFAULT_WEIGHTS
        if not path.is_file():
            raise SegmenterError(
                f"promptable weights {str(path)!r} do not exist (train them with "
                f"`polyhop perception train --out {path}`)"
            )
        try:
            blob = torch.load(path, map_location="cpu", weights_only=True)
            net = PromptableNet(**blob["model_config"])
            net.load_state_dict(blob["state_dict"])
        except Exception as e:
            raise SegmenterError(f"cannot load promptable weights {str(path)!r}: {e}") from None
        want = c.device
        if want == "auto":
            want = "cuda" if torch.cuda.is_available() else "cpu"
        if want == "cuda" and not torch.cuda.is_available():
            raise SegmenterError("device 'cuda' requested but torch sees no CUDA device")
        if want == "cpu":
            torch.set_num_threads(c.threads)
        self._device = torch.device(want)
        net.to(self._device).eval()  # (both in place)
        self._net = net
        self._torch = torch
        self.input_size = tuple(blob.get("input_size", (320, 240)))
        if c.auto_prompt == "opencv":
            from polyhop.perception.opencv_segmenter import OpenCVSegmenter, OpenCVSegmenterConfig

            self._proposer = OpenCVSegmenter(OpenCVSegmenterConfig()).open()
        log.info("promptable: %s on %s", path.name, self._device)

    def _close(self) -> None:
        self._net = None
        if self._proposer is not None:
            self._proposer.close()
            self._proposer = None

    @property
    def device(self) -> str:
        return str(self._device) if self._device is not None else "unopened"

    def reset(self) -> None:
        self._objects = []
        self._negative = []
        self._next_id = 0
        self._prompted = False
        if self._proposer is not None:
            self._proposer.reset()

    # -- model --------------------------------------------------------------------------------
    def predict(self, image: np.ndarray, prompts: list[list[Prompt]]) -> np.ndarray:
        """Raw model masks, one per prompt set.

        Args:
            image: ``(H, W, 3)`` uint8 BGR frame.
            prompts: Per object, its clicks (pixels of ``image``; label 1/0).

        Returns:
            ``(K, H, W)`` float32 logits at full resolution.
        """
        import cv2

        torch, net = self._torch, self._net
        if net is None:
            raise NotOpenError(self)
        h, w = image.shape[:2]
        iw, ih = self.input_size
        # the frame scaled to fit the input with its aspect kept, the rest padded by repeating
        # its last row and column (letterbox): the network learnt square pixels, and a 16:9
        # or square frame stretched to 4:3 makes every object a third wider or narrower
        scale = min(iw / w, ih / h)
        rw, rh = min(iw, max(1, round(w * scale))), min(ih, max(1, round(h * scale)))
        small = cv2.resize(image, (rw, rh), interpolation=cv2.INTER_AREA)
        if (rw, rh) != (iw, ih):
            small = cv2.copyMakeBorder(small, 0, ih - rh, 0, iw - rw, cv2.BORDER_REPLICATE)
        small = small[:, :, ::-1]
        x = torch.from_numpy(np.ascontiguousarray(small)).to(self._device)
        x = x.permute(2, 0, 1)[None].float() / 255.0
        k = len(prompts)
        if k == 0:
            return np.zeros((0, h, w), np.float32)
        n = max(len(p) for p in prompts)
        pts = np.zeros((k, n, 2), np.float32)
        lab = np.full((k, n), 2, np.int64)
        sx, sy = rw / w, rh / h
        for i, ps in enumerate(prompts):
            for j, p in enumerate(ps):
                pts[i, j] = ((p.u_px + 0.5) * sx - 0.5, (p.v_px + 0.5) * sy - 0.5)
                lab[i, j] = p.label
        with torch.inference_mode():
            feats = net.encode(x)
            logits = net.decode(
                feats,
                torch.from_numpy(pts).to(self._device),
                torch.from_numpy(lab).to(self._device),
                (ih, iw),
            )
            if logits.shape[-2:] != (ih, iw):
                logits = torch.nn.functional.interpolate(
                    logits, size=(ih, iw), mode="bilinear", align_corners=False
                )
            logits = torch.nn.functional.interpolate(
                logits[:, :, :rh, :rw], size=(h, w), mode="bilinear", align_corners=False
            )
        return logits[:, 0].float().cpu().numpy()

    # -- segmenter ----------------------------------------------------------------------------
    def _segment(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        c = self.config
        for p in prompts:
            if p.label == 0:
                self._negative.append((p.u_px, p.v_px))
                for o in self._objects:
                    o.negative.append((p.u_px, p.v_px))
            else:
                oid = p.obj_id if p.obj_id is not None else self._new_id()
                self._next_id = max(self._next_id, oid + 1)
                self._objects = [o for o in self._objects if o.id != oid]
                self._objects.append(_Object(oid, [(p.u_px, p.v_px)], list(self._negative)))
                self._prompted = True
        if not self._prompted and self._proposer is not None:
            self._propose(image)
        if not self._objects:
            return []
        sets = [
            [Prompt(u, v, 1) for u, v in o.positive] + [Prompt(u, v, 0) for u, v in o.negative]
            for o in self._objects
        ]
        logits = self.predict(image, sets)
        out: list[Instance] = []
        keep: list[_Object] = []
        claimed = np.zeros(image.shape[:2], bool)
        for o, lg in zip(self._objects, logits):
            m = _component_at(lg > c.threshold, o.positive[0])
            if m is not None and c.refine_edges:
                from polyhop.perception.opencv_segmenter import _refine_edges

                m = _refine_edges(image, m.astype(np.uint8), 2).astype(bool)
                m = _component_at(m, o.positive[0]) if m.any() else None
            if m is not None:
                m &= ~claimed  # two prompts on one object: the first keeps it
            inst = Instance.from_full_mask(o.id, m) if m is not None else None
            if inst is None or inst.area_px < c.min_area_px:
                o.missed += 1
                if o.missed <= c.max_missed:
                    keep.append(o)
                continue
            claimed |= m
            o.missed = 0
            u, v = interior_point(inst.mask)
            o.positive = [(u + inst.bbox[0], v + inst.bbox[1])]  # next frame's click
            prob = 1.0 / (1.0 + np.exp(-lg[m]))
            out.append(Instance(o.id, inst.mask, inst.bbox, float(prob.mean())))
            keep.append(o)
        self._objects = keep
        return out

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def _propose(self, image: np.ndarray) -> None:
        """New objects at the floor-model blobs not covered by a tracked object."""
        assert self._proposer is not None  # called only with a proposer
        blobs = self._proposer.segment(image)
        for b in blobs:
            u, v = interior_point(b.mask)
            u, v = u + b.bbox[0], v + b.bbox[1]
            near = any(
                math.hypot(u - o.positive[0][0], v - o.positive[0][1])
                < 0.5 * math.sqrt(b.area_px) + 4
                for o in self._objects
            )
            if not near:
                self._objects.append(_Object(self._new_id(), [(u, v)], list(self._negative)))


def _component_at(mask: np.ndarray, point: tuple[float, float]) -> np.ndarray | None:
    """The connected component of ``mask`` under (or nearest to) ``point``."""
    import cv2

    if not mask.any():
        return None
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    h, w = mask.shape
    u = min(max(int(round(point[0])), 0), w - 1)
    v = min(max(int(round(point[1])), 0), h - 1)
    k = lab[v, u]
    if k == 0:
        ys, xs = np.nonzero(lab)
        j = int(np.argmin((xs - u) ** 2 + (ys - v) ** 2))
        k = lab[ys[j], xs[j]]
    return lab == k
