"""The optional SAM 2 adapter. Without the `sam2` package the adapter must say how to get it;
the tests that need SAM 2 itself run only where it is importable (and a checkpoint is given in
POLYHOP_SAM2_CHECKPOINT), and are skipped with that reason everywhere else."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from polyhop.perception.errors import SegmenterError
from polyhop.perception.registry import config_from_dict, create
from polyhop.perception.sam2_adapter import INSTALL_HINT, Sam2SegmenterConfig, sam2_available

NEEDS_SAM2 = pytest.mark.skipif(
    not sam2_available() or not os.environ.get("POLYHOP_SAM2_CHECKPOINT"),
    reason="SAM 2 is optional: install Meta's `sam2` package and set POLYHOP_SAM2_CHECKPOINT "
    "(and POLYHOP_SAM2_MODEL_CFG) to run the SAM 2 adapter on a recording",
)


def test_config_is_typed_and_loads_without_sam2() -> None:
    cfg = config_from_dict("segmenter", {"type": "sam2", "checkpoint": "x.pt", "mode": "image"})
    assert isinstance(cfg, Sam2SegmenterConfig) and cfg.checkpoint == Path("x.pt")
    with pytest.raises(ValueError, match="device"):
        Sam2SegmenterConfig(device="tpu")


@pytest.mark.skipif(sam2_available(), reason="sam2 is installed here")
def test_without_sam2_open_says_how_to_install() -> None:
    seg = create("segmenter", Sam2SegmenterConfig(checkpoint=Path("x.pt")))
    with pytest.raises(SegmenterError, match="optional and not installed"):
        seg.open()
    assert "pip install" in INSTALL_HINT


@NEEDS_SAM2
def test_sam2_video_mode_on_a_recording(recording_static) -> None:  # pragma: no cover
    from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
    from polyhop.perception.config import load_perception_config
    from polyhop.perception.pipeline import Perception
    from polyhop.tools.perception_metrics import match_obstacles
    from polyhop.tools.record import load_ground_truth

    truth = load_ground_truth(recording_static)
    cfg = load_perception_config(recording_static / "perception.yaml")
    seg = create(
        "segmenter",
        Sam2SegmenterConfig(
            checkpoint=Path(os.environ["POLYHOP_SAM2_CHECKPOINT"]),
            model_cfg=os.environ.get(
                "POLYHOP_SAM2_MODEL_CFG", "configs/sam2.1/sam2.1_hiera_s.yaml"
            ),
            mode="video",
            video=recording_static / "video.mkv",
        ),
    )
    with (
        VideoCamera(VideoCameraConfig(path=recording_static / "video.mkv")) as cam,
        Perception(cfg, segmenter=seg) as per,
    ):
        first = True
        for frame, gt in zip(cam, truth):
            prompts = None
            if first:
                from polyhop.perception.segmenter import Prompt

                px = [per.calibration.world_to_pixel(p).mean(axis=0) for p in gt["polygons"]]
                prompts = [Prompt(float(u), float(v)) for u, v in px]
                first = False
            res = per.process(frame, prompts)
            rep = match_obstacles(res.polygons, gt["polygons"])
            assert rep.missed == 0 and np.min(rep.iou) >= 0.85
