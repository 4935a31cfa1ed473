"""sim/link.py: the in-process MuJoCo robot link, stepped in lockstep with the commands.

Runs are a fraction of a simulated second. What is checked is the link's contract (the
:class:`~polyhop.control.link.RobotLink` interface as the control loop uses it): built from the
link registry, unusable before ``open``, the scenario's start read back, exactly one control
period of physics per command on the simulated clock, commands clipped (and a non-finite one
replaced by the safe command) before they reach the robot side, ``close`` idempotent and a
re-``open`` a fresh simulation.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyhop.control.link import LinkNotOpenError, MujocoLinkConfig, make_link
from polyhop.control.state import Mode, RobotCommand, StateFlag
from polyhop.deploy.registry import REPO_ROOT
from polyhop.planning.scenario import load_scenario, scenario_from_dict
from polyhop.sim.link import MujocoLink

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"


@pytest.fixture
def link(robot):
    lk = make_link(MujocoLinkConfig(scenario=SCENARIO), robot)
    yield lk
    lk.close()


def _run(seq: int, t: float, **kw) -> RobotCommand:
    return RobotCommand(seq=seq, stamp_s=t, mode=Mode.RUN, **kw)


def test_the_registry_builds_it_and_nothing_works_before_open(link) -> None:
    assert isinstance(link, MujocoLink) and link.lockstep and not link.is_open
    for call in (link.read_state, link.time_s, lambda: link.send_command(RobotCommand.safe())):
        with pytest.raises(LinkNotOpenError, match="not open"):
            call()
    with pytest.raises(LinkNotOpenError):
        _ = link.steps_per_tick


def test_open_reads_the_scenario_start(link) -> None:
    assert link.open() is link and link.open() is link  # idempotent
    assert link.time_s() == 0.0 and link.steps_per_tick == 1  # 1 kHz control, 1 ms physics
    s = link.read_state()
    start = load_scenario(SCENARIO).start
    assert s.stamp_s == 0.0 and s.flags == StateFlag.NONE
    np.testing.assert_allclose(s.pos_m[:2], start[:2], atol=1e-12)
    assert 0.3 < s.pos_m[2] < 0.6  # the torso above the floor, on its leg
    assert math.isclose(float(np.linalg.norm(s.quat_wxyz)), 1.0, abs_tol=1e-9)
    np.testing.assert_allclose(s.vel_mps, 0.0, atol=1e-12)
    assert link.wait(0.0) is True  # a lockstep link always has a state
    assert len(link.sim.obstacle_polygons()) == len(load_scenario(SCENARIO).obstacles)


def test_each_command_advances_one_control_period(link) -> None:
    link.open()
    stamps, seqs = [], []
    s = link.read_state()
    for i in range(50):
        link.send_command(_run(i + 1, s.stamp_s))
        s = link.read_state()
        stamps.append(s.stamp_s)
        seqs.append(s.seq)
    np.testing.assert_allclose(stamps, 0.001 * np.arange(1, 51), atol=1e-12)
    assert link.time_s() == pytest.approx(0.05, abs=1e-12)
    assert np.all(np.diff(seqs) == 1)  # a new state (sequence number) per read
    assert s.last_command_seq == 50  # the robot side echoes the command it applies
    assert link.stats.commands_sent == 50 and link.stats.states_received == 51
    # reading does not advance the clock: only commands do
    assert link.read_state().stamp_s == s.stamp_s


def test_a_slower_control_rate_steps_more_physics_per_command(robot) -> None:
    cfg = MujocoLinkConfig()
    with MujocoLink(cfg, make_link(cfg, robot).limits, robot=robot, rate_hz=250.0) as lk:
        assert lk.steps_per_tick == 4
        for i in range(10):
            lk.send_command(_run(i + 1, lk.time_s()))
        assert lk.read_state().stamp_s == pytest.approx(0.04, abs=1e-12)


def test_commands_are_clipped_or_replaced_before_the_robot_side(link, robot) -> None:
    link.open()
    sent = link.send_command(_run(1, 0.0, wheel_torque_nm=[100.0, -100.0, 0.1], foot_force_n=1e4))
    tmax, fmax = robot.wheels.torque_max_nm, robot.leg.force_max_n
    np.testing.assert_allclose(sent.wheel_torque_nm, [tmax, -tmax, 0.1])
    assert sent.foot_force_n == fmax and sent.mode == Mode.RUN
    assert link.stats.commands_clipped == 1
    np.testing.assert_allclose(link.read_state().wheel_torque_nm, [tmax, -tmax, 0.1])  # applied

    bad = link.send_command(_run(2, 0.001, wheel_torque_nm=[math.nan, 0.0, 0.0]))
    assert bad.mode == Mode.SAFE and bad.foot_force_n == 0.0 and not np.any(bad.wheel_torque_nm)
    assert link.stats.commands_replaced == 1
    s = link.read_state()
    np.testing.assert_allclose(s.wheel_torque_nm, 0.0)  # the safe command is what is applied
    assert s.stamp_s == pytest.approx(0.002)  # and it still advanced the physics


def test_the_physics_runs_the_robot_drops_onto_its_foot(link) -> None:
    link.open()
    z0 = link.read_state().pos_m[2]
    contact_t = None
    for i in range(300):  # 0.3 s of zero torque and force
        link.send_command(_run(i + 1, link.time_s()))
        s = link.read_state()
        if s.contact and contact_t is None:
            contact_t = s.stamp_s
    assert contact_t is not None and 0.0 < contact_t < 0.3
    assert s.pos_m[2] < z0  # it fell onto its spring
    assert s.foot_compression_m != 0.0


def test_a_scenario_object_or_an_empty_floor(robot) -> None:
    sc = scenario_from_dict(
        {
            "name": "unit",
            "workspace": [-1, -1, 1, 1],
            "start": [0.2, -0.3, 0, 0],
            "goal": [0.5, 0.5, 0, 0],
            "obstacles": [[[0.5, -0.5], [0.8, -0.5], [0.8, -0.2]]],
        }
    )
    cfg = MujocoLinkConfig(scenario=SCENARIO)  # the object wins over the file
    with MujocoLink(cfg, make_link(cfg, robot).limits, robot=robot, scenario=sc) as lk:
        np.testing.assert_allclose(lk.read_state().pos_m[:2], [0.2, -0.3], atol=1e-12)
        assert len(lk.sim.obstacle_polygons()) == 1
    with make_link(MujocoLinkConfig(), robot) as lk:
        assert len(lk.sim.obstacle_polygons()) == 0


def test_close_is_idempotent_and_a_reopen_starts_over(link) -> None:
    link.open()
    for i in range(20):
        link.send_command(_run(i + 1, link.time_s()))
    assert link.time_s() == pytest.approx(0.02)
    link.close()
    link.close()
    assert not link.is_open
    with pytest.raises(LinkNotOpenError):
        link.read_state()
    link.open()
    assert link.time_s() == 0.0 and link.read_state().stamp_s == 0.0
    assert link.stats.commands_sent == 0  # counters start over with the session
