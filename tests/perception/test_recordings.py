"""Recorded sim scenes through perception: accuracy on static and moving obstacles under
changing light, the record/replay/detect commands and their errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.cli import main
from polyhop.deploy.perception_service import obstacles_message
from polyhop.perception.camera import Frame
from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
from polyhop.perception.config import load_perception_config
from polyhop.perception.pipeline import Perception
from polyhop.tools.perception_metrics import match_obstacles
from polyhop.tools.record import load_ground_truth


def _evaluate(folder):
    """Every frame of a recording through the default pipeline with the recording's config."""
    cfg = load_perception_config(folder / "perception.yaml")
    truth = load_ground_truth(folder)
    reports = []
    with VideoCamera(VideoCameraConfig(path=folder / "video.mkv")) as cam, Perception(cfg) as per:
        for frame, gt in zip(cam, truth):
            assert frame.t_s == pytest.approx(gt["t_s"])
            res = per.process(frame)
            msg = obstacles_message(res)
            assert msg.t_s == pytest.approx(gt["t_s"]) and msg.source == "perception"
            reports.append(match_obstacles(res.polygons, gt["polygons"]))
    assert len(reports) == len(truth)
    return reports


def _check(reports) -> dict:
    iou = np.concatenate([r.iou for r in reports])
    verr = np.concatenate([r.vertex_error_m for r in reports])
    cerr = np.concatenate([r.centroid_error_m for r in reports])
    assert sum(r.missed for r in reports) == 0
    assert sum(len(r.false_positives) for r in reports) == 0
    assert iou.min() >= 0.9, f"IoU min {iou.min():.3f}"
    assert verr.max() <= 0.02, f"vertex error max {100 * verr.max():.2f} cm"
    assert cerr.max() <= 0.02, f"centroid error max {100 * cerr.max():.2f} cm"
    return {"iou_min": iou.min(), "iou_mean": iou.mean(), "verr_max": verr.max()}


def test_static_recording_meets_accuracy(recording_static) -> None:
    info = json.loads((recording_static / "recording.json").read_text())
    assert info["frames"] == 10 and info["codec"] == "ffv1"
    _check(_evaluate(recording_static))


def test_moving_obstacles_and_changing_light_meet_accuracy(recording_moving) -> None:
    truth = load_ground_truth(recording_moving)
    c = np.array([f["polygons"][0].mean(0) for f in truth])
    assert np.hypot(*(c - c[0]).T).max() > 0.05  # the obstacles really move
    _check(_evaluate(recording_moving))


def test_ids_follow_moving_obstacles(recording_moving) -> None:
    cfg = load_perception_config(recording_moving / "perception.yaml")
    ids_per_frame = []
    with (
        VideoCamera(VideoCameraConfig(path=recording_moving / "video.mkv")) as cam,
        Perception(cfg) as per,
    ):
        for frame in cam:
            ids_per_frame.append(sorted(per.process(frame).ids))
    assert all(ids == ids_per_frame[0] for ids in ids_per_frame)


def test_detect_cli_world_and_pixel(recording_static, tmp_path, capsys) -> None:
    video = recording_static / "video.mkv"
    out = tmp_path / "obs.json"
    rc = main(
        [
            "perception",
            "detect",
            str(video),
            "--calib",
            str(recording_static / "calib.yaml"),
            "--set",
            "geometry.obstacle_min_height_m=0.3",
            "--frame",
            "3",
            "--out",
            str(out),
            "--overlay",
            str(tmp_path / "ov.png"),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    doc = json.loads(out.read_text())
    truth = load_ground_truth(recording_static)[3]["polygons"]
    assert doc["frame"] == "world" and doc["unit"] == "m" and len(doc["obstacles"]) == len(truth)
    assert (tmp_path / "ov.png").stat().st_size > 10_000
    rc = main(["perception", "detect", str(video), "--out", str(tmp_path / "px.json")])
    doc = json.loads((tmp_path / "px.json").read_text())
    assert rc == 0 and doc["frame"] == "pixel" and doc["unit"] == "px"
    assert len(doc["obstacles"]) >= len(truth)  # the markers too: nothing masks them in pixels
    rc = main(["perception", "detect", str(video), "--out", str(out), "--prompt", "9999,10"])
    assert rc == 2 and "outside the 640x480 image" in capsys.readouterr().err
    rc = main(["perception", "detect", str(video), "--out", str(out), "--set", "geometri.x=1"])
    assert rc == 2 and "did you mean 'geometry'" in capsys.readouterr().err


def test_replay_offline_and_its_errors(recording_static, tmp_path, capsys) -> None:
    out = tmp_path / "det.jsonl"
    rc = main(
        [
            "replay",
            str(recording_static / "video.mkv"),
            "--calib",
            str(recording_static / "calib.yaml"),
            "--fast",
            "--no-bus",
            "--out",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert len(rows) == 10 and all(r["frame"] == "world" for r in rows)
    rc = main(
        [
            "replay",
            str(tmp_path / "missing.mkv"),
            "--calib",
            str(recording_static / "calib.yaml"),
            "--no-bus",
            "--out",
            str(out),
        ]
    )
    assert rc == 2 and "missing.mkv' does not exist" in capsys.readouterr().err
    corrupt = tmp_path / "corrupt.mkv"
    corrupt.write_bytes((recording_static / "video.mkv").read_bytes()[:300])
    rc = main(
        [
            "replay",
            str(corrupt),
            "--calib",
            str(recording_static / "calib.yaml"),
            "--no-bus",
            "--out",
            str(out),
        ]
    )
    assert rc == 2 and "corrupt.mkv" in capsys.readouterr().err
    rc = main(
        [
            "replay",
            str(recording_static / "video.mkv"),
            "--calib",
            str(tmp_path / "c.yaml"),
            "--no-bus",
            "--out",
            str(out),
        ]
    )
    assert rc == 2 and "c.yaml' does not exist" in capsys.readouterr().err


def test_record_cli_errors(tmp_path, capsys) -> None:
    rc = main(
        [
            "record",
            "--source",
            "sim",
            "--scenario",
            str(tmp_path / "none.yaml"),
            "--duration",
            "1",
            "--out",
            str(tmp_path / "r"),
        ]
    )
    assert rc == 2 and "none.yaml" in capsys.readouterr().err


def test_frame_of_the_wrong_size_is_refused(recording_static) -> None:
    from polyhop.perception.errors import CalibrationError

    cfg = load_perception_config(recording_static / "perception.yaml")
    with Perception(cfg) as per:
        with pytest.raises(
            CalibrationError, match="frame 0 is 320x240 px but the calibration is for 640x480"
        ):
            per.process(Frame(np.zeros((240, 320, 3), np.uint8), 0.0, 0))
