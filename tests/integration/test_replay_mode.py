"""``polyhop up --mode replay``: a recorded video drives perception, the stack plans on what it
sees, and the MuJoCo robot (the robot end only: no ground-truth obstacles on the bus) tracks it."""

from __future__ import annotations

import json

import pytest

from polyhop.tools.record import RecordOptions, record_sim

from .test_stack import SCENARIOS_USED, SMALL, _check_run_dir, _reached  # noqa: F401

pytestmark = pytest.mark.slow


def test_replayed_video_drives_the_whole_stack(stack, tmp_path) -> None:
    rec = tmp_path / "rec"
    record_sim(
        RecordOptions(
            scenario=SCENARIOS_USED / "forest-small.yaml", out=rec, duration_s=3.0, fps=10.0
        )
    )
    st = stack(
        "forest-small.yaml",
        "--mode",
        "replay",
        "--video",
        str(rec / "video.mkv"),
        "--stop-at-goal",
        *SMALL,
    )
    assert st.wait(150) == 0
    s = _check_run_dir(st)
    assert s["mode"] == "replay"
    _reached(s, [3.0, 1.25])
    m = json.loads((st.run_dir / "metrics" / "perception.json").read_text())
    assert m["exit_code"] == 0, m["last_error"]
    lines = (st.run_dir / "obstacles_perception.jsonl").read_text().splitlines()
    assert len(lines) >= 10 and len(json.loads(lines[-1])["polygons"]) == 5
    # what the camera saw is in the recording, with the obstacles drawn over it
    assert m["counters"].get("camera_out.published", 0) >= 2, m["counters"]
    from rerun.chunk import RrdReader

    chunks = RrdReader(st.run_dir / "recording.rrd").stream().to_chunks()
    rows = {}
    for c in chunks:
        rows[str(c.entity_path)] = rows.get(str(c.entity_path), 0) + c.num_rows
    assert rows.get("/camera/image", 0) >= 2 and rows.get("/camera/obstacles", 0) >= 1, rows
