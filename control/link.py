"""The robot link: one small interface to whatever is at the other end (robot, HIL, sim, fake).

``RobotLink`` implementations (STYLE.md "Interfaces for hardware"):

* ``fake``    — :class:`FakeLink`, in-package, no hardware: replays queued states, records
  commands, can be severed; for unit and CLI tests.
* ``udp``     — :class:`polyhop.control.udp.UdpLink`, the binary protocol of
  ``docs/robot-link.md`` (the real robot, or ``polyhop sim hil``).
* ``mujoco``  — :class:`polyhop.sim.link.MujocoLink`, the simulator in this process, stepped in
  lockstep with the control loop (faster than real time).

Each has a typed, frozen config whose ``type`` names it in :data:`LINK_TYPES`, the one registry.
The registry stores the implementing class as ``"module:Class"`` and imports it on first use,
so a controller that only speaks UDP never imports MuJoCo. Constructors only store their
arguments; :meth:`RobotLink.open` touches sockets or the simulator, :meth:`RobotLink.close` is
idempotent, and both work as a context manager. In the loop a lost link is a value:
``read_state()`` returns ``None`` and :attr:`LinkStats.link_down_events` counts it; it never
raises for it. ``send_command`` returns the command actually sent, after clipping.
"""

from __future__ import annotations

import collections
import inspect
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from polyhop import plugins
from polyhop.control.state import RobotCommand, RobotState
from polyhop.robot import RobotConfig

__all__ = [
    "RobotLink",
    "LinkStats",
    "LinkLimits",
    "LinkNotOpenError",
    "FakeLinkConfig",
    "FakeLink",
    "UdpLinkConfig",
    "MujocoLinkConfig",
    "LinkConfig",
    "LINK_TYPES",
    "make_link",
]

log = logging.getLogger(__name__)


class LinkNotOpenError(RuntimeError):
    """A link used before :meth:`RobotLink.open` or after :meth:`RobotLink.close`."""


@dataclass(frozen=True)
class LinkLimits:
    """What ``send_command`` clips to (the robot clips again on its side)."""

    torque_max_nm: float
    force_max_n: float

    @classmethod
    def of(cls, robot: RobotConfig) -> "LinkLimits":
        return cls(robot.wheels.torque_max_nm, robot.leg.force_max_n)


@dataclass
class LinkStats:
    """Counters of one link (since open)."""

    states_received: int = 0  # valid states taken in
    states_rejected: collections.Counter[str] = field(default_factory=collections.Counter)
    link_down: bool = False  # currently no valid state for longer than the watchdog
    link_down_events: int = 0  # transitions up → down
    link_down_reads: int = 0  # read_state calls that returned None
    commands_sent: int = 0
    commands_clipped: int = 0  # sent after clipping to the limits
    commands_replaced: int = 0  # non-finite: the safe command was sent instead
    send_errors: int = 0  # transport refused the datagram (counted, not raised)
    handshakes_sent: int = 0  # SAFE commands that answered a robot not yet in session
    handshakes_received: int = 0  # states of a robot not yet in session (never acted on)

    def as_dict(self) -> dict[str, Any]:
        return {
            "states_received": self.states_received,
            "states_rejected": dict(self.states_rejected),
            "link_down": self.link_down,
            "link_down_events": self.link_down_events,
            "link_down_reads": self.link_down_reads,
            "commands_sent": self.commands_sent,
            "commands_clipped": self.commands_clipped,
            "commands_replaced": self.commands_replaced,
            "send_errors": self.send_errors,
            "handshakes_sent": self.handshakes_sent,
            "handshakes_received": self.handshakes_received,
        }


class RobotLink:
    """Base class. Subclasses implement ``_open``, ``_close``, ``_read`` and ``_send``.

    Args:
        config: The link's typed config.
        limits: Torque and force limits for clipping outgoing commands.
    """

    #: True when the link's clock is a simulator advanced by ``send_command`` (lockstep).
    lockstep: bool = False

    def __init__(self, config: object, limits: LinkLimits) -> None:
        self.config = config
        self.limits = limits
        self.stats = LinkStats()
        self._open = False

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> "RobotLink":
        """Acquire the resource (socket, simulator). Idempotent. Returns ``self``."""
        if not self._open:
            # down until the first valid state: only up → down transitions count as events
            self.stats = LinkStats(link_down=True)
            self._do_open()
            self._open = True
        return self

    def close(self) -> None:
        """Release the resource. Idempotent."""
        if self._open:
            self._open = False
            self._do_close()

    def __enter__(self) -> "RobotLink":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._open:
            raise LinkNotOpenError(f"{type(self).__name__} is not open. Call .open() first.")

    # -- data ------------------------------------------------------------------------------
    def read_state(self) -> RobotState | None:
        """Newest valid state, or ``None`` while the link is down (no valid state within the
        link's watchdog). Never raises for transport trouble.

        Raises:
            LinkNotOpenError: the link is not open (a programming error, not a lost link).
        """
        self._require_open()
        state = self._read()
        if state is None:
            self.stats.link_down_reads += 1
            if not self.stats.link_down:
                self.stats.link_down = True
                self.stats.link_down_events += 1
                log.warning("%s: link down (no valid state)", type(self).__name__)
        elif self.stats.link_down:
            self.stats.link_down = False
            log.info("%s: link up", type(self).__name__)
        return state

    def send_command(self, cmd: RobotCommand) -> RobotCommand:
        """Clip ``cmd`` to the limits (a non-finite one becomes the safe command) and send it.

        Returns:
            The command actually sent.

        Raises:
            LinkNotOpenError: the link is not open.
        """
        self._require_open()
        if not cmd.finite():
            self.stats.commands_replaced += 1
            cmd = RobotCommand.safe(
                seq=cmd.seq, stamp_s=cmd.stamp_s if math.isfinite(cmd.stamp_s) else 0.0
            )
        cmd, clipped = cmd.clipped(self.limits.torque_max_nm, self.limits.force_max_n)
        self.stats.commands_clipped += clipped
        if self._send(cmd):
            self.stats.commands_sent += 1
        else:
            self.stats.send_errors += 1
        return cmd

    def time_s(self) -> float:
        """The link's clock (lockstep links: simulated time)."""
        return time.monotonic()

    def wait(self, timeout_s: float) -> bool:
        """Block until a state may be waiting or ``timeout_s`` passes (a loop paced by the
        robot's own stream uses this). Returns whether data is waiting; links that always have
        a state (fake, lockstep) return ``True`` at once."""
        self._require_open()
        return True

    # -- for subclasses ----------------------------------------------------------------------
    def _do_open(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _do_close(self) -> None:  # pragma: no cover - interface
        raise NotImplementedError

    def _read(self) -> RobotState | None:  # pragma: no cover - interface
        raise NotImplementedError

    def _send(self, cmd: RobotCommand) -> bool:  # pragma: no cover - interface
        raise NotImplementedError


# --------------------------------------------------------------------------------- configs


@dataclass(frozen=True, kw_only=True)
class FakeLinkConfig:
    type: Literal["fake"] = "fake"
    watchdog_s: float = 0.02  # no state pushed for this long → link down
    pos_m: tuple[float, float, float] = (0.0, 0.0, 0.45)  # pose of the default (idle) state


#: Bind addresses that listen on every interface: refused where ``allow_wildcard`` is off.
WILDCARD_HOSTS = frozenset({"0.0.0.0", "", "::", "*"})


@dataclass(frozen=True, kw_only=True)
class UdpLinkConfig:
    type: Literal["udp"] = "udp"
    robot_host: str = "127.0.0.1"  # where commands go, and the only source states come from
    robot_port: int = 47001
    bind_host: str = "127.0.0.1"  # where states arrive (loopback by default)
    bind_port: int = 47002
    watchdog_s: float = 0.02  # no valid state for this long → link down
    # the link key both ends hold (docs/robot-link.md; `polyhop link keygen FILE`): every
    # packet is authenticated with it. None: the link cannot open (`polyhop up` makes one per
    # run in sim and replay modes)
    key_file: Path | None = None
    seq_window: int = 1000  # largest forward step of the robot's seq accepted while live
    # bind_host 0.0.0.0 listens on every interface: refused unless this is set
    allow_wildcard: bool = False

    def __post_init__(self) -> None:
        for name in ("robot_port", "bind_port"):
            p = getattr(self, name)
            if not 0 <= p <= 65535:
                raise ValueError(f"{name} must be a UDP port 0..65535, got {p!r}")
        if not self.watchdog_s > 0:
            raise ValueError(f"watchdog_s must be > 0, got {self.watchdog_s!r}")
        if not 1 <= self.seq_window < 2**31:
            raise ValueError(f"seq_window must be in 1 .. 2^31 - 1, got {self.seq_window!r}")
        if self.bind_host in WILDCARD_HOSTS and not self.allow_wildcard:
            raise ValueError(
                f"bind_host {self.bind_host!r} listens on every interface: bind "
                f"the address of the interface the robot is on (or set "
                f"allow_wildcard: true)"
            )


@dataclass(frozen=True, kw_only=True)
class MujocoLinkConfig:
    type: Literal["mujoco"] = "mujoco"
    scenario: Path | None = None  # scenario file (obstacles, start); None: empty floor
    obstacle_height_m: float | None = None  # None: robot.sim.obstacle_height_m
    watchdog_s: float = 0.02  # robot-side command watchdog (simulated time)


LinkConfig = FakeLinkConfig | UdpLinkConfig | MujocoLinkConfig

#: type → (config class, "module:Class"). The one registry of link implementations.
LINK_TYPES: dict[str, tuple[type, str]] = {
    "fake": (FakeLinkConfig, "polyhop.control.link:FakeLink"),
    "udp": (UdpLinkConfig, "polyhop.control.udp:UdpLink"),
    "mujoco": (MujocoLinkConfig, "polyhop.sim.link:MujocoLink"),
}


def make_link(config: LinkConfig, robot: RobotConfig, **kwargs: object) -> RobotLink:
    """Construct (not open) the link named by ``config.type``.

    Raises:
        ValueError: unknown ``type`` (the message lists the known ones and the closest), or a
            config of the wrong class for it.
        ImportError: the implementation cannot be imported (the message names the target and
            the cause).
    """
    type_name = getattr(config, "type", None)
    try:
        cfg_cls, target = plugins.lookup(LINK_TYPES, type_name, what="link type")
    except plugins.UnknownNameError as e:
        raise ValueError(str(e)) from None
    if not isinstance(config, cfg_cls):
        raise ValueError(
            f"link type {type_name!r} needs a {cfg_cls.__name__}, got {type(config).__name__}"
        )
    cls: Callable[..., RobotLink] = plugins.load(target, what=f"link type {type_name!r}")
    if "robot" in inspect.signature(cls).parameters:  # the simulator needs the whole model
        kwargs.setdefault("robot", robot)
    return cls(config, LinkLimits.of(robot), **kwargs)


# --------------------------------------------------------------------------------- fake


class FakeLink(RobotLink):
    """A link with nothing behind it.

    ``read_state`` returns queued states in order (see :meth:`push`), then keeps returning the
    last one until ``watchdog_s`` passes on its clock without a new one, then ``None``. With
    nothing ever pushed it serves an idle state at ``config.pos_m`` (a robot on a stand).
    Sent commands are kept in :attr:`sent`.

    Args:
        config: :class:`FakeLinkConfig`.
        limits: Clipping limits.
        clock: Time source in seconds (tests pass a fake clock).
    """

    config: FakeLinkConfig

    def __init__(
        self,
        config: FakeLinkConfig,
        limits: LinkLimits,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        super().__init__(config, limits)
        self._clock = clock
        self.sent: list[RobotCommand] = []
        self._queue: collections.deque[RobotState] = collections.deque()
        self._last: RobotState | None = None
        self._last_s = 0.0
        self._severed = False

    def push(self, state: RobotState) -> None:
        """Queue a state as if it had just arrived (marks the link alive)."""
        self._queue.append(state)

    def sever(self, severed: bool = True) -> None:
        """Stop (or resume) delivering states: the link goes down after the watchdog."""
        self._severed = severed

    def time_s(self) -> float:
        return self._clock()

    def _do_open(self) -> None:
        self.sent = []
        self._last = RobotState(pos_m=np.array(self.config.pos_m))
        self._last_s = self._clock()

    def _do_close(self) -> None:
        self._queue.clear()

    def _read(self) -> RobotState | None:
        now = self._clock()
        if self._queue and not self._severed:
            self._last = self._queue.popleft()
            self._last_s = now
            self.stats.states_received += 1
        elif not self._severed and self.stats.states_received == 0:
            self._last_s = now  # idle robot: always there
        if now - self._last_s > self.config.watchdog_s:
            return None
        return self._last

    def _send(self, cmd: RobotCommand) -> bool:
        self.sent.append(cmd)
        return True
