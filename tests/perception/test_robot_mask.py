"""The robot itself is not reported as an obstacle (hardware mode): silhouette geometry against
an independent projection, the live sim camera with the hopper in view, the service."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.perception.geometry import point_polygon_distance
from polyhop.perception.robot_mask import (RobotMaskConfig, robot_instances_dropped,
                                           robot_silhouette)
from polyhop.perception.segmenter import Instance

from .conftest import bench_scenario

ROBOT_XY = np.array([1.2, 1.5])  # next to the large hexagon of bench_scenario (0.15 m away)


def _inside(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Point in convex CCW polygon (independent of point_polygon_distance's sign rules)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    cross = ((b[:, 0] - a[:, 0])[None] * (points[:, 1, None] - a[:, 1][None])
             - (b[:, 1] - a[:, 1])[None] * (points[:, 0, None] - a[:, 0][None]))
    return np.all(cross >= -1e-9, axis=1)


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-3, 3), y=st.floats(-3, 3), cx=st.floats(-1, 1), cy=st.floats(-1, 1),
       cz=st.floats(1.0, 6.0), r=st.floats(0.05, 0.3), h=st.floats(0.1, 0.9))
def test_silhouette_contains_every_point_of_the_cylinder_as_seen(x, y, cx, cy, cz, r, h) -> None:
    if cz <= h + 0.05:
        return
    cfg = RobotMaskConfig(radius_m=r, height_m=h, pad_m=0.0)
    poly = robot_silhouette((x, y), cfg, np.array([cx, cy, cz]))
    # the cylinder's surface, each point projected along its ray from the camera to the floor
    a = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    z = np.linspace(0.0, h, 12)
    A, Z = np.meshgrid(a, z)
    p = np.stack([x + r * np.cos(A).ravel(), y + r * np.sin(A).ravel(), Z.ravel()], axis=1)
    cam = np.array([cx, cy, cz])
    s = cz / (cz - p[:, 2])
    floor = cam[:2] + (p[:, :2] - cam[:2]) * s[:, None]
    assert _inside(floor, poly).all()
    # and it is not much more than that: its farthest vertex is within the scaled top disc
    k = cz / (cz - h)
    top_far = np.linalg.norm(cam[:2] + k * (np.array([x, y]) - cam[:2]) - [x, y]) + k * r
    assert np.linalg.norm(poly - [x, y], axis=1).max() <= top_far / math.cos(math.pi / 32) + 1e-9


def test_silhouette_refusals() -> None:
    cfg = RobotMaskConfig()
    with pytest.raises(ValueError, match="no camera centre.*lean_m"):
        robot_silhouette((0, 0), cfg, None)
    with pytest.raises(ValueError, match="must be above the robot's top"):
        robot_silhouette((0, 0), cfg, np.array([0, 0, 0.5]))
    with pytest.raises(ValueError, match="finite"):
        robot_silhouette((np.nan, 0), cfg, np.array([0, 0, 3.0]))
    grown = robot_silhouette((1, 1), dataclasses.replace(cfg, lean_m=0.2), None)
    assert np.linalg.norm(grown - [1, 1], axis=1).min() >= cfg.radius_m + cfg.pad_m + 0.2 - 1e-9
    for bad in ({"radius_m": 0}, {"height_m": math.inf}, {"pad_m": -0.1}, {"min_inside": 0},
                {"min_inside": 1.5}):
        with pytest.raises(ValueError, match="robot_mask"):
            RobotMaskConfig(**bad)


def test_only_whole_instances_inside_the_silhouette_are_dropped() -> None:
    robot = np.zeros((100, 100), bool)
    robot[40:60, 40:60] = True
    full = np.zeros((100, 100), bool)

    def inst(i, sl):
        m = full.copy()
        m[sl] = True
        return Instance.from_full_mask(i, m, 1.0)

    inside = inst(1, np.s_[45:55, 45:55])  # the robot
    merged = inst(2, np.s_[42:58, 42:90])  # robot and an obstacle touching it: kept whole
    apart = inst(3, np.s_[0:10, 0:10])
    kept = robot_instances_dropped([inside, merged, apart], robot, 0.9)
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
    markers = MarkerSet(DEFAULT_DICTIONARY, {m.id: marker_corners_m(m) for m in sim.markers},
                        Intrinsics(fovy_deg=robot.sim.camera_fovy_deg))
    cal = calibrate_markers(bgr, markers, min_markers=4)
    d = tmp_path_factory.mktemp("robot_view")
    (d / "frames").mkdir()
    cv2.imwrite(str(d / "frames" / "f000.png"), bgr)
    cal.save(d / "calib.yaml")
    return bgr, cal, list(sc.obstacles), d


def test_the_hopper_in_view_is_dropped_and_the_obstacles_stay_whole(robot_in_view) -> None:
    from polyhop.perception.camera import Frame
    from polyhop.perception.config import PerceptionConfig
    from polyhop.perception.metrics import match_obstacles
    from polyhop.perception.pipeline import Perception

    bgr, cal, truth, _ = robot_in_view
    per = Perception(PerceptionConfig(), calibration=cal).open()
    frame = Frame(image=bgr, t_s=0.0, index=0)
    plain = per.process(frame)
    per.reset()
    masked = per.process(frame, robot_xy_m=ROBOT_XY)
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


def test_service_masks_the_robot_from_the_state_and_says_when_it_cannot(robot_in_view,
                                                                        make_profile) -> None:
    from polyhop.config import load_config
    from polyhop.deploy.bus import Bus
    from polyhop.deploy.messages import State, encode
    from polyhop.deploy.registry import REPO_ROOT
    from polyhop.deploy.service import ServiceContext
    from polyhop.perception.service import PerceptionService, PerceptionServiceConfig

    _, _, truth, d = robot_in_view
    (d / "perception.yaml").write_text(
        f"camera: {{type: folder, path: {d / 'frames'}, loop: true}}\n"
        f"calibration: {d / 'calib.yaml'}\n")
    cfg = load_config(PerceptionServiceConfig, REPO_ROOT / "configs/services/perception.yaml",
                      overrides=[f"perception_config={d / 'perception.yaml'}"])
    bus = Bus(make_profile(["perception"]), "perception").open()
    try:
        svc = PerceptionService(cfg, ServiceContext(name="perception", bus=bus,
                                                    mode="hardware"))
        svc.configure()
        assert svc.mask_robot
        out: list = []
        svc.pub.put = out.append
        svc.step(0.0)  # no state yet: published unmasked, and said so
        assert svc.counters["robot_mask.no_state"] == 1 and svc.health == "degraded"
        assert "not masked out" in svc.last_error
        assert min(point_polygon_distance(ROBOT_XY[None], p)[0] for p in out[-1].polygons) == 0
        svc.inbox.feed("state", encode(State(t_s=1.0, reduced=[*ROBOT_XY, 0.0, 0.0],
                                             pos_m=[*ROBOT_XY, 0.45])))
        svc.step(0.1)
        assert svc.counters["robot_mask.dropped"] >= 1 and svc.health == "ok"
        assert len(out[-1].polygons) == len(truth)
        assert all(point_polygon_distance(ROBOT_XY[None], p)[0] > 0.1 for p in out[-1].polygons)
        svc.shutdown()
        replay = PerceptionService(cfg, ServiceContext(name="perception", bus=bus, mode="replay"))
        replay.configure()
        assert not replay.mask_robot  # replayed videos were recorded without the robot
        replay.shutdown()
    finally:
        bus.close()
