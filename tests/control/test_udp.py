"""UDP robot link on loopback: the handshake, round trip, rejection, both watchdogs.

Everything binds 127.0.0.1, loops are bounded, and threads are joined in ``finally``. The
robot is either :class:`FakeRobot` (a raw socket speaking protocol v2 by hand) or the HIL
server.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from polyhop.control.link import LinkLimits, UdpLinkConfig, make_link
from polyhop.control.protocol import (
    decode_command,
    encode_command,
    encode_state,
    new_session,
    write_key,
)
from polyhop.control.state import Mode, RobotCommand, RobotState, StateFlag
from polyhop.control.udp import UdpLink
from polyhop.sim.hil import HilConfig, HilServer
from polyhop.tools.bench_control import free_udp_port


class FakeRobot:
    """The robot's end by hand: its own session, the controller session it learned."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)
        self.session = new_session()
        self.peer = 0  # the controller session (from its commands)
        self.to = None

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def send(
        self,
        state: RobotState,
        peer: int | None = None,
        key: bytes | None = None,
        session: int | None = None,
    ) -> bytes:
        pkt = encode_state(
            state, key or self.key, session or self.session, self.peer if peer is None else peer
        )
        self.sock.sendto(pkt, self.to)
        return pkt

    def recv(self):
        cmd, meta = decode_command(self.sock.recv(512), self.key)
        assert meta.peer_session == self.session
        self.peer = meta.session
        return cmd, meta

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def key_file(tmp_path):
    path = tmp_path / "link.key"
    write_key(path)
    return path


@pytest.fixture
def fake_robot(key_file):
    from polyhop.control.protocol import load_key

    r = FakeRobot(load_key(key_file))
    yield r
    r.close()


def _link(robot, fake_robot, key_file, clock=time.monotonic) -> UdpLink:
    return UdpLink(
        UdpLinkConfig(robot_port=fake_robot.port, bind_port=0, key_file=key_file),
        LinkLimits.of(robot),
        clock=clock,
    )


def _wait_state(link, timeout_s: float = 1.0, seq: int | None = None):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        s = link.read_state()
        if s is not None and (seq is None or s.seq == seq):
            return s
        time.sleep(0.001)
    return None


def _session(link, fake_robot, seq: int = 1) -> None:
    """The handshake: the robot's first state is answered with a SAFE command, after which
    the robot's states answer the controller's session."""
    fake_robot.to = ("127.0.0.1", link.local_port)
    fake_robot.send(RobotState(seq=seq, stamp_s=0.25))
    t0 = time.monotonic()
    while link.stats.handshakes_sent == 0 and time.monotonic() - t0 < 1.0:
        assert link.read_state() is None  # a handshake is never acted on
        time.sleep(0.001)
    hello, meta = fake_robot.recv()
    assert hello.mode is Mode.SAFE and hello.stamp_s == pytest.approx(0.25)
    assert meta.session == link.session and link.stats.handshakes_received == 1


def test_handshake_round_trip_and_rejection(robot, fake_robot, key_file, clock):
    link = _link(robot, fake_robot, key_file, clock)
    with link:
        assert link.read_state() is None  # nothing yet: down
        _session(link, fake_robot)
        fake_robot.send(RobotState(seq=2, pos_m=[1.0, 2.0, 0.4], last_command_seq=0))
        s = _wait_state(link)
        assert s is not None and s.seq == 2 and s.pos_m[1] == pytest.approx(2.0)
        # command out, decoded by the robot; clipped to the limits on the way
        sent = link.send_command(
            RobotCommand(seq=5, wheel_torque_nm=[9.0, 0.1, 0.0], foot_force_n=10.0, mode=Mode.RUN)
        )
        got, meta = fake_robot.recv()
        assert got.mode is Mode.RUN and meta.seq == 2  # the link's own packet counter
        np.testing.assert_allclose(got.wheel_torque_nm, sent.wheel_torque_nm, atol=1e-6)
        assert got.wheel_torque_nm[0] == pytest.approx(robot.wheels.torque_max_nm)
        # corrupted, truncated and replayed packets are dropped and counted
        good = bytearray(
            encode_state(
                RobotState(seq=3, pos_m=[9.0, 9.0, 9.0]),
                fake_robot.key,
                fake_robot.session,
                fake_robot.peer,
            )
        )
        good[40] ^= 0x40
        fake_robot.sock.sendto(bytes(good), fake_robot.to)
        fake_robot.sock.sendto(b"\x50\x48\x02", fake_robot.to)
        fake_robot.send(RobotState(seq=2, pos_m=[7.0, 7.0, 7.0]))
        fake_robot.send(RobotState(seq=4, pos_m=[3.0, 0.0, 0.4], last_command_seq=2))
        s = _wait_state(link, seq=4)
        assert s.pos_m[0] == pytest.approx(3.0)
        rej = link.stats.states_rejected
        assert (rej["mac"], rej["length"], rej["replay"]) == (1, 1, 1), rej
        assert link.last_rtt_s is not None  # the robot echoed command packet 2


def test_controller_watchdog_reports_link_down(robot, fake_robot, key_file, clock):
    link = _link(robot, fake_robot, key_file, clock)
    with link:
        _session(link, fake_robot)
        fake_robot.send(RobotState(seq=2))
        assert _wait_state(link) is not None
        clock.advance(0.019)
        assert link.read_state() is not None  # 19 ms: still up
        clock.advance(0.002)
        assert link.read_state() is None  # 21 ms without a state: down, as a value
        assert link.stats.link_down and link.stats.link_down_events == 1
        fake_robot.send(RobotState(seq=3))
        assert _wait_state(link).seq == 3 and not link.stats.link_down


def test_robot_watchdog_applies_safe_command(robot, key_file):
    """HIL server in a thread: the handshake, valid commands, then silence → safe command +
    WATCHDOG flag; a corrupted command is rejected and counted."""
    cmd_port, state_port = free_udp_port(), free_udp_port()
    server = HilServer(
        robot, None, HilConfig(bind_port=cmd_port, controller_port=state_port, key_file=key_file)
    )
    stop = threading.Event()
    link = make_link(
        UdpLinkConfig(robot_port=cmd_port, bind_port=state_port, key_file=key_file), robot
    )
    with server, link:
        th = threading.Thread(target=server.run, kwargs={"duration_s": 5.0, "stop": stop})
        th.start()
        try:
            s = _wait_state(link, 3.0)
            assert s is not None and s.flags & StateFlag.WAITING  # on its stand
            for k in range(1, 40):  # ~40 ms of commands at 1 kHz
                link.send_command(RobotCommand(seq=k, wheel_torque_nm=[0.5, 0, 0], mode=Mode.RUN))
                time.sleep(0.001)
            bad = bytearray(
                encode_command(
                    RobotCommand(seq=100, mode=Mode.RUN), b"\0" * 32, link.session, link.guard.peer
                )
            )
            link._sock.sendto(bytes(bad), ("127.0.0.1", cmd_port))
            saw_torque = saw_watchdog = saw_rejected = False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0 and not saw_watchdog:
                s = link.read_state()
                saw_rejected |= s is not None and bool(s.flags & StateFlag.REJECTED)
                if s is not None and not s.flags & StateFlag.WATCHDOG:
                    saw_torque |= s.wheel_torque_nm[0] == pytest.approx(0.5)
                if s is not None and s.flags & StateFlag.WATCHDOG:
                    saw_watchdog = True
                    assert np.all(s.wheel_torque_nm == 0)
                time.sleep(0.001)
            assert saw_torque and saw_watchdog
            assert server.link.stats.commands_rejected["mac"] == 1  # counted at the port
        finally:
            stop.set()
            th.join(5.0)
    assert not th.is_alive()
    c = server.robot_side.counters
    assert c.watchdog_trips >= 1
    assert c.commands_rejected["mac"] == 1  # counted by the robot end too ...
    assert not saw_rejected  # ... but junk does not raise the robot's REJECTED flag
    assert c.commands_accepted >= 30


def test_nan_or_impossible_state_packet_gives_safe_command(robot, fake_robot, key_file, clock):
    from polyhop.control.controller import HopperController

    link = _link(robot, fake_robot, key_file, clock)
    ctl = HopperController(robot)
    with link:
        _session(link, fake_robot)
        for seq, kw, status in (
            (2, {"pos_m": [float("nan"), 0.0, 0.4]}, "non_finite"),
            (3, {"quat_wxyz": [0.7, 0.0, 0.0, 0.0]}, "bad_quaternion"),
            (4, {"pos_m": [0.0, 0.0, 0.45]}, "ok"),
        ):
            fake_robot.send(RobotState(seq=seq, **kw))
            s = _wait_state(link, seq=seq)
            out = ctl.step(s, 0.0)
            assert out.status == status
            sent = link.send_command(out.command)
            assert (sent.mode is Mode.SAFE) == (status != "ok")
    assert ctl.counters.bad_state == {"non_finite": 1, "bad_quaternion": 1}


def test_robot_side_clips_over_limit_torque_and_flags_it(robot):
    from polyhop.sim.robot import SimRobot
    from polyhop.sim.simulator import HopperSim

    rs = SimRobot(HopperSim(robot))
    assert rs.offer(
        RobotCommand(seq=1, wheel_torque_nm=[50.0, -50.0, 0.0], foot_force_n=-1e5, mode=Mode.RUN),
        0.0,
    )
    rs.tick(0.0)
    s = rs.state()
    np.testing.assert_allclose(
        s.wheel_torque_nm, [robot.wheels.torque_max_nm, -robot.wheels.torque_max_nm, 0.0]
    )
    assert s.flags & StateFlag.CLIPPED and rs.counters.commands_clipped == 1
    assert not rs.offer(RobotCommand(seq=2, foot_force_n=float("nan"), mode=Mode.RUN), 0.0005)
    assert rs.counters.commands_rejected["non_finite"] == 1
    assert rs.state().flags & StateFlag.REJECTED
    # mode SAFE: zero output whatever the numbers say
    rs.offer(RobotCommand(seq=3, wheel_torque_nm=[1.0, 1.0, 1.0], mode=Mode.SAFE), 0.001)
    rs.tick(0.001)
    assert np.all(rs.state().wheel_torque_nm == 0) and rs.counters.safe_ticks == 1
    # watchdog on simulated time: 20 ms without a valid command
    rs.tick(0.0215)
    assert rs.state().flags & StateFlag.WATCHDOG and rs.counters.watchdog_trips == 1


def test_wait_blocks_until_a_state_arrives(robot, fake_robot, key_file):
    link = _link(robot, fake_robot, key_file)
    with link:
        assert link.wait(0.01) is False
        fake_robot.to = ("127.0.0.1", link.local_port)
        fake_robot.send(RobotState(seq=1))
        assert link.wait(1.0) is True


def test_command_paced_hil_steps_one_period_per_command_and_holds_when_silent(robot, key_file):
    """``pace="commands"``: every accepted command is one control period of physics (simulated
    time is the count of commands, whatever the wall clock did), and a controller that goes
    silent finds the world paused with the robot's state repeated unchanged, never its
    watchdog tripped; the wall pace under the same silence trips it (the test above)."""
    cmd_port, state_port = free_udp_port(), free_udp_port()
    config = HilConfig(
        bind_port=cmd_port, controller_port=state_port, key_file=key_file, pace="commands"
    )
    server = HilServer(robot, None, config)
    period = 1.0 / robot.control.rate_hz
    stop = threading.Event()
    out: dict = {}
    link = make_link(
        UdpLinkConfig(robot_port=cmd_port, bind_port=state_port, key_file=key_file), robot
    )
    with server, link:
        th = threading.Thread(
            target=lambda: out.update(server.run(duration_s=10.0, stop=stop)), daemon=True
        )
        th.start()
        try:
            s = _wait_state(link, 3.0)
            assert s is not None and s.flags & StateFlag.WAITING  # on its stand, states streamed
            n = 25
            for k in range(1, n + 1):
                link.send_command(RobotCommand(seq=k, wheel_torque_nm=[0.2, 0, 0], mode=Mode.RUN))
                time.sleep(0.004)  # 4 ms of wall clock per command: 4x slower than real time
            time.sleep(0.1)  # silence: 100 ms, five times the 20 ms watchdog
            seen = []
            t0 = time.monotonic()
            while time.monotonic() - t0 < 0.5 and len(seen) < 5:
                s = link.read_state()
                if s is not None:
                    seen.append(s)
                time.sleep(0.002)
        finally:
            stop.set()
            th.join(5.0)
    assert not th.is_alive()
    assert len(seen) == 5  # the robot still speaks while no command comes ...
    assert {st.stamp_s for st in seen} == {seen[0].stamp_s}  # ... and its world stands still
    assert not any(st.flags & StateFlag.WATCHDOG for st in seen)
    assert out["pace"] == "commands" and out["loop"]["ticks"] == 25
    assert out["sim_time_s"] == pytest.approx(25 * period)  # not the ~0.2 s of wall clock
    assert seen[0].stamp_s == pytest.approx(25 * period)
    assert out["loop"]["repeated_states"] >= 5
    c = server.robot_side.counters
    # every RUN command stepped (the link's opening SAFE command is accepted on the stand)
    assert c.commands_accepted >= 25 and (c.watchdog_trips, c.safe_ticks) == (0, 0), c


def test_hil_config_refuses_an_unknown_pace(key_file):
    with pytest.raises(ValueError, match="pace must be one of wall, commands, got 'fast'"):
        HilConfig(key_file=key_file, pace="fast")
