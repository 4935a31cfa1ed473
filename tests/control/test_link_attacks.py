"""Attacks on the robot link, against both ends (docs/robot-link.md, "Receiving").

An attacker on the same network sends datagrams to either end: forged (no key or another key),
corrupted, from another address or port, recorded and replayed (in the same session after a
gap, or from an older session), or a sequence number pushed far ahead. None of them may be acted
on, and each is counted by its reason; the real peer keeps its session throughout.
"""

from __future__ import annotations

import socket
import time

import pytest

from polyhop.control.link import LinkLimits, UdpLinkConfig
from polyhop.control.protocol import (
    decode_command,
    encode_command,
    encode_state,
    load_key,
    new_session,
    write_key,
)
from polyhop.control.state import Mode, RobotCommand, RobotState
from polyhop.control.udp import RobotPort, UdpLink


def _sock() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    return s


@pytest.fixture
def key_file(tmp_path):
    write_key(tmp_path / "link.key")
    return tmp_path / "link.key"


# ------------------------------------------------------------------- against the controller
class ControllerUnderAttack:
    """A UdpLink in session with a hand-made robot; ``attacker`` is another socket."""

    def __init__(self, robot, key_file) -> None:
        self.key = load_key(key_file)
        self.robot_sock, self.attacker = _sock(), _sock()
        self.session = new_session()
        self.link = UdpLink(
            UdpLinkConfig(
                robot_port=self.robot_sock.getsockname()[1],
                bind_port=0,
                key_file=key_file,
                watchdog_s=0.2,
            ),
            LinkLimits.of(robot),
        ).open()
        self.to = ("127.0.0.1", self.link.local_port)
        self.seq = 0
        self.robot(RobotState(), peer=0)  # handshake
        self._drain()
        hello, meta = decode_command(self.robot_sock.recv(512), self.key)
        self.peer = meta.session
        self.recorded = [self.robot(RobotState(pos_m=[0.0, 0.0, 0.45]))]
        assert self.newest().pos_m[2] == pytest.approx(0.45)

    def state(self, pos=(0.0, 0.0, 0.45), peer=None, session=None, seq=None, key=None):
        if seq is None:
            self.seq += 1
            seq = self.seq
        return encode_state(
            RobotState(seq=seq, pos_m=list(pos)),
            key or self.key,
            session or self.session,
            self.peer if peer is None else peer,
        )

    def robot(self, state: RobotState, peer=None) -> bytes:
        self.seq += 1
        pkt = encode_state(
            RobotState(seq=self.seq, pos_m=state.pos_m),
            self.key,
            self.session,
            getattr(self, "peer", 0) if peer is None else peer,
        )
        self.robot_sock.sendto(pkt, self.to)
        return pkt

    def _drain(self):
        """Read for 30 ms; the newest state taken (``None``: none)."""
        t0, got = time.monotonic(), None
        while time.monotonic() - t0 < 0.03:
            got = self.link.read_state() or got
            time.sleep(0.002)
        return got

    def newest(self):
        return self._drain()

    def close(self) -> None:
        self.link.close()
        self.robot_sock.close()
        self.attacker.close()


@pytest.fixture
def controller(robot, key_file):
    c = ControllerUnderAttack(robot, key_file)
    yield c
    c.close()


def test_controller_ignores_forged_corrupt_and_foreign_states(controller):
    c = controller
    evil = (9.0, 9.0, 0.45)
    c.attacker.sendto(c.state(evil), c.to)  # right key, wrong source port
    c.robot_sock.sendto(c.state(evil, key=bytes(32)), c.to)  # no key: forged
    bad = bytearray(c.state(evil))
    bad[33] ^= 1
    c.robot_sock.sendto(bytes(bad), c.to)  # corrupted in flight
    c.robot_sock.sendto(c.state(evil, session=12345), c.to)  # another session while live
    assert c.newest().pos_m[0] == pytest.approx(0.0)
    rej = c.link.stats.states_rejected
    assert (rej["source"], rej["mac"], rej["wrong_session"]) == (1, 2, 1), rej


def test_controller_never_replays_a_recorded_state(controller):
    c = controller
    c.robot(RobotState(pos_m=[0.1, 0.0, 0.45]))
    assert c.newest().pos_m[0] == pytest.approx(0.1)
    c.robot_sock.sendto(c.recorded[0], c.to)  # replayed at once ...
    time.sleep(0.3)  # ... and after a gap longer than the watchdog (the session lapsed)
    c.robot_sock.sendto(c.recorded[0], c.to)
    c._drain()
    assert c.link.stats.states_rejected["replay"] == 2
    # a state of an older session of this controller (recorded before it restarted)
    c.robot_sock.sendto(c.state(peer=0x42, seq=c.seq + 1), c.to)
    c._drain()
    assert c.link.stats.states_received == 2


def test_controller_refuses_a_sequence_pushed_ahead(controller):
    """Only a key holder can make the packet; even then, while live, a jump beyond the window
    is refused, so the real robot's next states keep being taken."""
    c = controller
    c.robot_sock.sendto(c.state(seq=c.seq + 2**31 - 5), c.to)
    c.robot(RobotState(pos_m=[0.2, 0.0, 0.45]))
    assert c.newest().pos_m[0] == pytest.approx(0.2)
    assert c.link.stats.states_rejected["seq_jump"] == 1


# ------------------------------------------------------------------- against the robot end
class RobotUnderAttack:
    """A RobotPort in session with a hand-made controller."""

    def __init__(self, key_file, lapse_s: float = 0.5) -> None:
        self.key = load_key(key_file)
        self.ctl, self.attacker = _sock(), _sock()
        self.port = RobotPort(
            "127.0.0.1", 0, "127.0.0.1", self.ctl.getsockname()[1], key_file, lapse_s
        )
        self.to = ("127.0.0.1", self.port.port)
        self.session = new_session()
        self.seq = 0
        self.port.send(RobotState())  # the robot streams: learn its session
        _, meta = __import__("polyhop.control.protocol", fromlist=["x"]).decode_state(
            self.ctl.recv(512), self.key
        )
        self.robot_session = meta.session
        self.recorded = self.command(0.5)
        self.ctl.sendto(self.recorded, self.to)
        assert [c.wheel_torque_nm[0] for c in self.accepted()] == [0.5]

    def command(self, torque, peer=None, key=None, session=None, seq=None):
        if seq is None:
            self.seq += 1
            seq = self.seq
        return encode_command(
            RobotCommand(seq=seq, wheel_torque_nm=[torque, 0, 0], mode=Mode.RUN),
            key or self.key,
            session or self.session,
            self.robot_session if peer is None else peer,
        )

    def accepted(self):
        time.sleep(0.02)
        return self.port.receive()

    def close(self) -> None:
        self.port.close()
        self.ctl.close()
        self.attacker.close()


@pytest.fixture
def robot_end(key_file):
    r = RobotUnderAttack(key_file)
    yield r
    r.close()


def test_robot_end_refuses_forged_corrupt_foreign_and_replayed_commands(robot_end):
    r = robot_end
    r.attacker.sendto(r.command(2.0), r.to)  # wrong source
    r.ctl.sendto(r.command(2.0, key=bytes(32)), r.to)  # forged
    bad = bytearray(r.command(2.0))
    bad[40] ^= 4
    r.ctl.sendto(bytes(bad), r.to)  # corrupted
    r.ctl.sendto(r.recorded, r.to)  # replayed
    r.ctl.sendto(r.command(2.0, session=777), r.to)  # a second controller while one is live
    r.ctl.sendto(r.command(2.0, seq=r.seq + 5000), r.to)  # hijack attempt
    r.ctl.sendto(r.command(0.25), r.to)  # the real controller, next packet
    assert [c.wheel_torque_nm[0] for c in r.accepted()] == [0.25]
    rej = r.port.stats.commands_rejected
    assert dict(rej) == {"source": 1, "mac": 2, "replay": 1, "wrong_session": 1, "seq_jump": 1}, rej


def test_robot_end_refuses_commands_of_an_older_robot_session(key_file):
    """A command recorded before the robot restarted answers a session that no longer exists:
    never acted on (a handshake while the controller is live, and after it lapses too)."""
    r = RobotUnderAttack(key_file, lapse_s=0.02)
    try:
        r.ctl.sendto(r.command(2.0, peer=0x1234), r.to)
        time.sleep(0.05)
        r.ctl.sendto(r.command(2.0, peer=0x1234), r.to)
        assert r.accepted() == []
        # and the session itself is not disturbed: the controller's next command is taken
        r.ctl.sendto(r.command(0.25), r.to)
        assert [c.wheel_torque_nm[0] for c in r.accepted()] == [0.25]
    finally:
        r.close()
