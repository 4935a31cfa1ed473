"""``polyhop service control``: the 1 kHz hopper controller over the robot link.

Each tick waits for the robot's next state (the robot sends at 1 kHz, so the link paces the
loop; at most 1.5 periods), takes the newest state from the
:class:`polyhop.control.udp.UdpLink` (``None`` after ``link.watchdog_s``: the controller sends
its safe command and the published state says ``link_ok = False``), runs
:class:`polyhop.control.controller.HopperController` on the **robot clock** (the state's
``stamp_s``) and sends the command. A tracking-error figure (torso xy against the reference) is
kept in the metrics, and with a run directory every fresh tick is recorded
(:class:`polyhop.control.session.RunLog`: state, reference, command) to ``control.npz``. A new ``reference`` from the inbox replaces the controller's
(references are on the same robot clock). The newest state goes out on ``state`` at
``state_hz``.

Latency figure: when a reference derived from a *new* obstacle message first arrives, the time
from that obstacle message's stamp to its arrival here is one sample of the
obstacle-change → new-reference-at-control latency (wall clocks; one machine or synced clocks).
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from polyhop.control.link import UdpLinkConfig
from polyhop.control.monitor import MonitorConfig
from polyhop.deploy.messages import Obstacles, Reference, State
from polyhop.deploy.service import Service, ServiceContext, percentiles

__all__ = ["ControlServiceConfig", "ControlService"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class ControlServiceConfig:
    rate_hz: float = 1000.0  # control loop rate
    state_hz: float = 200.0  # rate of the published reduced + full state
    # UDP robot link (docs/robot-link.md): commands to robot_host:robot_port, states arrive
    # on bind_host:bind_port; no valid state for watchdog_s: the link is down
    link: UdpLinkConfig = field(default_factory=lambda: UdpLinkConfig(watchdog_s=0.05))
    # A reference is followed at most this long (robot clock) after it arrived, and never past
    # its own expires_s: then the collision monitor brakes along it (a dead or frozen mpc).
    reference_timeout_s: float = 1.0
    # The collision monitor (polyhop.control.monitor): what it checks and how often.
    monitor: MonitorConfig = field(default_factory=MonitorConfig)
    record: bool = True  # with a run dir: every fresh tick to control.npz (polyhop.control RunLog)
    # Real-time preparation on the robot computer (each falls back, with a warning, where the
    # OS refuses): SCHED_FIFO priority (None: normal), the CPU to pin the process to (None: any),
    # and mlockall so that no page fault waits on the disk.
    rt_priority: Optional[int] = None
    cpu: Optional[int] = None
    lock_memory: bool = False

    def __post_init__(self) -> None:
        if not self.rate_hz > 0 or not self.state_hz > 0:
            raise ValueError(
                f"rate_hz and state_hz must be > 0, got {self.rate_hz!r}, {self.state_hz!r}"
            )
        if not (math.isfinite(self.reference_timeout_s) and self.reference_timeout_s > 0):
            raise ValueError(
                f"reference_timeout_s must be finite and > 0, got {self.reference_timeout_s!r}"
            )
        if self.rt_priority is not None and not 1 <= self.rt_priority <= 99:
            raise ValueError(
                f"rt_priority must be in [1, 99] (SCHED_FIFO), got {self.rt_priority!r}"
            )
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"cpu must be >= 0, got {self.cpu!r}")


class ControlService(Service):
    NAME = "control"
    CONFIG = ControlServiceConfig
    SELF_PACED = True  # each tick waits (≤ 1.5 periods) for the robot's next state

    def __init__(self, config: ControlServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.link = None
        self.controller = None
        self.monitor = None
        self._state = None  # newest RobotState
        self._log = None  # RunLog of the fresh ticks (with a run directory)
        self._last_seq = None
        self._next_pub = 0.0
        self._reset = False
        self._last_obs_seq = -1
        self._latency_ms: list[float] = []
        self._ref_age_ms: list[float] = []
        # obstacle change -> graph path published / -> reference published / -> here, ms
        self._stages: dict[str, list[float]] = {"planner": [], "mpc": [], "to_control": []}
        self._err: list[float] = []  # |torso xy - reference xy|, every 10th tick, metres
        self._err_all: list[float] = []
        self._err_max = 0.0
        self._nerr = 0
        self._braking = ""  # why the monitor is braking ("" while following the mpc)
        self._last_t = -math.inf  # robot clock of the previous tick
        self._brake_ms: dict[str, list[float]] = {}  # reason -> reaction times
        self._in_tube = True
        self._robot_watchdog = False  # the robot's WATCHDOG flag is set
        self._rejected_run = 0  # consecutive fresh states with the REJECTED flag

    def configure(self) -> None:
        from polyhop.control.controller import HopperController
        from polyhop.control.link import make_link
        from polyhop.control.monitor import CollisionMonitor
        from polyhop.planning.safety import Envelope
        from polyhop.robot import load_robot

        robot = load_robot(self.ctx.robot_config)
        self.robot = robot
        self._realtime_setup()
        self.controller = HopperController(robot)
        limits = robot.reference_limits()  # the robot's own: a reference may not exceed them
        self.tube = (robot.tube.position_m, robot.tube.velocity_mps)
        self.monitor = CollisionMonitor(
            self.config.monitor, Envelope.from_limits(limits), limits.margin_m, self.tube
        )
        self.link = self._open_link(make_link(self.config.link, robot))
        if self.config.record and self.ctx.run_dir is not None:
            from polyhop.control.session import RunLog

            self._log = RunLog(capacity=60_000)
        bus = self.ctx.bus
        bus.subscribe(self.inbox, "reference", Reference, timeout_s=self.config.reference_timeout_s)
        bus.subscribe(
            self.inbox,
            "obstacles",
            Obstacles,
            timeout_s=self.config.monitor.obstacles_timeout_s,
            on_message=self._on_obstacles,
        )
        self.pub = bus.publisher(State, realtime=True)

    def _open_link(self, link):
        """Open the robot link; a missing key or an address this machine does not have is a
        configuration error (exit 2: a restart would fail the same way)."""
        from polyhop.config import ConfigError
        from polyhop.control.protocol import KeyFileError

        c = self.config.link
        try:
            return link.open()
        except KeyFileError as e:
            raise ConfigError(f"control link: {e}") from None
        except OSError as e:
            raise ConfigError(
                f"control link: cannot bind {c.bind_host}:{c.bind_port} "
                f"({e.strerror or e}); set link.bind_host to this machine's "
                f"address on the robot's network"
            ) from None

    def _on_obstacles(self, msg: Obstacles, _received_ns: int) -> None:
        """zenoh's thread: the monitor rebuilds its set when the content changed (the loop
        re-checks the tracked reference on its next tick)."""
        self.monitor.set_obstacles(msg.vertices_m, msg.counts)

    def _realtime_setup(self) -> None:
        from polyhop.priority import prepare_realtime

        c = self.config
        rt = prepare_realtime(cpu=c.cpu, lock_memory=c.lock_memory, priority=c.rt_priority)
        if c.cpu is not None:
            self.metrics["pinned_cpu"] = float(c.cpu) if rt["cpu"] is not None else -1.0
        if c.lock_memory:
            self.metrics["memory_locked"] = float(rt["memory_locked"])
        if c.rt_priority is not None:
            self.metrics["rt_priority"] = float(rt["rt_priority"] or 0)

    def step(self, now_s: float) -> None:
        self.link.wait(1.5 / self.config.rate_hz)  # paced by the robot's 1 kHz states
        now_s = time.monotonic()
        state = self.link.read_state()  # None: link down (no valid state within its watchdog)
        fresh = state is not None and state.seq != self._last_seq
        if state is not None:
            self._state, self._last_seq = state, state.seq
            if not self._reset:  # first state: hop in place where the robot is
                self.controller.reset(state.stamp_s, hold_xy=np.asarray(state.pos_m[:2]))
                self._reset = True
        else:
            self.counters["ticks_without_state"] += 1
        if self._state is None:
            self.health = "starting"
            return  # nothing heard from the robot yet: nothing to command
        t = self._state.stamp_s  # the robot clock (references use it too)
        if t < self._last_t - 1e-3:
            self._clock_reset(t)
        self._last_t = t
        if fresh:
            self._robot_flags(state, t)
        ref = self.inbox.get("reference")
        if ref.new and ref.msg is not None:
            self._take_reference(ref.msg, ref.received_ns, t, self._state)
        decision = self.monitor.watch(self.controller.reference, t)
        if decision is not None:
            self._brake(decision, t)
        out = self.controller.step(state, t)
        sent = self.link.send_command(out.command)
        if fresh and out.status == "ok":
            self._track_error(state, out)
        if fresh and self._log is not None:
            self._log.append(t, state, out, sent)
        self._update_health(state is not None, out.status)
        if now_s >= self._next_pub:
            self._next_pub = now_s + 1.0 / self.config.state_hz
            self._publish_state(self._state, state is not None)
            st = self.link.stats
            self.counters["link_down_events"] = st.link_down_events
            self.counters["states_rejected"] = sum(st.states_rejected.values())
            for k, v in self.monitor.counters.items():
                self.counters[f"monitor.{k}"] = v
            cc = self.controller.counters  # tick_errors: ticks that sent the safe command
            self.counters["tick_errors"] = cc.tick_errors
            self.counters["reference_errors"] = cc.reference_errors

    def _robot_flags(self, state, t: float) -> None:
        """Act on the flags of a fresh state (docs/robot-link.md, "The robot's flags").

        WATCHDOG: the robot applies its safe command, our commands do not reach it; when it
        clears, the reference tracked meanwhile ran on without the robot: hop in place where it
        is until the MPC's next reference is accepted. REJECTED: the robot dropped a command;
        on more than ``REJECTED_LIMIT`` states in a row the link is misconfigured (health
        ``error``)."""
        from polyhop.control.reference import HoldReference
        from polyhop.control.state import StateFlag

        flags = StateFlag(state.flags)
        if flags & StateFlag.WATCHDOG:
            self.counters["robot_watchdog_ticks"] += 1
            if not self._robot_watchdog:
                self.counters["robot_watchdog_events"] += 1
                log.warning(
                    "control: the robot applies its safe command at t=%.3f s: our "
                    "commands do not reach it",
                    t,
                )
            self._robot_watchdog = True
        elif self._robot_watchdog and not flags & StateFlag.WAITING:
            self._robot_watchdog = False
            self.controller.reference = HoldReference(np.asarray(state.pos_m[:2], float))
            self._braking = "robot_watchdog"
            self.last_error = "the robot's watchdog tripped: holding until the next reference"
            log.warning(
                "control: the robot takes our commands again at t=%.3f s: holding "
                "position until the next reference",
                t,
            )
        if flags & StateFlag.REJECTED:
            self.counters["robot_rejected"] += 1
            self._rejected_run += 1
        else:
            self._rejected_run = 0

    REJECTED_LIMIT = 50  # consecutive states with REJECTED (50 ms at 1 kHz): misconfigured

    def _clock_reset(self, t: float) -> None:
        """The robot clock went back (the robot or the sim restarted): no reference or expiry
        on the old clock means anything now. Hop in place where the robot is until the MPC
        sends references on the new clock."""
        from polyhop.control.reference import HoldReference

        self.counters["clock_resets"] += 1
        log.error(
            "control: the robot clock went back from %.3f to %.3f s: holding position",
            self._last_t,
            t,
        )
        self.controller.reference = HoldReference(np.asarray(self._state.pos_m[:2], float))
        self._braking = "clock_reset"
        self.last_error = f"robot clock went back from {self._last_t:.3f} to {t:.3f} s"

    def _update_health(self, link_ok: bool, status: str) -> None:
        fallen = self.controller.fallen
        if fallen is not None:
            if self.health != "error":
                self.counters["falls"] += 1
            self.health, self.last_error = "error", f"fallen: {fallen}"
            self.metrics["fallen"] = 1.0
        elif self._rejected_run > self.REJECTED_LIMIT:
            self.health = "error"
            self.last_error = (
                f"the robot rejected our commands on {self._rejected_run} "
                f"states in a row: another link key, or a wrong address or "
                f"port (docs/robot-link.md)"
            )
        elif not link_ok or self._robot_watchdog:
            self.health = "degraded"
        elif self._braking:
            self.health = "degraded"
        else:
            self.health = "ok"

    def _brake(self, d, t: float) -> None:
        """The monitor asks to brake: track its stop from now (see polyhop.control.monitor)."""
        self.controller.reference = d.reference
        self.counters[f"brakes.{d.reason}"] += 1
        if not d.certified:
            self.counters["brakes.uncertified"] += 1
        if math.isfinite(d.late_ms):  # once per cause (the monitor gives nan for repeats)
            self._brake_ms.setdefault(d.reason, []).append(d.late_ms)
            key = f"brake_ms_max.{d.reason}"
            self.metrics[key] = max(self.metrics.get(key, 0.0), d.late_ms)
        if d.reason != self._braking:
            log.warning("control: braking at t=%.3f s: %s", t, d.detail)
        self._braking = d.reason
        self.last_error = f"braking ({d.reason}): {d.detail}"[:1000]

    def _track_error(self, state, out) -> None:
        e = math.hypot(state.pos_m[0] - out.ref.pos_m[0], state.pos_m[1] - out.ref.pos_m[1])
        self._err_max = max(self._err_max, e)
        self._nerr += 1
        ep = max(abs(state.pos_m[0] - out.ref.pos_m[0]), abs(state.pos_m[1] - out.ref.pos_m[1]))
        ev = max(
            abs(state.vel_mps[0] - out.ref.vel_mps[0]), abs(state.vel_mps[1] - out.ref.vel_mps[1])
        )
        inside = ep <= self.tube[0] and ev <= self.tube[1]
        if not inside:
            self.counters["tube_exit_ticks"] += 1
            if self._in_tube:
                self.counters["tube_exits"] += 1
        self._in_tube = inside
        if self._nerr % 10 == 0:
            self._err.append(e)
        if len(self._err) >= 100:
            self._err_all.extend(self._err)
            p = percentiles(self._err)
            self.metrics.update(
                {
                    "tracking_error_m_p50": p["p50"],
                    "tracking_error_m_p99": p["p99"],
                    "tracking_error_m_max": self._err_max,
                }
            )
            self._err = []

    def _take_reference(self, msg: Reference, received_ns: int, t: float, state) -> None:
        from polyhop.control.reference import ReferenceStatus, TrajectoryReference

        try:
            ref = TrajectoryReference(
                msg.trajectory(),
                expires_s=min(msg.expires_s, t + self.config.reference_timeout_s),
                is_stop=msg.status in ("stop", "hold"),
            )
        except ValueError as e:
            self.counters["reference_rejected.shape"] += 1
            log.debug("control: reference rejected: %s", e)
            return
        reduced = np.array([state.pos_m[0], state.pos_m[1], state.vel_mps[0], state.vel_mps[1]])
        why = self.monitor.refuse(ref, t, reduced)
        if why is not None:
            self.counters[f"reference_rejected.{why}"] += 1
            return
        status = self.controller.set_reference(ref, t)
        if status is not ReferenceStatus.OK:
            self.counters[f"reference_rejected.{status.value}"] += 1
            return
        if self._braking:
            log.info("control: following the mpc again at t=%.3f s (%s reference)", t, msg.status)
        self._braking = ""
        self.counters["references"] += 1
        self._ref_age_ms.append((received_ns - msg.header.stamp_ns) / 1e6)
        if msg.obstacles_seq >= 0 and msg.obstacles_seq != self._last_obs_seq:
            if self._last_obs_seq >= 0:  # the first one measures start-up, not a change
                self._latency_ms.append((received_ns - msg.obstacles_stamp_ns) / 1e6)
                if msg.graph_stamp_ns > 0:  # where the time went
                    self._stages["planner"].append(
                        (msg.graph_stamp_ns - msg.obstacles_stamp_ns) / 1e6
                    )
                    self._stages["mpc"].append((msg.header.stamp_ns - msg.graph_stamp_ns) / 1e6)
                    self._stages["to_control"].append((received_ns - msg.header.stamp_ns) / 1e6)
                if len(self._latency_ms) % 10 == 0:
                    p = percentiles(self._latency_ms[-500:])
                    self.metrics.update(
                        {
                            "latency_ms_p50": p["p50"],
                            "latency_ms_p99": p["p99"],
                            "latency_n": len(self._latency_ms),
                        }
                    )
            self._last_obs_seq = msg.obstacles_seq

    def _publish_state(self, s, link_ok: bool) -> None:
        self.pub.put(
            State(
                header=self.pub.header(),
                t_s=s.stamp_s,
                reduced=[s.pos_m[0], s.pos_m[1], s.vel_mps[0], s.vel_mps[1]],
                pos_m=s.pos_m,
                quat_wxyz=s.quat_wxyz / np.linalg.norm(s.quat_wxyz),
                vel_mps=s.vel_mps,
                omega_radps=s.omega_radps,
                joint_pos=[s.foot_compression_m],
                joint_vel=np.concatenate([[s.foot_velocity_mps], s.wheel_speed_radps]),
                in_contact=s.contact,
                link_ok=link_ok,
            )
        )

    def shutdown(self) -> None:
        if self.link is not None:
            self.link.close()
        if self._log is not None and not self._shut:
            self._log.save(self.ctx.output_path("control.npz"))
        super().shutdown()

    def report(self) -> dict:
        return {
            "latency_ms": percentiles(self._latency_ms),
            "latency_samples_ms": [round(x, 3) for x in self._latency_ms],
            "latency_stages_ms": {k: percentiles(v) for k, v in self._stages.items()},
            "reference_transport_ms": percentiles(self._ref_age_ms),
            "tracking_error_m": {**percentiles(self._err_all + self._err), "max": self._err_max},
            "fallen": self.controller.fallen if self.controller else None,
            "brake_reaction_ms": {
                k: {**percentiles(v), "max": max(v), "n": len(v)} for k, v in self._brake_ms.items()
            },
            "tube_exits": int(self.counters["tube_exits"]),
        }
