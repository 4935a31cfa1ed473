"""Camera sources behind one interface: video, folder, device, topic, fake; their errors."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from polyhop.deploy.topic_camera import TopicCamera, TopicCameraConfig
from polyhop.perception.camera import FakeCamera, FakeCameraConfig, Frame
from polyhop.perception.cameras import (
    DeviceCamera,
    DeviceCameraConfig,
    FolderCamera,
    FolderCameraConfig,
    VideoCamera,
    VideoCameraConfig,
    camera_for_source,
)
from polyhop.perception.errors import CameraError, NotOpenError
from polyhop.perception.registry import config_from_dict, create, kinds
from polyhop.tools.record import open_writer


def _frames(n=5, size=(64, 48)):
    return [np.full((size[1], size[0], 3), (30 * i) % 250, np.uint8) for i in range(n)]


def test_video_camera_yields_frames_with_timestamps(tmp_path) -> None:
    w = open_writer(tmp_path / "v.mkv", "ffv1", 10.0, (64, 48))
    for f in _frames():
        w.write(f)
    w.release()
    cam = VideoCamera(VideoCameraConfig(path=tmp_path / "v.mkv"))
    with pytest.raises(NotOpenError, match="VideoCamera is not open. Call .open\\(\\) first."):
        cam.read()
    with cam:
        frames = list(cam)
    assert [f.index for f in frames] == [0, 1, 2, 3, 4]
    assert [f.t_s for f in frames] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    assert frames[3].image[0, 0, 0] == 90 and cam.finished
    cam.close()  # idempotent
    # a recording's frames.jsonl next to the video gives the exact times
    (tmp_path / "frames.jsonl").write_text(
        "".join(json.dumps({"t_s": 5 + 0.25 * i}) + "\n" for i in range(5))
    )
    with VideoCamera(VideoCameraConfig(path=tmp_path / "v.mkv")) as cam:
        assert [f.t_s for f in cam] == pytest.approx([5, 5.25, 5.5, 5.75, 6])


def test_missing_and_corrupt_videos_are_clear_errors(tmp_path) -> None:
    with pytest.raises(CameraError, match="video file .*nope.mkv' does not exist"):
        VideoCamera(VideoCameraConfig(path=tmp_path / "nope.mkv")).open()
    bad = tmp_path / "bad.mkv"
    bad.write_bytes(b"\x1aE\xdf\xa3 not really a video " * 50)
    with pytest.raises(CameraError, match="bad.mkv"):
        VideoCamera(VideoCameraConfig(path=bad)).open()
    w = open_writer(tmp_path / "ok.mkv", "ffv1", 10.0, (64, 48))
    for f in _frames(20):
        w.write(f)
    w.release()
    data = (tmp_path / "ok.mkv").read_bytes()
    (tmp_path / "cut.mkv").write_bytes(data[:200])  # truncated inside the header
    with pytest.raises(CameraError, match="cut.mkv"):
        VideoCamera(VideoCameraConfig(path=tmp_path / "cut.mkv")).open()
    with pytest.raises(CameraError, match="unknown codec"):
        open_writer(tmp_path / "x.mp4", "h264", 10.0, (64, 48))


def test_folder_camera_and_source_detection(tmp_path) -> None:
    for i, f in enumerate(_frames(3)):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), f)
    (tmp_path / "notes.txt").write_text("not an image")
    with FolderCamera(FolderCameraConfig(path=tmp_path, fps=4.0)) as cam:
        frames = list(cam)
    assert len(frames) == 3 and [f.t_s for f in frames] == [0.0, 0.25, 0.5]
    single = camera_for_source(tmp_path / "f001.png")
    with single:
        assert single.read().image[0, 0, 0] == 30 and single.read() is None
    assert isinstance(camera_for_source("3"), DeviceCamera)
    with pytest.raises(CameraError, match="does not exist"):
        camera_for_source(tmp_path / "gone.mkv")
    with pytest.raises(CameraError, match="has no images"):
        FolderCamera(FolderCameraConfig(path=tmp_path, pattern="*.jpg")).open()
    with pytest.raises(CameraError, match="does not exist"):
        FolderCamera(FolderCameraConfig(path=tmp_path / "none")).open()


def test_device_camera_that_does_not_exist() -> None:
    cam = DeviceCamera(DeviceCameraConfig(path="/dev/video-polyhop-none"))
    with pytest.raises(CameraError, match="cannot open camera device path"):
        cam.open()
    cam.close()


def test_topic_camera_decodes_sim_frames_and_counts_bad_ones() -> None:
    from polyhop.deploy.messages import Camera as CameraMsg
    from polyhop.deploy.messages import encode

    img = np.zeros((48, 64, 3), np.uint8)
    img[:, :32] = (10, 20, 200)  # BGR
    cam = TopicCamera(TopicCameraConfig(wait_s=0.01))
    cam._is_open = True  # no bus: frames are fed by hand (what the zenoh callback does)
    assert cam.read() is None
    rgb = np.ascontiguousarray(img[:, :, ::-1])
    cam.feed(encode(CameraMsg(format="rgb8", width=64, height=48, data=rgb.tobytes(), t_s=1.5)))
    f = cam.read()
    assert f.t_s == 1.5 and tuple(f.image[0, 0]) == (10, 20, 200)
    ok, png = cv2.imencode(".png", img)
    cam.feed(encode(CameraMsg(format="png", width=64, height=48, data=png.tobytes(), t_s=1.6)))
    assert cam.read().t_s == 1.6
    cam.feed(encode(CameraMsg(format="jpeg", width=64, height=48, data=b"garbage", t_s=1.7)))
    assert cam.read() is None and cam.counters["bad"] == 1
    with pytest.raises(CameraError, match="needs a bus"):
        TopicCamera(TopicCameraConfig()).open()


def test_registry_and_fake_camera() -> None:
    assert kinds("camera") == ["device", "fake", "folder", "topic", "video"]
    cfg = config_from_dict("camera", {"type": "fake", "n_frames": 3, "n_obstacles": 2})
    with create("camera", cfg) as cam:
        assert isinstance(cam, FakeCamera) and len(cam.polygons_px) == 2
        frames = list(cam)
    assert len(frames) == 3 and isinstance(frames[0], Frame) and frames[0].size == (640, 480)
    from polyhop.config import ConfigError

    with pytest.raises(ConfigError, match="unknown camera type 'vidoe'; did you mean 'video'"):
        config_from_dict("camera", {"type": "vidoe"}, path="camera")
    with pytest.raises(ConfigError, match="camera.fsp"):
        config_from_dict("camera", {"type": "video", "fsp": 3}, path="camera")
    with pytest.raises(ValueError, match="fps"):
        FakeCameraConfig(fps=0)
