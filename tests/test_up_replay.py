"""``polyhop up --mode replay``: the settings the mode makes and how the user's --set edits
combine with them (the user's win; a perception_overrides list is appended, not replaced)."""

from __future__ import annotations

import argparse
import json

import pytest

from polyhop.commands.up import _replay_overrides
from polyhop.perception.config import load_perception_config

KEY = "perception.perception_overrides="


def _args(tmp_path, *overrides: str) -> argparse.Namespace:
    (tmp_path / "v.mkv").write_bytes(b"")
    (tmp_path / "calib.yaml").write_text("")
    return argparse.Namespace(video=tmp_path / "v.mkv", calib=None, overrides=list(overrides))


def _edits(out: list[str]) -> list[str]:
    (line,) = [o for o in out if o.startswith(KEY)]
    return json.loads(line[len(KEY) :])


def test_the_mode_points_perception_at_the_video(tmp_path) -> None:
    out = _replay_overrides(_args(tmp_path, "planner.rate_hz=5"))
    edits = _edits(out)
    assert out[-1] == "planner.rate_hz=5"  # the user's other edits come after the mode's
    cfg = load_perception_config(None, overrides=edits)
    assert cfg.camera.type == "video" and str(cfg.camera.path) == str(tmp_path / "v.mkv")
    assert cfg.camera.realtime and cfg.camera.loop


def test_a_user_list_is_appended_and_its_edits_win(tmp_path) -> None:
    out = _replay_overrides(_args(tmp_path, KEY + '["segmenter.type=promptable"]'))
    cfg = load_perception_config(None, overrides=_edits(out))
    assert cfg.camera.type == "video" and cfg.segmenter.type == "promptable"  # video kept
    cam = f"camera={{type: device, path: '{tmp_path / 'v.mkv'}', max_failures: 90}}"
    out = _replay_overrides(_args(tmp_path, KEY + json.dumps([cam])))
    cfg = load_perception_config(None, overrides=_edits(out))
    assert cfg.camera.type == "device" and cfg.camera.max_failures == 90  # replaced


@pytest.mark.parametrize(
    "value, match",
    [('{"a": 1}', "list of KEY=VALUE strings"), ("[1, 2]", "list of KEY=VALUE"), ("[a", "YAML")],
)
def test_a_bad_user_list_is_a_clear_error(tmp_path, value, match) -> None:
    with pytest.raises(ValueError, match=match):
        _replay_overrides(_args(tmp_path, KEY + value))


def test_missing_files_are_named(tmp_path) -> None:
    a = argparse.Namespace(video=tmp_path / "nope.mkv", calib=None, overrides=[])
    with pytest.raises(ValueError, match="--video .*nope.mkv: no such file"):
        _replay_overrides(a)
    a = argparse.Namespace(video=None, calib=None, overrides=[])
    with pytest.raises(ValueError, match="needs --video"):
        _replay_overrides(a)
