"""Camera faults, frame by frame (polyhop.perception.frame_health): each on synthetic frames,
and none on a good stream; a lost device is reopened with backoff (DeviceCamera)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from polyhop.perception.frame_health import FrameHealth, FrameHealthConfig
from polyhop.perception.synthetic import SyntheticScene

SIZE = (640, 480)


@pytest.fixture(scope="module")
def base() -> np.ndarray:
    return SyntheticScene.random(SIZE, 4, seed=3).draw()


def _noisy(base: np.ndarray, rng, sigma: float = 2.0) -> np.ndarray:
    """``base`` with sensor noise (a real camera's frames never repeat exactly)."""
    return np.clip(base + rng.normal(0.0, sigma, base.shape), 0, 255).astype(np.uint8)


def _stream(h: FrameHealth, frames, t0: float = 0.0, dt: float = 0.1) -> list[str]:
    return [h.check(f, t0 + k * dt).status for k, f in enumerate(frames)]


def test_a_good_noisy_stream_is_ok(base) -> None:
    rng = np.random.default_rng(0)
    h = FrameHealth(FrameHealthConfig(), check_frozen=True)
    assert set(_stream(h, [_noisy(base, rng) for _ in range(30)])) == {"ok"}


def test_frozen_camera_identical_and_near_identical(base) -> None:
    rng = np.random.default_rng(1)
    c = FrameHealthConfig(frozen_frames=5)
    # identical, then near-identical (one level on a few pixels: a compressed stream's jitter,
    # far below sensor noise's ~1.3 levels of mean absolute difference)
    for stuck in (_noisy(base, rng), None):
        h = FrameHealth(c, check_frozen=True)
        good = [_noisy(base, rng) for _ in range(5)]
        img = good[-1]
        if stuck is None:
            same = [
                np.clip(img.astype(int) + (rng.random(img.shape) < 0.15), 0, 255).astype(np.uint8)
                for k in range(8)
            ]
        else:
            same = [stuck] * 8
        s = _stream(h, good + same)
        assert s[:5] == ["ok"] * 5
        assert "frozen" in s and s[-1] == "frozen", s
        assert s.index("frozen") <= 5 + 5
        # a frame with sensor noise again: ok
        assert h.check(_noisy(base, rng), 1.3).status == "ok"


def test_frozen_is_not_checked_for_noiseless_sources_by_default(base) -> None:
    h = FrameHealth(FrameHealthConfig())  # frozen: auto; the caller did not say "device"
    assert set(_stream(h, [base] * 20)) == {"ok"}  # a still rendered scene repeats exactly


def test_black_and_saturated_frames(base) -> None:
    rng = np.random.default_rng(2)
    h = FrameHealth(FrameHealthConfig(), check_frozen=True)
    _stream(h, [_noisy(base, rng) for _ in range(5)])
    black = _noisy(np.zeros_like(base), rng, 3.0)
    check = h.check(black, 0.5)
    assert check.status == "black" and not check.usable and "black" in check.detail
    white = np.full_like(base, 255)
    assert h.check(white, 0.6).status == "saturated"
    # back to the scene: ok (the lighting reference is the one before the fault)
    assert h.check(_noisy(base, rng), 0.7).status == "ok"


def test_sudden_lighting_change_is_held_then_accepted(base) -> None:
    rng = np.random.default_rng(3)
    c = FrameHealthConfig(lighting_hold_frames=3)
    h = FrameHealth(c, check_frozen=True)
    _stream(h, [_noisy(base, rng) for _ in range(5)])
    dim = (base * 0.5).astype(np.uint8)
    s = _stream(h, [_noisy(dim, rng) for _ in range(6)], t0=0.5)
    assert s == ["lighting_change"] * 4 + ["ok", "ok"], s
    # slow drift is no lighting change
    h = FrameHealth(c, check_frozen=True)
    s = _stream(h, [_noisy((base * (1 - 0.02 * k)).astype(np.uint8), rng) for k in range(20)])
    assert set(s) == {"ok"}, s


def test_dropped_frames_are_counted_and_the_frame_used(base) -> None:
    rng = np.random.default_rng(4)
    h = FrameHealth(FrameHealthConfig(), check_frozen=True)
    _stream(h, [_noisy(base, rng) for _ in range(6)])  # t = 0 .. 0.5 at 10 Hz
    check = h.check(_noisy(base, rng), 0.5 + 0.4)  # 3 frames missing
    assert check.status == "dropped_frames" and check.dropped == 3 and check.usable
    assert h.check(_noisy(base, rng), 1.0).status == "ok"
    # a clock that restarts (a looped video) is no gap
    assert h.check(_noisy(base, rng), 0.0).status == "ok"


def test_device_camera_reconnects_with_backoff(monkeypatch) -> None:
    import cv2

    from polyhop.perception.cameras import DeviceCamera, DeviceCameraConfig

    state = {"plugged": True, "opens": 0}

    class Cap:
        def __init__(self, _target):
            state["opens"] += 1
            self.ok = state["plugged"]

        def isOpened(self):
            return self.ok

        def set(self, *a):
            return True

        def read(self):
            if state["plugged"] and self.ok:
                return True, np.zeros((8, 8, 3), np.uint8)
            return False, None

        def release(self):
            self.ok = False

    monkeypatch.setattr(cv2, "VideoCapture", Cap)
    cam = DeviceCamera(DeviceCameraConfig(max_failures=3, reconnect_s=0.05, reconnect_max_s=0.1))
    cam.open()
    assert cam.read() is not None
    state["plugged"] = False
    assert [cam.read() for _ in range(3)] == [None] * 3
    assert not cam.connected and cam.counters["disconnects"] == 1
    opens = state["opens"]
    assert cam.read() is None and state["opens"] == opens  # backoff: no try yet
    time.sleep(0.06)
    assert cam.read() is None and state["opens"] == opens + 1  # tried, still unplugged
    state["plugged"] = True
    time.sleep(0.12)
    assert cam.read() is not None
    assert cam.connected and cam.counters["reconnects"] == 1
    cam.close()


def test_the_service_publishes_nothing_from_a_bad_frame_and_says_why(base, make_profile) -> None:
    """A bad frame gives no obstacle set (the last good one is not re-stamped: it ages out
    downstream), a status (health degraded, last_error ``camera <status>: ...``, the
    ``camera_status`` metric, ``camera.<status>`` counters); a good frame clears it."""
    from types import SimpleNamespace

    from polyhop.deploy.bus import Bus
    from polyhop.deploy.messages import GraphPath, encode
    from polyhop.deploy.perception_service import PerceptionService, PerceptionServiceConfig
    from polyhop.deploy.service import ServiceContext
    from polyhop.perception.camera import Frame
    from polyhop.perception.frame_health import FRAME_STATUSES
    from polyhop.perception.pipeline import PerceptionResult

    rng = np.random.default_rng(6)
    queue: list = []

    class Cam:
        finished = False
        connected = True
        counters: dict = {}

        def read(self):
            return queue.pop(0) if queue else None

    class Pipe:
        def process(self, frame, robot_pose=None):
            sq = np.array([[1.0, 1.0], [1.2, 1.0], [1.2, 1.2], [1.0, 1.2]])
            return PerceptionResult(
                frame.index,
                frame.t_s,
                frame.stamp_ns,
                [1],
                [sq],
                "world",
                [],
                {"total": 1.0},
                SIZE,
            )

    bus = Bus(make_profile(["perception"]), "perception").open()
    try:
        svc = PerceptionService(
            PerceptionServiceConfig(log_obstacles=False, no_frame_s=0.05),
            ServiceContext(name="perception", bus=bus, mode="replay"),
        )
        svc.camera, svc.perception = Cam(), Pipe()
        svc.pcfg = SimpleNamespace(source="perception", camera=SimpleNamespace(type="video"))
        svc.frame_health = FrameHealth(FrameHealthConfig())
        out: list = []
        svc.pub = SimpleNamespace(put=out.append, header=lambda: None)

        def feed(image, k):
            queue.append(Frame(image=image, t_s=0.1 * k, index=k))
            svc.step(0.1 * k)

        for k in range(3):
            feed(_noisy(base, rng), k)
        assert len(out) == 3 and svc.health == "ok" and svc.camera_status == "ok"
        for k in range(3, 6):
            feed(np.zeros_like(base), k)
        assert len(out) == 3, "a black frame made obstacles"
        assert svc.camera_status == "black" and svc.health == "degraded"
        assert svc.last_error.startswith("camera black:")
        assert svc.counters["camera.black"] == 3
        assert svc.metrics["camera_status"] == FRAME_STATUSES.index("black")
        feed(_noisy(base, rng), 6)
        assert len(out) == 4 and svc.health == "ok" and svc.last_error == ""
        # the source gives nothing: no_frame after no_frame_s; a disconnected device says so
        time.sleep(0.06)
        svc.step(0.7)
        assert svc.camera_status == "no_frame" and svc.counters["camera.no_frame"] == 1
        svc.camera.connected = False
        svc.step(0.8)
        assert svc.camera_status == "disconnected" and len(out) == 4
        svc.camera.connected = True
        feed(_noisy(base, rng), 9)  # back: counted, the history forgotten, published
        assert svc.counters["camera.reconnected"] == 1 and len(out) == 5
        assert svc.camera_status == "ok" and svc.health == "ok"
        # an obstacle left over the robot after the mask: published, and said
        svc.mask_robot = True
        svc._robot_pose = lambda frame: (np.array([1.1, 1.1, 0.45]), np.array([1.0, 0, 0, 0]))
        feed(_noisy(base, rng), 10)
        assert len(out) == 6 and svc.camera_status == "obstacle_on_robot"
        assert svc.counters["camera.obstacle_on_robot"] == 1 and svc.health == "degraded"
        svc._robot_pose = lambda frame: (np.array([3.0, 3.0, 0.45]), np.array([1.0, 0, 0, 0]))
        feed(_noisy(base, rng), 11)
        assert svc.camera_status == "ok" and svc.health == "ok"
        # an obstacle on the planner's goal: published, and said
        svc.ctx.bus.subscribe(svc.inbox, "graph_path", GraphPath, timeout_s=math.inf)
        svc._goal_input = True
        gp = GraphPath(plan_id=1, status="no_path", goal_m=np.array([1.1, 1.1, 0.0, 0.0]))
        svc.inbox.feed("graph_path", encode(gp))
        feed(_noisy(base, rng), 12)
        assert len(out) == 8 and svc.camera_status == "goal_blocked"
        assert svc.counters["camera.goal_blocked"] == 1 and "goal" in svc.last_error
        svc.inbox.feed(
            "graph_path",
            encode(GraphPath(plan_id=2, status="no_path", goal_m=np.array([3.0, 3.0, 0, 0]))),
        )
        feed(_noisy(base, rng), 13)
        assert svc.camera_status == "ok" and svc.health == "ok"
    finally:
        bus.close()


def test_the_service_republishes_what_the_camera_sees_scaled_and_rate_limited(
    base, make_profile
) -> None:
    """Every frame, good or bad (a black one is what an operator must see), goes out on
    ``camera`` as JPEG scaled to ``camera_out_width`` with the aspect kept, at most
    ``camera_out_hz``; the frame's own time travels with it."""

    import cv2

    from polyhop.deploy.bus import Bus
    from polyhop.deploy.perception_service import PerceptionService, PerceptionServiceConfig
    from polyhop.deploy.service import ServiceContext
    from polyhop.perception.camera import Frame

    bus = Bus(make_profile(["perception"]), "perception").open()
    svc = PerceptionService(
        PerceptionServiceConfig(camera_out_hz=0.5, camera_out_width=320),
        ServiceContext(name="perception", bus=bus, mode="replay"),
    )
    out: list = []
    svc._camera_pub = bus.publisher("camera")
    svc._camera_pub.put = out.append  # what it would send
    big = cv2.resize(base, (1280, 960))
    svc._publish_frame(Frame(image=big, t_s=1.5, index=0))
    svc._publish_frame(Frame(image=big, t_s=1.6, index=1))  # within 2 s: not again
    assert len(out) == 1 and svc.counters["camera_out.published"] == 1
    (m,) = out
    assert (m.format, m.width, m.height, m.t_s) == ("jpeg", 320, 240, 1.5)
    img = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR)
    ref = cv2.resize(big, (320, 240), interpolation=cv2.INTER_AREA).astype(float)
    assert img.shape == (240, 320, 3) and np.abs(img - ref).mean() < 4.0  # the same picture
    svc._next_camera_out = 0.0
    small = np.zeros((120, 160, 3), np.uint8)  # narrower than the width: as it is; black too
    svc._publish_frame(Frame(image=small, t_s=2.0, index=2))
    bus.close()
    assert (out[-1].width, out[-1].height) == (160, 120)


def test_camera_out_settings_are_checked() -> None:
    from polyhop.deploy.perception_service import PerceptionServiceConfig

    for kw, what in (
        ({"camera_out_hz": -1.0}, "camera_out_hz"),
        ({"camera_out_width": 8}, "camera_out_width"),
        ({"camera_out_quality": 0}, "camera_out_quality"),
    ):
        with pytest.raises(ValueError, match=what):
            PerceptionServiceConfig(**kw)
