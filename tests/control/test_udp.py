"""UDP robot link on loopback: round trip, checksum rejection, both watchdogs.

Everything binds 127.0.0.1, loops are bounded, and threads are joined in ``finally``.
"""

from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from polyhop.control.bench import free_udp_port
from polyhop.control.link import UdpLinkConfig, make_link
from polyhop.control.protocol import decode_command, encode_command, encode_state
from polyhop.control.state import Mode, RobotCommand, RobotState, StateFlag
from polyhop.control.udp import UdpLink
from polyhop.control.link import LinkLimits
from polyhop.sim.hil import HilConfig, HilServer


@pytest.fixture
def robot_socket():
    """A raw UDP socket standing in for the robot."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(1.0)
    yield s
    s.close()


def _wait_state(link, timeout_s: float = 1.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        s = link.read_state()
        if s is not None:
            return s
        time.sleep(0.001)
    return None


def test_round_trip_and_checksum_rejection(robot, robot_socket, clock):
    link = UdpLink(UdpLinkConfig(robot_port=robot_socket.getsockname()[1], bind_port=0),
                   LinkLimits.of(robot), clock=clock)
    with link:
        to_link = ("127.0.0.1", link.local_port)
        assert link.read_state() is None  # nothing yet: down
        robot_socket.sendto(encode_state(RobotState(seq=1, pos_m=[1.0, 2.0, 0.4],
                                                    last_command_seq=0)), to_link)
        s = _wait_state(link)
        assert s is not None and s.seq == 1 and s.pos_m[1] == pytest.approx(2.0)
        # command out, decoded by the robot; clipped to the limits on the way
        sent = link.send_command(RobotCommand(seq=5, wheel_torque_nm=[9.0, 0.1, 0.0],
                                              foot_force_n=10.0, mode=Mode.RUN))
        got = decode_command(robot_socket.recv(512))
        assert got.seq == 5 and got.mode is Mode.RUN
        np.testing.assert_allclose(got.wheel_torque_nm, sent.wheel_torque_nm, atol=1e-6)
        assert got.wheel_torque_nm[0] == pytest.approx(robot.wheels.torque_max_nm)
        # corrupted, truncated and stale packets are dropped and counted
        good = bytearray(encode_state(RobotState(seq=2, pos_m=[9.0, 9.0, 9.0])))
        good[20] ^= 0x40
        robot_socket.sendto(bytes(good), to_link)
        robot_socket.sendto(b"\x50\x48\x01", to_link)
        robot_socket.sendto(encode_state(RobotState(seq=1, pos_m=[7.0, 7.0, 7.0])), to_link)
        robot_socket.sendto(encode_state(RobotState(seq=3, pos_m=[3.0, 0.0, 0.4],
                                                    last_command_seq=5)), to_link)
        t0 = time.monotonic()
        while link.stats.states_received < 2 and time.monotonic() - t0 < 1.0:
            link.read_state()
            time.sleep(0.001)
        s = link.read_state()
        assert s.seq == 3 and s.pos_m[0] == pytest.approx(3.0)
        assert link.stats.states_rejected == {"checksum": 1, "length": 1, "stale_seq": 1}
        assert link.last_rtt_s is not None  # the robot echoed command seq 5


def test_controller_watchdog_reports_link_down(robot, robot_socket, clock):
    link = UdpLink(UdpLinkConfig(robot_port=robot_socket.getsockname()[1], bind_port=0),
                   LinkLimits.of(robot), clock=clock)
    with link:
        robot_socket.sendto(encode_state(RobotState(seq=1)), ("127.0.0.1", link.local_port))
        assert _wait_state(link) is not None
        clock.advance(0.019)
        assert link.read_state() is not None  # 19 ms: still up
        clock.advance(0.002)
        assert link.read_state() is None  # 21 ms without a state: down, as a value
        assert link.stats.link_down and link.stats.link_down_events == 1
        robot_socket.sendto(encode_state(RobotState(seq=2)), ("127.0.0.1", link.local_port))
        assert _wait_state(link).seq == 2 and not link.stats.link_down


def test_robot_watchdog_applies_safe_command(robot):
    """HIL server in a thread: valid commands, then silence → safe command + WATCHDOG flag;
    a corrupted command is rejected and counted."""
    cmd_port, state_port = free_udp_port(), free_udp_port()
    server = HilServer(robot, None, HilConfig(bind_port=cmd_port, controller_port=state_port))
    stop = threading.Event()
    link = make_link(UdpLinkConfig(robot_port=cmd_port, bind_port=state_port), robot)
    with server, link:
        th = threading.Thread(target=server.run, kwargs={"duration_s": 5.0, "stop": stop})
        th.start()
        try:
            s = _wait_state(link, 3.0)
            assert s is not None and s.flags & StateFlag.WAITING  # on its stand
            for k in range(1, 40):  # ~40 ms of commands at 1 kHz
                link.send_command(RobotCommand(seq=k, wheel_torque_nm=[0.5, 0, 0],
                                               mode=Mode.RUN))
                time.sleep(0.001)
            bad = bytearray(encode_command(RobotCommand(seq=100, mode=Mode.RUN)))
            bad[-1] ^= 0xFF
            link._sock.sendto(bytes(bad), ("127.0.0.1", cmd_port))
            saw_torque = saw_watchdog = False
            t0 = time.monotonic()
            while time.monotonic() - t0 < 2.0 and not saw_watchdog:
                s = link.read_state()
                if s is not None and not s.flags & StateFlag.WATCHDOG:
                    saw_torque |= s.wheel_torque_nm[0] == pytest.approx(0.5)
                if s is not None and s.flags & StateFlag.WATCHDOG:
                    saw_watchdog = True
                    assert np.all(s.wheel_torque_nm == 0)
                time.sleep(0.001)
            assert saw_torque and saw_watchdog
        finally:
            stop.set()
            th.join(5.0)
    assert not th.is_alive()
    c = server.robot_side.counters
    assert c.watchdog_trips >= 1 and c.commands_rejected.get("checksum") == 1
    assert c.commands_accepted >= 30


def test_nan_or_impossible_state_packet_gives_safe_command(robot, robot_socket, clock):
    from polyhop.control.controller import HopperController

    link = UdpLink(UdpLinkConfig(robot_port=robot_socket.getsockname()[1], bind_port=0),
                   LinkLimits.of(robot), clock=clock)
    ctl = HopperController(robot)
    with link:
        to_link = ("127.0.0.1", link.local_port)
        for seq, kw, status in ((1, {"pos_m": [float("nan"), 0.0, 0.4]}, "non_finite"),
                                (2, {"quat_wxyz": [0.7, 0.0, 0.0, 0.0]}, "bad_quaternion"),
                                (3, {"pos_m": [0.0, 0.0, 0.45]}, "ok")):
            robot_socket.sendto(encode_state(RobotState(seq=seq, **kw)), to_link)
            t0 = time.monotonic()
            s = link.read_state()
            while (s is None or s.seq != seq) and time.monotonic() - t0 < 1.0:
                time.sleep(0.001)
                s = link.read_state()
            out = ctl.step(s, 0.0)
            assert out.status == status
            sent = link.send_command(out.command)
            assert (sent.mode is Mode.SAFE) == (status != "ok")
    assert ctl.counters.bad_state == {"non_finite": 1, "bad_quaternion": 1}


def test_robot_side_clips_over_limit_torque_and_flags_it(robot):
    from polyhop.sim.robot import SimRobot
    from polyhop.sim.simulator import HopperSim

    rs = SimRobot(HopperSim(robot))
    assert rs.offer(RobotCommand(seq=1, wheel_torque_nm=[50.0, -50.0, 0.0],
                                 foot_force_n=-1e5, mode=Mode.RUN), 0.0)
    rs.tick(0.0)
    s = rs.state()
    np.testing.assert_allclose(s.wheel_torque_nm, [robot.wheels.torque_max_nm,
                                                   -robot.wheels.torque_max_nm, 0.0])
    assert s.flags & StateFlag.CLIPPED and rs.counters.commands_clipped == 1
    assert not rs.offer(RobotCommand(seq=1, mode=Mode.RUN), 0.0005)  # duplicate seq
    assert rs.counters.commands_rejected["stale_seq"] == 1
    assert rs.state().flags & StateFlag.REJECTED
    # mode SAFE: zero output whatever the numbers say
    rs.offer(RobotCommand(seq=2, wheel_torque_nm=[1.0, 1.0, 1.0], mode=Mode.SAFE), 0.001)
    rs.tick(0.001)
    assert np.all(rs.state().wheel_torque_nm == 0) and rs.counters.safe_ticks == 1
    # watchdog on simulated time: 20 ms without a valid command
    rs.tick(0.0215)
    assert rs.state().flags & StateFlag.WATCHDOG and rs.counters.watchdog_trips == 1


def test_wait_blocks_until_a_state_arrives(robot, robot_socket):
    link = UdpLink(UdpLinkConfig(robot_port=robot_socket.getsockname()[1], bind_port=0),
                   LinkLimits.of(robot))
    with link:
        assert link.wait(0.01) is False
        robot_socket.sendto(encode_state(RobotState(seq=1)), ("127.0.0.1", link.local_port))
        assert link.wait(1.0) is True
        assert link.read_state().seq == 1
