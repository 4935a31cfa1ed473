"""A camera fault injected into a recorded video, in replay mode (issue #17 item 3): the
perception service says so, publishes no obstacles from the bad frames, the last good set goes
stale, and the MPC answers with a certified stop (``stop.stale_obstacles``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.tools.record import RecordOptions, open_writer, record_sim

from .test_stack import SCENARIOS_USED, SMALL

pytestmark = pytest.mark.slow

# frames at 10 fps: 2 s of video, then a 10 s black-out (> the 2 s obstacles timeout, also
# when a loaded machine segments the good frames slower than real time: the black ones are
# read faster, catching up with the video's clock)
GOOD, BLACK = 20, 100


def _blacked_out(rec) -> tuple:
    """``rec/blackout.mkv``: the recording's first GOOD frames, then BLACK black ones (looped by
    replay mode: 2 s good, 10 s black, ...)."""
    import cv2

    cap = cv2.VideoCapture(str(rec / "video.mkv"))
    frames = []
    while len(frames) < GOOD:
        ok, img = cap.read()
        assert ok, "the recording is shorter than expected"
        frames.append(img)
    cap.release()
    h, w = frames[0].shape[:2]
    out = rec / "blackout.mkv"
    wr = open_writer(out, "ffv1", 10.0, (w, h))
    for img in frames + [np.zeros_like(frames[0])] * BLACK:
        wr.write(img)
    wr.release()
    return out


def test_a_black_out_gives_a_status_stale_obstacles_and_a_certified_stop(stack, tmp_path) -> None:
    rec = tmp_path / "rec"
    record_sim(
        RecordOptions(
            scenario=SCENARIOS_USED / "forest-small.yaml", out=rec, duration_s=2.0, fps=10.0
        )
    )
    video = _blacked_out(rec)
    st = stack("forest-small.yaml", "--mode", "replay", "--video", str(video), *SMALL)
    beats = st.heartbeats()
    p = beats.wait(
        "perception",
        90,
        until=lambda s: s.counters.get("camera.black", 0) >= 25,
        proc=st.proc,
    )
    assert p.counters.get("published", 0) >= 5  # the good frames made obstacles
    assert p.health == "degraded" and p.last_error.startswith("camera black:"), p.last_error
    m = beats.wait(
        "mpc", 40, until=lambda s: s.counters.get("stop.stale_obstacles", 0) >= 1, proc=st.proc
    )
    assert m.counters.get("stop.uncertified", 0) == 0, m.counters
    st.stop()
    pm = json.loads((st.run_dir / "metrics" / "perception.json").read_text())
    assert pm["exit_code"] == 0
    assert pm["counters"]["camera.black"] >= 25
    # no obstacle set from a black frame: every published one is a good frame's
    lines = (st.run_dir / "obstacles_perception.jsonl").read_text().splitlines()
    assert lines and all(json.loads(x)["index"] % (GOOD + BLACK) < GOOD for x in lines)
    mm = json.loads((st.run_dir / "metrics" / "mpc.json").read_text())
    assert mm["counters"]["stop.stale_obstacles"] >= 1
    assert mm["counters"].get("stop.uncertified", 0) == 0
