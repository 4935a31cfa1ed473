"""The viz service: what its recording holds (read back from the .rrd) and its live modes.

The service runs alone, as ``polyhop service viz`` builds it (the shipped config, a
:class:`~polyhop.deploy.service.ServiceContext`), over the in-memory bus: this test plays the
other processes and steps it with explicit times. The web viewer (a browser) is
tests/integration/test_web_viewer.py.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")

from rerun.chunk import RrdReader  # noqa: E402

from polyhop.config import ConfigError, load_config  # noqa: E402
from polyhop.deploy.memory_bus import MemoryBus, MemoryNetwork  # noqa: E402
from polyhop.deploy.messages import (  # noqa: E402
    Camera,
    Goal,
    GraphPath,
    Obstacles,
    Reference,
    State,
    Status,
)
from polyhop.deploy.registry import REPO_ROOT  # noqa: E402
from polyhop.deploy.service import ServiceContext  # noqa: E402
from polyhop.deploy.viz_service import VizService, VizServiceConfig  # noqa: E402
from polyhop.planning.scenario import load_scenario  # noqa: E402

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"
SC = load_scenario(SCENARIO)
RUN = 0x5EED_0000_0000_0002
W, H = 64, 48  # camera frames of the test
STATIC_ONCE = (  # what the service logs once, statically
    "/world",
    "/world/workspace",
    "/world/start",
    "/world/robot/model/origin",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Tool:
    """The other processes: publishers with proper headers (seq, stamp, run)."""

    def __init__(self, net: MemoryNetwork) -> None:
        self.bus = net.bus("tool", run_id=RUN)
        self._pubs: dict = {}

    def put(self, msg, sub=None) -> None:
        import dataclasses

        key = (type(msg), sub)
        if key not in self._pubs:
            self._pubs[key] = self.bus.publisher(type(msg), sub)
        pub = self._pubs[key]
        pub.put(dataclasses.replace(msg, header=pub.header()))


def _viz(net, run_dir, *overrides, mode="sim", **ctx) -> VizService:
    cfg = load_config(
        VizServiceConfig,
        REPO_ROOT / "configs" / "services" / "viz.yaml",
        # inputs never go stale within a test, and every message sent is drawn (the messages
        # come faster than the service samples them: test_inputs_are_sampled_before_decoding)
        overrides=["timeout_s=60", "input_sampling=false", *overrides],
    )
    bus = MemoryBus(net, "viz", run_id=RUN).open()
    return VizService(cfg, ServiceContext(name="viz", bus=bus, run_dir=run_dir, mode=mode, **ctx))


def _state(t: float, x: float, *, contact: bool = False, link_ok: bool = True) -> State:
    tilt = 0.1  # about y: the torso leans forward
    q = [np.cos(tilt / 2), 0.0, np.sin(tilt / 2), 0.0]
    return State(
        t_s=t,
        reduced=[x, 1.25, 0.2, 0.0],
        pos_m=[x, 1.25, 0.45],
        quat_wxyz=q,
        vel_mps=[0.2, 0.0, 0.0],
        joint_pos=[0.02],
        joint_vel=[0.0, 0.0, 0.0, 0.0],
        in_contact=contact,
        link_ok=link_ok,
    )


def _path(goal=(1.1, 1.25)) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    states = np.array([[0.5, 1.25, 0, 0], [0.8, 1.25, 0.3, 0], [*goal, 0, 0]], float)
    a, b, T = states[:-1], states[1:], 1.5
    cp = np.stack([a[:, :2], a[:, :2] + a[:, 2:] * T / 3, b[:, :2] - b[:, 2:] * T / 3, b[:, :2]], 1)
    return states, cp, np.full(len(a), T)


def _calibration(tmp_path: Path) -> Path:
    """A top-down camera over the workspace: 64 x 48 px."""
    from polyhop.perception.calibration import Calibration

    x0, y0, x1, y1 = SC.workspace
    sx, sy = (x1 - x0) / W, (y1 - y0) / H  # u right = +x, v down = -y
    Hm = np.array([[sx, 0.0, x0], [0.0, -sy, y1], [0.0, 0.0, 1.0]])
    cal = Calibration(
        world_from_pixel=Hm,
        image_size=(W, H),
        rms_error_px=0.0,
        max_point_error_px=0.0,
        n_points=4,
        method="manual",
    )
    return cal.save(tmp_path / "calib.yaml")


def _chunks(path: Path):
    r = RrdReader(path)
    return r, r.stream().to_chunks()


def _rows(chunks, entity: str, *, static=None) -> int:
    return sum(
        c.num_rows
        for c in chunks
        if str(c.entity_path) == entity and (static is None or c.is_static == static)
    )


def _values(chunks, entity: str, column: str) -> list:
    out = []
    for c in chunks:
        if str(c.entity_path) == entity:
            rb = c.to_record_batch()
            if column in rb.schema.names:
                out += [v for v in rb.column(column).to_pylist() if v is not None]
    return out


def test_recording_holds_the_run_with_its_blueprint_and_logs_changes_only(tmp_path) -> None:
    net = MemoryNetwork()
    tool = _Tool(net)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    cal = _calibration(tmp_path)
    # as the launcher leaves it: the viz finds the scenario on the planner's command line and
    # the calibration on perception's
    (run_dir / "launch.json").write_text(
        json.dumps(
            {
                "mode": "replay",
                "argv": {
                    "planner": ["polyhop", "service", "planner", "--scenario", str(SCENARIO)],
                    "perception": [
                        "polyhop",
                        "service",
                        "perception",
                        "--config",
                        str(REPO_ROOT / "configs" / "services" / "perception.yaml"),
                        "--set",
                        f'perception_overrides=["calibration={cal}"]',
                    ],
                },
            }
        )
    )
    viz = _viz(net, run_dir, mode="replay")
    viz.configure()
    assert viz.world is not None and viz.world["workspace"] == SC.workspace
    assert viz.calibration is not None
    polys = [np.asarray(p, float) for p in SC.obstacles]
    moved = [p + np.array([0.05, 0.0]) if i == 0 else p for i, p in enumerate(polys)]
    states, cp, du = _path()
    frame = np.zeros((H, W, 3), np.uint8)
    frame[:, : W // 2] = (200, 180, 40)
    n = 8
    try:
        tool.put(Status(service="planner", health="ok", rate_hz=9.5), "planner")  # before a state
        viz.step(0.5)
        for i in range(n):
            # the obstacle source republishes the same set at 10 Hz, then one moves (step 5)
            tool.put(Obstacles.from_polygons(moved if i >= 5 else polys, source="test"))
            tool.put(_state(0.1 * i, 0.5 + 0.02 * i, contact=i % 2 == 0, link_ok=i != 6))
            if i >= 1:  # the first path after the first state: the scenario's goal before it
                tool.put(
                    GraphPath(
                        plan_id=1,
                        status="ok",
                        nodes=states,
                        control_points_m=cp,
                        durations_s=du,
                        goal_m=states[-1],
                    )
                )
            tool.put(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=du))
            tool.put(
                Status(
                    service="mpc",
                    health="ok",
                    rate_hz=99.0,
                    counters={"reference.ok": 10 * (i // 3), "tube_exits": 0},
                    metrics={"latency_ms_p50": 3.0},
                ),
                "mpc",
            )
            tool.put(Camera(format="rgb8", width=W, height=H, data=frame.tobytes(), t_s=0.1 * i))
            if i == 3:
                tool.put(Goal(pos_m=[3.0, 1.25], goal_id=4))
            viz.step(1.0 + i)
    finally:
        viz.shutdown()
    r, chunks = _chunks(run_dir / "recording.rrd")
    entities = {str(c.entity_path) for c in chunks}

    # the blueprint travels with the recording: the world, the camera and the plots
    (bp,) = r.blueprints()
    texts = " ".join(
        str(rb.column(k).to_pylist())
        for rb in (c.to_record_batch() for c in r.stream(store=bp).to_chunks())
        for k in rb.schema.names
        if ":" in k  # the components, not the row ids and times
    )
    for name in ("World", "Camera", "Tracking error vs tube", "Service rates", "MPC status counts"):
        assert name in texts, name
    for origin in ("/world", "/camera", "/tracking", "/rates", "/mpc"):
        assert origin in texts, origin

    # logged once, statically, and never again
    for e in STATIC_ONCE:
        assert _rows(chunks, e, static=True) == 1, e
        assert _rows(chunks, e, static=False) == 0, e
    geoms = [
        e for e in entities if e.startswith("/world/robot/model/") and "/visual_geometries/" in e
    ]
    assert any(e.endswith("/torso_geom") for e in geoms) and any("foot_geom" in e for e in geoms)
    assert all(_rows(chunks, e, static=False) == 0 for e in geoms)
    start = _values(chunks, "/world/start", "Points3D:positions")
    np.testing.assert_allclose(start[0][0][:2], SC.start[:2])

    # the same obstacles republished n times: logged when they changed only (first, step 5)
    assert viz.report()["logged"]["world/obstacles"] == 2
    assert _rows(chunks, "/world/obstacles") == 2
    assert _rows(chunks, "/world/inflated") == 2
    assert _rows(chunks, "/camera/obstacles") >= 1
    # unchanged paths: once; the goal: the scenario's, the one sent, the one planned to
    assert _rows(chunks, "/world/graph_path") == 1
    assert _rows(chunks, "/world/reference") == 1
    goals = [p[0][:2] for p in _values(chunks, "/world/goal", "Points3D:positions")]
    np.testing.assert_allclose(goals, [SC.goal[:2], states[-1, :2]])
    labels = _values(chunks, "/world/goal", "Points3D:labels")
    assert "scenario" in labels[0][0], labels
    (sent,) = _values(chunks, "/world/goal/sent", "Points3D:labels")
    assert sent == ["goal #4 sent"]
    # the hopper: one pose per state, its leg, the foot's contact
    assert _rows(chunks, "/world/robot", static=False) == n
    assert _rows(chunks, "/world/robot/leg") == n
    colors = _values(chunks, "/world/robot/foot", "Points3D:colors")
    assert len({c[0] for c in colors}) == 2  # stance and flight
    for e in (
        "/world/trail",
        "/world/graph_path/nodes",
        "/world/reference/knots",
        "/world/reference/now",
        "/tracking/position_error_m",
        "/tracking/velocity_error_mps",
        "/robot/tilt_deg",
        "/robot/foot_compression_m",
        "/rates/planner",
        "/rates/mpc",
        "/latency/mpc/latency_ms_p50",
        "/camera/image",
        "/camera/robot",
        "/events",
    ):
        assert e in entities, (e, sorted(entities))
    # counters logged when they change: 0, 10, 20 over 8 heartbeats
    assert _rows(chunks, "/mpc/reference/ok", static=False) == 3
    events = [t for row in _values(chunks, "/events", "TextLog:text") for t in row]
    assert any("link down" in t for t in events) and any("link up" in t for t in events), events
    # nothing of the world before the first state (robot_time): the rate before it is there
    assert _rows(chunks, "/rates/planner") >= 1


def test_config_refuses_what_cannot_work() -> None:
    for bad in ("bind=localhost", "grpc_port=70000", "web_port=-1", "curve_samples=1"):
        with pytest.raises(ConfigError):
            load_config(VizServiceConfig, overrides=[bad])


def test_live_serve_hosts_a_relay_on_the_configured_port(tmp_path, capsys) -> None:
    port = _free_port()
    net = MemoryNetwork()
    viz = _viz(net, tmp_path, "live=serve", f"grpc_port={port}")
    viz.configure()
    try:
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        assert viz.report()["urls"] == {"relay": url}
        assert url in capsys.readouterr().out
        with socket.create_connection(("127.0.0.1", port), timeout=5):
            pass
        # a second one on the same port: a clear configuration error, not a silent failure
        other = _viz(MemoryNetwork(), None, "live=serve", f"grpc_port={port}")
        with pytest.raises(ConfigError, match="in use"):
            other.configure()
        _Tool(net).put(_state(0.0, 0.5))
        viz.step(1.0)
    finally:
        viz.shutdown()
    assert (tmp_path / "recording.rrd").stat().st_size > 0


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # the server was interrupted
def test_live_connect_streams_to_a_running_viewer(tmp_path) -> None:
    rerun_cli = Path(sys.executable).with_name("rerun")
    if not rerun_cli.exists():
        pytest.skip(f"no rerun command next to {sys.executable}")
    port = _free_port()
    received = tmp_path / "received.rrd"
    # a rerun server of the SDK's command: it takes what the SDKs send and writes it to a file
    server = subprocess.Popen(
        [str(rerun_cli), "--port", str(port), "--save", str(received)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if time.monotonic() > deadline or server.poll() is not None:
                    pytest.fail("the rerun server did not start")
                time.sleep(0.1)
        net = MemoryNetwork()
        viz = _viz(net, None, "live=connect", f"url=rerun+http://127.0.0.1:{port}/proxy")
        viz.configure()
        try:
            tool = _Tool(net)
            tool.put(Obstacles.from_polygons([np.asarray(p) for p in SC.obstacles], source="t"))
            for i in range(3):
                tool.put(_state(0.1 * i, 0.5))
                viz.step(1.0 + i)
        finally:
            viz.shutdown()  # flushes and says goodbye
        time.sleep(0.5)
    finally:
        os.killpg(server.pid, signal.SIGINT)
        try:
            server.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
            server.wait()
    r, chunks = _chunks(received)
    entities = {str(c.entity_path) for c in chunks}
    assert {"/world/robot", "/world/obstacles", "/world/robot/model/origin"} <= entities
    assert _rows(chunks, "/world/robot", static=False) == 3
    assert r.blueprints(), "the live viewer gets the same blueprint"


def test_camera_overlay_lands_where_perception_saw_it() -> None:
    """Obstacles drawn over the frame go through the calibration's lens distortion: a pixel
    perception maps to the floor maps back onto itself."""
    pytest.importorskip("cv2")
    from polyhop.deploy.viz_service import _to_image
    from polyhop.perception.calibration import Calibration

    K = np.array([[300.0, 0, 320], [0, 300.0, 240], [0, 0, 1]])
    cal = Calibration(
        world_from_pixel=np.array([[0.01, 0, -3.2], [0, -0.01, 2.4], [0, 0, 1]]),
        image_size=(640, 480),
        rms_error_px=0.0,
        max_point_error_px=0.0,
        n_points=4,
        method="manual",
        camera_matrix=K,
        distortion=(-0.2, 0.05, 0.0, 0.0, 0.0),
    )
    uv = np.array([[100.0, 50.0], [600.0, 400.0], [320.0, 240.0], [20.0, 460.0]])
    np.testing.assert_allclose(_to_image(cal, cal.pixel_to_world(uv)), uv, atol=0.1)


def _overlay_run(tmp_path: Path, size: tuple[int, int]):
    """A replay-mode viz with the 64 x 48 px calibration, fed perception's frames at ``size``
    (JPEG, as perception republishes them); the recording's chunks."""
    import cv2

    net = MemoryNetwork()
    tool = _Tool(net)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    viz = _viz(net, run_dir, f"calibration={_calibration(tmp_path)}", mode="replay")
    viz.configure()
    poly = np.array([[1.0, 1.0], [1.5, 1.0], [1.5, 1.5], [1.0, 1.5]])
    ok, jpg = cv2.imencode(".jpg", np.full((size[1], size[0], 3), 90, np.uint8))
    assert ok
    try:
        for i in range(3):
            tool.put(Obstacles.from_polygons([poly], source="test"))
            tool.put(_state(0.1 * i, 0.5))
            tool.put(Camera(format="jpeg", width=size[0], height=size[1], data=jpg.tobytes()))
            viz.step(1.0 + i)
    finally:
        viz.shutdown()
    return poly, _chunks(run_dir / "recording.rrd")[1]


def test_camera_overlay_scales_with_frames_scaled_down(tmp_path) -> None:
    """Perception republishes its frames scaled down (camera_out_width): the obstacles are drawn
    at the frame's scale, where they lie in it, not at the calibration's pixel size."""
    from polyhop.perception.calibration import load_calibration

    poly, chunks = _overlay_run(tmp_path, (W // 2, H // 2))
    assert _rows(chunks, "/camera/image") >= 1
    (strip,) = _values(chunks, "/camera/obstacles", "LineStrips2D:strips")[0]
    cal = load_calibration(tmp_path / "calib.yaml")
    full = np.array([cal.world_to_pixel(p) for p in poly]).reshape(-1, 2)
    np.testing.assert_allclose(np.asarray(strip)[:4], full * 0.5, atol=1e-3)
    (robot,) = _values(chunks, "/camera/robot", "Points2D:positions")[0]
    assert 0 <= robot[0] <= W // 2 and 0 <= robot[1] <= H // 2


def test_camera_overlay_is_refused_for_another_aspect_ratio(tmp_path, caplog) -> None:
    with caplog.at_level("WARNING", logger="polyhop.deploy.viz_service"):
        _, chunks = _overlay_run(tmp_path, (W, H // 2))
    assert _rows(chunks, "/camera/image") >= 1  # the frame is shown ...
    assert _rows(chunks, "/camera/obstacles") == 0  # ... without an overlay that would lie
    assert "another aspect ratio" in caplog.text


def test_inputs_are_sampled_before_decoding(tmp_path) -> None:
    """With ``input_sampling`` (the default) a burst of states and references is decoded at
    most at the drawing rates; the rest is skipped undecoded and counted."""
    net = MemoryNetwork()
    tool = _Tool(net)
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    viz = _viz(net, run_dir, "input_sampling=true")
    viz.configure()
    _, cp, du = _path()
    import math
    import time

    t0 = time.monotonic()
    try:
        for i in range(50):  # 50 of each at once: far above 25 Hz and 10 Hz
            tool.put(_state(0.005 * i, 0.5))
            tool.put(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=du))
        elapsed = time.monotonic() - t0
        viz.step(1.0)
    finally:
        viz.shutdown()
    c = viz.inbox.counters()
    # at most one per period of the burst's own duration (a loaded machine stretches it)
    for name, hz in (("state", 25.0), ("reference", 10.0)):
        got = c[f"received.{name}"]
        assert 1 <= got <= 1 + math.ceil(elapsed * hz), (name, c, elapsed)
        assert got + c[f"sampled_out.{name}"] == 50, c
    assert len(viz._trail) == c["received.state"]  # the trail is fed by what was decoded only
