"""What crosses the robot link: the robot's measured state and the controller's command.

These are the in-memory forms of the two packet kinds of ``docs/robot-link.md``
(:mod:`polyhop.control.protocol` encodes them). Frames: ``pos_m`` and ``vel_mps`` are the torso
centre in the world frame (z up); ``quat_wxyz`` rotates torso-frame vectors into the world frame
(scalar first, like MuJoCo); ``omega_radps`` is the torso angular rate in the torso frame.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Mode", "RobotState", "RobotCommand", "StateFlag", "state_problem", "QUAT_NORM_TOL"]

#: A reported quaternion whose norm is further than this from 1 is "impossible" and rejected.
QUAT_NORM_TOL = 0.01


class Mode(enum.IntEnum):
    """Command mode byte."""

    SAFE = 0  # robot applies its safe command: zero wheel torque, zero foot force
    RUN = 1  # robot applies the command's torques and force (after its own clipping)


class StateFlag(enum.IntFlag):
    """Bits of the state packet's ``flags`` byte (robot-side status)."""

    NONE = 0
    WATCHDOG = 1  # no valid command for the robot's watchdog period: safe command applied
    WAITING = 2  # no valid command received yet since start (sim: physics paused)
    CLIPPED = 4  # the last applied command was clipped to the robot's limits
    REJECTED = 8  # a command packet was rejected since the previous state packet


def _vec(x: object, n: int) -> np.ndarray:
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):
        return x  # fast path for the 1 kHz loop
    a = np.asarray(x, dtype=float).reshape(-1)
    if a.shape != (n,):
        raise ValueError(f"expected {n} values, got shape {a.shape}")
    return a


@dataclass(frozen=True, kw_only=True, eq=False)
class RobotState:
    """One state sample as the robot reports it (robot → controller at 1 kHz).

    Attributes:
        seq: Robot's packet sequence number (uint32, wraps).
        stamp_s: Robot clock at the sample, seconds (monotonic; sim: simulated time).
        pos_m: ``(3,)`` float64 torso position, m, world frame.
        quat_wxyz: ``(4,)`` float64 torso orientation, torso → world, unit norm.
        vel_mps: ``(3,)`` float64 torso linear velocity, m/s, world frame.
        omega_radps: ``(3,)`` float64 torso angular rate, rad/s, torso frame.
        wheel_speed_radps: ``(3,)`` float64 wheel speeds relative to the torso, rad/s.
        wheel_torque_nm: ``(3,)`` float64 wheel motor torques the robot is applying, N m.
        foot_compression_m: Spring compression, m (0 = leg fully extended).
        foot_velocity_mps: Compression rate, m/s (positive = compressing).
        contact: The robot's foot switch (sim: touch sensor above a force threshold).
        flags: :class:`StateFlag` bits.
        last_command_seq: Sequence number of the last command the robot accepted.
    """

    seq: int = 0
    stamp_s: float = 0.0
    pos_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quat_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    vel_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    omega_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wheel_speed_radps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wheel_torque_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    foot_compression_m: float = 0.0
    foot_velocity_mps: float = 0.0
    contact: bool = False
    flags: int = 0
    last_command_seq: int = 0

    def __post_init__(self) -> None:
        for name, n in (
            ("pos_m", 3),
            ("quat_wxyz", 4),
            ("vel_mps", 3),
            ("omega_radps", 3),
            ("wheel_speed_radps", 3),
            ("wheel_torque_nm", 3),
        ):
            object.__setattr__(self, name, _vec(getattr(self, name), n))


@dataclass(frozen=True, kw_only=True, eq=False)
class RobotCommand:
    """One command (controller → robot at 1 kHz).

    Attributes:
        seq: Controller's packet sequence number (uint32, wraps).
        stamp_s: Controller clock when the command was made, seconds.
        wheel_torque_nm: ``(3,)`` float64 wheel motor torques, N m (positive along each axis).
        foot_force_n: Foot motor force, N (positive compresses the spring).
        mode: :class:`Mode`.
    """

    seq: int = 0
    stamp_s: float = 0.0
    wheel_torque_nm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    foot_force_n: float = 0.0
    mode: Mode = Mode.SAFE

    def __post_init__(self) -> None:
        object.__setattr__(self, "wheel_torque_nm", _vec(self.wheel_torque_nm, 3))
        object.__setattr__(self, "mode", Mode(int(self.mode)))

    @classmethod
    def safe(cls, seq: int = 0, stamp_s: float = 0.0) -> "RobotCommand":
        """The safe command: zero wheel torques, zero foot force, mode SAFE."""
        return cls(seq=seq, stamp_s=stamp_s, mode=Mode.SAFE)

    def finite(self) -> bool:
        # a sum is NaN/inf if any term is (finite values near 1e308 would also fail: fine)
        return math.isfinite(sum(self.wheel_torque_nm.tolist()) + self.foot_force_n + self.stamp_s)

    def clipped(self, torque_max_nm: float, force_max_n: float) -> tuple["RobotCommand", bool]:
        """This command with torques and force clipped to ``±limits``, and whether any was."""
        t0, t1, t2 = self.wheel_torque_nm.tolist()
        f = self.foot_force_n
        if (
            -torque_max_nm <= t0 <= torque_max_nm
            and -torque_max_nm <= t1 <= torque_max_nm
            and -torque_max_nm <= t2 <= torque_max_nm
            and -force_max_n <= f <= force_max_n
        ):
            return self, False
        tau = np.clip(self.wheel_torque_nm, -torque_max_nm, torque_max_nm)
        f = min(max(f, -force_max_n), force_max_n)
        return RobotCommand(
            seq=self.seq, stamp_s=self.stamp_s, wheel_torque_nm=tau, foot_force_n=f, mode=self.mode
        ), True


def state_problem(state: RobotState) -> str | None:
    """Why a state cannot be used by the controller, or ``None`` when it can.

    Checks: every number finite and the quaternion's norm within :data:`QUAT_NORM_TOL` of 1.
    """
    q = state.quat_wxyz.tolist()
    total = (
        sum(state.pos_m.tolist())
        + sum(q)
        + sum(state.vel_mps.tolist())
        + sum(state.omega_radps.tolist())
        + sum(state.wheel_speed_radps.tolist())
        + sum(state.wheel_torque_nm.tolist())
        + state.foot_compression_m
        + state.foot_velocity_mps
        + state.stamp_s
    )
    if not math.isfinite(total):  # NaN or inf anywhere makes the sum non-finite
        return "non_finite"
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(n - 1.0) > QUAT_NORM_TOL:
        return "bad_quaternion"
    return None
