"""``sam2``: an adapter to Meta's official SAM 2 for users who install it (optional).

SAM 2 is an optional extra and no weights are downloaded: ``make venv`` installs it (the
``sam2`` extra, then ``SAM2_BUILD_CUDA=0 pip install --no-deps --no-build-isolation sam2``, which
keeps the CPU torch: docs/perception.md) and you point the config at your checkpoint and its
model config::

    segmenter:
      type: sam2
      checkpoint: ~/models/sam2.1_hiera_small.pt
      model_cfg: configs/sam2.1/sam2.1_hiera_s.yaml
      mode: video                 # video: the official video predictor over a file
      video: run/video.mkv        # ... needs the video's path (replay, detect)
      device: cuda

Two modes:

* ``video`` — the paper's setup (one click per obstacle, then SAM 2 follows them): on the first
  frame with prompts the adapter builds the official video predictor
  (``build_sam2_video_predictor``), calls ``init_state`` on the video file, adds each click with
  ``add_new_points_or_box`` at that frame and runs ``propagate_in_video`` once; later frames are
  served from those masklets by frame index. Needs a file (``video``) — the video predictor
  reads the whole video. sam2 itself reads only a folder of JPEG frames or an ``.mp4`` (through
  ``decord``), so the adapter decodes the file with OpenCV into a temporary folder of JPEGs
  (``00000.jpg``, ...) and gives sam2 that folder: ``.mkv`` recordings work, no ``decord``.
* ``image`` — streaming (a live camera): the official image predictor (``build_sam2`` +
  ``SAM2ImagePredictor``) on each frame, each object prompted again at the most interior point
  of its previous mask, like the ``promptable`` segmenter. sam2's image predictor imports
  ``torchvision`` (its transforms), which the video predictor does not.

Without ``sam2`` importable, ``open()`` raises :class:`SegmenterError` saying how to install it;
the tests in ``tests/perception/test_sam2_adapter.py`` are skipped with that reason.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from polyhop.perception.errors import SegmenterError
from polyhop.perception.segmenter import Instance, Prompt, Segmenter, SegmenterConfig

__all__ = ["Sam2SegmenterConfig", "Sam2Segmenter", "sam2_available", "INSTALL_HINT"]

log = logging.getLogger(__name__)

INSTALL_HINT = (
    "the sam2 segmenter needs Meta's `sam2` package, which is optional and not "
    "installed: pip install -e '.[sam2]' then SAM2_BUILD_CUDA=0 pip install --no-deps "
    "--no-build-isolation sam2 (keeps your torch), and give segmenter.checkpoint and "
    "segmenter.model_cfg"
)


def sam2_available() -> bool:
    """Whether ``import sam2`` works here."""
    import importlib.util

    return importlib.util.find_spec("sam2") is not None


@dataclass(frozen=True, kw_only=True)
class Sam2SegmenterConfig(SegmenterConfig):
    """Settings of the SAM 2 adapter (module docstring)."""

    type: Literal["sam2"] = "sam2"
    checkpoint: Path | None = None  # your SAM 2 checkpoint (.pt)
    model_cfg: str = "configs/sam2.1/sam2.1_hiera_s.yaml"  # its model config, as sam2 names it
    mode: Literal["video", "image"] = "video"  # video: official video predictor over a file
    video: Path | None = None  # the video file (mode video)
    device: str = "auto"  # auto (cuda when present) | cpu | cuda
    threshold: float = 0.0  # mask logit threshold
    min_area_px: int = 30  # smaller masks count as lost

    def __post_init__(self) -> None:
        if self.device not in ("auto", "cpu", "cuda"):
            raise ValueError(f"device must be auto, cpu or cuda, got {self.device!r}")


@dataclass
class _Track:
    id: int
    point: tuple[float, float]
    negative: list[tuple[float, float]] = field(default_factory=list)


class Sam2Segmenter(Segmenter):
    """SAM 2 behind the :class:`Segmenter` interface (module docstring)."""

    CONFIG = Sam2SegmenterConfig

    def __init__(self, config: Sam2SegmenterConfig) -> None:
        super().__init__(config)
        # sam2's predictor and its video state (sam2 has no type information), and the torch
        # module: all set by open()
        self._predictor: Any = None
        self._torch: Any = None
        self._device = "cpu"
        self._state: Any = None
        self._frames: Any = None  # tempfile.TemporaryDirectory of the video's JPEG frames
        self._masklets: dict[int, dict[int, np.ndarray]] | None = None
        self._tracks: list[_Track] = []
        self._next_id = 0

    def _open(self) -> None:
        c = self.config
        if not sam2_available():
            raise SegmenterError(INSTALL_HINT)
        if c.checkpoint is None or not Path(c.checkpoint).expanduser().is_file():
            raise SegmenterError(
                f"segmenter.checkpoint {str(c.checkpoint)!r} is not a file: "
                f"download a SAM 2 checkpoint yourself and point to it"
            )
        if c.mode == "video" and (c.video is None or not Path(c.video).is_file()):
            raise SegmenterError(
                f"sam2 mode 'video' needs segmenter.video, the video file "
                f"(got {str(c.video)!r}); use mode 'image' for a live camera"
            )
        import torch

        dev = c.device if c.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
        self._torch, self._device = torch, dev
        ckpt = str(Path(c.checkpoint).expanduser())
        try:
            if c.mode == "video":
                from sam2.build_sam import build_sam2_video_predictor

                self._predictor = build_sam2_video_predictor(c.model_cfg, ckpt, device=dev)
            else:
                from sam2.build_sam import build_sam2
                from sam2.sam2_image_predictor import SAM2ImagePredictor

                self._predictor = SAM2ImagePredictor(build_sam2(c.model_cfg, ckpt, device=dev))
        except Exception as e:
            raise SegmenterError(
                f"cannot build SAM 2 from {ckpt!r} / {c.model_cfg!r}: {e}"
            ) from None
        log.info("sam2: %s mode on %s", c.mode, dev)

    def _close(self) -> None:
        self._predictor = None
        self._state = None
        self._masklets = None
        if self._frames is not None:
            self._frames.cleanup()
            self._frames = None

    def _video_frames(self) -> str:
        """The video as sam2 reads it: a folder of ``00000.jpg``, ... (decoded once, here)."""
        if self._frames is None:
            import tempfile

            import cv2

            d = tempfile.TemporaryDirectory(prefix="polyhop-sam2-")
            cap = cv2.VideoCapture(str(self.config.video))
            n = 0
            try:
                while True:
                    ok, img = cap.read()
                    if not ok:
                        break
                    cv2.imwrite(
                        str(Path(d.name) / f"{n:05d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 95]
                    )
                    n += 1
            finally:
                cap.release()
            if n == 0:
                d.cleanup()
                raise SegmenterError(
                    f"sam2: no frames could be read from {str(self.config.video)!r}"
                )
            self._frames = d
        return str(self._frames.name)

    def reset(self) -> None:
        self._state = None
        self._masklets = None
        self._tracks = []
        self._next_id = 0

    def _segment(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        if self.config.mode == "video":
            return self._segment_video(image, prompts)
        return self._segment_image(image, prompts)

    # -- video: the official video predictor over the file ------------------------------------
    def _segment_video(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        torch = self._torch
        k = self.frame_index
        if prompts:
            p = self._predictor
            with torch.inference_mode(), self._autocast():
                if self._state is None:
                    self._state = p.init_state(video_path=self._video_frames())
                else:
                    p.reset_state(self._state)
                positives = [q for q in prompts if q.label == 1]
                negatives = [(q.u_px, q.v_px) for q in prompts if q.label == 0]
                for q in positives:
                    oid = q.obj_id if q.obj_id is not None else self._new_id()
                    pts = np.array([(q.u_px, q.v_px)] + negatives, np.float32)
                    lab = np.array([1] + [0] * len(negatives), np.int32)
                    p.add_new_points_or_box(
                        self._state, frame_idx=k, obj_id=oid, points=pts, labels=lab
                    )
                masklets: dict[int, dict[int, np.ndarray]] = {}
                for f_idx, obj_ids, logits in p.propagate_in_video(self._state):
                    masklets[int(f_idx)] = {
                        int(o): (logits[i, 0] > self.config.threshold).cpu().numpy()
                        for i, o in enumerate(obj_ids)
                    }
            self._masklets = masklets
        if self._masklets is None:
            return []
        out = []
        for oid, m in self._masklets.get(k, {}).items():
            inst = Instance.from_full_mask(oid, m)
            if inst is not None and inst.area_px >= self.config.min_area_px:
                out.append(inst)
        return out

    # -- image: per frame, re-prompted ---------------------------------------------------------
    def _segment_image(self, image: np.ndarray, prompts: list[Prompt]) -> list[Instance]:
        from polyhop.perception.promptable import interior_point

        torch = self._torch
        negatives = [(q.u_px, q.v_px) for q in prompts if q.label == 0]
        for t in self._tracks:
            t.negative += negatives
        for q in prompts:
            if q.label == 1:
                oid = q.obj_id if q.obj_id is not None else self._new_id()
                self._tracks = [t for t in self._tracks if t.id != oid]
                self._tracks.append(_Track(oid, (q.u_px, q.v_px), list(negatives)))
        if not self._tracks:
            return []
        out, keep = [], []
        with torch.inference_mode(), self._autocast():
            self._predictor.set_image(np.ascontiguousarray(image[:, :, ::-1]))
            for t in self._tracks:
                pts = np.array([t.point] + t.negative, np.float32)
                lab = np.array([1] + [0] * len(t.negative), np.int32)
                masks, scores, _ = self._predictor.predict(
                    point_coords=pts, point_labels=lab, multimask_output=False
                )
                m = np.asarray(masks[0]) > 0.5
                inst = Instance.from_full_mask(t.id, m, float(np.asarray(scores).ravel()[0]))
                if inst is None or inst.area_px < self.config.min_area_px:
                    continue
                u, v = interior_point(inst.mask)
                t.point = (u + inst.bbox[0], v + inst.bbox[1])
                out.append(inst)
                keep.append(t)
        self._tracks = keep
        return out

    def _new_id(self) -> int:
        self._next_id += 1
        return self._next_id - 1

    def _autocast(self):
        import contextlib

        if self._device == "cuda":
            return self._torch.autocast("cuda", dtype=self._torch.bfloat16)
        return contextlib.nullcontext()
