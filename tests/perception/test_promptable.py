"""The promptable model: the committed weights on held-out rendered scenes, and the segmenter
interface around it (prompts, ids across frames, automatic prompts, errors)."""

from __future__ import annotations

import numpy as np
import pytest

from polyhop.perception.errors import PromptError, SegmenterError
from polyhop.perception.promptable import (
    DEFAULT_WEIGHTS,
    PromptableSegmenter,
    PromptableSegmenterConfig,
    interior_point,
)
from polyhop.perception.segmenter import Prompt

pytestmark = pytest.mark.skipif(
    not DEFAULT_WEIGHTS.is_file(), reason=f"no committed weights at {DEFAULT_WEIGHTS}"
)


@pytest.fixture(scope="module")
def model():
    with PromptableSegmenter(PromptableSegmenterConfig(device="cpu", auto_prompt="none")) as seg:
        yield seg


def test_committed_weights_are_small() -> None:
    assert DEFAULT_WEIGHTS.stat().st_size < 3_000_000


def test_heldout_rendered_scenes_reach_iou_0_9(model) -> None:
    from polyhop.tools.train import HELDOUT_SEED_BASE, evaluate, render_scenes

    # seeds neither training nor the training report used
    images, labels = render_scenes([HELDOUT_SEED_BASE + 500 + i for i in range(5)])
    ious = evaluate(model, images, labels)
    assert len(ious) >= 25
    assert ious.mean() >= 0.9, f"held-out IoU mean {ious.mean():.3f}, min {ious.min():.3f}"
    assert np.median(ious) >= 0.9


def test_prompts_give_ids_that_follow_objects(model, recording_moving) -> None:
    from polyhop.perception.calibration import load_calibration
    from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
    from polyhop.tools.record import load_ground_truth

    cal = load_calibration(recording_moving / "calib.yaml")
    truth = load_ground_truth(recording_moving)
    model.reset()
    with VideoCamera(VideoCameraConfig(path=recording_moving / "video.mkv")) as cam:
        frames = list(cam)
    # one click per obstacle on the first frame, at the footprint's centre
    clicks = [
        Prompt(*map(float, cal.world_to_pixel(p).mean(axis=0)), obj_id=10 + i)
        for i, p in enumerate(truth[0]["polygons"])
    ]
    first = model.segment(frames[0], clicks)
    assert [d.id for d in first] == [10 + i for i in range(len(clicks))]
    for f in frames[1::3]:
        got = model.segment(f)
        assert [d.id for d in got] == [d.id for d in first]
    with pytest.raises(PromptError, match="outside the 640x480 image"):
        model.segment(frames[0], [Prompt(-5.0, 10.0)])


def test_automatic_prompts_from_the_floor_model(recording_static) -> None:
    from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
    from polyhop.perception.config import load_perception_config
    from polyhop.perception.pipeline import Perception
    from polyhop.tools.perception_metrics import match_obstacles
    from polyhop.tools.record import load_ground_truth

    cfg = load_perception_config(
        recording_static / "perception.yaml",
        overrides=["segmenter={type: promptable, device: cpu}"],
    )
    truth = load_ground_truth(recording_static)
    with (
        VideoCamera(VideoCameraConfig(path=recording_static / "video.mkv")) as cam,
        Perception(cfg) as per,
    ):
        for k, (frame, gt) in enumerate(zip(cam, truth)):
            res = per.process(frame)
            if k in (0, 5):
                rep = match_obstacles(res.polygons, gt["polygons"])
                assert rep.missed == 0 and not rep.false_positives
                assert rep.iou.min() >= 0.85, rep.iou


def test_errors(tmp_path) -> None:
    with pytest.raises(SegmenterError, match="weights .*nope.pt' do not exist"):
        PromptableSegmenter(PromptableSegmenterConfig(weights=tmp_path / "nope.pt")).open()
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(SegmenterError, match="cannot load promptable weights"):
        PromptableSegmenter(PromptableSegmenterConfig(weights=bad)).open()
    import torch

    if not torch.cuda.is_available():
        with pytest.raises(SegmenterError, match="no CUDA device"):
            PromptableSegmenter(PromptableSegmenterConfig(device="cuda")).open()
    m = np.zeros((20, 30), bool)
    m[5:15, 2:12] = True
    assert interior_point(m) in ((6.0, 9.0), (7.0, 9.0), (6.0, 10.0), (7.0, 10.0))


@pytest.mark.skipif("not __import__('torch').cuda.is_available()", reason="no CUDA device here")
def test_runs_on_cuda() -> None:  # pragma: no cover - needs a GPU
    from polyhop.perception.synthetic import SyntheticScene

    scene = SyntheticScene.random((640, 480), 4, seed=1)
    with PromptableSegmenter(PromptableSegmenterConfig(device="cuda", auto_prompt="none")) as seg:
        got = seg.segment(scene.draw(), [Prompt(*p.mean(axis=0)) for p in scene.polygons_px])
        assert seg.device.startswith("cuda") and len(got) == 4


def test_the_committed_weights_find_real_objects_from_one_click_each() -> None:
    # issue #17's target for the learned model off the renderer: recall >= 90 % at IoU >= 0.5
    # on the real photographs of tests/data/real, one click per object at its interior point
    from polyhop.tools.bench_perception_real import bench_perception_real

    row = bench_perception_real(["promptable"])["segmenters"][0]
    assert "skipped" not in row, row
    assert row["recall"] >= 0.9, (row["matched"], row["labelled"], row["false_positives"])
    assert row["median_iou"] >= 0.85, row["median_iou"]


def test_training_runs_end_to_end_and_reports_on_renders_and_real_photographs(tmp_path) -> None:
    import torch

    from polyhop.tools.train import TrainOptions, train

    out = tmp_path / "w.pt"
    r = train(TrainOptions(out=out, scenes=2, heldout=1, steps=3, batch=4, composites=4, threads=2))
    assert out.is_file() and out.with_suffix(".json").is_file()
    assert r["steps"] == 3 and r["composites"] == 4 and r["augment"] is True
    assert 0.0 <= r["heldout_iou_mean"] <= 1.0 and r["heldout_objects"] >= 1
    assert r["real_objects"] == 49 and 0.0 <= r["real_recall"] <= 1.0
    blob = torch.load(out, map_location="cpu", weights_only=True)
    assert blob["train_report"]["real_objects"] == 49 and "state_dict" in blob
    # the weights it wrote load as a segmenter
    with PromptableSegmenter(PromptableSegmenterConfig(weights=out, device="cpu")) as seg:
        assert seg.device == "cpu"


@pytest.mark.parametrize("size", [(1280, 720), (480, 640), (600, 200)])
def test_frames_of_any_shape_are_fitted_not_stretched(model, size) -> None:
    # the frame is scaled to fit the 320 x 240 input with its aspect kept (padded): a disk
    # stays a disk, and each click's mask lands on its own disk at the frame's own resolution
    import cv2

    w, h = size
    img = np.full((h, w, 3), (150, 160, 165), np.uint8)
    r = max(8, min(w, h) // 8)
    centres = [(w // 4, h // 2), (w // 2, h // 3), (3 * w // 4, 2 * h // 3)]
    colours = [(40, 40, 200), (40, 160, 40), (180, 60, 30)]
    for c, col in zip(centres, colours):
        cv2.circle(img, c, r, col, -1, cv2.LINE_AA)
    model.reset()
    logits = model.predict(img, [[Prompt(float(u), float(v), 1)] for u, v in centres])
    assert logits.shape == (3, h, w)
    model.reset()
    insts = model.segment(
        img, [Prompt(float(u), float(v), 1, obj_id=i) for i, (u, v) in enumerate(centres)]
    )
    assert len(insts) == 3
    yy, xx = np.mgrid[0:h, 0:w]
    for d in insts:
        u, v = centres[d.id]
        gt = (xx - u) ** 2 + (yy - v) ** 2 <= r * r
        m = d.full_mask((w, h))
        iou = (m & gt).sum() / max((m | gt).sum(), 1)
        assert iou >= 0.85, (size, (u, v), iou)
