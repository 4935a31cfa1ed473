"""The MJCF model and the simulator: ARCHER's numbers, obstacles, contacts, rendering."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from polyhop.control.attitude import wheel_axes
from polyhop.planning.scenario import scenario_from_dict
from polyhop.sim.simulator import HopperSim, ObstacleMove

SQUARE = [[1.0, 1.0], [1.4, 1.0], [1.4, 1.4], [1.0, 1.4]]
TRI = [[-1.5, 0.5], [-1.0, 0.5], [-1.2, 1.0]]


def _scenario(**kw):
    d = {
        "name": "unit",
        "workspace": [-2, -2, 2, 2],
        "start": [0, 0, 0, 0],
        "goal": [1.5, -1.5, 0, 0],
        "obstacles": [SQUARE, TRI],
    }
    d.update(kw)
    return scenario_from_dict(d)


@pytest.fixture
def sim(robot):
    s = HopperSim(robot, _scenario())
    yield s
    s.close()


def _id(m, kind, name):
    return mujoco.mj_name2id(m, kind, name)


@pytest.mark.parametrize(
    "overrides",
    [
        (),
        (
            "sim.timestep_s=0.002",
            "sim.torso_mass_kg=5.0",
            "sim.wheel_spin_inertia_kgm2=0.001",
            "wheels.torque_max_nm=1.5",
            "leg.stroke_m=0.08",
            "leg.spring_n_per_m=9000.0",
            "body.radius_m=0.06",
        ),
    ],
)
def test_the_model_is_built_from_the_robot_config(overrides):
    """Every number of the MJCF comes from the robot config (the shipped one, and one with
    other values): nothing is written into the model twice."""
    from polyhop.robot import load_robot

    robot = load_robot(overrides=overrides)
    c = robot.sim
    sim = HopperSim(robot, _scenario())
    try:
        m = sim.model
        assert m.opt.timestep == pytest.approx(c.timestep_s)
        torso = _id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
        assert m.body_subtreemass[torso] == pytest.approx(
            c.torso_mass_kg + 3 * c.wheel_mass_kg + c.foot_mass_kg
        )
        np.testing.assert_allclose(m.body_inertia[torso], c.torso_inertia_kgm2)
        # wheels: hinge axes along their centre vectors, torque limits, spin inertia
        mujoco.mj_forward(m, sim.data)
        axes = wheel_axes(robot.wheels)
        for i in range(3):
            j = _id(m, mujoco.mjtObj.mjOBJ_JOINT, f"wheel_{i}")
            b = m.jnt_bodyid[j]
            world_axis = sim.data.xmat[b].reshape(3, 3) @ m.jnt_axis[j]
            np.testing.assert_allclose(world_axis, axes[:, i], atol=1e-9)
            np.testing.assert_allclose(
                sorted(m.body_inertia[b]),
                sorted([c.wheel_transverse_inertia_kgm2] * 2 + [c.wheel_spin_inertia_kgm2]),
            )
            a = _id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"wheel_{i}")
            t = robot.wheels.torque_max_nm
            np.testing.assert_allclose(m.actuator_ctrlrange[a], [-t, t])
        foot = _id(m, mujoco.mjtObj.mjOBJ_JOINT, "foot")
        np.testing.assert_allclose(m.jnt_range[foot], [0.0, robot.leg.stroke_m])
        assert m.jnt_stiffness[foot] == pytest.approx(robot.leg.spring_n_per_m)
        g = _id(m, mujoco.mjtObj.mjOBJ_GEOM, "torso_geom")
        np.testing.assert_allclose(
            m.geom_size[g][:2], [robot.body.radius_m, robot.body.height_m / 2]
        )
    finally:
        sim.close()


def test_obstacles_are_prisms_where_the_polygons_are(sim, robot):
    mujoco.mj_forward(sim.model, sim.data)
    for i, poly in enumerate((SQUARE, TRI)):
        g = _id(sim.model, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle_{i}")
        centre = sim.data.geom_xpos[g]
        np.testing.assert_allclose(centre[:2], np.mean(poly, axis=0), atol=0.03)
        assert centre[2] == pytest.approx(robot.sim.obstacle_height_m / 2, abs=1e-6)
    tall = HopperSim(robot, _scenario(), obstacle_height_m=0.5)
    assert tall.data.geom_xpos[_id(tall.model, mujoco.mjtObj.mjOBJ_GEOM, "obstacle_0")][
        2
    ] == pytest.approx(0.25, abs=1e-6)


def test_contacts_and_scripted_moves(sim):
    sim.reset(start_xy=(0.0, 0.0), height_m=0.2)
    assert sim.contacts() == []
    # move the square onto the robot: a contact with obstacle 0, reported by geom
    sim.move_obstacle(0, (0.0, 0.0))
    sim.step(np.zeros(3), 0.0)
    cs = sim.contacts()
    assert cs and {c.obstacle for c in cs} == {0}
    from polyhop.sim.model import ROBOT_COLLISION_GEOMS

    assert cs and {c.robot_geom for c in cs} <= set(ROBOT_COLLISION_GEOMS)
    np.testing.assert_allclose(np.mean(sim.obstacle_polygons()[0], axis=0), [0, 0], atol=1e-12)
    # scripted: at t = 0.05 s the triangle jumps and turns
    sim.reset()
    sim.schedule([ObstacleMove(time_s=0.05, index=1, xy_m=(1.0, -1.0), yaw_rad=np.pi / 2)])
    for _ in range(40):
        sim.step(np.zeros(3), 0.0)
    np.testing.assert_allclose(sim.obstacle_polygons()[1], TRI)
    for _ in range(20):
        sim.step(np.zeros(3), 0.0)
    moved = sim.obstacle_polygons()[1]
    np.testing.assert_allclose(moved.mean(axis=0), [1.0, -1.0], atol=1e-12)
    local = np.array(TRI) - np.mean(TRI, axis=0)
    np.testing.assert_allclose(moved - [1.0, -1.0], local @ [[0, 1], [-1, 0]], atol=1e-9)
    sim.reset()  # obstacles home, script rearmed
    np.testing.assert_allclose(sim.obstacle_polygons()[1], TRI)
    with pytest.raises(IndexError):
        sim.move_obstacle(5, (0, 0))


def test_measure_is_the_robot_view(sim, robot):
    sim.reset(start_xy=(0.3, -0.2))
    s = sim.measure(seq=3)
    np.testing.assert_allclose(s.pos_m, [0.3, -0.2, robot.sim.initial_height_m])
    np.testing.assert_allclose(s.quat_wxyz, [1, 0, 0, 0])
    assert s.seq == 3 and not s.contact and s.foot_compression_m == 0.0
    touched = []
    for _ in range(400):  # falls onto its foot: the foot switch closes, the spring compresses
        sim.step(np.zeros(3), 0.0)
        s = sim.measure()
        if s.contact:
            touched.append(s.foot_compression_m)
    assert touched and max(touched) > 0.005


def test_overhead_camera_renders_the_workspace(sim, robot):
    img = sim.render()
    assert img.shape == (robot.sim.camera_height_px, robot.sim.camera_width_px, 3)
    assert img.dtype == np.uint8 and img.std() > 5
    # the obstacles are drawn in red, and the robot in blue, somewhere in view
    r, g, b = (img[..., k].astype(int) for k in range(3))
    assert np.count_nonzero((r > g + 60) & (r > b + 60)) > 200
    assert np.count_nonzero((b > r + 60) & (b > g + 30)) > 5


def test_the_leg_touches_obstacles_but_not_the_floor(robot):
    """The leg rods are collision geoms against obstacles (not the floor): a robot tilted 0.3 rad
    about y, its leg through a thin wall that neither the torso nor the foot reaches."""
    import math

    wall = [[-0.06, -0.1], [-0.05, -0.1], [-0.05, 0.1], [-0.06, 0.1]]
    sim = HopperSim(robot, _scenario(obstacles=[wall]))
    try:
        sim.reset(start_xy=(0.0, 0.0), height_m=0.45)
        a = 0.3
        sim.data.qpos[3:7] = [math.cos(a / 2), 0.0, math.sin(a / 2), 0.0]  # foot towards -x
        mujoco.mj_forward(sim.model, sim.data)
        foot = sim.data.site_xpos[_id(sim.model, mujoco.mjtObj.mjOBJ_SITE, "foot_site")]
        assert foot[0] < -0.08  # the foot is beyond the wall, the torso before it
        cs = sim.contacts()
        assert cs and {c.robot_geom for c in cs} <= {"leg_upper_geom", "leg_lower_geom"}
        sim.move_obstacle(0, (2.0, 2.0))  # wall gone: the leg meets nothing, not the floor
        sim.reset(start_xy=(0.0, 0.0), height_m=0.2)
        mujoco.mj_forward(sim.model, sim.data)
        floor = _id(sim.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        legs = {
            _id(sim.model, mujoco.mjtObj.mjOBJ_GEOM, n)
            for n in ("leg_upper_geom", "leg_lower_geom")
        }
        for k in range(sim.data.ncon):
            c = sim.data.contact[k]
            assert not ({int(c.geom1), int(c.geom2)} & legs and floor in (c.geom1, c.geom2))
    finally:
        sim.close()
