"""The default segmenter on synthetic overhead photographs (textured floors, uneven light,
shadows, objects close together) and its prompts and ids."""

from __future__ import annotations

import numpy as np
import pytest

from polyhop.perception.errors import NotOpenError, PromptError
from polyhop.perception.footprint import GeometryConfig, instances_to_polygons
from polyhop.perception.opencv_segmenter import OpenCVSegmenter, OpenCVSegmenterConfig
from polyhop.perception.segmenter import Prompt, parse_prompt
from polyhop.perception.synthetic import SyntheticScene
from polyhop.tools.perception_metrics import match_obstacles


@pytest.fixture(scope="module")
def segmenter():
    with OpenCVSegmenter(OpenCVSegmenterConfig()) as seg:
        yield seg


@pytest.mark.parametrize("floor", ["tiles", "wood", "speckle"])
def test_photographs_every_object_found_none_invented(segmenter, floor) -> None:
    ious, errs = [], []
    for seed in range(6):
        scene = SyntheticScene.random(
            (640, 480), 7, seed=100 * seed + len(floor), floor=floor, close_pairs=2
        )
        segmenter.reset()
        _, polys = instances_to_polygons(
            segmenter.segment(scene.draw(0.4 * seed)), None, GeometryConfig()
        )
        rep = match_obstacles(polys, scene.polygons_px)
        assert rep.missed == 0 and not rep.false_positives, (floor, seed, rep.summary())
        ious += list(rep.iou)
        errs += list(rep.vertex_error_m)  # pixels here
    ious, errs = np.array(ious), np.array(errs)
    # pixel-space accuracy of objects 18–55 px in radius: about one pixel
    assert ious.min() >= 0.75 and ious.mean() >= 0.88, (floor, ious.min(), ious.mean())
    assert np.median(errs) <= 2.0 and errs.max() <= 8.0, (floor, np.median(errs), errs.max())


def test_objects_a_few_pixels_apart_stay_separate(segmenter) -> None:
    scene = SyntheticScene.random((640, 480), 6, seed=11, close_pairs=3)
    segmenter.reset()
    inst = segmenter.segment(scene.draw())
    assert len(inst) == len(scene.polygons_px)


def test_ids_are_stable_while_objects_move(segmenter) -> None:
    scene = SyntheticScene.random((640, 480), 5, seed=3, close_pairs=0)
    segmenter.reset()
    history = []
    for k in range(6):
        scene.polygons_px = [
            p + (4.0 * (i % 2), -3.0 * (i % 3 == 0)) for i, p in enumerate(scene.polygons_px)
        ]
        inst = segmenter.segment(scene.draw(0.2 * k))
        by_pos = sorted(inst, key=lambda d: tuple(np.round(d.centroid_px / 80)))
        history.append([d.id for d in by_pos])
    assert all(h == history[0] for h in history) and len(history[0]) == 5


def test_prompts_select_and_exclude_blobs(segmenter) -> None:
    scene = SyntheticScene.random((640, 480), 5, seed=5, close_pairs=0)
    img = scene.draw()
    segmenter.reset()
    c0, c1, c2 = (p.mean(axis=0) for p in scene.polygons_px[:3])
    got = segmenter.segment(img, [Prompt(*c0), Prompt(*c1)])
    assert len(got) == 2
    ids = {d.id for d in got}
    later = segmenter.segment(scene.draw(0.5))  # no new prompt: the selection is kept
    assert {d.id for d in later} == ids
    segmenter.reset()
    got = segmenter.segment(img, [Prompt(*c2, label=0)])
    assert len(got) == 4  # everything but the excluded object
    with pytest.raises(PromptError, match=r"\(700, 20\) px is outside the 640x480 image"):
        segmenter.segment(img, [Prompt(700.0, 20.0)])
    with pytest.raises(PromptError, match="U,V"):
        parse_prompt("12;13")
    assert parse_prompt("10,20,0") == Prompt(10.0, 20.0, 0)


def test_config_validation_and_not_open() -> None:
    with pytest.raises(ValueError, match="dark_ratio"):
        OpenCVSegmenterConfig(dark_ratio=1.2)
    with pytest.raises(ValueError, match="open_px"):
        OpenCVSegmenterConfig(open_px=4)
    with pytest.raises(NotOpenError, match="OpenCVSegmenter is not open"):
        OpenCVSegmenter(OpenCVSegmenterConfig()).segment(np.zeros((48, 64, 3), np.uint8))
