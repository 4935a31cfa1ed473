"""The layered controller: bad input handling, references, phase detection, leg control."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyhop.control.controller import HopperController
from polyhop.control.hop import HopEvent, LegController, Phase, PhaseDetector
from polyhop.control.reference import (HoldReference, ReferenceStatus, TrajectoryReference,
                                       reference_from_plan)
from polyhop.control.state import Mode, RobotState
from polyhop.planning.trajectory import BezierTrajectory


def _flying(**kw) -> RobotState:
    base = dict(pos_m=[0.0, 0.0, 0.45], quat_wxyz=[1.0, 0.0, 0.0, 0.0])
    base.update(kw)
    return RobotState(**base)


@pytest.mark.parametrize("state, status", [
    (None, "no_state"),
    (_flying(pos_m=[math.nan, 0.0, 0.45]), "non_finite"),
    (_flying(omega_radps=[0.0, math.inf, 0.0]), "non_finite"),
    (_flying(quat_wxyz=[0.5, 0.0, 0.0, 0.0]), "bad_quaternion"),
    (_flying(quat_wxyz=[0.0, 0.0, 0.0, 0.0]), "bad_quaternion"),
])
def test_bad_state_gives_safe_command_with_status(robot, state, status):
    ctl = HopperController(robot)
    out = ctl.step(state, 0.0)
    assert out.status == status
    assert out.command.mode is Mode.SAFE
    assert np.all(out.command.wheel_torque_nm == 0) and out.command.foot_force_n == 0
    assert ctl.counters.bad_state[status] == 1
    good = ctl.step(_flying(), 0.001)  # and the loop carries on
    assert good.status == "ok" and good.command.mode is Mode.RUN


def _line(duration: float = 1.0) -> BezierTrajectory:
    return BezierTrajectory.from_states(np.array([[0, 0, 0, 0], [0.2, 0, 0, 0]], float),
                                        duration)


def test_reference_in_the_past_or_nan_is_refused_and_counted(robot):
    ctl = HopperController(robot)
    ctl.reset(0.0, hold_xy=np.array([0.5, 0.5]))
    held = ctl.reference
    assert ctl.set_reference(TrajectoryReference(_line(), start_s=-5.0), now_s=10.0) \
        is ReferenceStatus.IN_PAST
    bad = {"segments": [{"duration": 1.0, "control_points": [[0, 0], [math.nan, 0], [1, 0],
                                                              [1, 0]]}]}
    ref, status = reference_from_plan(bad, start_s=0.0)
    assert ref is None and status is ReferenceStatus.NON_FINITE
    ref, status = reference_from_plan({"segments": []}, start_s=0.0)
    assert status is ReferenceStatus.NON_FINITE
    assert ctl.set_reference(HoldReference(np.array([math.nan, 0.0])), 0.0) \
        is ReferenceStatus.NON_FINITE
    assert ctl.reference is held
    assert ctl.counters.rejected_reference == {"in_past": 1, "non_finite": 1}
    ok = TrajectoryReference(_line(), start_s=9.5)
    assert ctl.set_reference(ok, now_s=10.0) is ReferenceStatus.OK and ctl.reference is ok


def test_trajectory_reference_holds_before_and_after():
    ref = TrajectoryReference(_line(1.0), start_s=2.0)
    before, mid, after = ref.sample(0.0), ref.sample(2.5), ref.sample(10.0)
    np.testing.assert_allclose(before.pos_m, [0, 0])
    np.testing.assert_allclose(mid.pos_m, [0.1, 0], atol=1e-12)
    assert mid.vel_mps[0] == pytest.approx(0.3)  # 1.5 Δ/T at mid-segment
    np.testing.assert_allclose(after.pos_m, [0.2, 0])
    assert np.all(after.vel_mps == 0) and np.all(after.acc_mps2 == 0)
    traj = _line(1.0)
    np.testing.assert_allclose(ref.sample(2.3).acc_mps2, traj.evaluate(0.3, 2), atol=1e-12)
    np.testing.assert_allclose(ref.sample(2.3).vel_mps, traj.evaluate(0.3, 1), atol=1e-12)


def test_phase_detector_from_compression_signals(robot):
    det = PhaseDetector(robot.hop)
    sp = 0.012
    # too early after liftoff: ignored (debounce)
    assert det.update(0.01, sp + 0.01, 1.0, -1.0, sp) is None
    # in flight, foot at its set point: nothing
    assert det.update(0.2, sp, 0.0, -1.0, sp) is None
    # rising torso: not a touchdown even if the foot moves
    assert det.update(0.21, sp + 0.005, 0.5, 0.3, sp) is None
    ev = det.update(0.22, sp + 0.005, 0.5, -1.0, sp)
    assert ev == HopEvent("touchdown", 0.22) and det.phase is Phase.STANCE
    assert det.update(0.23, 0.001, -1.0, 0.5, 0.0) is None  # min stance time
    assert det.update(0.26, 0.001, -1.0, 0.5, 0.0) == HopEvent("liftoff", 0.26)
    assert det.phase is Phase.FLIGHT


def test_leg_controller_holds_releases_and_adapts(robot):
    leg = LegController(robot.hop, robot.leg)
    leg.reset(0.0)
    f, _ = leg.step(0.2, 0.0, 0.0, 0.45, -0.5)  # flight, fully retracted set point: pulls
    assert f > 0 and leg.setpoint_m == pytest.approx(robot.hop.preload_m)
    sp = leg.setpoint_m
    f, ev = leg.step(0.3, sp + 0.004, 0.8, 0.37, -1.0)
    assert ev.kind == "touchdown" and f == 0.0 and leg.phase is Phase.STANCE
    assert leg.last_apex_m == pytest.approx(0.45)
    assert leg.preload_m == pytest.approx(robot.hop.preload_m)  # apex on target: unchanged
    for t in np.arange(0.301, 0.36, 0.001):
        f, ev = leg.step(t, 0.02, 0.0, 0.35, 0.0)
        assert f == 0.0  # released for the whole stance
    f, ev = leg.step(0.36, 0.0005, -0.5, 0.37, 1.0)
    assert ev.kind == "liftoff"
    f, _ = leg.step(0.5, 0.0, 0.0, 0.40, -0.5)  # a low hop ...
    leg.step(0.6, leg.setpoint_m + 0.004, 0.8, 0.37, -1.0)
    assert leg.preload_m > robot.hop.preload_m  # ... raises the preload
    assert abs(f) <= robot.leg.force_max_n


def test_no_exception_escapes_on_garbage_reference(robot):
    class Broken(HoldReference):
        def sample(self, t_s):
            raise ValueError("boom")

    ctl = HopperController(robot)
    ctl.reference = Broken(np.zeros(2))
    out = ctl.step(_flying(), 0.0)
    assert out.status == "ok" and np.all(np.isfinite(out.command.wheel_torque_nm))
