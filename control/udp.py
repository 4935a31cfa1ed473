"""Controller side of the UDP robot link (protocol: ``docs/robot-link.md``).

The robot streams state packets to ``bind_host:bind_port`` at its own 1 kHz; the controller
sends one command packet per tick to ``robot_host:robot_port``. ``read_state`` drains every
datagram waiting on the socket without blocking and keeps the newest state that decodes
(checksum, length, magic, version, kind) and is not older than the one held (sequence number,
modulo 2³²); anything else is counted by reason in :attr:`LinkStats.states_rejected`. With no
valid state for ``watchdog_s`` the link is down: ``read_state`` returns ``None``.
A state that decodes but holds NaN or an impossible quaternion is passed on: the controller's
own check turns it into the safe command with a status (see
:class:`polyhop.control.controller.HopperController`).
"""

from __future__ import annotations

import errno
import logging
import select
import socket
import time
from collections.abc import Callable

from polyhop.control.link import LinkLimits, RobotLink, UdpLinkConfig
from polyhop.control.protocol import PacketError, decode_state, encode_command
from polyhop.control.state import RobotCommand, RobotState

__all__ = ["UdpLink"]

log = logging.getLogger(__name__)

_MAX_DRAIN = 256  # datagrams read per call at most (bounded time per tick)


class UdpLink(RobotLink):
    """UDP link to the robot (or to ``polyhop sim hil``).

    Args:
        config: Addresses and watchdog.
        limits: Clipping limits for outgoing commands.
        clock: Monotonic time source, seconds (for the watchdog).
    """

    def __init__(self, config: UdpLinkConfig, limits: LinkLimits,
                 clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__(config, limits)
        self._clock = clock
        self._sock: socket.socket | None = None
        self._last: RobotState | None = None
        self._last_s = -float("inf")
        self.last_rtt_s: float | None = None  # from the robot's echo of our command seq
        self._sent_at: dict[int, float] = {}

    @property
    def local_port(self) -> int:
        """The bound state port (useful when ``bind_port`` is 0)."""
        self._require_open()
        return self._sock.getsockname()[1]

    def time_s(self) -> float:
        return self._clock()

    def wait(self, timeout_s: float) -> bool:
        """Block until a datagram is waiting on the state socket or ``timeout_s`` passes."""
        self._require_open()
        ready, _, _ = select.select([self._sock], [], [], max(0.0, timeout_s))
        return bool(ready)

    def _do_open(self) -> None:
        c = self.config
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

    def _do_close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def _read(self) -> RobotState | None:
        sock = self._sock
        for _ in range(_MAX_DRAIN):
            try:
                data = sock.recv(512)
            except BlockingIOError:
                break
            except OSError as e:  # e.g. ECONNREFUSED echoed from an earlier send
                if e.errno not in (errno.ECONNREFUSED, errno.EAGAIN):
                    log.debug("recv: %s", e)
                continue
            try:
                state = decode_state(data)
            except PacketError as e:
                self.stats.states_rejected[e.reason] += 1
                continue
            if self._last is not None and self._clock() - self._last_s <= self.config.watchdog_s:
                # (after a watchdog period any seq is taken: the robot may have restarted)
                d = (state.seq - self._last.seq) & 0xFFFFFFFF
                if d == 0 or d >= 0x80000000:
                    self.stats.states_rejected["stale_seq"] += 1
                    continue
            self._last = state
            self._last_s = self._clock()
            self.stats.states_received += 1
            sent = self._sent_at.pop(state.last_command_seq, None)
            if sent is not None:
                self.last_rtt_s = self._last_s - sent
        if self._clock() - self._last_s > self.config.watchdog_s:
            return None
        return self._last

    def _send(self, cmd: RobotCommand) -> bool:
        try:
            self._sock.sendto(encode_command(cmd), (self.config.robot_host,
                                                    self.config.robot_port))
        except OSError as e:
            log.debug("send: %s", e)
            return False
        if len(self._sent_at) > 64:
            self._sent_at.clear()
        self._sent_at[cmd.seq] = self._clock()
        return True
