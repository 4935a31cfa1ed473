"""``polyhop service perception``: camera → obstacles at camera rate, on the bus.

Every tick the service reads the newest frame from its camera (a device in hardware mode, the
sim's ``camera`` topic in sim mode, a video in replay), runs the
:class:`~polyhop.perception.pipeline.Perception` pipeline and publishes the ``obstacles``
message stamped with the frame's time (``t_s``) — so the planner sees obstacles "as of" the
frame, not as of their arrival. No new frame, no message (the planner's input timeout notices a
dead camera). The heartbeat carries ``frames``, ``published``, ``lost`` and the latency from
frame acquisition to publication (``latency_ms_p50/p99``).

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

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if not (math.isfinite(self.state_timeout_s) and self.state_timeout_s > 0):
            raise ValueError(
                f"state_timeout_s must be finite and > 0, got {self.state_timeout_s!r}"
            )
        if not (math.isfinite(self.camera_latency_s) and 0 <= self.camera_latency_s < 1):
            raise ValueError(f"camera_latency_s must be in [0, 1), got {self.camera_latency_s!r}")


class PerceptionService(Service):
    NAME = "perception"
    CONFIG = PerceptionServiceConfig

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

    def configure(self) -> None:
        from polyhop.deploy.registry import resolve_path
        from polyhop.perception.config import load_perception_config
        from polyhop.perception.pipeline import Perception
        from polyhop.perception.registry import create

        cfg = load_perception_config(
            resolve_path(self.config.perception_config),
            overrides=list(self.config.perception_overrides),
        )
        if cfg.calibration is None:
            raise ConfigError(
                "the perception service needs a calibration (set calibration: in "
                f"{self.config.perception_config} or perception_overrides)",
                source=str(self.config.perception_config),
                path="calibration",
            )
        self.pcfg = cfg
        kw = {"bus": self.ctx.bus} if cfg.camera.type == "topic" else {}
        self.camera = create("camera", cfg.camera, **kw)
        self.perception = Perception(cfg).open()
        self.camera.open()
        self.pub = self.ctx.bus.publisher(Obstacles, realtime=True)
        c = self.config
        self.mask_robot = c.robot_mask == "on" or (
            c.robot_mask == "auto" and self.ctx.mode == "hardware"
        )
        if self.mask_robot:
            from polyhop.deploy.messages import State
            from polyhop.perception.robot_mask import robot_silhouettes

            # refuse at start what would fail every frame (no camera centre and no lean_m)
            try:
                robot_silhouettes(
                    (0.0, 0.0, 0.45),
                    (1.0, 0.0, 0.0, 0.0),
                    cfg.robot_mask,
                    self.perception.calibration.camera_position_m,
                )
            except ValueError as e:
                raise ConfigError(
                    str(e), source=str(self.config.perception_config), path="robot_mask"
                ) from None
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
        if frame is None:
            self.counters["no_frame"] += 1
            if self.camera.finished:
                self._finished()
            return
        self.counters["frames"] += 1
        pose = self._robot_pose(frame) if self.mask_robot else None
        result = self.perception.process(frame, robot_pose=pose)
        self.counters["robot_mask.dropped"] += result.robot_instances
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
        self.counters["lost"] = int(self.camera.counters.get("lost", 0))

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
