"""The optional SAM 2 adapter. Without the `sam2` package the adapter must say how to get it.

Where `sam2` is importable (the `sam2` extra, which `make venv` installs with --no-deps),
test_sam2_video_mode_random_weights builds sam2's smallest shipped model (sam2.1 hiera tiny)
from the package's own config with random weights, saves it as a checkpoint and runs the
adapter's video mode on a short clip: loading, prompting, propagation and mask-to-polygon,
not accuracy (random weights segment nothing in particular). Nothing is downloaded.
The accuracy test on a recording needs a real checkpoint in POLYHOP_SAM2_CHECKPOINT."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from polyhop.perception.errors import SegmenterError
from polyhop.perception.registry import config_from_dict, create
from polyhop.perception.sam2_adapter import INSTALL_HINT, Sam2SegmenterConfig, sam2_available

SAM2_MISSING = pytest.mark.skipif(
    not sam2_available(),
    reason="Meta's `sam2` package is not importable here (the optional `sam2` extra: "
    "SAM2_BUILD_CUDA=0 pip install --no-deps --no-build-isolation 'sam2==1.1.0' hydra-core iopath)",
)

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


@pytest.fixture(scope="module")
def random_tiny_checkpoint(tmp_path_factory) -> Path:
    """sam2.1 hiera tiny from sam2's own config, random weights, saved as sam2 loads it."""
    import torch
    from sam2.build_sam import build_sam2

    torch.manual_seed(0)
    model = build_sam2("configs/sam2.1/sam2.1_hiera_t.yaml", None, device="cpu")
    path = tmp_path_factory.mktemp("sam2") / "sam2.1_hiera_t_random.pt"
    torch.save({"model": model.state_dict()}, path)
    return path


def _clip(path: Path, n: int = 3, size: tuple[int, int] = (160, 120)) -> list[np.ndarray]:
    """A short video of two bright boxes on a dark floor, moving right; its frames (BGR)."""
    import cv2

    w, h = size
    frames = []
    for k in range(n):
        img = np.full((h, w, 3), 40, np.uint8)
        cv2.rectangle(img, (20 + 4 * k, 30), (60 + 4 * k, 70), (220, 220, 220), -1)
        cv2.rectangle(img, (100 + 2 * k, 60), (130 + 2 * k, 100), (60, 200, 240), -1)
        frames.append(img)
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, size)
    for img in frames:
        out.write(img)
    out.release()
    return frames


@SAM2_MISSING
def test_sam2_video_mode_random_weights(random_tiny_checkpoint, tmp_path, monkeypatch) -> None:
    import functools

    import sam2.build_sam

    from polyhop.perception.footprint import pixel_hull
    from polyhop.perception.geometry import area, convex_hull
    from polyhop.perception.segmenter import Prompt

    # sam2's image size 1024 -> 256 (a hydra override of its own config): the same model and
    # code path, 16x fewer pixels, so the CPU run takes seconds instead of minutes
    build = sam2.build_sam.build_sam2_video_predictor
    monkeypatch.setattr(
        sam2.build_sam,
        "build_sam2_video_predictor",
        functools.partial(build, hydra_overrides_extra=["++model.image_size=256"]),
    )
    video = tmp_path / "clip.mkv"
    frames = _clip(video)
    h, w = frames[0].shape[:2]
    cfg = Sam2SegmenterConfig(
        checkpoint=random_tiny_checkpoint,
        model_cfg="configs/sam2.1/sam2.1_hiera_t.yaml",
        mode="video",
        video=video,
        device="cpu",
        min_area_px=1,
    )
    prompts = [Prompt(40.0, 50.0, obj_id=3), Prompt(115.0, 80.0, obj_id=7), Prompt(5.0, 5.0, 0)]
    with create("segmenter", cfg) as seg:
        for k, img in enumerate(frames):
            insts = seg.segment(img, prompts if k == 0 else ())
            # random weights: each prompted object is a mask or cleanly absent, never another id
            assert {i.id for i in insts} <= {3, 7}
            for inst in insts:
                x0, y0, x1, y1 = inst.bbox
                assert 0 <= x0 < x1 <= w and 0 <= y0 < y1 <= h
                assert inst.mask.dtype == bool and inst.mask.shape == (y1 - y0, x1 - x0)
                assert inst.area_px >= 1
                hull = pixel_hull(inst)
                if hull is None:  # a mask too thin for a polygon
                    continue
                assert np.isfinite(hull).all() and hull.shape[1] == 2
                # the pixel squares' corners: pixel centres are integers, the image spans
                # [-0.5, w - 0.5] x [-0.5, h - 0.5]
                assert (hull >= -0.5).all() and (hull <= (w - 0.5, h - 0.5)).all()
                assert abs(area(hull)) > 0 and len(convex_hull(hull)) == len(hull)  # convex
        assert seg._frames is not None and len(list(Path(seg._frames.name).glob("*.jpg"))) == 3
    assert seg._frames is None  # the decoded frames are removed on close


@SAM2_MISSING
@pytest.mark.skipif(
    __import__("importlib").util.find_spec("torchvision") is not None,
    reason="torchvision is installed here",
)
def test_sam2_image_mode_without_torchvision_is_a_clean_error(tmp_path) -> None:
    ckpt = tmp_path / "x.pt"
    ckpt.write_bytes(b"")
    seg = create("segmenter", Sam2SegmenterConfig(checkpoint=ckpt, mode="image", device="cpu"))
    with pytest.raises(SegmenterError, match="torchvision"):
        seg.open()
