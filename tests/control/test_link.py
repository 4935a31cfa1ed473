"""RobotLink contract (fake and in-process MuJoCo), registry, clipping, lost link as a value."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyhop.control.link import (
    LINK_TYPES,
    FakeLink,
    FakeLinkConfig,
    LinkLimits,
    LinkNotOpenError,
    MujocoLinkConfig,
    UdpLinkConfig,
    make_link,
)
from polyhop.control.state import Mode, RobotCommand, RobotState


def test_registry_builds_every_type_without_touching_anything(robot):
    for cfg_cls, _ in LINK_TYPES.values():
        link = make_link(cfg_cls(), robot)
        assert not link.is_open  # constructors never open sockets or simulators
    with pytest.raises(ValueError, match="unknown link type"):
        make_link(type("Cfg", (), {"type": "serial"})(), robot)
    with pytest.raises(ValueError, match="needs a UdpLinkConfig"):
        make_link(type("Cfg", (), {"type": "udp"})(), robot)


def test_closed_link_raises_clearly_and_lifecycle_is_idempotent(robot, tmp_path):
    from polyhop.control.protocol import KeyFileError, write_key

    with pytest.raises(KeyFileError, match="link.key_file is not set"):
        make_link(UdpLinkConfig(bind_port=0), robot).open()
    with pytest.raises(ValueError, match="listens on every interface"):
        UdpLinkConfig(bind_host="0.0.0.0")
    write_key(tmp_path / "k")
    link = make_link(UdpLinkConfig(bind_port=0, key_file=tmp_path / "k"), robot)
    with pytest.raises(LinkNotOpenError, match=r"UdpLink is not open\. Call \.open\(\) first\."):
        link.read_state()
    with pytest.raises(LinkNotOpenError):
        link.send_command(RobotCommand())
    link.close()  # closing a closed link is fine
    with link:
        with link.open():  # open twice is fine
            assert link.is_open
    assert not link.is_open
    link.close()


def test_fake_link_serves_records_and_goes_down(robot, clock):
    link = FakeLink(FakeLinkConfig(), LinkLimits.of(robot), clock=clock)
    with link:
        idle = link.read_state()
        assert idle is not None and idle.pos_m[2] == pytest.approx(0.45)
        link.push(RobotState(seq=1, pos_m=[1.0, 2.0, 0.4]))
        assert link.read_state().seq == 1
        clock.advance(0.015)
        assert link.read_state().seq == 1  # within the watchdog: the last state
        link.sever()
        clock.advance(0.01)
        assert link.read_state() is None and link.stats.link_down
        assert link.read_state() is None
        assert link.stats.link_down_events == 1 and link.stats.link_down_reads == 2
        link.sever(False)
        link.push(RobotState(seq=2))
        assert link.read_state().seq == 2 and not link.stats.link_down


def test_send_command_clips_and_replaces_non_finite(robot):
    link = FakeLink(FakeLinkConfig(), LinkLimits.of(robot))
    tmax, fmax = robot.wheels.torque_max_nm, robot.leg.force_max_n
    with link:
        sent = link.send_command(
            RobotCommand(wheel_torque_nm=[10.0, -0.5, -99.0], foot_force_n=1e4, mode=Mode.RUN)
        )
        np.testing.assert_allclose(sent.wheel_torque_nm, [tmax, -0.5, -tmax])
        assert sent.foot_force_n == fmax and link.sent[-1] is sent
        bad = link.send_command(RobotCommand(wheel_torque_nm=[math.nan, 0, 0], mode=Mode.RUN))
        assert bad.mode is Mode.SAFE and np.all(bad.wheel_torque_nm == 0)
        assert link.stats.commands_clipped == 1 and link.stats.commands_replaced == 1
        assert link.stats.commands_sent == 2


def test_mujoco_link_lockstep_and_robot_side_limits(robot):
    link = make_link(MujocoLinkConfig(), robot)
    with link:
        assert link.lockstep and link.time_s() == 0.0
        s0 = link.read_state()
        assert s0.pos_m[2] == pytest.approx(robot.sim.initial_height_m)
        link.send_command(RobotCommand(seq=1, wheel_torque_nm=[1.0, 0, 0], mode=Mode.RUN))
        assert link.time_s() == pytest.approx(0.001)
        s1 = link.read_state()
        assert s1.wheel_speed_radps[0] > 0 and s1.wheel_torque_nm[0] == pytest.approx(1.0)
        # the robot side refuses a NaN command (counted) and keeps the last valid one
        link.robot_side.offer(RobotCommand(seq=2, foot_force_n=math.nan), link.time_s())
        assert link.robot_side.counters.commands_rejected["non_finite"] == 1
        # wheel speed limit: no torque that spins a wheel past the limit
        link.sim.data.qvel[link.sim._wheel_qvel[1]] = robot.wheels.speed_max_radps + 1.0
        link.send_command(RobotCommand(seq=3, wheel_torque_nm=[0, 2.0, 0], mode=Mode.RUN))
        assert link.read_state().wheel_torque_nm[1] == 0.0
        assert link.robot_side.counters.speed_limited == 1


def test_link_keygen_and_check_cli(tmp_path, capsys):
    import os

    from polyhop.cli import main

    key = tmp_path / "robot-link.key"
    assert main(["link", "keygen", str(key)]) == 0
    made = capsys.readouterr().out
    assert os.stat(key).st_mode & 0o777 == 0o600 and "fingerprint" in made
    assert main(["link", "keygen", str(key)]) == 1  # never overwritten
    assert "never overwritten" in capsys.readouterr().out
    assert main(["link", "check", str(key)]) == 0
    assert made.split("fingerprint ")[1].strip() in capsys.readouterr().out  # same key
    key.chmod(0o644)
    assert main(["link", "check", str(key)]) == 1
    assert "chmod 600" in capsys.readouterr().out
