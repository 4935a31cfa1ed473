"""Camera faults injected into a recorded video, in replay mode (issue #17 item 3).

One run of the whole stack on one video that goes through every fault a camera file can carry,
each long enough to have its consequence (10 fps), in an order that keeps the robot from reaching
the goal before the last fault (it drives about 3 s before the black segment ends):

==========  =======  =====================================================================
segment     frames   what perception must do
==========  =======  =====================================================================
goal        40       a dark square drawn over the goal: ``goal_blocked`` (the set is
                     published; the planner answers ``goal_in_collision`` and waits; 4 s,
                     so a slow start of the planner on a loaded machine still sees it)
goal_dim    20       the same with the light down to 60 % at once: ``lighting_change``,
                     the change and 5 frames held, then the new light is accepted
good        10       full light, goal free: ``lighting_change`` again (held 6 frames),
                     then obstacles published and the robot sets off
frozen      40       the same frame again and again: ``frozen`` after 5 (no obstacles)
saturated   15       a white frame: ``saturated``
black       15       a black frame: ``black``
dropped     20       good frames after a 0.5 s gap in the frame clock: ``dropped_frames``
                     (counted; the frame is used)
good2       60       published again; the robot goes on to the goal
==========  =======  =====================================================================

Every good frame carries sensor noise (a real camera's frames never repeat exactly; the frozen
check runs on videos too, ``health.frozen: always``). Frozen, saturated and black are 6.5 s
without a usable frame: the last good set goes stale (2 s) and the MPC answers with a certified
stop (``stop.stale_obstacles``), never an uncertified one; the robot then goes on to the goal
once obstacles are fresh again, without a contact.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.tools.record import RecordOptions, open_writer, record_sim

from .test_stack import SCENARIOS_USED, SMALL, _reached

pytestmark = pytest.mark.slow

FPS = 10.0
GOAL = (3.0, 1.25)  # forest-small's goal
# (name, frames): the video's segments, in order
SEGMENTS = (
    ("goal", 40),
    ("goal_dim", 20),
    ("good", 10),
    ("frozen", 40),
    ("saturated", 15),
    ("black", 15),
    ("dropped", 20),
    ("good2", 60),
)
HOLD = 6  # frames not used at a lighting change: the change and lighting_hold_frames (5)
GAP_S = 0.5  # the frame clock's jump before the "dropped" segment (four frames lost)


def _faulty_video(rec, out):
    """``out/video.mkv`` with ``frames.jsonl`` (the frame clock), ``calib.yaml`` and
    ``perception.yaml`` (the recording's, with the frozen check on). Returns the frame index
    range of each segment."""
    import cv2

    from polyhop.perception.calibration import load_calibration

    out.mkdir()
    cap = cv2.VideoCapture(str(rec / "video.mkv"))
    ok, base = cap.read()
    cap.release()
    assert ok
    (out / "calib.yaml").write_text((rec / "calib.yaml").read_text())
    (out / "perception.yaml").write_text(
        (rec / "perception.yaml").read_text() + "health:\n  frozen: always\n"
    )
    cal = load_calibration(out / "calib.yaml")
    # the goal's square, 0.4 m a side, drawn dark (the floor is light) in the image
    sq = np.array(GOAL) + 0.2 * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    goal_px = np.round(cal.world_to_pixel(sq)).astype(np.int32)
    rng = np.random.default_rng(17)

    def noisy(img):
        return np.clip(img + rng.normal(0.0, 2.0, img.shape), 0, 255).astype(np.uint8)

    h, w = base.shape[:2]
    wr = open_writer(out / "video.mkv", "ffv1", FPS, (w, h))
    times, ranges, t, k = [], {}, 0.0, 0
    frozen = None
    for name, n in SEGMENTS:
        ranges[name] = (k, k + n)
        if name == "dropped":
            t += GAP_S
        for _ in range(n):
            if name in ("goal", "goal_dim"):
                img = noisy(base if name == "goal" else (base * 0.6).astype(np.uint8))
                cv2.fillConvexPoly(img, goal_px, (40, 40, 40))
            elif name == "frozen":
                frozen = noisy(base) if frozen is None else frozen
                img = frozen
            elif name == "saturated":
                img = np.full_like(base, 255)
            elif name == "black":
                img = np.zeros_like(base)
            else:
                img = noisy(base)
            wr.write(img)
            times.append(t)
            t += 1.0 / FPS
            k += 1
    wr.release()
    (out / "frames.jsonl").write_text("".join(json.dumps({"t_s": x}) + "\n" for x in times))
    return ranges


def test_every_camera_fault_has_its_status_and_the_robot_stops_certified(stack, tmp_path) -> None:
    rec = tmp_path / "rec"
    record_sim(
        RecordOptions(
            scenario=SCENARIOS_USED / "forest-small.yaml", out=rec, duration_s=0.2, fps=10.0
        )
    )
    ranges = _faulty_video(rec, tmp_path / "faulty")
    st = stack(
        "forest-small.yaml",
        "--mode",
        "replay",
        "--video",
        str(tmp_path / "faulty" / "video.mkv"),
        "--stop-at-goal",
        *SMALL,
        duration_s=120.0,
    )
    assert st.wait(150) == 0
    s = st.summary()
    _reached(s, list(GOAL), tracking_in_tube=False)  # stops and restarts: not one reference
    pm = json.loads((st.run_dir / "metrics" / "perception.json").read_text())
    assert pm["exit_code"] == 0, pm["last_error"]
    c = pm["counters"]
    for status, at_least in (
        ("goal_blocked", 3),  # once the planner has answered with the goal
        ("frozen", 20),
        ("saturated", 10),
        ("black", 10),
        ("lighting_change", 2),  # down, then up again
    ):
        assert c.get(f"camera.{status}", 0) >= at_least, (status, c)
    assert c.get("camera.dropped_frames", 0) >= 3, c  # the 0.5 s gap: four frames lost
    # no obstacle set from a frame that is not usable: frozen after its fifth copy, white,
    # black, or the dim segment's first frames (the change and its hold)
    n = sum(k for _, k in SEGMENTS)
    bad = set()
    for name, skip in (("frozen", 5), ("saturated", 0), ("black", 0)):
        a, b = ranges[name]
        bad |= set(range(a + skip, b))
    for name in ("goal_dim", "good"):  # each begins with a lighting change
        a, _ = ranges[name]
        bad |= set(range(a, a + HOLD))
    lines = (st.run_dir / "obstacles_perception.jsonl").read_text().splitlines()
    published = {json.loads(x)["index"] % n for x in lines}
    assert published and not published & bad, sorted(published & bad)
    assert published & set(range(*ranges["goal_dim"])), "the dim light was never accepted"
    # the planner saw the blocked goal and said so; the MPC stopped, certified, when the
    # obstacles went stale; and the robot went on to the goal (checked above: no contact)
    planner = json.loads((st.run_dir / "metrics" / "planner.json").read_text())
    assert planner["counters"].get("plans.goal_in_collision", 0) >= 1, planner["counters"]
    mm = json.loads((st.run_dir / "metrics" / "mpc.json").read_text())
    assert mm["counters"].get("stop.stale_obstacles", 0) >= 1, mm["counters"]
    assert mm["counters"].get("stop.uncertified", 0) == 0, mm["counters"]


def test_a_camera_disconnect_and_reconnect_stops_certified_then_goes_on(stack, tmp_path) -> None:
    """The recorded video read as a live device (``camera.type: device`` on the file): its end
    is a lost device — reads fail, after ``max_failures`` (90, 3 s at the service's 30 Hz) the
    device counts as disconnected, and 0.5 s later it is reopened (a reconnect) and its frames
    come again. Each outage is 3.5 s without a frame: the perception status says
    ``disconnected``, the obstacles go stale and the MPC stops, certified; the robot reaches
    the goal over the reconnects without contact."""
    import cv2

    rec = tmp_path / "rec"
    record_sim(
        RecordOptions(
            scenario=SCENARIOS_USED / "forest-small.yaml", out=rec, duration_s=0.2, fps=10.0
        )
    )
    cap = cv2.VideoCapture(str(rec / "video.mkv"))
    ok, base = cap.read()
    cap.release()
    assert ok
    rng = np.random.default_rng(3)
    video = tmp_path / "live.mkv"
    wr = open_writer(video, "ffv1", FPS, (base.shape[1], base.shape[0]))
    for _ in range(30):  # 1 s at the service's 30 Hz; noisy, as a live camera's frames are
        wr.write(np.clip(base + rng.normal(0.0, 2.0, base.shape), 0, 255).astype(np.uint8))
    wr.release()
    camera = f"camera={{type: device, path: '{video}', max_failures: 90, reconnect_s: 0.5}}"
    st = stack(
        "forest-small.yaml",
        "--mode",
        "replay",
        "--video",
        str(video),
        "--calib",
        str(rec / "calib.yaml"),
        "--set",
        f"perception.perception_config={rec / 'perception.yaml'}",
        "--set",
        f'perception.perception_overrides=["{camera}"]',  # after the mode's video camera
        "--stop-at-goal",
        *SMALL,
        duration_s=90.0,
    )
    assert st.wait(120) == 0
    s = st.summary()
    _reached(s, list(GOAL), tracking_in_tube=False)
    pm = json.loads((st.run_dir / "metrics" / "perception.json").read_text())
    c = pm["counters"]
    assert c.get("camera.disconnected", 0) >= 1, c
    assert c.get("camera.reconnected", 0) >= 1, c
    assert c.get("published", 0) >= 30, c  # frames before and after the outages were used
    mm = json.loads((st.run_dir / "metrics" / "mpc.json").read_text())
    assert mm["counters"].get("stop.stale_obstacles", 0) >= 1, mm["counters"]
    assert mm["counters"].get("stop.uncertified", 0) == 0, mm["counters"]
