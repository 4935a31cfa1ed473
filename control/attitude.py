"""Quaternion helpers and the wheel attitude PD (paper §IV, low-level controller).

``tau_body = -K_p log(q_d^-1 q) - K_d (omega - omega_d)`` with ``omega_d = 0``, a torque on the
torso in the torso frame, realised by the three reaction wheels: a wheel motor torque ``t_i``
about unit axis ``a_i`` pushes the torso with ``-t_i a_i``, so ``tau_body = -A t`` and
``t = -A^{-1} tau_body`` (``A = [a_0 a_1 a_2]``, torso frame). The wheel torques are scaled down
together (direction kept) when one would exceed the limit.

The PD runs in flight only (paper: off in stance). In stance the foot pins the torso to the
ground, so a wheel torque there is reacted mostly by the ground: the wheels then only bleed the
momentum they soaked up in flight, ``t_i = -c w_i`` (``stance_wheel_damping_nms_per_rad``).
Without it a rigid-leg hopper at speed saturates its wheels within seconds, because every
stance pitches the torso forward (the leg sweeps with the body) and every flight must undo it.

Quaternions are ``(4,)`` float64 ``quat_wxyz``, scalar first (MuJoCo's order), unit norm.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from polyhop.hardware import AttitudeConfig, WheelsConfig

_F64 = NDArray[np.float64]
Quat = tuple[float, float, float, float]  # wxyz, plain floats
Vec3 = tuple[float, float, float]

__all__ = [
    "qmul",
    "qlog",
    "qexp",
    "quat_mul",
    "quat_conj",
    "quat_log",
    "quat_from_rotvec",
    "quat_rotate",
    "quat_from_yaw",
    "tilt_of",
    "wheel_axes",
    "AttitudeController",
]


def qmul(a: Quat, b: Quat) -> Quat:
    """Hamilton product of wxyz 4-tuples (plain floats: the 1 kHz path; numpy costs more at
    this size than the arithmetic)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def qlog(q: Quat) -> Vec3:
    """Rotation vector 3-tuple of a unit wxyz 4-tuple (shortest rotation)."""
    w, x, y, z = q
    if w < 0.0:
        w, x, y, z = -w, -x, -y, -z
    s = math.sqrt(x * x + y * y + z * z)
    if s < 1e-9:
        return (2.0 * x, 2.0 * y, 2.0 * z)
    k = 2.0 * math.atan2(s, w) / s
    return (k * x, k * y, k * z)


def qexp(rx: float, ry: float, rz: float) -> Quat:
    """Unit wxyz 4-tuple of the rotation vector ``(rx, ry, rz)`` (rad)."""
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle < 1e-12:
        return (1.0, 0.5 * rx, 0.5 * ry, 0.5 * rz)
    s = math.sin(0.5 * angle) / angle
    return (math.cos(0.5 * angle), s * rx, s * ry, s * rz)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of ``(4,)`` wxyz quaternions."""
    return np.array(qmul(tuple(a), tuple(b)))


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for a unit quaternion), ``(4,)`` wxyz."""
    return np.array([q[0], -q[1], -q[2], -q[3]])


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` (axis × angle, rad, angle in [0, π]) of a unit quaternion.

    ``q`` and ``-q`` give the same (shortest) rotation vector.
    """
    return np.array(qlog(tuple(q)))


def quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(4,)`` wxyz of rotation vector ``r`` (rad)."""
    return np.array(qexp(float(r[0]), float(r[1]), float(r[2])))


def quat_from_yaw(yaw_rad: float) -> np.ndarray:
    """Rotation about world z by ``yaw_rad``."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``q v q^-1``: a torso-frame vector ``(3,)`` expressed in the world frame."""
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec × v ; v' = v + w t + q_vec × t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return np.array(
        [
            vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx),
        ]
    )


def tilt_of(q: np.ndarray) -> float:
    """Angle (rad) between the torso z axis and world z."""
    w, x, y, z = q
    cz = 1.0 - 2.0 * (x * x + y * y)  # world-z component of the torso z axis
    return math.acos(max(-1.0, min(1.0, cz)))


def wheel_axes(wheels: WheelsConfig) -> np.ndarray:
    """``(3, 3)`` float64 matrix ``A`` whose column ``i`` is wheel ``i``'s unit spin axis
    (torso frame)."""
    c = np.asarray(wheels.centres_m, dtype=np.float64)
    axes: _F64 = (c / np.linalg.norm(c, axis=1, keepdims=True)).T
    return axes


class AttitudeController:
    """Quaternion PD through the reaction wheels.

    Args:
        config: Gains (torso-frame roll/pitch/yaw).
        wheels: Wheel geometry and torque limit.
    """

    def __init__(self, config: AttitudeConfig, wheels: WheelsConfig) -> None:
        self.config = config
        self.torque_max_nm = wheels.torque_max_nm
        self.axes = wheel_axes(wheels)
        self._a_inv = np.linalg.inv(self.axes)
        self._kp = np.asarray(config.kp_nm_per_rad, dtype=float)
        self._kd = np.asarray(config.kd_nms_per_rad, dtype=float)
        self._damp = config.stance_wheel_damping_nms_per_rad
        # plain-float copies for the 1 kHz path (numpy's per-call cost dominates at size 3)
        self._kp_t = tuple(config.kp_nm_per_rad)
        self._kd_t = tuple(config.kd_nms_per_rad)
        self._neg_a_inv_t = tuple(tuple(-v for v in row) for row in self._a_inv.tolist())

    def stance_torques(self, wheel_speed_radps: np.ndarray) -> np.ndarray:
        """Stance: ``(3,)`` wheel torques (N m) that bleed wheel speed into the ground."""
        m = self.torque_max_nm
        return np.array([min(max(-self._damp * w, -m), m) for w in wheel_speed_radps.tolist()])

    def error(self, q: np.ndarray, q_d: np.ndarray) -> np.ndarray:
        """``log(q_d^-1 q)``: ``(3,)`` rotation vector (rad), torso frame."""
        w, x, y, z = q_d.tolist()
        return np.array(qlog(qmul((w, -x, -y, -z), tuple(q.tolist()))))

    def wheel_torques(
        self, q: np.ndarray, omega_radps: np.ndarray, q_d: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Wheel motor torques for the PD.

        Args:
            q: ``(4,)`` measured orientation, wxyz.
            omega_radps: ``(3,)`` torso angular rate, rad/s, torso frame.
            q_d: ``(4,)`` desired orientation, wxyz.

        Returns:
            ``(3,)`` wheel torques (N m, within ±torque_max_nm) and the ``(3,)`` error (rad).
        """
        w, x, y, z = q_d.tolist()
        ex, ey, ez = qlog(qmul((w, -x, -y, -z), tuple(q.tolist())))
        ox, oy, oz = omega_radps.tolist()
        kp, kd = self._kp_t, self._kd_t
        tb = (-kp[0] * ex - kd[0] * ox, -kp[1] * ey - kd[1] * oy, -kp[2] * ez - kd[2] * oz)
        m = self._neg_a_inv_t
        t = [m[i][0] * tb[0] + m[i][1] * tb[1] + m[i][2] * tb[2] for i in range(3)]
        peak = max(abs(t[0]), abs(t[1]), abs(t[2]))
        if peak > self.torque_max_nm:
            k = self.torque_max_nm / peak
            t = [v * k for v in t]
        return np.array(t), np.array((ex, ey, ez))
