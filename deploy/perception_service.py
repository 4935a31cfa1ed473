"""``polyhop service perception``: camera → obstacles at camera rate, on the bus.

Every tick the service reads the newest frame from its camera (a device in hardware mode, the
sim's ``camera`` topic in sim mode, a video in replay), runs the
:class:`~polyhop.perception.pipeline.Perception` pipeline and publishes the ``obstacles``
message stamped with the frame's time (``t_s``) — so the planner sees obstacles "as of" the
frame, not as of their arrival. No new frame, no message (the planner's input timeout notices a
dead camera). At most ``camera_out_hz`` (2 Hz) it also republishes what it sees on ``camera``
(JPEG, scaled to ``camera_out_width``) for the visualiser's camera view; not for a ``topic``
camera, whose frames are on the bus already. The heartbeat carries ``frames``, ``published``,
``lost`` and the latency from frame acquisition to publication (``latency_ms_p50/p99``).

The robot itself is in the camera's view on the real robot: in hardware mode (``robot_mask:
auto``) the service takes its pose from control's ``state`` (position moved back by the
velocity to the frame's exposure, ``frame.stamp_ns − camera_latency_s``; both clocks are this
machine's) and drops the instances that are the robot (:mod:`polyhop.perception.robot_mask`;
counted as ``robot_mask.dropped``). A state that does not locate the robot now — none within
``state_timeout_s``, one whose robot clock stopped advancing for that long, or one sent with
the robot link down (``link_ok`` false: control republishes the last state it had) — leaves
the frame unmasked: the robot may then appear as an obstacle on itself and the planner holds
it, which is safe. That is counted as ``robot_mask.no_state``, with health ``degraded`` and the
reason in ``last_error``. Replayed videos were recorded with the robot out of view: no mask.

In hardware mode the camera's calibration (and, when it names one, the camera source) come from
the site config (``--site``, :mod:`polyhop.deploy.site`): its edits go before
``perception_overrides``. Before the run (:meth:`PerceptionService.check`, the launcher's
preflight) and at ``configure`` the service refuses, as a configuration error, what would make
every frame useless: no calibration or an unreadable one, a ``fake`` or ``topic`` camera in
hardware mode, a robot mask it cannot draw, a site workspace the camera does not see; the
preflight also refuses a camera source that is not there (no ``/dev/videoN``, a missing or
undecodable video, frames of another size than the calibration's).

A file source (video, folder) that ends stops the service (exit 0) unless ``exit_at_end`` is
false; ``report()`` adds the latency samples to ``metrics/perception.json``. With a run
directory, every published obstacle set is also appended to ``obstacles_perception.jsonl``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import signal
import time
from dataclasses import dataclass
from typing import Callable, Literal, Optional

import numpy as np

from polyhop.config import ConfigError
from polyhop.deploy.messages import Header, Obstacles
from polyhop.deploy.service import Service, ServiceContext, percentiles

__all__ = ["PerceptionServiceConfig", "PerceptionService"]

log = logging.getLogger(__name__)


def obstacles_message(result, *, source: str = "perception", header=None) -> Obstacles:
    """A :class:`~polyhop.perception.pipeline.PerceptionResult` as the ``obstacles`` message.

    Raises:
        ValueError: the polygons are in pixels (no calibration).
    """
    if result.frame != "world":
        raise ValueError("obstacles messages carry world-frame polygons: give a calibration")
    return Obstacles.from_polygons(
        result.polygons, source=source, header=header or Header(), t_s=result.t_s
    )


@dataclass(frozen=True, kw_only=True)
class PerceptionServiceConfig:
    """``configs/services/perception.yaml``."""

    rate_hz: float = 30.0  # loop rate: an upper bound on frames processed per second
    # absolute, relative to the current directory, or a shipped configs/... file
    perception_config: str = "configs/perception/default.yaml"
    perception_overrides: tuple[str, ...] = ()  # edits of that file, e.g. ["camera.index=1"]
    exit_at_end: bool = True  # a video or folder source that ends stops the service
    log_obstacles: bool = True  # with a run dir: append each message to obstacles_perception.jsonl
    wait_for_subscriber_s: float = 0.0  # before the first frame, wait this long for a subscriber
    # drop the robot itself from the obstacles, located from control's state (module
    # docstring): auto = in hardware mode only
    robot_mask: Literal["auto", "on", "off"] = "auto"
    state_timeout_s: float = 0.2  # an older state does not locate the robot (frame unmasked)
    # exposure -> read() of a frame (the camera's own latency: measure it, e.g. by filming a
    # clock); the robot is placed where it was at the exposure
    camera_latency_s: float = 0.0
    # no frame for this long from a live source: status no_frame (health degraded)
    no_frame_s: float = 0.5
    # frames republished on `camera` for watching (viz's camera view), as JPEG, at most this
    # often (0: none); not with a `topic` camera, whose frames are on the bus already
    camera_out_hz: float = 2.0
    camera_out_width: int = 640  # px: wider frames are scaled down to this (aspect kept)
    camera_out_quality: int = 80  # JPEG quality, 1..100

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if not (math.isfinite(self.state_timeout_s) and self.state_timeout_s > 0):
            raise ValueError(
                f"state_timeout_s must be finite and > 0, got {self.state_timeout_s!r}"
            )
        if not (math.isfinite(self.camera_latency_s) and 0 <= self.camera_latency_s < 1):
            raise ValueError(f"camera_latency_s must be in [0, 1), got {self.camera_latency_s!r}")
        if not (math.isfinite(self.camera_out_hz) and self.camera_out_hz >= 0):
            raise ValueError(f"camera_out_hz must be finite and >= 0, got {self.camera_out_hz!r}")
        if not 16 <= self.camera_out_width <= 4096:
            raise ValueError(
                f"camera_out_width must be in [16, 4096] px, got {self.camera_out_width!r}"
            )
        if not 1 <= self.camera_out_quality <= 100:
            raise ValueError(
                f"camera_out_quality must be in [1, 100], got {self.camera_out_quality!r}"
            )


def _calibration(cfg, config: PerceptionServiceConfig, site_path=None):
    """The calibration the config names (the site config's, with ``--site``), loaded.

    Raises:
        ConfigError: none named, or the file cannot be used.
    """
    from polyhop.perception.calibration import load_calibration
    from polyhop.perception.errors import CalibrationError

    if cfg.calibration is None:
        raise ConfigError(
            "the perception service needs a calibration (set calibration: in the site config, "
            f"in {config.perception_config} or perception_overrides)",
            source=str(config.perception_config),
            path="calibration",
        )
    try:
        return load_calibration(cfg.calibration)
    except CalibrationError as e:
        raise ConfigError(
            f"{e} (make one with `polyhop calibrate`, docs/perception.md)",
            source=str(site_path or config.perception_config),
            path="calibration",
        ) from None


def site_overrides(site) -> list[str]:
    """The perception-config edits a site config makes (``calibration=...``, and
    ``camera={...}`` when the site names a camera), applied before the service's own
    ``perception_overrides``."""
    out = [f"calibration={json.dumps(str(site.calibration))}"]
    if site.camera is not None:
        out.append(f"camera={json.dumps(site.camera)}")
    return out


def perception_config(config: PerceptionServiceConfig, site_path=None):
    """The :class:`~polyhop.perception.config.PerceptionConfig` the service runs with: its
    ``perception_config`` file, the site config's calibration and camera (``--site``), then its
    ``perception_overrides``.

    Raises:
        ConfigError: naming the file or override.
    """
    from polyhop.deploy.registry import resolve_path
    from polyhop.perception.config import load_perception_config

    edits = []
    if site_path is not None:
        from polyhop.deploy.site import load_site

        edits = site_overrides(load_site(site_path))
    return load_perception_config(
        resolve_path(config.perception_config),
        overrides=edits + list(config.perception_overrides),
    )


def _check_for_the_run(cfg, calibration, config, *, mode: str, site_path) -> bool:
    """What would make every frame of this run useless or unsafe; returns whether the robot is
    masked. A camera that is not a camera in hardware mode (``fake``, the sim's ``topic``), a
    robot mask that cannot be drawn (no camera centre and no ``lean_m``), a site workspace the
    camera does not see (obstacles there would never be reported).

    Raises:
        ConfigError: naming the key.
    """
    source = str(site_path or config.perception_config)
    if mode == "hardware" and cfg.camera.type in ("fake", "topic"):
        what = (
            "a synthetic scene drawn by OpenCV"
            if cfg.camera.type == "fake"
            else "the simulator's camera topic, which nothing publishes in hardware mode"
        )
        raise ConfigError(
            f"camera.type {cfg.camera.type}: {what}, not the overhead camera; hardware mode needs "
            f"a device (or a recorded video): set camera: in the site config",
            source=source,
            path="camera.type",
        )
    mask = config.robot_mask == "on" or (config.robot_mask == "auto" and mode == "hardware")
    if mask:
        from polyhop.perception.robot_mask import robot_silhouettes

        try:
            robot_silhouettes(
                (0.0, 0.0, 0.45),
                (1.0, 0.0, 0.0, 0.0),
                cfg.robot_mask,
                calibration.camera_position_m,
            )
        except ValueError as e:
            raise ConfigError(
                str(e), source=str(config.perception_config), path="robot_mask"
            ) from None
    if site_path is not None:
        from polyhop.deploy.site import load_site, workspace_outside_view

        site = load_site(site_path)
        out = workspace_outside_view(site.workspace, calibration)
        if out is not None:
            w, h = calibration.image_size
            raise ConfigError(
                f"workspace {list(site.workspace)}: its point ({out[0]:.3g}, {out[1]:.3g}) is "
                f"outside the camera's view (calibration {site.calibration}, {w}x{h} px): "
                f"obstacles there would never be seen; shrink the workspace to what the camera "
                f"sees, or move the camera and calibrate again",
                source=str(site_path),
                path="workspace",
            )
    return mask


def _check_camera_source(cfg, calibration, source: str) -> None:
    """The camera source exists: a device file (``/dev/videoN`` for ``index`` N on Linux), a
    video or image folder that opens and whose frames have the calibration's size. A device is
    not opened (the service does that); a stream URL is not checked.

    Raises:
        ConfigError: naming ``camera.*``.
    """
    import sys
    from pathlib import Path

    from polyhop.perception.errors import PerceptionError
    from polyhop.perception.registry import create

    cam = cfg.camera
    if cam.type == "device":
        if cam.path is not None:
            if "://" not in cam.path and not Path(cam.path).exists():
                raise ConfigError(
                    f"camera.path {cam.path}: no such camera device",
                    source=source,
                    path="camera.path",
                )
        elif sys.platform.startswith("linux") and not Path(f"/dev/video{cam.index}").exists():
            raise ConfigError(
                f"camera.index {cam.index}: no camera device /dev/video{cam.index} on this "
                f"machine (is the camera plugged in? `ls /dev/video*`)",
                source=source,
                path="camera.index",
            )
        return
    if cam.type not in ("video", "folder"):
        return
    camera = create("camera", cam)
    try:
        camera.open()
        frame = camera.read()
        if frame is None:
            raise ConfigError(
                f"camera.path {cam.path}: no frame to read", source=source, path="camera.path"
            )
        h, w = frame.image.shape[:2]
        calibration.check_image((w, h), f"camera {cam.type} {cam.path}")
    except PerceptionError as e:
        raise ConfigError(str(e), source=source, path="camera.path") from None
    finally:
        camera.close()


class PerceptionService(Service):
    NAME = "perception"
    CONFIG = PerceptionServiceConfig

    @classmethod
    def check(cls, config, *, mode, scenario, site) -> None:
        """Before the run: the perception config (with the site's calibration and camera), the
        calibration file, the camera source (:func:`_check_camera_source`) and
        :func:`_check_for_the_run`."""
        cfg = perception_config(config, site)
        calibration = _calibration(cfg, config, site)
        _check_camera_source(cfg, calibration, str(site or config.perception_config))
        _check_for_the_run(cfg, calibration, config, mode=mode, site_path=site)

    def __init__(self, config: PerceptionServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.camera = None
        self.perception = None
        self.pub = None
        self._latency_ms: list[float] = []
        self._process_ms: list[float] = []
        self._log = None
        self.on_finished: Optional[Callable[[], None]] = None
        self.inbox = ctx.inbox()
        self.mask_robot = False
        self._robot_t = (-math.inf, -math.inf)  # (newest robot clock seen, monotonic when)
        self._mask_degraded = False
        self.frame_health = None
        self.camera_status = "ok"  # the newest frame's or the source's (frame_health module)
        self._camera_pub = None  # frames republished for watching (camera_out_hz)
        self._next_camera_out = 0.0
        self._camera_fault = False
        self._last_frame_at = time.monotonic()
        self._goal_input = False  # subscribed to the planner's graph_path (configure)

    def configure(self) -> None:
        from polyhop.perception.pipeline import Perception
        from polyhop.perception.registry import create

        cfg = perception_config(self.config, self.ctx.site)  # the site's calibration, camera
        calibration = _calibration(cfg, self.config, self.ctx.site)
        # refuse at start what would fail every frame (no camera centre and no lean_m for the
        # robot mask) or what the camera cannot see
        self.mask_robot = _check_for_the_run(
            cfg, calibration, self.config, mode=self.ctx.mode, site_path=self.ctx.site
        )
        self.pcfg = cfg
        kw = {"bus": self.ctx.bus} if cfg.camera.type == "topic" else {}
        self.camera = create("camera", cfg.camera, **kw)
        self.perception = Perception(cfg).open()
        if cfg.health.enabled:
            from polyhop.perception.frame_health import FrameHealth

            frozen = cfg.health.frozen == "always" or (
                cfg.health.frozen == "auto" and cfg.camera.type == "device"
            )
            self.frame_health = FrameHealth(cfg.health, check_frozen=frozen)
        self.camera.open()
        self._last_frame_at = time.monotonic()
        self.pub = self.ctx.bus.publisher(Obstacles, realtime=True)
        c = self.config
        from polyhop.deploy.messages import Camera, GraphPath

        if c.camera_out_hz > 0 and cfg.camera.type != "topic":
            self._camera_pub = self.ctx.bus.publisher(Camera)
        elif c.camera_out_hz > 0:
            log.info(
                "perception: topic camera: its frames are on the bus already, none republished"
            )

        # the planner's goal (goal_m of its answers): an obstacle on it is goal_blocked
        self.ctx.bus.subscribe(self.inbox, "graph_path", GraphPath, timeout_s=math.inf)
        self._goal_input = True
        if self.mask_robot:
            from polyhop.deploy.messages import State

            self.ctx.bus.subscribe(self.inbox, "state", State, timeout_s=c.state_timeout_s)
        if self.config.wait_for_subscriber_s > 0:  # a one-shot replay must not talk to nobody
            deadline = time.monotonic() + self.config.wait_for_subscriber_s
            while not self.pub.matched and time.monotonic() < deadline:
                time.sleep(0.02)
            if not self.pub.matched:
                log.warning(
                    "perception: no subscriber for obstacles after %.1f s; going on",
                    self.config.wait_for_subscriber_s,
                )
        if self.ctx.run_dir is not None and self.config.log_obstacles:
            self._log = open(self.ctx.output_path("obstacles_perception.jsonl"), "w")
        log.info(
            "perception: %s camera, %s segmenter, calibration %s, robot mask %s",
            cfg.camera.type,
            cfg.segmenter.type,
            cfg.calibration,
            "on" if self.mask_robot else "off",
        )

    def step(self, now_s: float) -> None:
        frame = self.camera.read()
        self.counters["lost"] = int(self.camera.counters.get("lost", 0))
        if frame is None:
            self.counters["no_frame"] += 1
            if self.camera.finished:
                self._finished()
            elif getattr(self.camera, "connected", True) is False:
                self._camera_status("disconnected", "the device is lost; reopening it")
            elif time.monotonic() - self._last_frame_at > self.config.no_frame_s:
                self._camera_status(
                    "no_frame", f"no frame from the camera for {self.config.no_frame_s:g} s"
                )
            return
        self._last_frame_at = time.monotonic()
        self.counters["frames"] += 1
        self._publish_frame(frame)
        if self.camera_status in ("disconnected", "no_frame"):  # the stream is back: anew
            self.counters["camera.reconnected"] += 1
            log.warning("perception: camera frames again after %s", self.camera_status)
            if self.frame_health is not None:
                self.frame_health.reset()
        if self.frame_health is not None:
            check = self.frame_health.check(frame.image, frame.t_s)
            if check.dropped:
                self.counters["camera.dropped_frames"] += check.dropped
            if not check.usable:  # no obstacles from it: the last good set ages downstream
                self._camera_status(check.status, check.detail)
                return
            self._camera_status(check.status, check.detail)
        elif self.camera_status != "ok":
            self._camera_status("ok", "")
        pose = self._robot_pose(frame) if self.mask_robot else None
        result = self.perception.process(frame, robot_pose=pose)
        self.counters["robot_mask.dropped"] += result.robot_instances
        if pose is not None:
            self._check_robot_clear(pose[0], result.polygons)
        self._check_goal_clear(result.polygons)
        msg = obstacles_message(result, source=self.pcfg.source, header=self.pub.header())
        self.pub.put(msg)
        lat = (time.time_ns() - frame.stamp_ns) / 1e6
        self._latency_ms.append(lat)
        self._process_ms.append(result.timings_ms["total"])
        self.counters["published"] += 1
        if self._log is not None:
            self._log.write(
                json.dumps(
                    {
                        "index": frame.index,
                        "t_s": frame.t_s,
                        "ids": result.ids,
                        "polygons": [np.round(p, 6).tolist() for p in result.polygons],
                    }
                )
                + "\n"
            )
        if len(self._latency_ms) % 10 == 0:
            p = percentiles(self._latency_ms[-300:])
            q = percentiles(self._process_ms[-300:])
            self.metrics.update(
                {
                    "latency_ms_p50": p["p50"],
                    "latency_ms_p99": p["p99"],
                    "process_ms_p50": q["p50"],
                    "obstacles": len(result.polygons),
                }
            )

    def _publish_frame(self, frame) -> None:
        """The frame on ``camera`` for watching (at most ``camera_out_hz``; a black or frozen one
        too: what the camera sees is what an operator needs), scaled to ``camera_out_width``,
        JPEG. Overlays scale the calibration's pixels by the width ratio."""
        c = self.config
        now = time.monotonic()
        if self._camera_pub is None or now < self._next_camera_out:
            return
        import cv2

        from polyhop.deploy.messages import Camera

        self._next_camera_out = now + 1.0 / c.camera_out_hz
        img = frame.image
        h, w = img.shape[:2]
        if w > c.camera_out_width:
            size = (c.camera_out_width, max(1, round(h * c.camera_out_width / w)))
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, c.camera_out_quality])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 BGR image
            self.counters["camera_out.encode_failed"] += 1
            return
        self._camera_pub.put(
            Camera(
                header=self._camera_pub.header(),
                format="jpeg",
                width=img.shape[1],
                height=img.shape[0],
                data=buf.tobytes(),
                t_s=frame.t_s,
            )
        )
        self.counters["camera_out.published"] += 1

    def _camera_status(self, status: str, detail: str) -> None:
        """Note the camera's status (:data:`~polyhop.perception.frame_health.FRAME_STATUSES`):
        the ``camera_status`` metric (its index there), a ``camera.<status>`` counter per frame
        or tick with a fault, and a fault as health ``degraded`` with ``last_error`` starting
        ``camera <status>:`` (logged once per change). ``ok`` clears only what a camera fault
        set."""
        from polyhop.perception.frame_health import FRAME_STATUSES, USABLE

        changed = status != self.camera_status
        self.camera_status = status
        self.metrics["camera_status"] = float(FRAME_STATUSES.index(status))
        if status in USABLE and status != "dropped_frames":
            if self._camera_fault:
                self.health, self.last_error, self._camera_fault = "ok", "", False
                log.info("perception: camera ok again; obstacles published")
            return
        self.counters[f"camera.{status}"] += 1
        self.health, self._camera_fault = "degraded", True
        self.last_error = f"camera {status}: {detail}"
        if changed:
            log.warning(
                "perception: %s%s",
                self.last_error,
                ""
                if status in ("dropped_frames", "obstacle_on_robot")
                else "; no obstacles published",
            )

    def _check_robot_clear(self, pos_m, polygons) -> None:
        """An obstacle over the robot's position after the mask (the mask missed part of the
        robot, or something lies on it): status ``obstacle_on_robot``. The set is published
        all the same: the planner answers it as ``start_in_collision`` (no new path) and the
        MPC vets what it tracks against it."""
        from polyhop.perception.geometry import point_polygon_distance

        xy = np.asarray(pos_m, float)[None, :2]
        if any(point_polygon_distance(xy, p)[0] <= 0.0 for p in polygons):
            self._camera_status(
                "obstacle_on_robot",
                f"an obstacle covers the robot at ({xy[0, 0]:.2f}, {xy[0, 1]:.2f}) m after the "
                f"robot mask (planner: start_in_collision)",
            )

    def _check_goal_clear(self, polygons) -> None:
        """An obstacle over the goal the planner plans to (``goal_m`` of its newest answer):
        status ``goal_blocked``. The set is published: the planner answers it as
        ``goal_in_collision``."""
        from polyhop.perception.geometry import point_polygon_distance

        gp = self.inbox.get("graph_path", mark=False).msg if self._goal_input else None
        if gp is None or gp.goal_m.shape[0] < 2:
            return
        xy = np.asarray(gp.goal_m[:2], float)[None]
        if any(point_polygon_distance(xy, p)[0] <= 0.0 for p in polygons):
            self._camera_status(
                "goal_blocked",
                f"an obstacle covers the goal ({xy[0, 0]:.2f}, {xy[0, 1]:.2f}) m "
                f"(planner: goal_in_collision)",
            )

    def _robot_pose(self, frame) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """``(pos_m, quat_wxyz)`` of the robot at ``frame``'s exposure, or ``None`` when no
        state locates it now (module docstring)."""
        st = self.inbox.get("state")
        now = time.monotonic()
        why = None
        if not st.fresh or st.msg is None:
            why = f"no state newer than {self.config.state_timeout_s} s"
        else:
            if st.msg.t_s > self._robot_t[0]:
                self._robot_t = (st.msg.t_s, now)
            if not st.msg.link_ok:
                why = "the robot link is down (control republishes its last state)"
            elif now - self._robot_t[1] > self.config.state_timeout_s:
                why = f"the robot clock has not advanced for {self.config.state_timeout_s} s"
        if why is not None:
            self.counters["robot_mask.no_state"] += 1
            self.health, self._mask_degraded = "degraded", True
            self.last_error = (
                f"robot mask: {why}; the robot is not masked out (it may be seen as an obstacle)"
            )
            return None
        if self._mask_degraded:  # clear only what the mask itself reported
            self.health, self.last_error, self._mask_degraded = "ok", "", False
        exposure_ns = frame.stamp_ns - int(self.config.camera_latency_s * 1e9)
        dt = (st.received_ns - exposure_ns) / 1e9
        pos = np.asarray(st.msg.pos_m, float) - np.asarray(st.msg.vel_mps, float) * dt
        return pos, np.asarray(st.msg.quat_wxyz, float)

    def _finished(self) -> None:
        if not self.config.exit_at_end or getattr(self, "_done", False):
            return
        self._done = True
        log.info(
            "perception: end of the %s source after %d frames",
            self.pcfg.camera.type,
            self.counters["frames"],
        )
        if self.on_finished is not None:
            self.on_finished()
        else:  # the Runner stops on SIGINT/SIGTERM like on Ctrl-C
            os.kill(os.getpid(), signal.SIGTERM)

    def shutdown(self) -> None:
        if self.camera is not None:
            self.camera.close()
        if self.perception is not None:
            self.perception.close()
        if self._log is not None:
            self._log.close()
            self._log = None
        super().shutdown()

    def report(self) -> dict:
        return {
            "latency_ms": percentiles(self._latency_ms),
            "process_ms": percentiles(self._process_ms),
            "frames": int(self.counters["frames"]),
            "published": int(self.counters["published"]),
        }
