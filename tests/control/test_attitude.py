"""Quaternion helpers, the wheel attitude PD and the Raibert tracker."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from polyhop.control.attitude import (
    AttitudeController,
    quat_conj,
    quat_from_rotvec,
    quat_log,
    quat_mul,
    quat_rotate,
    tilt_of,
    wheel_axes,
)
from polyhop.control.raibert import RaibertTracker
from polyhop.control.reference import RefSample

rotvecs = st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3).map(np.array)


@settings(max_examples=60, deadline=None)
@given(rotvecs, rotvecs)
def test_quaternions_match_scipy(a, b):
    qa, qb = quat_from_rotvec(a), quat_from_rotvec(b)
    ra, rb = Rotation.from_rotvec(a), Rotation.from_rotvec(b)
    np.testing.assert_allclose(np.abs(qa @ ra.as_quat(scalar_first=True)), 1.0, atol=1e-9)
    prod = Rotation.from_quat(quat_mul(qa, qb), scalar_first=True)
    assert (prod * (ra * rb).inv()).magnitude() < 1e-9
    np.testing.assert_allclose(
        quat_rotate(qa, np.array([0.1, 0.2, 0.3])), ra.apply([0.1, 0.2, 0.3]), atol=1e-9
    )
    if np.linalg.norm(a) < np.pi - 1e-6:
        np.testing.assert_allclose(quat_log(qa), a, atol=1e-8)
        np.testing.assert_allclose(quat_log(-qa), a, atol=1e-8)  # q and -q: same rotation


def test_wheel_axes_from_design_numbers(robot):
    a = wheel_axes(robot.wheels)
    np.testing.assert_allclose(np.linalg.norm(a, axis=0), 1.0)
    elev = np.degrees(np.arcsin(a[2]))
    np.testing.assert_allclose(elev, 35.2, atol=0.3)  # ≈35° above horizontal
    az = np.degrees(np.arctan2(a[1], a[0]))
    np.testing.assert_allclose(sorted(az), [-120.0, 0.0, 120.0], atol=0.05)


def test_pd_torque_maps_through_the_wheels(robot):
    att = AttitudeController(robot.attitude, robot.wheels)
    q = quat_from_rotvec(np.array([0.01, -0.004, 0.002]))  # small: no saturation
    omega = np.array([0.05, 0.02, -0.01])
    tau, err = att.wheel_torques(q, omega, np.array([1.0, 0, 0, 0]))
    np.testing.assert_allclose(err, [0.01, -0.004, 0.002], atol=1e-9)
    kp, kd = np.array(robot.attitude.kp_nm_per_rad), np.array(robot.attitude.kd_nms_per_rad)
    body = -kp * err - kd * omega
    # the wheels push the torso with -A t: that must equal the requested body torque
    np.testing.assert_allclose(-att.axes @ tau, body, atol=1e-9)


def test_pd_saturates_keeping_direction(robot):
    att = AttitudeController(robot.attitude, robot.wheels)
    q = quat_from_rotvec(np.array([0.0, 0.6, 0.0]))
    tau, _ = att.wheel_torques(q, np.zeros(3), np.array([1.0, 0, 0, 0]))
    assert np.max(np.abs(tau)) == pytest.approx(robot.wheels.torque_max_nm)
    small, _ = att.wheel_torques(
        quat_from_rotvec(np.array([0.0, 1e-3, 0.0])), np.zeros(3), np.array([1.0, 0, 0, 0])
    )
    np.testing.assert_allclose(tau / np.linalg.norm(tau), small / np.linalg.norm(small), atol=1e-9)


def test_stance_torques_bleed_wheel_speed(robot):
    att = AttitudeController(robot.attitude, robot.wheels)
    t = att.stance_torques(np.array([100.0, -5.0, 0.0]))
    assert t[0] < 0 < t[1] and t[2] == 0
    assert np.all(np.abs(t) <= robot.wheels.torque_max_nm)


def test_raibert_lean_signs_clip_and_quaternion(robot):
    tr = RaibertTracker(robot.tracker)
    k = robot.tracker
    zero = np.zeros(2)
    ref = RefSample(np.array([1.0, 0.0]), zero, zero)
    lean, clipped = tr.lean(np.array([0.9, 0.0]), zero, ref, zero)  # behind: lean forward
    assert lean[0] == pytest.approx(k.kp_rad_per_m * 0.1) and not clipped
    lean, _ = tr.lean(zero, zero, RefSample(zero, zero, zero), np.array([0.0, 1.0]))
    assert lean[1] == pytest.approx(k.kff_rad_per_mps2)  # feed-forward on u_d
    lean, _ = tr.lean(zero, np.array([0.4, 0.0]), RefSample(zero, np.array([0.4, 0.0]), zero), zero)
    assert lean[0] == pytest.approx(-k.kvff_rad_per_mps * 0.4)  # neutral-point lean-back
    lean, clipped = tr.lean(np.array([-50.0, 50.0]), zero, RefSample(zero, zero, zero), zero)
    assert clipped and np.allclose(np.abs(lean), k.tilt_max_rad)
    # a lean (lx, ly) tips the torso z axis towards (+x, +y)
    q = tr.desired_quat(np.array([0.2, -0.1]))
    z = quat_rotate(q, np.array([0.0, 0.0, 1.0]))
    assert z[0] > 0 > z[1]
    assert np.arctan2(z[0], z[2]) == pytest.approx(0.2, abs=0.01)
    assert tilt_of(q) == pytest.approx(np.hypot(0.2, 0.1), abs=1e-3)
    assert np.allclose(quat_mul(q, quat_conj(q)), [1, 0, 0, 0])
