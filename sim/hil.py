"""``polyhop sim hil``: MuJoCo in real time behind the robot-link UDP protocol.

The server plays the robot's side of ``docs/robot-link.md`` exactly: at ``rate_hz`` it takes in
every command datagram waiting on ``bind_host:bind_port`` through
:class:`polyhop.control.udp.RobotPort` (source, MAC and session checks; rejections counted by
reason), hands the accepted ones to the firmware stand-in (:class:`~polyhop.sim.robot.SimRobot`: clipping,
wheel speed limit, 20 ms watchdog → safe command), steps the physics by one period and sends
one state packet to ``controller_host:controller_port``. Until the first valid RUN command the
physics is paused (the robot hangs on its stand) but states are streamed, so a controller can
connect at leisure. A controller cannot tell this from the robot. The stats :meth:`HilServer.run`
returns (``polyhop sim hil --stats``) include the robot-obstacle contacts (MuJoCo's contact
list, checked every tick) and the torso's final position: what the robot did, for a test.

Two paces (``HilConfig.pace``):

* ``wall`` (default, the robot): physics keeps up with the wall clock whatever the controller
  does; a late or silent controller is met by the watchdog, exactly as on the real robot.
* ``commands`` (a test bench on a machine too small for two real-time processes): the physics
  advances one control period per accepted command, so simulated time is the count of commands
  and a controller that is starved for a while pauses the world instead of dropping the robot.
  Between commands the robot repeats its state once per period (a controller's link watchdog
  sees a live robot), unchanged. The command watchdog then runs on simulated time and cannot
  trip (every period has its command); the session's lapse (``watchdog_s`` of wall clock without
  a command: the controller must handshake again) still applies. Everything the controller sees
  is the protocol; only the world's clock differs, which is why the real-time pace is the
  default and the one ``docs/robot-link.md`` describes.
"""

from __future__ import annotations

import logging
import math
import select
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Optional

from polyhop.control.loop import FixedRateLoop, WallClock
from polyhop.planning.scenario import Scenario
from polyhop.robot import RobotConfig
from polyhop.sim.robot import SimRobot
from polyhop.sim.simulator import HopperSim

if TYPE_CHECKING:
    from polyhop.control.udp import RobotPort

__all__ = ["PACES", "HilConfig", "HilServer"]

log = logging.getLogger(__name__)

_MAX_DRAIN = 64
PACES = ("wall", "commands")


@dataclass(frozen=True, kw_only=True)
class HilConfig:
    bind_host: str = "127.0.0.1"  # where commands arrive (the robot's address)
    bind_port: int = 47001
    controller_host: str = "127.0.0.1"  # where states go
    controller_port: int = 47002
    watchdog_s: float = 0.02  # no valid command for this long → safe command
    wait_for_command: bool = True  # physics paused until the first valid RUN command
    key_file: Optional[Path] = None  # the link key (docs/robot-link.md): required
    pace: str = "wall"  # "wall": real time; "commands": one control period per command

    def __post_init__(self) -> None:
        if self.pace not in PACES:
            raise ValueError(f"pace must be one of {', '.join(PACES)}, got {self.pace!r}")
        for name in ("bind_port", "controller_port"):
            p = getattr(self, name)
            if not 0 <= p <= 65535:
                raise ValueError(f"{name} must be a UDP port 0..65535, got {p!r}")
        if not self.watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {self.watchdog_s!r}")


class HilServer:
    """The simulated robot on the network.

    Args:
        robot: Robot config (model, limits, rate).
        scenario: Obstacles and start (``None``: empty floor at the origin).
        config: Addresses, watchdog.
    """

    def __init__(self, robot: RobotConfig, scenario: Scenario | None, config: HilConfig) -> None:
        self.robot = robot
        self.scenario = scenario
        self.config = config
        self.sim: HopperSim | None = None
        self.robot_side: SimRobot | None = None
        self._port: RobotPort | None = None  # once open

    def open(self) -> "HilServer":
        if self._port is None:
            from polyhop.control.udp import RobotPort

            c = self.config
            self._port = RobotPort(
                c.bind_host,
                c.bind_port,
                c.controller_host,
                c.controller_port,
                c.key_file,
                c.watchdog_s,
            )
            self.sim = HopperSim(self.robot, self.scenario)
            self.robot_side = SimRobot(
                self.sim, watchdog_s=c.watchdog_s, wait_for_command=c.wait_for_command
            )
        return self

    def close(self) -> None:
        if self._port is not None:
            self._port.close()
            self._port = None
        if self.sim is not None:
            self.sim.close()

    def __enter__(self) -> "HilServer":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> int:
        """The bound command port (useful with ``bind_port`` 0)."""
        if self._port is None:
            raise RuntimeError("HilServer is not open. Call .open() first.")
        return self._port.port

    @property
    def link(self):
        """The robot end's transport (:class:`polyhop.control.udp.RobotPort`)."""
        return self._port

    def _drain(self, now_s: float) -> None:
        port, robot_side = self._port, self.robot_side
        assert port is not None and robot_side is not None  # run() checked it is open
        for cmd in port.receive(_MAX_DRAIN, on_reject=robot_side.note_rejected):
            robot_side.offer(cmd, now_s)

    def run(self, *, duration_s: float | None = None, stop: threading.Event | None = None) -> dict:
        """Serve at the configured pace until ``duration_s`` (wall clock) or ``stop``.

        Returns:
            Stats: ``loop`` (ticks, achieved rate; the fixed-rate loop's figures at the wall
            pace), the robot side's counters, link counters, ``sim_time_s``, robot-obstacle
            ``contacts`` (events: ticks that start one) and the torso's final position.
        """
        if self._port is None:
            raise RuntimeError("HilServer is not open. Call .open() first.")
        if stop is None:
            stop = threading.Event()
        rate = self.robot.control.rate_hz
        n_steps = max(1, round(1.0 / (rate * self.robot.sim.timestep_s)))
        dest = (self.config.controller_host, self.config.controller_port)
        rs, port, sim = self.robot_side, self._port, self.sim
        assert rs is not None and sim is not None  # made with the port by open()
        contacts = _ContactLog(sim)
        log.info(
            "hil: commands on %s:%d, states to %s:%d, %.0f Hz, %s pace",
            self.config.bind_host,
            self.port,
            *dest,
            rate,
            self.config.pace,
        )
        if self.config.pace == "commands":
            loop_stats = self._run_command_paced(rate, n_steps, contacts, duration_s, stop)
        else:
            loop = FixedRateLoop(rate, WallClock(spin_s=self.robot.control.spin_s))
            done = [0]  # control periods simulated so far

            def tick(k: int, due: float) -> None:
                self._drain(due)
                # Physics does not wait: after skipped ticks (a late loop) simulate the missed
                # periods too, so simulated time keeps up with the wall clock (at most 50 ms).
                if rs.waiting:  # on its stand: no physics, nothing to catch up later
                    done[0] = k + 1
                else:
                    behind = max(1, min(k + 1 - done[0], 50))
                    rs.tick(due, n_steps * behind)
                    done[0] = k + 1
                    contacts.check()
                port.send(rs.state())

            loop_stats = loop.run(tick, duration_s=duration_s, stop=stop).as_dict()
        return {
            "pace": self.config.pace,
            "loop": loop_stats,
            "robot_side": rs.counters.as_dict(),
            "states_sent": port.stats.states_sent,
            "send_errors": port.stats.send_errors,
            "commands_rejected": dict(port.stats.commands_rejected),
            "sim_time_s": sim.time_s,
            "contacts": contacts.events,
            "contact_ticks": contacts.ticks,
            "contacts_first": contacts.first,
            "final_torso_pos_m": [float(v) for v in sim.data.qpos[0:3]],
        }

    def _run_command_paced(
        self,
        rate: float,
        n_steps: int,
        contacts: "_ContactLog",
        duration_s: float | None,
        stop: threading.Event,
    ) -> dict:
        """The ``commands`` pace: one control period of physics per accepted command, and the
        unchanged state again after a period of wall clock without one."""
        rs, port, sim = self.robot_side, self._port, self.sim
        assert rs is not None and port is not None and sim is not None
        period = 1.0 / rate
        t_start = time.monotonic()
        end = math.inf if duration_s is None else t_start + duration_s
        steps = repeats = 0
        last_sent = -math.inf
        while not stop.is_set():
            now = time.monotonic()
            if now >= end:
                break
            select.select([port.sock], [], [], max(0.0, min(period, end - now)))
            stepped = False
            for cmd in port.receive(_MAX_DRAIN, on_reject=rs.note_rejected):
                # the robot's clock is simulated time here: the command watchdog never trips
                if not rs.offer(cmd, sim.time_s) or rs.waiting:
                    continue
                rs.tick(sim.time_s, n_steps)
                contacts.check()
                port.send(rs.state())  # every period's state, as at the wall pace
                steps += 1
                stepped = True
            now = time.monotonic()
            if stepped:
                last_sent = now
            elif now - last_sent >= period:  # no command for a period: the state again
                port.send(rs.state())
                repeats += 1
                last_sent = now
        wall = time.monotonic() - t_start
        return {
            "ticks": steps,
            "repeated_states": repeats,
            "wall_s": wall,
            "achieved_rate_hz": steps / wall if wall > 0 else 0.0,
            "misses": 0,  # nothing is due at this pace
            "jitter_p99_us": 0.0,
        }


class _ContactLog:
    """Robot-obstacle contacts (MuJoCo's list; the floor ignored), checked after each tick:
    ``events`` counts ticks that start one, ``first`` keeps the first ten."""

    def __init__(self, sim: HopperSim) -> None:
        self.sim = sim
        self.events = 0
        self.ticks = 0
        self.first: list[dict] = []
        self._touching = False

    def check(self) -> None:
        now = self.sim.contacts()
        if now:
            self.ticks += 1
            if not self._touching:
                self.events += 1
                if len(self.first) < 10:
                    c = now[0]
                    self.first.append(
                        {
                            "t_s": self.sim.time_s,
                            "obstacle": c.obstacle,
                            "robot_geom": c.robot_geom,
                            "depth_m": c.depth_m,
                        }
                    )
        self._touching = bool(now)
