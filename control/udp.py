"""The two ends of the UDP robot link (protocol: ``docs/robot-link.md``).

:class:`UdpLink` is the controller's end. The robot streams state packets to
``bind_host:bind_port`` at its own 1 kHz; the controller sends one command packet per tick to
``robot_host:robot_port``. ``read_state`` drains every datagram waiting on the socket without
blocking and keeps the newest state that

1. comes from the robot's address (``robot_host:robot_port``: the robot sends its states from
   the port it receives commands on),
2. decodes, with a valid MAC under the link key (``key_file``), and
3. passes :class:`~polyhop.control.protocol.SessionGuard` (it answers this controller's
   session, with a sequence number that moves forward);

anything else is counted by reason in :attr:`LinkStats.states_rejected` (``source``,
``length``, ``mac``, ..., ``handshake``, ``replay``, ``wrong_session``, ``seq_jump``). While no
robot session is live, a state that does not answer this controller yet (the robot just started,
or this controller did) is answered at once with a SAFE command: the handshake, after which the
robot's states answer this session. With no valid state for ``watchdog_s`` the link is down:
``read_state`` returns ``None``.

:class:`RobotPort` is the robot's end of the same protocol for the simulated robot (``polyhop
sim hil`` and the sim service): commands only from the controller's address, MAC, the same
guard; states sent with this end's session and the controller session it answers.

A state that decodes but holds NaN or an impossible quaternion is passed on: the controller's
own check turns it into the safe command with a status (see
:class:`polyhop.control.controller.HopperController`).
"""

from __future__ import annotations

import collections
import dataclasses
import errno
import logging
import os
import select
import socket
import time
from collections.abc import Callable
from typing import Optional

from polyhop.control.link import LinkLimits, RobotLink, UdpLinkConfig
from polyhop.control.protocol import (
    UNAUTHENTICATED,  # noqa: F401  (re-exported)
    KeyFileError,
    PacketError,
    SessionGuard,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    load_key,
)
from polyhop.control.state import RobotCommand, RobotState

__all__ = ["UdpLink", "RobotPort", "resolve_host", "UNAUTHENTICATED"]


log = logging.getLogger(__name__)

_MAX_DRAIN = 256  # datagrams read per call at most (bounded time per tick)


def resolve_host(host: str) -> str:
    """``host`` as the dotted IPv4 address ``recvfrom`` reports (names resolved once)."""
    try:
        return socket.gethostbyname(host)
    except OSError as e:
        raise ValueError(f"cannot resolve {host!r}: {e}") from None


class UdpLink(RobotLink):
    """UDP link to the robot (or to ``polyhop sim hil``).

    Args:
        config: Addresses, key file, watchdog.
        limits: Clipping limits for outgoing commands.
        clock: Monotonic time source, seconds (for the watchdog and the session guard).

    Raises (from :meth:`open`):
        KeyFileError: no ``key_file`` set, or it cannot be used.
    """

    config: UdpLinkConfig

    def __init__(
        self, config: UdpLinkConfig, limits: LinkLimits, clock: Callable[[], float] = time.monotonic
    ) -> None:
        super().__init__(config, limits)
        self._clock = clock
        self._sock: socket.socket | None = None
        self._last: RobotState | None = None
        self._last_s = -float("inf")
        self.last_rtt_s: float | None = None  # from the robot's echo of our command seq
        self._sent_at: dict[int, float] = {}
        self._key = b""
        self.guard: SessionGuard | None = None
        self._peer: tuple[str, int] = ("", 0)
        self._tx_seq = 0
        self._hello_stamp: Optional[float] = None  # a handshake state to answer
        self.robot_flags = 0  # flags of the newest accepted state

    @property
    def local_port(self) -> int:
        """The bound state port (useful when ``bind_port`` is 0)."""
        self._require_open()
        assert self._sock is not None  # set by open
        port: int = self._sock.getsockname()[1]
        return port

    @property
    def session(self) -> int:
        """This controller's session number (new at every open)."""
        self._require_open()
        assert self.guard is not None  # set by open
        return self.guard.session

    def time_s(self) -> float:
        return self._clock()

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is waiting on the state socket or ``timeout_s`` passes."""
        self._require_open()
        assert self._sock is not None  # set by open
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        return bool(ready)

    def _do_open(self) -> None:
        c = self.config
        if c.key_file is None:
            raise KeyFileError(
                "link.key_file is not set: the robot link authenticates every "
                "packet with a key both ends hold; make one with `polyhop link "
                "keygen FILE` and set link.key_file on both ends"
            )
        self._key = load_key(c.key_file)
        self._peer = (resolve_host(c.robot_host), c.robot_port)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.bind((c.bind_host, c.bind_port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._last = None
        self._last_s = -float("inf")
        self._sent_at = {}
        self.guard = SessionGuard(c.watchdog_s, c.seq_window, clock=self._clock)
        self._tx_seq = 0

    def _do_close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _read(self) -> RobotState | None:
        sock, guard, rejected = self._sock, self.guard, self.stats.states_rejected
        assert sock is not None and guard is not None  # set by open
        for _ in range(_MAX_DRAIN):
            try:
                data, src = sock.recvfrom(512)
            except BlockingIOError:
                break
            except OSError as e:  # e.g. ECONNREFUSED echoed from an earlier send
                if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                    log.debug("recv: %s", e)
                continue
            if src != self._peer:
                rejected["source"] += 1
                continue
            try:
                state, meta = decode_state(data, self._key)
            except PacketError as e:
                rejected[e.reason] += 1
                continue
            why = guard.check(meta)
            if why == "handshake" and not guard.live:  # the start of a session: answer it
                self.stats.handshakes_received += 1
                self._hello_stamp = state.stamp_s
                continue
            if why is not None:
                rejected[why] += 1
                continue
            self._last = state
            self._last_s = self._clock()
            self.robot_flags = state.flags
            self.stats.states_received += 1
            sent = self._sent_at.pop(state.last_command_seq, None)
            if sent is not None:
                self.last_rtt_s = self._last_s - sent
        if self._hello_stamp is not None:  # the robot does not know this session: tell it
            self._hello(self._hello_stamp)
            self._hello_stamp = None
        if self._clock() - self._last_s > self.config.watchdog_s:
            return None
        return self._last

    def _hello(self, stamp_s: float) -> None:
        self.stats.handshakes_sent += 1
        self._send(RobotCommand.safe(stamp_s=stamp_s))

    def _send(self, cmd: RobotCommand) -> bool:
        sock, guard = self._sock, self.guard
        assert sock is not None and guard is not None  # set by open
        self._tx_seq = guard.next_seq()
        try:
            sock.sendto(
                encode_command(cmd, self._key, guard.session, guard.peer, seq=self._tx_seq),
                self._peer,
            )
        except OSError as e:
            log.debug("send: %s", e)
            return False
        if len(self._sent_at) > 64:
            self._sent_at.clear()
        self._sent_at[self._tx_seq] = self._clock()
        return True


@dataclasses.dataclass
class PortStats:
    """What the robot end's transport has seen (since open)."""

    commands_rejected: collections.Counter[str] = dataclasses.field(
        default_factory=collections.Counter
    )
    states_sent: int = 0
    send_errors: int = 0
    handshakes_received: int = 0  # commands of a controller not yet in session (not acted on)


class RobotPort:
    """The robot's end of the link for a simulated robot: one UDP socket on
    ``bind_host:robot_port`` (commands in, states out, both with the controller at
    ``controller_host:controller_port``).

    Args:
        bind_host, robot_port: where commands arrive (states are sent from there too).
        controller_host, controller_port: the controller: states go there, and commands are
            accepted only from there.
        key_file: the link key (the controller's ``link.key_file``).
        watchdog_s: the robot's command watchdog (a controller session lapses after it).
        clock: monotonic seconds for the guard's lapse (wall clock: the same as the controller's).

    Raises:
        KeyFileError: no key file, or one that cannot be used.
        OSError: the port cannot be bound.
    """

    def __init__(
        self,
        bind_host: str,
        robot_port: int,
        controller_host: str,
        controller_port: int,
        key_file: str | os.PathLike[str] | None,
        watchdog_s: float,
        *,
        seq_window: int = 1000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if key_file is None:
            raise KeyFileError(
                "link.key_file is not set: the robot end needs the controller's "
                "link key (`polyhop link keygen FILE`)"
            )
        self._key = load_key(key_file)
        self.guard = SessionGuard(watchdog_s, seq_window, clock=clock)
        self.controller = (resolve_host(controller_host), int(controller_port))
        self.stats = PortStats()
        self._seq = 0
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((bind_host, robot_port))
            sock.setblocking(False)
        except OSError:
            sock.close()
            raise
        self.sock = sock

    @property
    def port(self) -> int:
        port: int = self.sock.getsockname()[1]
        return port

    def close(self) -> None:
        self.sock.close()

    def receive(
        self, max_packets: int = 64, on_reject: Optional[Callable[[str], None]] = None
    ) -> list[RobotCommand]:
        """Every command waiting that passes the source, MAC and session checks, in order of
        arrival; the others are counted in ``stats.commands_rejected`` by reason (and handed to
        ``on_reject``)."""
        out: list[RobotCommand] = []
        for _ in range(max_packets):
            try:
                data, src = self.sock.recvfrom(512)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # ECONNREFUSED echoed from an earlier send
            why = None
            if src != self.controller:
                why = "source"
            else:
                try:
                    cmd, meta = decode_command(data, self._key)
                    why = self.guard.check(meta)
                except PacketError as e:
                    why = e.reason
            if why == "handshake" and not self.guard.live:  # the start of a session
                self.stats.handshakes_received += 1
                continue
            if why is not None:
                self.stats.commands_rejected[why] += 1
                if on_reject is not None:
                    on_reject(why)
                continue
            out.append(cmd)
        return out

    def send(self, state: RobotState) -> bool:
        """Send a state (its ``seq`` is this end's packet counter) to the controller."""
        self._seq = self.guard.next_seq()
        try:
            self.sock.sendto(
                encode_state(state, self._key, self.guard.session, self.guard.peer, seq=self._seq),
                self.controller,
            )
        except OSError:  # nobody listening yet: a lost packet, not an error
            self.stats.send_errors += 1
            return False
        self.stats.states_sent += 1
        return True
