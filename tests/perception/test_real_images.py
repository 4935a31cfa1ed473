"""The real-photograph set (tests/data/real): its labels, the bench's metric, and the default
segmenter's targets on it (issue #17: recall >= 95 %, at most one false positive per image,
median IoU >= 0.85, no detection that is mostly the frame's border)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from polyhop.tools.bench_perception_real import (
    DEFAULT_SET,
    TARGETS,
    LabelError,
    LabelledObject,
    bench_perception_real,
    evaluate,
    format_table,
    iou_matrix,
    load_labels,
    match,
    meets_targets,
    shape_mask,
)

README = DEFAULT_SET / "README.md"


# ------------------------------------------------------------------------------ the set


def test_every_label_file_loads_and_every_object_lies_in_its_image() -> None:
    images = load_labels(DEFAULT_SET)
    assert [i.file for i in images] == ["coins.png", "smarties.png", "stuff.jpg", "propellers.png"]
    assert sum(len(i.objects) for i in images) == 49
    for img in images:
        bgr = img.image()
        assert (bgr.shape[1], bgr.shape[0]) == img.size and bgr.dtype == np.uint8
        masks = img.masks()
        assert masks.shape == (len(img.objects), img.size[1], img.size[0])
        areas = masks.reshape(len(masks), -1).sum(1)
        assert areas.min() >= 300, (img.file, areas.min())  # every object covers real pixels
        # labels are separate objects: no two overlap
        assert (masks.sum(0) > 1).sum() == 0, img.file
        for o in img.objects:
            if o.kind == "ellipse":
                cu, cv = o.params[:2]
            else:
                cu, cv = np.asarray(o.params).mean(axis=0)
            assert 0 <= cu < img.size[0] and 0 <= cv < img.size[1], (img.file, o.name)
        assert img.conditions, img.file


def test_every_photograph_has_its_source_and_licence_written_down_and_is_small() -> None:
    text = README.read_text()
    files = sorted(p.name for p in DEFAULT_SET.iterdir() if p.suffix in (".png", ".jpg"))
    assert files == sorted(i.file for i in load_labels(DEFAULT_SET))
    for name in files:
        row = next((ln for ln in text.splitlines() if ln.startswith(f"| `{name}` | the ")), None)
        assert row is not None, f"{name}: no row in the sources table of {README}"
        licence = row.strip().strip("|").split(" | ")[-1]
        same = re.match(r"as `([^`]+)`", licence)
        assert re.search(r"licen[cs]e|Apache|BSD|copyright", licence, re.I) or (
            same and same.group(1) in files
        ), row
        assert (DEFAULT_SET / name).stat().st_size < 300_000, name


def _write(tmp_path: Path, data: dict, copy: str = "coins.png") -> Path:
    shutil.copy(DEFAULT_SET / copy, tmp_path / copy)
    (tmp_path / "labels.json").write_text(json.dumps(data))
    return tmp_path


def _one(objects: list, size: list | None = None) -> dict:
    return {
        "format": "polyhop-real-labels/1",
        "images": [{"file": "coins.png", "size": size or [384, 303], "objects": objects}],
    }


@pytest.mark.parametrize(
    "objects, size, says",
    [
        ([{"name": "a", "ellipse": [10, 10, 5, 5]}], None, r"ellipse must be \[cu, cv, ru, rv"),
        ([{"name": "a", "ellipse": [10, 10, 0, 5, 0]}], None, "semi-axes must be > 0"),
        ([{"name": "a", "polygon": [[0, 0], [5, 5]]}], None, "3 or more vertices"),
        ([{"name": "a", "ellipse": [400, 10, 5, 5, 0]}], None, "outside the 384x303 image"),
        ([{"name": "a", "polygon": [[500, 0], [600, 0], [600, 50]]}], None, "covers no pixel"),
        ([{"ellipse": [10, 10, 5, 5, 0]}], None, "non-empty 'name'"),
        ([{"name": "a", "circle": [10, 10, 5]}], None, "unknown key"),
        (
            [{"name": "a", "ellipse": [10, 10, 5, 5, 0], "polygon": [[0, 0], [9, 0], [0, 9]]}],
            None,
            "exactly one of",
        ),
        (
            [
                {"name": "a", "ellipse": [10, 10, 5, 5, 0]},
                {"name": "a", "ellipse": [50, 50, 5, 5, 0]},
            ],
            None,
            "duplicate object name",
        ),
        ([], [300, 303], r"size \[300, 303\] but the image is 384x303"),
    ],
)
def test_a_malformed_label_file_is_refused_with_where_and_what(
    tmp_path: Path, objects: list, size: list | None, says: str
) -> None:
    folder = _write(tmp_path, _one(objects, size))
    with pytest.raises(LabelError, match=says) as e:
        load_labels(folder)
    assert "labels.json" in str(e.value) and "coins.png" in str(e.value)


def test_a_missing_file_or_format_is_refused(tmp_path: Path) -> None:
    with pytest.raises(LabelError, match="no such file"):
        load_labels(tmp_path)
    (tmp_path / "labels.json").write_text('{"format": "other", "images": []}')
    with pytest.raises(LabelError, match="'format' must be"):
        load_labels(tmp_path)
    _write(
        tmp_path,
        {
            "format": "polyhop-real-labels/1",
            "images": [{"file": "x.png", "size": [1, 1], "objects": []}],
        },
    )
    with pytest.raises(LabelError, match="x.png: the image is missing"):
        load_labels(tmp_path)


def test_the_mask_rule_is_pixel_centres_inside_the_outline() -> None:
    # a circle of radius 2 about a pixel centre: the 13 pixels within distance 2
    m = shape_mask(LabelledObject("c", "ellipse", (5.0, 5.0, 2.0, 2.0, 0.0)), (11, 11))
    assert m.sum() == 13 and m[5, 3] and m[3, 5] and not m[4, 3]
    # a square from pixel centre 2 to 5 (inclusive edges are ambiguous: keep them off-centre)
    sq = LabelledObject("s", "polygon", ((1.5, 1.5), (5.5, 1.5), (5.5, 4.5), (1.5, 4.5)))
    m = shape_mask(sq, (8, 8))
    assert m.sum() == 4 * 3 and m[2:5, 2:6].all()
    # a turned ellipse: 60 px long along the diagonal, so it reaches (u, v) = (30 ± 21, 30 ± 21)
    e = shape_mask(LabelledObject("e", "ellipse", (30.0, 30.0, 30.0, 3.0, 45.0)), (61, 61))
    assert e[9, 9] and e[51, 51] and not e[9, 51] and not e[51, 9]
    # cut off at the image's edge, not wrapped
    cut = shape_mask(LabelledObject("c", "ellipse", (0.0, 0.0, 10.0, 10.0, 0.0)), (50, 50))
    assert cut[:11, :11].any() and not cut[40:, :].any() and not cut[:, 40:].any()


# ---------------------------------------------------------------------------- the metric


def _disc(size: tuple[int, int], cu: float, cv: float, r: float) -> np.ndarray:
    return shape_mask(LabelledObject("d", "ellipse", (cu, cv, r, r, 0.0)), size)


def test_matching_counts_on_hand_made_masks() -> None:
    size = (100, 60)
    gt = np.stack([_disc(size, 20, 30, 10), _disc(size, 50, 30, 10), _disc(size, 80, 30, 8)])
    dets = np.stack(
        [
            _disc(size, 21, 30, 10),  # the first object, shifted by a pixel
            np.zeros((60, 100), bool),  # (made below: both the 2nd and 3rd objects at once)
            _disc(size, 50, 30, 10) & (np.arange(100)[None, :] < 47),  # a sliver of the 2nd
            np.zeros((60, 100), bool),  # the frame's left edge
        ]
    )
    dets[1] = gt[1] | gt[2]
    dets[3][:, :3] = True
    r = evaluate(gt, dets, ["a", "b", "c"])
    # b|c covers b (IoU 0.62) and c (0.38): it matches b, and c is missed; the sliver of b
    # (0.29) is a false positive, and so is the frame's edge. (An assignment that maximised
    # the summed IoU over every pair would pair b|c with c and the sliver with b, 0.67 > 0.62,
    # and then count no match at all for either.)
    assert (r["labelled"], r["detections"], r["matched"]) == (3, 4, 2)
    assert (r["false_positives"], r["missed"], r["missed_names"]) == (2, 1, ["c"])
    assert r["recall"] == pytest.approx(2 / 3)
    ious = iou_matrix(gt, dets)
    assert r["median_iou"] == pytest.approx(np.median([ious[0, 0], ious[1, 1]]))
    by = {tuple(d["bbox"]): d for d in r["detection_list"]}
    edge = by[(0, 0, 3, 60)]
    assert edge["label"] is None and edge["touches_border"] and edge["border_fraction"] == 1.0
    assert r["fp_touching_border"] == 1 and r["fp_mostly_border"] == 1
    assert [d["label"] for d in r["detection_list"]] == ["a", "b", None, None]


def test_matching_is_one_to_one_and_optimal_not_greedy() -> None:
    # rows are labels: label 0 overlaps detection 0 best (0.80) and detection 1 a little less
    # (0.70), label 1 only detection 0 (0.75). Greedy (best pair first) takes 0-0 and leaves
    # label 1 unmatched; the Hungarian assignment pairs 0-1 and 1-0: two matches.
    iou = np.array([[0.80, 0.70], [0.75, 0.0]])
    pairs = match(iou)
    assert sorted((i, j) for i, j, _ in pairs) == [(0, 1), (1, 0)]
    # pairs below the threshold do not count
    assert match(np.array([[0.49]])) == [] and len(match(np.array([[0.5]]))) == 1
    # no detections: every label missed; no labels: every detection a false positive
    size = (20, 20)
    one = _disc(size, 10, 10, 5)[None]
    r = evaluate(one, np.zeros((0, 20, 20), bool))
    assert (r["matched"], r["missed"], r["false_positives"], r["median_iou"]) == (0, 1, 0, None)
    r = evaluate(np.zeros((0, 20, 20), bool), one)
    assert (r["matched"], r["missed"], r["false_positives"], r["recall"]) == (0, 0, 1, None)


def test_targets_are_checked_in_words() -> None:
    ok = {
        "recall": 0.96,
        "max_false_positives_per_image": 1,
        "median_iou": 0.9,
        "fp_mostly_border": 0,
    }
    assert meets_targets(ok) == []
    bad = dict(ok, recall=0.9, max_false_positives_per_image=2, median_iou=0.8, fp_mostly_border=1)
    miss = meets_targets(bad)
    assert len(miss) == 4 and "recall 90.0 %" in miss[0] and "mostly frame border" in miss[3]
    assert TARGETS == {"recall": 0.95, "max_false_positives_per_image": 1, "median_iou": 0.85}


# --------------------------------------------------------------- the default segmenter


def test_the_default_segmenter_meets_the_targets_on_the_real_photographs() -> None:
    """Accuracy, not speed: the opencv segmenter's default config on every labelled photograph."""
    report = bench_perception_real(["opencv"])
    row = report["segmenters"][0]
    table = format_table(report)
    assert row["recall"] >= TARGETS["recall"], table
    assert row["max_false_positives_per_image"] <= TARGETS["max_false_positives_per_image"], table
    assert row["median_iou"] >= TARGETS["median_iou"], table
    assert row["fp_mostly_border"] == 0, table
    assert row["misses_targets"] == [] and "targets" in table and ": met" in table
    for img in row["images"]:  # and on each photograph on its own
        assert img["median_iou"] >= TARGETS["median_iou"], (img["image"], table)


def test_bench_with_unreadable_weights_fails_instead_of_skipping(tmp_path, capsys) -> None:
    from polyhop.cli import main

    bad = tmp_path / "w.pt"
    bad.write_bytes(b"not a torch file")
    rc = main(
        ["bench", "perception", "--real", "--weights", str(bad), "--segmenters", "promptable",
         "--out", str(tmp_path / "r.json")]
    )  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert f"--weights {bad}" in err, err
    assert (tmp_path / "r.json").is_file()  # the report still says what happened
