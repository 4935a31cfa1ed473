"""MJCF of an ARCHER-like 3D hopper, a floor, an overhead camera and the scenario's obstacles.

Written from ARCHER's published numbers (no third-party model is used). The kinematic tree::

    world
    ├── floor (plane), overhead camera, light
    ├── obstacle_<i> (mocap body; a convex prism from scenario polygon i, movable by script)
    └── torso (free joint; collision cylinder = ``body:`` radius/height)
        ├── wheel_<i> (hinge along the unit vector to its centre; motor ±torque_max_nm)
        └── foot (slide along torso +z: compression 0..stroke; spring, motor in parallel)

Names used by :mod:`polyhop.sim.simulator`: joints ``root``, ``wheel_0..2``, ``foot``; actuators
``wheel_0..2``, ``foot``; sensor ``foot_touch``; geoms ``torso_geom``, ``leg_upper_geom``,
``leg_lower_geom``, ``foot_geom`` (the robot's collision geoms), ``obstacle_<i>``; camera
``overhead``.

Torso frame: origin at the torso centre (its centre of mass), z along the leg from foot to torso.
A positive foot-joint coordinate compresses the spring (the foot moves towards the torso); a
positive foot-motor force compresses it too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from polyhop.robot import RobotConfig

__all__ = ["build_mjcf", "ROBOT_COLLISION_GEOMS", "WHEEL_NAMES", "obstacle_geometry"]

ROBOT_COLLISION_GEOMS = (
    "torso_geom",
    "leg_upper_geom",
    "leg_lower_geom",
    "foot_geom",
    "wheel_0_geom",
    "wheel_1_geom",
    "wheel_2_geom",
)
"""The robot's geoms that touch obstacles (the whole body the margin covers). The leg rods and
the wheels collide with obstacles only (contype 2, matched by the obstacles' conaffinity 3), not
with the floor or the robot's own geoms."""
WHEEL_NAMES = ("wheel_0", "wheel_1", "wheel_2")


def _f(values: Iterable[float]) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def obstacle_geometry(polygon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split a polygon into its centroid and vertices relative to it.

    Args:
        polygon: ``(k, 2)`` float64 vertices, metres, world frame, either orientation.

    Returns:
        ``centre (2,)`` (vertex mean, m, world) and ``local (k, 2)`` vertices minus the centre.
    """
    poly = np.asarray(polygon, dtype=float)
    centre = poly.mean(axis=0)
    return centre, poly - centre


def _obstacle_xml(i: int, polygon: np.ndarray, height_m: float) -> tuple[str, str]:
    centre, local = obstacle_geometry(polygon)
    verts = np.concatenate(
        [np.c_[local, np.zeros(len(local))], np.c_[local, np.full(len(local), height_m)]]
    )
    asset = f'<mesh name="obstacle_{i}_mesh" vertex="{_f(verts.ravel())}"/>'
    body = (
        f'<body name="obstacle_{i}" mocap="true" pos="{_f([*centre, 0.0])}">'
        f'<geom name="obstacle_{i}" type="mesh" mesh="obstacle_{i}_mesh" '
        f'material="obstacle" group="1" conaffinity="3"/></body>'
    )
    return asset, body


def _camera_height(workspace: Sequence[float], fovy_deg: float, aspect: float) -> float:
    w = workspace[2] - workspace[0]
    h = workspace[3] - workspace[1]
    half_fov = math.radians(fovy_deg) / 2.0
    need_vertical = max(h, w / aspect) / 2.0 * 1.05  # 5 % border
    return need_vertical / math.tan(half_fov)


def build_mjcf(
    robot: RobotConfig,
    *,
    workspace: Sequence[float] = (-2.0, -2.0, 2.0, 2.0),
    obstacles: Sequence[np.ndarray] = (),
    obstacle_height_m: float | None = None,
) -> str:
    """The whole MJCF document as a string.

    Args:
        robot: Robot config; uses ``sim``, ``wheels``, ``leg`` and ``body``.
        workspace: ``(xmin, ymin, xmax, ymax)`` metres, world frame; sizes the floor and places
            the overhead camera so the whole workspace is in view.
        obstacles: Convex polygons ``(k, 2)`` metres, world frame, extruded to prisms.
        obstacle_height_m: Prism height; ``None`` uses ``robot.sim.obstacle_height_m``.

    Returns:
        MJCF XML text for ``mujoco.MjModel.from_xml_string``.
    """
    s, wh, leg, body = robot.sim, robot.wheels, robot.leg, robot.body
    height = s.obstacle_height_m if obstacle_height_m is None else float(obstacle_height_m)
    if not height > 0:
        raise ValueError(f"obstacle_height_m must be > 0, got {height!r}")
    xmin, ymin, xmax, ymax = (float(v) for v in workspace)
    cx, cy = (xmin + xmax) / 2.0, (ymin + ymax) / 2.0
    half = max(xmax - xmin, ymax - ymin) / 2.0 + 2.0
    cam_z = _camera_height(workspace, s.camera_fovy_deg, s.camera_width_px / s.camera_height_px)

    wheels = []
    for i, c in enumerate(wh.centres_m):
        axis = np.asarray(c, dtype=float) / np.linalg.norm(c)
        it, isp = s.wheel_transverse_inertia_kgm2, s.wheel_spin_inertia_kgm2
        wheels.append(
            f'<body name="{WHEEL_NAMES[i]}" pos="{_f(c)}" zaxis="{_f(axis)}">'
            f'<inertial pos="0 0 0" mass="{s.wheel_mass_kg}" diaginertia="{_f([it, it, isp])}"/>'
            f'<joint name="{WHEEL_NAMES[i]}" type="hinge" axis="0 0 1" damping="0" armature="0"/>'
            f'<geom name="{WHEEL_NAMES[i]}_geom" type="cylinder" size="{s.wheel_radius_m} 0.006" '
            f'contype="2" conaffinity="0" group="2" material="wheel"/>'
            f'<geom type="box" pos="{s.wheel_radius_m * 0.6} 0 0.007" size="0.008 0.004 0.002" '
            f'contype="0" conaffinity="0" group="2" material="mark"/></body>'
        )

    assets, bodies = [], []
    for i, poly in enumerate(obstacles):
        a, b = _obstacle_xml(i, poly, height)
        assets.append(a)
        bodies.append(b)

    r_foot = leg.foot_radius_m
    z0 = s.initial_height_m
    xml = f"""<mujoco model="archer_like_hopper">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{s.timestep_s}" gravity="0 0 -9.81"/>
  <size memory="16M"/>
  <visual>
    <global offwidth="{s.camera_width_px}" offheight="{s.camera_height_px}"/>
    <quality shadowsize="0"/>
    <map znear="0.01" zfar="{max(100.0, 4 * cam_z):.3f}"/>
  </visual>
  <statistic center="{_f([cx, cy, 0.2])}" extent="{max(2.0, half):.3f}"/>
  <default>
    <geom friction="{s.friction} 0.005 0.0001" condim="3"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.82 0.80" rgb2="0.72 0.72 0.70"
             width="256" height="256"/>
    <material name="floor" texture="grid" texrepeat="{2 * half:.1f} {2 * half:.1f}"/>
    <material name="obstacle" rgba="0.80 0.25 0.15 1"/>
    <material name="torso" rgba="0.15 0.35 0.80 1"/>
    <material name="wheel" rgba="0.2 0.2 0.2 1"/>
    <material name="mark" rgba="1.0 0.9 0.1 1"/>
    <material name="foot" rgba="0.1 0.1 0.1 1"/>
    {"".join(assets)}
  </asset>
  <worldbody>
    <light name="sun" pos="{_f([cx, cy, cam_z])}" dir="0 0 -1" directional="true"
           castshadow="false" diffuse="0.8 0.8 0.8"/>
    <geom name="floor" type="plane" pos="{_f([cx, cy, 0])}" size="{half:.3f} {half:.3f} 0.1"
          material="floor"/>
    <camera name="overhead" pos="{_f([cx, cy, cam_z])}" quat="1 0 0 0" fovy="{s.camera_fovy_deg}"/>
    {"".join(bodies)}
    <body name="torso" pos="{_f([cx, cy, z0])}">
      <freejoint name="root"/>
      <inertial pos="0 0 0" mass="{s.torso_mass_kg}" diaginertia="{_f(s.torso_inertia_kgm2)}"/>
      <geom name="torso_geom" type="cylinder" size="{body.radius_m} {body.height_m / 2}"
            material="torso" mass="0"/>
      <geom name="leg_upper_geom" type="cylinder" fromto="0 0 0 0 0 {
        -(leg.length_m - leg.stroke_m)
    }"
            size="0.008" contype="2" conaffinity="0" group="2" mass="0" rgba="0.6 0.6 0.6 1"/>
      <site name="imu" pos="0 0 0"/>
      {"".join(wheels)}
      <body name="foot" pos="0 0 0">
        <joint name="foot" type="slide" axis="0 0 1" range="0 {leg.stroke_m}"
               stiffness="{leg.spring_n_per_m}" springref="0" damping="{s.leg_damping_ns_per_m}"/>
        <inertial pos="0 0 {-leg.length_m}" mass="{s.foot_mass_kg}"
                  diaginertia="2e-4 2e-4 2e-4"/>
        <geom name="leg_lower_geom" type="cylinder"
              fromto="0 0 {-leg.length_m} 0 0 {-(leg.length_m - leg.stroke_m)}"
              size="0.006" contype="2" conaffinity="0" group="2" mass="0" rgba="0.3 0.3 0.3 1"/>
        <geom name="foot_geom" type="sphere" pos="0 0 {-leg.length_m}" size="{r_foot}"
              material="foot" mass="0"/>
        <site name="foot_site" pos="0 0 {-leg.length_m}" size="{r_foot * 1.05}" group="3"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    {
        "".join(
            f'<motor name="{n}" joint="{n}" ctrlrange="{-wh.torque_max_nm} {wh.torque_max_nm}"/>'
            for n in WHEEL_NAMES
        )
    }
    <motor name="foot" joint="foot" ctrlrange="{-leg.force_max_n} {leg.force_max_n}"/>
  </actuator>
  <sensor>
    <touch name="foot_touch" site="foot_site"/>
  </sensor>
</mujoco>
"""
    return xml
