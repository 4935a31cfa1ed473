"""``polyhop service sim``: the MuJoCo hopper at the robot end of the link, plus ground truth.

What it does, every tick (1 ms of simulated time, paced to the wall clock):

* the robot end of the UDP link: apply the newest command (zero torque and force after
  ``watchdog_s`` without one; physics waits for the first command, so the robot is not
  dropped before control is up), step :class:`polyhop.sim.simulator.HopperSim`, send the
  measured state;
* the ground-truth obstacle source of sim mode (until perception lands): publish the simulator's
  obstacle polygons on ``obstacles`` at ``obstacles_hz``, applying the scripted obstacle motion
  (``moves``: at a sim time, move obstacle ``index`` to ``xy_m``, or onto the current graph path
  ``onto_path_ahead_m`` metres ahead of the robot);
* with ``camera_hz > 0``, the overhead camera rendered and published on ``camera`` (JPEG or
  raw RGB, stamped with the sim time) for perception in sim mode;
* ground truth for the run directory: torso and foot positions at ``truth_hz`` →
  ``robot.npz``; every obstacle configuration with its time → ``obstacles.jsonl``;
  robot–obstacle contacts from MuJoCo's contact list; whether and when the goal was reached
  (status metrics ``goal_reached``, ``time_to_goal_s``: the launcher stops on them); the goal
  is the scenario's until the planner accepts another (``GraphPath.goal_m``).

The robot side (command validation, clipping, wheel speed limit, watchdog, "waiting" until the
first command) is the hopper issue's :class:`polyhop.sim.robot.SimRobot`, the packets are
:mod:`polyhop.control.protocol` (``docs/robot-link.md``), the same ones the controller's
:class:`polyhop.control.udp.UdpLink` speaks.
"""

from __future__ import annotations

import json
import logging
import math
import select
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import numpy as np

from polyhop.deploy.messages import Camera, GraphPath, Obstacles
from polyhop.deploy.service import Service, ServiceContext

__all__ = ["SimServiceConfig", "RobotEndConfig", "MoveSpec", "SimService"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class MoveSpec:
    """One scripted obstacle move.

    Exactly one of ``xy_m`` and ``onto_path_ahead_m`` is set.
    """

    t_s: float  # sim time of the move, s
    index: int = -1  # obstacle index (scenario order); -1: the one nearest to the target point
    xy_m: Optional[tuple[float, float]] = None  # new centroid, m, world frame
    onto_path_ahead_m: Optional[float] = None  # target: this far ahead along the current path
    yaw_rad: float = 0.0  # rotation relative to the scenario polygon

    def __post_init__(self) -> None:
        if (self.xy_m is None) == (self.onto_path_ahead_m is None):
            raise ValueError("a move needs exactly one of xy_m and onto_path_ahead_m")


@dataclass(frozen=True, kw_only=True)
class RobotEndConfig:
    """The robot end of the UDP link (the controller's ``UdpLinkConfig`` mirrored)."""

    bind_host: str = "127.0.0.1"  # commands arrive here ...
    robot_port: int = 47001  # ... on this port (the controller's link.robot_port)
    controller_host: str = "127.0.0.1"  # states go to the controller here ...
    controller_port: int = 47002  # ... on this port (the controller's link.bind_port)
    key_file: Optional[Path] = None  # the controller's link.key_file (docs/robot-link.md)
    seq_window: int = 1000  # largest forward step of the controller's seq accepted while live

    def __post_init__(self) -> None:
        for name in ("robot_port", "controller_port"):
            v = getattr(self, name)
            if not 0 < v < 65536:
                raise ValueError(f"{name} must be a UDP port 1..65535, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class SimServiceConfig:
    rate_hz: float = 1000.0  # ticks per second of wall clock; each advances steps_per_tick ms
    steps_per_tick: int = 1  # physics steps per tick
    link: RobotEndConfig = field(default_factory=RobotEndConfig)  # UDP robot link (robot end)
    watchdog_s: float = 0.05  # no command for this long: zero torque and force
    # lockstep: after sending state k, wait (up to watchdog_s) for the command computed from it
    # before stepping, so a busy machine slows the simulation down instead of starving the
    # closed loop (HIL lockstep, never faster than real time). realtime: step every tick with
    # the newest command, like the real robot.
    sync: Literal["lockstep", "realtime"] = "lockstep"
    obstacles_hz: float = 10.0  # ground-truth obstacle publication rate
    publish_obstacles: bool = True  # False in replay mode: perception reports the obstacles
    truth_hz: float = 200.0  # ground-truth sampling rate for robot.npz
    goal_tolerance_m: float = 0.15  # torso within this of the goal (xy) counts as reached
    moves: tuple[MoveSpec, ...] = ()  # scripted obstacle motion
    # > 0: before every obstacle publication, nudge the obstacle farthest from the start-goal
    # line by ±jitter_m (alternately), so that every obstacle message is a change (benchmarks
    # of the obstacle-change -> reference latency); the robot never comes near it.
    jitter_m: float = 0.0
    camera_hz: float = 0.0  # > 0: render the overhead camera and publish it on `camera`
    camera_format: Literal["jpeg", "rgb8"] = "jpeg"  # jpeg needs OpenCV; rgb8 is raw
    jpeg_quality: int = 90  # 1..100

    def __post_init__(self) -> None:
        if not (self.camera_hz >= 0 and 1 <= self.jpeg_quality <= 100):
            raise ValueError(
                f"camera_hz must be >= 0 and jpeg_quality in 1..100, got "
                f"{self.camera_hz!r}, {self.jpeg_quality!r}"
            )
        for name in ("rate_hz", "obstacles_hz", "truth_hz", "watchdog_s", "goal_tolerance_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        if self.steps_per_tick < 1:
            raise ValueError(f"steps_per_tick must be >= 1, got {self.steps_per_tick!r}")


def _point_along(cp: np.ndarray, robot_xy: np.ndarray, ahead_m: float) -> Optional[np.ndarray]:
    """The point ``ahead_m`` along the sampled chain ``cp (S, 4, 2)`` from the sample nearest
    ``robot_xy``; ``None`` if the path ends sooner."""
    from polyhop.planning.bezier import bernstein

    b = bernstein(cp.shape[1] - 1, np.linspace(0.0, 1.0, 16))
    pts = np.einsum("nj,sjd->snd", b, cp).reshape(-1, 2)
    i0 = int(np.argmin(np.hypot(*(pts - robot_xy).T)))
    seg = np.hypot(*np.diff(pts[i0:], axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    j = int(np.searchsorted(arc, ahead_m))
    return None if j >= len(arc) else pts[i0 + j]


class SimService(Service):
    NAME = "sim"
    CONFIG = SimServiceConfig

    def __init__(self, config: SimServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.sim = None
        self.robot_side = None
        self._port = None  # RobotPort: the robot end of the UDP link
        self._started = False
        self._truth: dict[str, list] = {
            "t": [],
            "torso_pos": [],
            "foot_pos": [],
            "torso_quat": [],
            "contact": [],
        }
        self._next_truth = 0.0
        self._next_obs = 0.0
        self._next_cam = 0.0
        self._obs_log = None
        self._moves: list[MoveSpec] = sorted(config.moves, key=lambda m: m.t_s)
        self._in_contact = False
        self._goal: Optional[np.ndarray] = None
        self._goal_id = -1  # GraphPath.goal_id of the goal held (-1: the scenario's)
        self._goal_set_t = 0.0
        self._wall_start = None
        self._last_t = 0.0
        self._jitter_idx: Optional[int] = None
        self._jitter_home = None
        self._jitter_sign = 1.0

    def configure(self) -> None:
        from polyhop.config import ConfigError

        if self.config.camera_hz > 0:
            from polyhop.headless import HeadlessGLError, ensure_headless_gl

            try:
                ensure_headless_gl()  # before mujoco is imported: it picks its GL backend then
            except HeadlessGLError as e:
                raise ConfigError(f"camera_hz {self.config.camera_hz:g}: {e}") from None
        import mujoco

        from polyhop.planning.scenario import load_scenario
        from polyhop.robot import load_robot
        from polyhop.sim.robot import SimRobot
        from polyhop.sim.simulator import HopperSim

        if self.ctx.scenario is None:
            raise ValueError("the sim needs --scenario (obstacles, start, goal)")
        self.scenario = load_scenario(self.ctx.scenario)
        self.robot = load_robot(self.ctx.robot_config)
        self.sim = HopperSim(self.robot, self.scenario)
        self.robot_side = SimRobot(
            self.sim, watchdog_s=self.config.watchdog_s, wait_for_command=True
        )
        self._foot_site = mujoco.mj_name2id(self.sim.model, mujoco.mjtObj.mjOBJ_SITE, "foot_site")
        self._goal = np.asarray(self.scenario.goal[:2], dtype=float)
        c = self.config.link
        from polyhop.control.protocol import KeyFileError
        from polyhop.control.udp import RobotPort

        try:
            self._port = RobotPort(
                c.bind_host,
                c.robot_port,
                c.controller_host,
                c.controller_port,
                c.key_file,
                self.config.watchdog_s,
                seq_window=c.seq_window,
            )
        except (KeyFileError, ValueError) as e:
            raise ConfigError(f"sim link: {e}") from None
        bus = self.ctx.bus
        bus.subscribe(self.inbox, "graph_path", GraphPath, timeout_s=math.inf)
        self.obs_pub = (
            bus.publisher(Obstacles, realtime=True) if self.config.publish_obstacles else None
        )
        self.cam_pub = bus.publisher(Camera) if self.config.camera_hz > 0 else None
        if self.ctx.run_dir is not None:
            self._obs_log = open(self.ctx.output_path("obstacles.jsonl"), "w")
        self._log_obstacles("initial")
        self.metrics.update({"goal_reached": 0.0, "contacts": 0.0, "sim_time_s": 0.0})

    # -- per tick ----------------------------------------------------------------------------
    def step(self, now_s: float) -> None:
        sim, rs, c = self.sim, self.robot_side, self.config
        got = self._receive()
        if self._started and c.sync == "lockstep" and not got:
            got = self._await_command(sim.time_s, now_s + c.watchdog_s)
        if not self._started and not rs.waiting:
            self._started = True
            self._wall_start = time.monotonic()
            log.info("sim: first command received, physics running")
        for _ in range(c.steps_per_tick):
            self._apply_moves()
            rs.tick(sim.time_s)
            self._check_contacts()
        if sim.time_s < self._last_t:
            self.counters["sim_resets"] += 1
            self.health = "error"
            self.last_error = "MuJoCo reset the simulation (unstable: NaN/huge accelerations)"
            log.error("sim: %s at t=%.3f s", self.last_error, self._last_t)
        self._last_t = sim.time_s
        if not self._port.send(rs.state()):
            self.counters["states_unsent"] += 1
        t = sim.time_s
        if t >= self._next_truth:
            self._next_truth = t + 1.0 / c.truth_hz
            self._record_truth(t)
        now = time.monotonic()
        if now >= self._next_obs:
            self._next_obs = now + 1.0 / c.obstacles_hz
            self._publish_obstacles(t)
        if self.cam_pub is not None and now >= self._next_cam:
            self._next_cam = now + 1.0 / c.camera_hz
            self._publish_camera(t)
        self._check_goal(t)
        self.metrics["sim_time_s"] = t
        if self._started and now > self._wall_start:
            self.metrics["real_time_factor"] = t / (now - self._wall_start)

    def _receive(self, match_t: Optional[float] = None) -> bool:
        """Offer every waiting command to the robot side; whether one computed from the state
        at sim time ``match_t`` (default: now) was among them."""
        t = self.sim.time_s if match_t is None else match_t
        matched = False
        for cmd in self._port.receive(max_packets=256, on_reject=self._rejected):
            if self.robot_side.offer(cmd, self.sim.time_s) and abs(cmd.stamp_s - t) < 1e-6:
                matched = True
        return matched

    def _rejected(self, reason: str) -> None:
        """A command packet the link refused: counted here by reason, and by the robot end
        (which raises REJECTED for an authenticated one: :meth:`SimRobot.note_rejected`)."""
        self.counters[f"link_rejected.{reason}"] += 1
        self.robot_side.note_rejected(reason)

    def _await_command(self, t: float, deadline: float) -> bool:
        """Lockstep: wait for the command computed from the state at sim time ``t``."""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                self.counters["lockstep_timeouts"] += 1
                return False
            r, _, _ = select.select([self._port.sock], [], [], left)
            if r and self._receive(t):
                return True

    def _check_contacts(self) -> None:
        hits = self.sim.contacts()
        if hits and not self._in_contact:
            self.counters["contacts"] += 1
            self.metrics["contacts"] = float(self.counters["contacts"])
            h = hits[0]
            log.warning(
                "sim: robot %s touches obstacle %d at t=%.3f s (depth %.4f m)",
                h.robot_geom,
                h.obstacle,
                self.sim.time_s,
                h.depth_m,
            )
            if self._obs_log is not None:  # on disk at once: a killed sim still tells it
                self._obs_log.write(
                    json.dumps(
                        {
                            "t_s": self.sim.time_s,
                            "wall_ns": time.time_ns(),
                            "event": "contact",
                            "robot_geom": h.robot_geom,
                            "obstacle": int(h.obstacle),
                            "depth_m": float(h.depth_m),
                        }
                    )
                    + "\n"
                )
                self._obs_log.flush()
        if hits:
            self.counters["contact_steps"] += 1
        self._in_contact = bool(hits)

    def _record_truth(self, t: float) -> None:
        d = self.sim.data
        tr = self._truth
        tr["t"].append(t)
        tr["torso_pos"].append(d.qpos[0:3].copy())
        tr["torso_quat"].append(d.qpos[3:7].copy())
        tr["foot_pos"].append(d.site_xpos[self._foot_site].copy())
        tr["contact"].append(self._in_contact)

    def _check_goal(self, t: float) -> None:
        # the goal is the planner's (an accepted goal: a rejected one never becomes it)
        gp = self.inbox.get("graph_path")
        if (
            gp.new
            and gp.msg is not None
            and gp.msg.goal_accepted
            and gp.msg.goal_m.size
            and gp.msg.goal_id != self._goal_id
        ):
            self._goal_id = gp.msg.goal_id
            new = np.asarray(gp.msg.goal_m[:2], dtype=float)
            if not np.array_equal(new, self._goal):
                self._goal = new
                self._goal_set_t = t
                self.metrics["goal_reached"] = 0.0
                self.metrics.pop("time_to_goal_s", None)
                log.info("sim: new goal (%.2f, %.2f) at t=%.2f s", *self._goal, t)
        self.metrics["goal_x"], self.metrics["goal_y"] = float(self._goal[0]), float(self._goal[1])
        if not self._started or self.metrics.get("goal_reached"):
            return
        xy = self.sim.data.qpos[0:2]
        if math.hypot(xy[0] - self._goal[0], xy[1] - self._goal[1]) <= self.config.goal_tolerance_m:
            self.metrics["goal_reached"] = 1.0
            self.metrics["time_to_goal_s"] = t - self._goal_set_t
            log.info("sim: goal reached after %.2f s", t - self._goal_set_t)

    # -- obstacles ---------------------------------------------------------------------------
    def _apply_moves(self) -> None:
        t = self.sim.time_s
        while self._moves and self._moves[0].t_s <= t:
            mv = self._moves.pop(0)
            target = np.array(mv.xy_m, dtype=float) if mv.xy_m is not None else None
            if target is None:
                gp = self.inbox.get("graph_path", mark=False).msg
                if gp is None or not gp.ok:
                    log.warning("sim: move at t=%.2f skipped: no current path", mv.t_s)
                    continue
                target = _point_along(
                    np.asarray(gp.control_points_m),
                    self.sim.data.qpos[0:2].copy(),
                    mv.onto_path_ahead_m,
                )
                if target is None:
                    log.warning(
                        "sim: move at t=%.2f skipped: path shorter than %.2f m",
                        mv.t_s,
                        mv.onto_path_ahead_m,
                    )
                    continue
            idx = mv.index
            if idx < 0:
                cents = np.array([p.mean(axis=0) for p in self.sim.obstacle_polygons()])
                idx = int(np.argmin(np.hypot(*(cents - target).T)))
            if self._lands_on_robot(self.sim.obstacle_polygon_at(idx, target, mv.yaw_rad)):
                # a script that drops an obstacle onto the robot tests nothing a planner or
                # controller could avoid: said and skipped
                self.counters["obstacle_moves_skipped"] += 1
                log.warning(
                    "sim: move at t=%.2f skipped: obstacle %d at (%.2f, %.2f) would "
                    "land on the robot",
                    mv.t_s,
                    idx,
                    *target,
                )
                continue
            self.sim.move_obstacle(idx, target, mv.yaw_rad)
            self.counters["obstacle_moves"] += 1
            log.info("sim: t=%.2f s obstacle %d moved to (%.2f, %.2f)", t, idx, *target)
            self._log_obstacles(f"move {idx}")
            self._next_obs = 0.0  # publish the change at once

    def _lands_on_robot(self, polygon: np.ndarray) -> bool:
        """Whether the polygon meets the robot's body cover around its torso now."""
        from polyhop.planning.cut import points_hit
        from polyhop.planning.obstacles import ObstacleSet

        obs = ObstacleSet.from_polygons([polygon], self.robot.body_cover_m())
        return bool(points_hit(self.sim.data.qpos[0:2], obs)[0])

    def _jitter(self) -> None:
        sim = self.sim
        if self._jitter_idx is None:
            a, b = np.asarray(self.scenario.start[:2]), np.asarray(self.scenario.goal[:2])
            d = b - a
            n = np.array([-d[1], d[0]]) / max(np.hypot(*d), 1e-9)
            cents = np.array([p.mean(axis=0) for p in sim.obstacle_polygons()])
            self._jitter_idx = int(np.argmax(np.abs((cents - a) @ n)))
            self._jitter_home = cents[self._jitter_idx]
        self._jitter_sign = -self._jitter_sign
        xy = self._jitter_home + np.array([self._jitter_sign * self.config.jitter_m, 0.0])
        sim.move_obstacle(self._jitter_idx, xy)
        self.counters["obstacle_jitters"] += 1
        if self._obs_log is not None:
            poly = sim.obstacle_polygons()[self._jitter_idx]
            self._obs_log.write(
                json.dumps(
                    {
                        "t_s": sim.time_s,
                        "wall_ns": time.time_ns(),
                        "event": "jitter",
                        "index": self._jitter_idx,
                        "polygon": np.round(poly, 6).tolist(),
                    }
                )
                + "\n"
            )

    def _publish_obstacles(self, t: float) -> None:
        if self.config.jitter_m > 0 and self.sim.n_obstacles:
            self._jitter()
        if self.obs_pub is None:  # replay mode: the obstacles are perception's
            return
        polys = self.sim.obstacle_polygons()
        self.obs_pub.put(
            Obstacles.from_polygons(polys, source="sim_truth", header=self.obs_pub.header(), t_s=t)
        )

    def _publish_camera(self, t: float) -> None:
        """Render the overhead camera (headless: the backend :func:`configure` chose)."""
        try:
            rgb = self.sim.render()
            h, w = rgb.shape[:2]
            if self.config.camera_format == "jpeg":
                import cv2

                ok, buf = cv2.imencode(
                    ".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.config.jpeg_quality]
                )
                if not ok:
                    raise RuntimeError("cv2.imencode failed")
                data, fmt = buf.tobytes(), "jpeg"
            else:
                data, fmt = rgb.tobytes(), "rgb8"
        except Exception as e:  # no GL context, no OpenCV: say it once, stop trying
            log.error("sim: camera disabled: %s (set MUJOCO_GL=egl or osmesa)", e)
            self.last_error = f"camera: {e}"
            self.cam_pub = None
            return
        self.cam_pub.put(
            Camera(header=self.cam_pub.header(), format=fmt, width=w, height=h, data=data, t_s=t)
        )
        self.counters["camera_frames"] += 1

    def _log_obstacles(self, why: str) -> None:
        if self._obs_log is None:
            return
        polys = [np.round(p, 6).tolist() for p in self.sim.obstacle_polygons()]
        self._obs_log.write(
            json.dumps(
                {"t_s": self.sim.time_s, "wall_ns": time.time_ns(), "event": why, "polygons": polys}
            )
            + "\n"
        )
        self._obs_log.flush()

    # -- end ---------------------------------------------------------------------------------
    def shutdown(self) -> None:
        if self._shut:
            return
        if self._port is not None:
            self._port.close()
            self._port = None
        if self._obs_log is not None:
            self._obs_log.close()
            self._obs_log = None
        if self.ctx.run_dir is not None and self.sim is not None:
            tr = self._truth
            np.savez(
                self.ctx.output_path("robot.npz"),
                t=np.asarray(tr["t"], dtype=float),
                torso_pos=np.asarray(tr["torso_pos"], dtype=float).reshape(-1, 3),
                torso_quat=np.asarray(tr["torso_quat"], dtype=float).reshape(-1, 4),
                foot_pos=np.asarray(tr["foot_pos"], dtype=float).reshape(-1, 3),
                contact=np.asarray(tr["contact"], dtype=bool),
            )
        if self.sim is not None:
            self.sim.close()
        super().shutdown()

    def report(self) -> dict:
        robot_side = self.robot_side.counters.as_dict() if self.robot_side else {}
        return {
            "robot_side": robot_side,
            "contacts": int(self.counters["contacts"]),
            "contact_steps": int(self.counters["contact_steps"]),
            "goal_reached": bool(self.metrics.get("goal_reached")),
            "time_to_goal_s": self.metrics.get("time_to_goal_s"),
            "sim_time_s": self.metrics.get("sim_time_s", 0.0),
            "real_time_factor": self.metrics.get("real_time_factor"),
        }
