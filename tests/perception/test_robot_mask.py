"""The robot itself is not reported as an obstacle (hardware mode): silhouette geometry against
an independent projection, the live sim camera with the hopper in view, the service."""

from __future__ import annotations

import dataclasses
import math
import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.perception.geometry import point_polygon_distance
from polyhop.perception.robot_mask import (
    RobotMaskConfig,
    robot_instances_dropped,
    robot_silhouettes,
)
from polyhop.perception.segmenter import Instance

from .conftest import bench_scenario

ROBOT_XY = np.array([1.2, 1.5])  # next to the large hexagon of bench_scenario (0.15 m away)
UPRIGHT = np.array([1.0, 0.0, 0.0, 0.0])


def _inside(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Point in convex CCW polygon (independent of point_polygon_distance's sign rules)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = (b[:, 0] - a[:, 0])[None] * (points[:, 1, None] - a[:, 1][None]) - (b[:, 1] - a[:, 1])[
        None
    ] * (points[:, 0, None] - a[:, 0][None])
    return np.all(cross >= -1e-9, axis=1)


def _quat(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return np.r_[math.cos(angle / 2), math.sin(angle / 2) * axis]


def _surface(centre, rot, radius, z0, z1):
    """Points on a cylinder's surface (body axis z), world frame."""
    a = np.linspace(0, 2 * np.pi, 60, endpoint=False)
    z = np.linspace(z0, z1, 9)
    A, Z = np.meshgrid(a, z)
    local = np.stack([radius * np.cos(A).ravel(), radius * np.sin(A).ravel(), Z.ravel()], 1)
    return centre + local @ rot.T


@settings(max_examples=60, deadline=None)
@given(
    x=st.floats(-3, 3),
    y=st.floats(-3, 3),
    z=st.floats(0.3, 0.6),
    cx=st.floats(-1, 1),
    cy=st.floats(-1, 1),
    cz=st.floats(1.5, 6.0),
    ax=st.floats(-1, 1),
    ay=st.floats(-1, 1),
    tilt=st.floats(0.0, 0.4),
)
def test_silhouettes_contain_both_parts_as_the_camera_sees_them(
    x, y, z, cx, cy, cz, ax, ay, tilt
) -> None:
    from scipy.spatial.transform import Rotation

    cfg = RobotMaskConfig(pad_m=0.0)
    quat = _quat([ax, ay, 0.0] if abs(ax) + abs(ay) > 1e-3 else [1, 0, 0], tilt)
    body, leg = robot_silhouettes((x, y, z), quat, cfg, np.array([cx, cy, cz]))
    rot = Rotation.from_quat(np.r_[quat[1:], quat[0]]).as_matrix()  # scipy: scalar last
    cam = np.array([cx, cy, cz])
    for poly, (r, z0, z1) in (
        (body, (cfg.body_radius_m, -cfg.body_below_m, cfg.body_above_m)),
        (leg, (cfg.leg_radius_m, -cfg.leg_length_m, 0.0)),
    ):
        p = _surface(np.array([x, y, z]), rot, r, z0, z1)
        floor = cam[:2] + (p[:, :2] - cam[:2]) * (cz / (cz - p[:, 2]))[:, None]
        assert _inside(floor, poly).all()
    # the leg's silhouette follows the tilt: the foot's image is inside it, not under the torso
    foot = np.array([x, y, z]) - cfg.leg_length_m * rot[:, 2]
    foot_img = cam[:2] + (foot[:2] - cam[:2]) * cz / (cz - foot[2])
    assert _inside(foot_img[None], leg).all()


def test_silhouette_refusals() -> None:
    cfg = RobotMaskConfig()
    up = (1.0, 0.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="no camera centre.*lean_m"):
        robot_silhouettes((0, 0, 0.45), up, cfg, None)
    with pytest.raises(ValueError, match="must be above the robot's top"):
        robot_silhouettes((0, 0, 0.45), up, cfg, np.array([0, 0, 0.5]))
    with pytest.raises(ValueError, match="finite"):
        robot_silhouettes((np.nan, 0, 0.45), up, cfg, np.array([0, 0, 3.0]))
    grown = robot_silhouettes((1, 1, 0.45), up, dataclasses.replace(cfg, lean_m=0.2), None)[0]
    assert (
        np.linalg.norm(grown - [1, 1], axis=1).min() >= cfg.body_radius_m + cfg.pad_m + 0.2 - 1e-9
    )
    for bad in (
        {"body_radius_m": 0},
        {"leg_length_m": math.inf},
        {"pad_m": -0.1},
        {"max_outside_px": -1},
        {"max_outside_px": 2.5},
    ):
        with pytest.raises(ValueError, match="robot_mask"):
            RobotMaskConfig(**bad)


def test_only_whole_instances_inside_the_silhouette_are_dropped() -> None:
    robot = np.zeros((100, 100), bool)
    robot[30:70, 30:70] = True  # 1600 px
    full = np.zeros((100, 100), bool)

    def inst(i, *slices):
        m = full.copy()
        for sl in slices:
            m[sl] = True
        return Instance.from_full_mask(i, m, 1.0)

    inside = inst(1, np.s_[32:68, 32:68])  # the robot, 1296 px
    # the robot merged with a small box it touches (13 x 14 px outside, 11 % of the pixels):
    # a share rule would drop it with the box; it is kept whole
    merged = inst(2, np.s_[32:68, 32:68], np.s_[40:53, 68:82])
    apart = inst(3, np.s_[0:10, 0:10])
    edge = inst(4, np.s_[35:45, 69:71])  # 20 px, 10 of them outside: within max_outside_px
    kept = robot_instances_dropped([inside, merged, apart, edge], robot, 12)
    assert [k.id for k in kept] == [2, 3]
    assert kept[0] is merged  # unchanged, not shaved


@pytest.fixture(scope="module")
def robot_in_view(tmp_path_factory):
    """The live sim's camera (the hopper in view next to an obstacle), its calibration and the
    true obstacles."""
    from polyhop.perception.calibration import calibrate_markers
    from polyhop.perception.markers import Intrinsics, MarkerSet
    from polyhop.robot import load_robot
    from polyhop.sim.markers import DEFAULT_DICTIONARY, marker_corners_m
    from polyhop.sim.simulator import HopperSim

    robot = load_robot()
    sc = dataclasses.replace(bench_scenario(), start=(*ROBOT_XY, 0.0, 0.0))
    sim = HopperSim(robot, sc)
    bgr = cv2.cvtColor(sim.render(), cv2.COLOR_RGB2BGR)
    markers = MarkerSet(
        DEFAULT_DICTIONARY,
        {m.id: marker_corners_m(m) for m in sim.markers},
        Intrinsics(fovy_deg=robot.sim.camera_fovy_deg),
    )
    cal = calibrate_markers(bgr, markers, min_markers=4)
    import mujoco

    sim.data.qpos[2] = 0.40  # tilted by 0.3 rad (the hop-in-place bound): leg and foot swing out
    sim.data.qpos[3:7] = _quat([1.0, 0.0, 0.0], 0.3)
    mujoco.mj_forward(sim.model, sim.data)
    tilted = (
        cv2.cvtColor(sim.render(), cv2.COLOR_RGB2BGR),
        sim.data.qpos[:3].copy(),
        sim.data.qpos[3:7].copy(),
    )
    d = tmp_path_factory.mktemp("robot_view")
    (d / "frames").mkdir()
    cv2.imwrite(str(d / "frames" / "f000.png"), bgr)
    cal.save(d / "calib.yaml")
    return bgr, cal, list(sc.obstacles), d, tilted


def test_the_hopper_in_view_is_dropped_and_the_obstacles_stay_whole(robot_in_view) -> None:
    from polyhop.perception.camera import Frame
    from polyhop.perception.config import PerceptionConfig
    from polyhop.perception.pipeline import Perception
    from polyhop.tools.perception_metrics import match_obstacles

    bgr, cal, truth, _, tilted = robot_in_view
    per = Perception(PerceptionConfig(), calibration=cal).open()
    frame = Frame(image=bgr, t_s=0.0, index=0)
    plain = per.process(frame)
    per.reset()
    masked = per.process(frame, robot_pose=(np.r_[ROBOT_XY, 0.45], UPRIGHT))
    near = [float(point_polygon_distance(ROBOT_XY[None], p)[0]) for p in plain.polygons]
    assert min(near) == 0.0  # unmasked, the hopper is an obstacle on itself
    assert masked.robot_instances >= 1
    assert all(point_polygon_distance(ROBOT_XY[None], p)[0] > 0.1 for p in masked.polygons)
    # every real obstacle is still found, and covered (the whole silhouette is reported)
    rep = match_obstacles(masked.polygons, truth)
    assert rep.missed == 0 and not rep.false_positives
    for t in truth:
        d = np.min([point_polygon_distance(np.asarray(t), p) for p in masked.polygons], axis=0)
        assert d.max() < 0.01
    # the neighbouring obstacle (0.15 m from the robot's axis) is not shaved: same polygon
    kept = {tuple(np.round(p, 9).ravel()) for p in masked.polygons}
    assert kept <= {tuple(np.round(p, 9).ravel()) for p in plain.polygons}
    assert min(point_polygon_distance(ROBOT_XY[None], p)[0] for p in masked.polygons) < 0.2
    # tilted, posed by its quaternion: dropped too, and nothing else
    img, pos, quat = tilted
    per.reset()
    lean = per.process(Frame(image=img, t_s=0.0, index=0), robot_pose=(pos, quat))
    assert lean.robot_instances >= 1 and len(lean.polygons) == len(truth)
    assert all(point_polygon_distance(pos[None, :2], p)[0] > 0.1 for p in lean.polygons)


def test_service_masks_the_robot_from_the_state_and_says_when_it_cannot(
    robot_in_view, make_profile
) -> None:
    from polyhop.config import load_config
    from polyhop.deploy.bus import Bus
    from polyhop.deploy.messages import State, encode
    from polyhop.deploy.perception_service import PerceptionService, PerceptionServiceConfig
    from polyhop.deploy.registry import REPO_ROOT
    from polyhop.deploy.service import ServiceContext

    _, _, truth, d, _ = robot_in_view

    def _st(t, **kw):
        return State(t_s=t, reduced=[*ROBOT_XY, 0.0, 0.0], pos_m=[*ROBOT_XY, 0.45], **kw)

    (d / "perception.yaml").write_text(
        f"camera: {{type: folder, path: {d / 'frames'}, loop: true}}\n"
        f"calibration: {d / 'calib.yaml'}\n"
    )
    cfg = load_config(
        PerceptionServiceConfig,
        REPO_ROOT / "configs/services/perception.yaml",
        # 1 s, not 0.2: one segmentation on a loaded CI machine took longer
        # than 0.2 s between feeding a state and using it
        overrides=[f"perception_config={d / 'perception.yaml'}", "state_timeout_s=1.0"],
    )
    bus = Bus(make_profile(["perception"]), "perception").open()
    try:
        svc = PerceptionService(cfg, ServiceContext(name="perception", bus=bus, mode="hardware"))
        svc.configure()
        assert svc.mask_robot
        out: list = []
        svc.pub.put = out.append
        svc.step(0.0)  # no state yet: published unmasked, and said so
        assert svc.counters["robot_mask.no_state"] == 1 and svc.health == "degraded"
        assert "not masked out" in svc.last_error
        assert min(point_polygon_distance(ROBOT_XY[None], p)[0] for p in out[-1].polygons) == 0
        svc.inbox.feed(
            "state", encode(State(t_s=1.0, reduced=[*ROBOT_XY, 0.0, 0.0], pos_m=[*ROBOT_XY, 0.45]))
        )
        svc.step(0.1)
        assert svc.counters["robot_mask.dropped"] >= 1 and svc.health == "ok"
        assert svc.last_error == ""
        assert len(out[-1].polygons) == len(truth)
        assert all(point_polygon_distance(ROBOT_XY[None], p)[0] > 0.1 for p in out[-1].polygons)
        # the link is down: control republishes its last state, which locates nothing
        svc.inbox.feed("state", encode(_st(1.0, link_ok=False)))
        svc.step(0.2)
        assert svc.counters["robot_mask.no_state"] == 2 and "link is down" in svc.last_error
        # fresh messages whose robot clock does not advance: stale after state_timeout_s
        svc.inbox.feed("state", encode(_st(2.0)))
        svc.step(0.3)
        assert svc.health == "ok"
        time.sleep(cfg.state_timeout_s + 0.05)
        svc.inbox.feed("state", encode(_st(2.0)))
        svc.step(0.4)
        assert svc.counters["robot_mask.no_state"] == 3 and "not advanced" in svc.last_error
        # the position is taken back to the exposure: frame read at t, exposed latency earlier
        svc.config = dataclasses.replace(cfg, camera_latency_s=0.2)
        frame = svc.camera.read()  # first: the state must be fresh (0.2 s) when it is used
        svc.inbox.feed("state", encode(_st(3.0, vel_mps=[0.5, 0.0, 0.0])))
        pos, _ = svc._robot_pose(frame)
        assert 0.5 * 0.2 - 0.02 <= ROBOT_XY[0] - pos[0] <= 0.5 * 0.2 + 0.02
        svc.shutdown()
        replay = PerceptionService(cfg, ServiceContext(name="perception", bus=bus, mode="replay"))
        replay.configure()
        assert not replay.mask_robot  # replayed videos were recorded without the robot
        replay.shutdown()
    finally:
        bus.close()
