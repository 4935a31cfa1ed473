"""The perception config: strict loading, typed camera/segmenter sections, overrides."""

from __future__ import annotations

from pathlib import Path

import pytest

from polyhop.config import ConfigError
from polyhop.perception.cameras import DeviceCameraConfig, VideoCameraConfig
from polyhop.perception.config import DEFAULT_CONFIG, load_perception_config
from polyhop.perception.opencv_segmenter import OpenCVSegmenterConfig


def test_default_config_loads() -> None:
    cfg = load_perception_config()
    assert isinstance(cfg.camera, DeviceCameraConfig) and cfg.camera.index == 0
    assert isinstance(cfg.segmenter, OpenCVSegmenterConfig)
    assert cfg.calibration is None and cfg.geometry.max_vertices == 16
    assert DEFAULT_CONFIG.is_file()


def test_overrides_retype_sections_and_relative_paths(tmp_path) -> None:
    (tmp_path / "calib.yaml").write_text("x: 1\n")
    f = tmp_path / "p.yaml"
    f.write_text("calibration: calib.yaml\ncamera: {type: video, path: v.mkv}\n")
    cfg = load_perception_config(f, overrides=["segmenter.min_chroma=12", "camera.realtime=true"])
    assert cfg.calibration == tmp_path / "calib.yaml"
    assert isinstance(cfg.camera, VideoCameraConfig) and cfg.camera.realtime
    assert cfg.segmenter.min_chroma == 12.0
    cfg = load_perception_config(f, overrides=["segmenter={type: promptable, device: cpu}"])
    assert cfg.segmenter.type == "promptable" and cfg.segmenter.device == "cpu"


def test_errors_name_the_file_the_path_and_the_closest_key(tmp_path) -> None:
    f = tmp_path / "p.yaml"
    f.write_text("segmenter: {type: opencv, min_chroam: 3}\n")
    with pytest.raises(ConfigError, match=r"p\.yaml.*segmenter\.min_chroam.*segmenter\.min_chroma"):
        load_perception_config(f)
    f.write_text("segmenter: {type: opencvv}\n")
    with pytest.raises(
        ConfigError, match="unknown segmenter type 'opencvv'; did you mean 'opencv'"
    ):
        load_perception_config(f)
    f.write_text("geometry: {max_vertices: 99}\n")
    with pytest.raises(ConfigError, match="max_vertices must be in 3..64"):
        load_perception_config(f)
    with pytest.raises(ConfigError, match="rate_hz must be finite and > 0, got -1"):
        load_perception_config(None, overrides=["rate_hz=-1"])
    with pytest.raises(ConfigError, match="roi_m"):
        load_perception_config(None, overrides=["roi_m=[1, 1, 0, 2]"])
    with pytest.raises(ConfigError, match="cannot read"):
        load_perception_config(Path(tmp_path / "missing.yaml"))
