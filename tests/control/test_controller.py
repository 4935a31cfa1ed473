"""The layered controller: bad input handling, references, phase detection, leg control."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polyhop.control.controller import HopperController
from polyhop.control.hop import HopEvent, LegController, Phase, PhaseDetector
from polyhop.control.reference import (
    HoldReference,
    ReferenceStatus,
    TrajectoryReference,
    reference_from_plan,
)
from polyhop.control.state import Mode, RobotState
from polyhop.planning.trajectory import BezierTrajectory


def _flying(**kw) -> RobotState:
    base = dict(pos_m=[0.0, 0.0, 0.45], quat_wxyz=[1.0, 0.0, 0.0, 0.0])
    base.update(kw)
    return RobotState(**base)


@pytest.mark.parametrize(
    "state, status",
    [
        (None, "no_state"),
        (_flying(pos_m=[math.nan, 0.0, 0.45]), "non_finite"),
        (_flying(omega_radps=[0.0, math.inf, 0.0]), "non_finite"),
        (_flying(quat_wxyz=[0.5, 0.0, 0.0, 0.0]), "bad_quaternion"),
        (_flying(quat_wxyz=[0.0, 0.0, 0.0, 0.0]), "bad_quaternion"),
    ],
)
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
    return BezierTrajectory.from_states(np.array([[0, 0, 0, 0], [0.2, 0, 0, 0]], float), duration)


def test_reference_in_the_past_or_nan_is_refused_and_counted(robot):
    ctl = HopperController(robot)
    ctl.reset(0.0, hold_xy=np.array([0.5, 0.5]))
    held = ctl.reference
    assert (
        ctl.set_reference(TrajectoryReference(_line().starting_at(-5.0)), now_s=10.0)
        is ReferenceStatus.IN_PAST
    )
    bad = {
        "segments": [{"duration": 1.0, "control_points": [[0, 0], [math.nan, 0], [1, 0], [1, 0]]}]
    }
    ref, status = reference_from_plan(bad, start_s=0.0)
    assert ref is None and status is ReferenceStatus.NON_FINITE
    ref, status = reference_from_plan({"segments": []}, start_s=0.0)
    assert status is ReferenceStatus.NON_FINITE
    assert (
        ctl.set_reference(HoldReference(np.array([math.nan, 0.0])), 0.0)
        is ReferenceStatus.NON_FINITE
    )
    assert ctl.reference is held
    assert ctl.counters.rejected_reference == {"in_past": 1, "non_finite": 1}
    ok = TrajectoryReference(_line().starting_at(9.5))
    assert ctl.set_reference(ok, now_s=10.0) is ReferenceStatus.OK and ctl.reference is ok


def test_trajectory_reference_holds_before_and_after():
    ref = TrajectoryReference(_line(1.0).starting_at(2.0))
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


# ---------------------------------------------------------------------- feed-forward (#5)
def _on(ref, t: float) -> RobotState:
    """A flying robot exactly on ``ref`` at ``t`` (position and velocity): only the
    feed-forward terms of the tracker are left in the lean."""
    s = ref.sample(t)
    return _flying(pos_m=[*s.pos_m, 0.45], vel_mps=[*s.vel_mps, 0.0])


def test_feed_forward_does_not_read_the_hold_before_a_reference_starts(robot):
    """A reference at constant velocity that starts 50 ms before now (as the MPC's do): the
    tracker's window reaches back before its start, where the reference holds still. Reading
    that hold as the curve gave a phantom forward acceleration of v / window (issue #5)."""
    v = 0.3
    line = BezierTrajectory.from_states(np.array([[0.0, 0.0, v, 0.0], [v * 10, 0.0, v, 0.0]]), 10.0)
    assert robot.tracker.preview_s - 0.5 * robot.tracker.ff_window_s < -0.05  # the case
    leans = []
    for start in (9.95, 5.0):  # just started; long running (the whole window on the curve)
        ctl = HopperController(robot)
        ref = TrajectoryReference(line.starting_at(start))
        assert ctl.set_reference(ref, 10.0) is ReferenceStatus.OK
        leans.append(ctl.step(_on(ref, 10.0), 10.0).lean)
    np.testing.assert_allclose(leans[0], leans[1], atol=1e-9)
    # no error, no acceleration: only the neutral-point lean-back is left
    np.testing.assert_allclose(leans[0], [-robot.tracker.kvff_rad_per_mps * v, 0.0], atol=1e-9)


def test_feed_forward_is_unchanged_by_references_replaced_every_tick(robot):
    """The MPC publishes the same chain every tick, cut to start one step before now; the
    tracker must see the curve, whichever cut it holds. (Where the window is clipped to the
    cut's start it averages u_d over a shorter span: equal up to part of max |u_d|, where
    the hold read as the curve was off by ~v / window.)"""
    dt = 0.1
    tk = np.arange(0.0, 3.0 + 1e-9, dt)
    acc = np.where(tk < 1.5, 0.4, -0.4)  # accelerate, then brake
    vel = np.concatenate([[0.0], np.cumsum(acc[:-1] * dt)])
    pos = np.concatenate([[0.0], np.cumsum((vel[:-1] + vel[1:]) / 2 * dt)])
    chain = BezierTrajectory.from_states(
        np.c_[pos, np.zeros_like(pos), vel, np.zeros_like(vel)], dt
    )
    whole = HopperController(robot)
    whole.set_reference(TrajectoryReference(chain), 0.0)
    cut = HopperController(robot)
    tol = 0.5 * robot.tracker.kff_rad_per_mps2 * np.abs(acc).max()
    worst = 0.0
    for t in np.arange(0.55, 2.2, 0.013):
        k = int(np.ceil(t / dt - 1e-9)) - 1  # the step containing now, as the MPC's output
        part = BezierTrajectory(chain.control_points[k:], chain.durations_s[k:])
        assert (
            cut.set_reference(TrajectoryReference(part.starting_at(k * dt)), t)
            is ReferenceStatus.OK
        )
        state = _on(whole.reference, t)
        diff = np.abs(cut.step(state, t).lean - whole.step(state, t).lean).max()
        worst = max(worst, diff)
        assert diff <= tol, f"t = {t}: lean differs by {diff:.4f} rad"
    assert worst > 0.0  # the cuts did clip the window (the case under test happened)


def test_reference_at_its_start_has_the_curve_velocity():
    ref = TrajectoryReference(
        BezierTrajectory.from_states(
            np.array([[0.0, 0.0, 0.3, 0.0], [0.6, 0.0, 0.3, 0.0]]), 2.0, t0_s=1.0
        ),
    )
    np.testing.assert_allclose(ref.sample(1.0).vel_mps, [0.3, 0.0], atol=1e-12)
    np.testing.assert_allclose(ref.sample(0.999).vel_mps, [0.0, 0.0])  # before: the hold


def test_feed_forward_previews_a_start_from_rest(robot):
    """A planned start from rest (a reference that starts in the future at rest): its hold is
    its past, so the window previews the start just as it would with that rest written out."""
    go = BezierTrajectory.from_states(
        np.array([[0.0, 0.0, 0.0, 0.0], [0.1, 0.0, 0.2, 0.0], [0.5, 0.0, 0.2, 0.0]]), 1.0
    )
    rest = BezierTrajectory(np.zeros((1, 4, 2)), np.array([1.0]))
    written = BezierTrajectory(
        np.concatenate([rest.control_points, go.control_points]),
        np.r_[rest.durations_s, go.durations_s],
    )
    for t in (9.8, 9.95, 10.05):
        a, b = HopperController(robot), HopperController(robot)
        a.set_reference(TrajectoryReference(go.starting_at(10.0)), t)
        b.set_reference(TrajectoryReference(written.starting_at(9.0)), t)
        state = _on(b.reference, t)
        lean = a.step(state, t).lean
        np.testing.assert_allclose(lean, b.step(state, t).lean, atol=1e-12)
        assert lean[0] > 0.0  # the start is previewed: lean into it


def _tilted(angle_rad: float, z: float = 0.45) -> RobotState:
    return _flying(
        pos_m=[0.0, 0.0, z], quat_wxyz=[math.cos(angle_rad / 2), math.sin(angle_rad / 2), 0.0, 0.0]
    )


@pytest.mark.parametrize("state, what", [(_tilted(1.0), "tilt"), (_tilted(0.0, z=0.06), "torso")])
def test_a_fall_is_latched_safe_mode(robot, state, what):
    """Tilt past fall_tilt_rad or a torso below fall_height_m: safe command and status fallen,
    and never "ok" again, even when the robot reads upright later (a restarted controller sees
    the fall from the state itself)."""
    ctl = HopperController(robot)
    assert ctl.step(_tilted(0.3), 0.0).status == "ok"  # at the tracker's clip: still upright
    out = ctl.step(state, 0.001)
    assert out.status == "fallen" and out.command.mode is Mode.SAFE
    assert np.all(out.command.wheel_torque_nm == 0) and out.command.foot_force_n == 0
    assert what in ctl.fallen
    for k in range(5):
        later = ctl.step(_flying(), 0.002 + 0.001 * k)
        assert later.status == "fallen" and later.command.mode is Mode.SAFE
    ctl.reset(1.0, hold_xy=np.zeros(2))
    assert ctl.step(_flying(), 1.0).status == "fallen"
