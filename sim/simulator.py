"""MuJoCo simulator of the hopper among a scenario's obstacles.

:class:`HopperSim` owns the model and data: it steps with wheel torques and a foot force, resets,
moves obstacles (now, or on a script of timed moves), reports contacts between the robot's
collision geoms and obstacle geoms, measures the robot's state the way its sensors would, and
renders the overhead camera. It applies actuator commands as given (MuJoCo clamps them to the
actuator ranges); robot-side rules (watchdog, speed limit, safe command) are
:class:`polyhop.sim.robot.SimRobot`'s job.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

from polyhop.control.state import RobotState
from polyhop.planning.scenario import Scenario
from polyhop.robot import RobotConfig
from polyhop.sim.markers import add_markers, markers_for_camera
from polyhop.sim.model import ROBOT_COLLISION_GEOMS, WHEEL_NAMES, build_mjcf, obstacle_geometry

__all__ = ["HopperSim", "ObstacleMove", "Contact"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObstacleMove:
    """A scripted obstacle move: at sim time ``time_s`` obstacle ``index`` jumps to the pose.

    Attributes:
        time_s: When to apply, s of simulated time.
        index: Obstacle index (scenario order).
        xy_m: ``(2,)`` new centroid position, m, world frame.
        yaw_rad: Rotation about world z relative to the polygon as given in the scenario.
    """

    time_s: float
    index: int
    xy_m: tuple[float, float]
    yaw_rad: float = 0.0


@dataclass(frozen=True)
class Contact:
    """A robot–obstacle contact: obstacle index, robot geom name, penetration depth (m, ≥ 0)."""

    obstacle: int
    robot_geom: str
    depth_m: float


class HopperSim:
    """The hopper in MuJoCo.

    Args:
        robot: Robot config (model numbers in ``sim``, ``wheels``, ``leg``, ``body``).
        scenario: Optional scenario: workspace (floor, camera), obstacles, start position.
        obstacle_height_m: Prism height; ``None`` uses ``robot.sim.obstacle_height_m``.
    """

    def __init__(
        self,
        robot: RobotConfig,
        scenario: Scenario | None = None,
        *,
        obstacle_height_m: float | None = None,
    ) -> None:
        self.robot = robot
        self.scenario = scenario
        ws = scenario.workspace if scenario is not None else (-2.0, -2.0, 2.0, 2.0)
        polys = list(scenario.obstacles) if scenario is not None else []
        xml = build_mjcf(robot, workspace=ws, obstacles=polys, obstacle_height_m=obstacle_height_m)
        # ArUco markers on the floor (visual only, contype 0) so the overhead camera is
        # calibrated exactly as a real one would be (`polyhop calibrate`, docs/perception.md).
        sim_cfg = robot.sim
        self.markers = markers_for_camera(
            ws, sim_cfg.camera_fovy_deg, sim_cfg.camera_width_px / sim_cfg.camera_height_px
        )
        self.xml, self._assets = add_markers(xml, self.markers)
        self.model = mujoco.MjModel.from_xml_string(self.xml, self._assets)
        self.data = mujoco.MjData(self.model)
        m = self.model
        name = mujoco.mj_name2id
        J, G, B, A = (
            mujoco.mjtObj.mjOBJ_JOINT,
            mujoco.mjtObj.mjOBJ_GEOM,
            mujoco.mjtObj.mjOBJ_BODY,
            mujoco.mjtObj.mjOBJ_ACTUATOR,
        )
        self._wheel_qvel = np.array([m.jnt_dofadr[name(m, J, n)] for n in WHEEL_NAMES])
        foot_j = name(m, J, "foot")
        self._foot_qpos = int(m.jnt_qposadr[foot_j])
        self._foot_qvel = int(m.jnt_dofadr[foot_j])
        self._wheel_act = np.array([name(m, A, n) for n in WHEEL_NAMES])
        self._foot_act = name(m, A, "foot")
        self._touch = int(m.sensor_adr[name(m, mujoco.mjtObj.mjOBJ_SENSOR, "foot_touch")])
        self._robot_geoms = {name(m, G, n): n for n in ROBOT_COLLISION_GEOMS}
        self._obstacle_geoms = {name(m, G, f"obstacle_{i}"): i for i in range(len(polys))}
        self._obstacle_mocap = [
            int(m.body_mocapid[name(m, B, f"obstacle_{i}")]) for i in range(len(polys))
        ]
        self._local = [obstacle_geometry(p)[1] for p in polys]
        self._home = np.array([obstacle_geometry(p)[0] for p in polys]).reshape(-1, 2)
        self._script: list[ObstacleMove] = []
        self._renderer: mujoco.Renderer | None = None
        start = scenario.start[:2] if scenario is not None else (0.0, 0.0)
        self.reset(start_xy=start)

    # -- time and stepping ---------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.data.time)

    @property
    def timestep_s(self) -> float:
        return float(self.model.opt.timestep)

    @property
    def n_obstacles(self) -> int:
        return len(self._local)

    def reset(
        self,
        start_xy: Sequence[float] | None = None,
        height_m: float | None = None,
        yaw_rad: float = 0.0,
    ) -> None:
        """Robot at rest at ``start_xy`` (m, world), torso at ``height_m``, leg extended;
        obstacles back home; time 0; script kept (its moves run again)."""
        mujoco.mj_resetData(self.model, self.data)
        d = self.data
        if start_xy is None:
            start_xy = self.scenario.start[:2] if self.scenario is not None else (0.0, 0.0)
        z = self.robot.sim.initial_height_m if height_m is None else float(height_m)
        d.qpos[0:3] = [float(start_xy[0]), float(start_xy[1]), z]
        d.qpos[3:7] = [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]
        for i in range(self.n_obstacles):
            self._set_mocap(i, self._home[i], 0.0)
        self._pending = sorted(self._script, key=lambda mv: mv.time_s)
        mujoco.mj_forward(self.model, d)

    def step(self, wheel_torque_nm: np.ndarray, foot_force_n: float, n_steps: int = 1) -> None:
        """Hold the actuator inputs for ``n_steps`` physics steps.

        Args:
            wheel_torque_nm: ``(3,)`` wheel motor torques, N m (clamped to the actuator range).
            foot_force_n: Foot motor force, N, positive compresses the spring.
            n_steps: Physics steps of ``timestep_s``.
        """
        d = self.data
        d.ctrl[self._wheel_act] = wheel_torque_nm
        d.ctrl[self._foot_act] = foot_force_n
        for _ in range(n_steps):
            if self._pending and self._pending[0].time_s <= d.time:
                self._apply_due_moves()
            mujoco.mj_step(self.model, d)

    # -- measurements ----------------------------------------------------------------------
    def wheel_speeds(self) -> np.ndarray:
        """``(3,)`` wheel speeds relative to the torso, rad/s."""
        return self.data.qvel[self._wheel_qvel].copy()

    def measure(
        self,
        seq: int = 0,
        *,
        wheel_torque_nm: np.ndarray | None = None,
        flags: int = 0,
        last_command_seq: int = 0,
    ) -> RobotState:
        """The state the robot's sensors report (perfect measurement of the torso pose/twist,
        encoders, foot switch). ``stamp_s`` is simulated time."""
        d = self.data
        q = d.qpos
        v = d.qvel
        tau = d.ctrl[self._wheel_act] if wheel_torque_nm is None else wheel_torque_nm
        return RobotState(
            seq=seq,
            stamp_s=float(d.time),
            pos_m=q[0:3].copy(),
            quat_wxyz=q[3:7].copy(),
            vel_mps=v[0:3].copy(),
            omega_radps=v[3:6].copy(),
            wheel_speed_radps=v[self._wheel_qvel].copy(),
            wheel_torque_nm=np.array(tau),
            foot_compression_m=float(q[self._foot_qpos]),
            foot_velocity_mps=float(v[self._foot_qvel]),
            contact=bool(d.sensordata[self._touch] > self.robot.sim.foot_touch_threshold_n),
            flags=flags,
            last_command_seq=last_command_seq,
        )

    def contacts(self) -> list[Contact]:
        """Robot–obstacle contacts active now (MuJoCo's contact list; floor ignored)."""
        d = self.data
        out = []
        for k in range(d.ncon):
            c = d.contact[k]
            g1, g2 = int(c.geom1), int(c.geom2)
            for a, b in ((g1, g2), (g2, g1)):
                if a in self._robot_geoms and b in self._obstacle_geoms:
                    out.append(
                        Contact(
                            self._obstacle_geoms[b], self._robot_geoms[a], max(0.0, -float(c.dist))
                        )
                    )
        return out

    # -- obstacles -------------------------------------------------------------------------
    def _set_mocap(self, i: int, xy: Sequence[float], yaw_rad: float) -> None:
        mid = self._obstacle_mocap[i]
        self.data.mocap_pos[mid] = [float(xy[0]), float(xy[1]), 0.0]
        self.data.mocap_quat[mid] = [math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]

    def move_obstacle(self, index: int, xy_m: Sequence[float], yaw_rad: float = 0.0) -> None:
        """Put obstacle ``index`` with its centroid at ``xy_m`` (m, world), rotated by
        ``yaw_rad`` about world z relative to its scenario shape.

        Raises:
            IndexError: no such obstacle.
        """
        if not 0 <= index < self.n_obstacles:
            raise IndexError(f"obstacle index {index} out of range 0..{self.n_obstacles - 1}")
        if not (all(math.isfinite(float(v)) for v in xy_m) and math.isfinite(yaw_rad)):
            raise ValueError(f"obstacle pose must be finite, got xy={xy_m!r} yaw={yaw_rad!r}")
        self._set_mocap(index, xy_m, yaw_rad)
        mujoco.mj_kinematics(self.model, self.data)

    def schedule(self, moves: Sequence[ObstacleMove]) -> None:
        """Set the obstacle script (replaces the previous one; applied as time passes)."""
        for mv in moves:
            if not 0 <= mv.index < self.n_obstacles:
                raise IndexError(f"scripted move for obstacle {mv.index}: out of range")
        self._script = list(moves)
        self._pending = sorted(
            (mv for mv in self._script if mv.time_s >= self.time_s), key=lambda mv: mv.time_s
        )

    def _apply_due_moves(self) -> None:
        while self._pending and self._pending[0].time_s <= self.data.time:
            mv = self._pending.pop(0)
            log.debug(
                "t=%.3f: obstacle %d -> %s yaw %.2f", self.data.time, mv.index, mv.xy_m, mv.yaw_rad
            )
            self.move_obstacle(mv.index, mv.xy_m, mv.yaw_rad)

    def obstacle_polygon_at(
        self, index: int, xy_m: Sequence[float], yaw_rad: float = 0.0
    ) -> np.ndarray:
        """``(k, 2)`` footprint obstacle ``index`` would have with its centroid at ``xy_m``
        (m, world) and turned ``yaw_rad`` from its scenario shape (as :meth:`move_obstacle`)."""
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        return self._local[index] @ np.array([[c, -s], [s, c]]).T + np.asarray(xy_m, float)

    def obstacle_polygons(self) -> list[np.ndarray]:
        """Current obstacle footprints: ``(k, 2)`` float64 vertices, m, world frame."""
        out = []
        for i, local in enumerate(self._local):
            mid = self._obstacle_mocap[i]
            w, _, _, z = self.data.mocap_quat[mid]
            yaw = 2.0 * math.atan2(z, w)
            c, s = math.cos(yaw), math.sin(yaw)
            rot = np.array([[c, -s], [s, c]])
            out.append(local @ rot.T + self.data.mocap_pos[mid, :2])
        return out

    # -- rendering -------------------------------------------------------------------------
    def render(self, camera: str = "overhead") -> np.ndarray:
        """Image from ``camera``: ``(H, W, 3)`` uint8 RGB (size from ``sim.camera_*_px``).

        Needs an OpenGL context: set ``MUJOCO_GL=egl`` or ``osmesa`` before importing mujoco
        on a headless machine (the Makefile and ``.ci/run`` do).
        """
        if self._renderer is None:
            s = self.robot.sim
            self._renderer = mujoco.Renderer(self.model, s.camera_height_px, s.camera_width_px)
            flags = self._renderer.scene.flags
            for f in (
                mujoco.mjtRndFlag.mjRND_SHADOW,
                mujoco.mjtRndFlag.mjRND_REFLECTION,
                mujoco.mjtRndFlag.mjRND_SKYBOX,
            ):
                flags[f] = 0
        self._renderer.update_scene(self.data, camera)
        return self._renderer.render()

    def close(self) -> None:
        """Free the renderer (idempotent)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
