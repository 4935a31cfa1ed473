"""The layered hopper controller run at 1 kHz: state + reference in, command out.

Per tick (paper §IV): the Raibert-style tracker turns the reference into a desired orientation
``q_d``; in flight the attitude PD turns ``log(q_d^-1 q)`` into wheel torques (off in stance);
the leg controller holds or releases the spring. Bad input never raises: an unusable state
gives the safe command with a status, a bad reference is refused and the previous one kept;
every such event is counted in :attr:`HopperController.counters`.
"""

from __future__ import annotations

import collections
import logging
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from polyhop.control.attitude import AttitudeController, tilt_of
from polyhop.control.hop import LegController, Phase
from polyhop.control.raibert import RaibertTracker
from polyhop.control.reference import (
    HoldReference,
    ReferenceSignal,
    ReferenceStatus,
    RefSample,
    check_reference,
)
from polyhop.control.state import Mode, RobotCommand, RobotState, state_problem
from polyhop.robot import RobotConfig

__all__ = ["HopperController", "ControlOutput"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """One tick's command and what led to it (for logs).

    Attributes:
        command: What to send (already within the robot's limits).
        status: ``"ok"``, ``"no_state"``, ``"non_finite"``, ``"bad_quaternion"``, ``"fallen"``
            (latched: see :attr:`HopperController.fallen`).
        phase: Detected :class:`~polyhop.control.hop.Phase` (``-1`` when no state).
        ref: Reference sample at this tick.
        lean: ``(2,)`` desired lean, rad, world x/y.
        q_d: ``(4,)`` desired orientation, wxyz.
        att_err: ``(3,)`` ``log(q_d^-1 q)``, rad, torso frame.
    """

    command: RobotCommand
    status: str
    phase: int
    ref: RefSample
    lean: _F64
    q_d: _F64
    att_err: _F64


_ZERO3 = np.zeros(3)
_ZERO2 = np.zeros(2)
_QI = np.array([1.0, 0.0, 0.0, 0.0])


@dataclass
class _Counters:
    ticks: int = 0
    bad_state: collections.Counter[str] = field(default_factory=collections.Counter)
    rejected_reference: collections.Counter[str] = field(default_factory=collections.Counter)
    lean_clipped: int = 0
    reference_errors: int = 0
    tick_errors: int = 0  # ticks whose computation raised: the safe command was sent
    touchdowns: int = 0
    liftoffs: int = 0


class HopperController:
    """Raibert tracker + wheel attitude PD + leg controller.

    Args:
        robot: Robot config (``tracker``, ``attitude``, ``wheels``, ``leg``, ``hop``).
    """

    def __init__(self, robot: RobotConfig) -> None:
        self.robot = robot
        self.tracker = RaibertTracker(robot.tracker, robot.attitude.yaw_d_rad)
        self.attitude = AttitudeController(robot.attitude, robot.wheels)
        self.leg = LegController(robot.hop, robot.leg)
        self.counters = _Counters()
        self.reference: ReferenceSignal = HoldReference(np.zeros(2))
        self._seq = 0
        self.fallen: str | None = None  # why the robot fell (latched), None while upright

    def reset(self, t0_s: float = 0.0, hold_xy: _F64 | None = None) -> None:
        """Start over: flight phase, nominal preload, hold ``hold_xy`` (m, world) if given."""
        self.leg.reset(t0_s)
        self.counters = _Counters()
        if hold_xy is not None:
            self.reference = HoldReference(np.asarray(hold_xy, dtype=float))

    def set_reference(self, ref: ReferenceSignal, now_s: float) -> ReferenceStatus:
        """Replace the reference unless it is unusable (then keep the old one and count it)."""
        status = check_reference(ref, now_s)
        if status is ReferenceStatus.OK:
            self.reference = ref
        else:
            self.counters.rejected_reference[status.value] += 1
        return status

    def _feed_forward(self, t_s: float, ref: RefSample) -> _F64:
        """``u_d`` for the feed-forward: read ``preview_s`` ahead, averaged over
        ``ff_window_s`` (the mean of u_d over a window is ``Δv_d / window``, still within the
        reference's acceleration bound).

        For a reference that starts moving, the window is clipped to start no earlier than the
        reference does. Before its start a reference holds its first point at *zero* velocity,
        so a window reaching back past the start of a moving curve would read a velocity step
        ``0 -> v_d`` that the curve does not have: a phantom ``v_d / window`` of forward
        acceleration. The MPC's references start at most one step (0.1 s) before "now" and are
        replaced every tick, so with ``preview_s - ff_window_s/2 < 0`` that phantom was there
        on nearly every tick of the running stack and drove the hopper ahead of its reference
        (issue #5). A reference that starts at rest keeps the hold as its past
        (:attr:`~polyhop.control.reference.ReferenceSignal.past_is_hold`): before a planned start
        the window previews the start from rest, as it should.
        """
        c = self.robot.tracker
        w = c.ff_window_s
        tc = t_s + c.preview_s
        if w > 0:
            lo = tc - 0.5 * w
            if not self.reference.past_is_hold:
                lo = max(lo, self.reference.start_s)
            hi = tc + 0.5 * w
            if hi - lo < 1e-6:  # the whole window is before the start: the reference holds
                return _ZERO2
            a = self.reference.sample(lo).vel_mps
            b = self.reference.sample(hi).vel_mps
            return (b - a) / (hi - lo)
        return self.reference.sample(tc).acc_mps2 if c.preview_s > 0 else ref.acc_mps2

    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def step(self, state: RobotState | None, t_s: float) -> ControlOutput:
        """One control tick at controller time ``t_s`` (s) on ``state`` (``None``: link down).

        Never raises: the control tick's one error policy (every loop that drives the robot
        calls this) is that a tick whose computation raises sends the safe command, status
        ``"error"``, counted in ``tick_errors`` (the first one logged with its traceback)."""
        self.counters.ticks += 1
        try:
            return self._step(state, t_s)
        except Exception:  # noqa: BLE001 - last line of defence: safe command, counted
            self.counters.tick_errors += 1
            if self.counters.tick_errors == 1:
                log.exception("control tick raised; sending the safe command (counted from now on)")
            cmd = RobotCommand.safe(seq=self._next_seq(), stamp_s=t_s)
            return ControlOutput(
                cmd, "error", -1, RefSample(_ZERO2, _ZERO2, _ZERO2), _ZERO2, _QI, _ZERO3
            )

    def _step(self, state: RobotState | None, t_s: float) -> ControlOutput:
        try:
            ref = self.reference.sample(t_s)
            acc_ff = self._feed_forward(t_s, ref)
        except Exception:  # noqa: BLE001 - a broken reference must not stop the 1 kHz loop
            self.counters.reference_errors += 1
            if self.counters.reference_errors == 1:
                log.exception("reference raised; holding zero reference (counted from now on)")
            ref = RefSample(_ZERO2, _ZERO2, _ZERO2)
            acc_ff = _ZERO2
        if state is None:
            return self._unusable_state("no_state", ref, t_s)
        problem = state_problem(state)
        if problem is not None:
            return self._unusable_state(problem, ref, t_s)
        q = state.quat_wxyz
        q = q / math.sqrt(float(q @ q))
        pos, vel = state.pos_m, state.vel_mps
        if self.fallen is None:
            self._check_fall(q, float(pos[2]), t_s)
        if self.fallen is not None:  # latched: nothing but the safe command from now on
            cmd = RobotCommand.safe(seq=self._next_seq(), stamp_s=t_s)
            return ControlOutput(cmd, "fallen", -1, ref, _ZERO2, _QI, _ZERO3)
        lean, clipped = self.tracker.lean(pos[:2], vel[:2], ref, acc_ff)
        self.counters.lean_clipped += clipped
        q_d = self.tracker.desired_quat(lean)
        force, event = self.leg.step(
            t_s, state.foot_compression_m, state.foot_velocity_mps, float(pos[2]), float(vel[2])
        )
        if event is not None:
            if event.kind == "touchdown":
                self.counters.touchdowns += 1
            else:
                self.counters.liftoffs += 1
        phase = self.leg.phase
        if phase is Phase.FLIGHT or self.robot.attitude.active_in_stance:
            tau, err = self.attitude.wheel_torques(q, state.omega_radps, q_d)
        else:
            tau = self.attitude.stance_torques(state.wheel_speed_radps)
            err = self.attitude.error(q, q_d)
        cmd = RobotCommand(
            seq=self._next_seq(),
            stamp_s=t_s,
            wheel_torque_nm=tau,
            foot_force_n=force,
            mode=Mode.RUN,
        )
        return ControlOutput(cmd, "ok", int(phase), ref, lean, q_d, err)

    def _unusable_state(self, problem: str, ref: RefSample, t_s: float) -> ControlOutput:
        """The safe command for a state the controller cannot use (``problem``: why), counted."""
        self.counters.bad_state[problem] += 1
        cmd = RobotCommand.safe(seq=self._next_seq(), stamp_s=t_s)
        return ControlOutput(cmd, problem, -1, ref, _ZERO2, _QI, _ZERO3)

    def _check_fall(self, q: _F64, z_m: float, t_s: float) -> None:
        c = self.robot.control
        tilt = tilt_of(q)
        if tilt > c.fall_tilt_rad:
            self.fallen = (
                f"tilt {tilt:.2f} rad > fall_tilt_rad {c.fall_tilt_rad:.2f} at t={t_s:.3f} s"
            )
        elif z_m < c.fall_height_m:
            self.fallen = (
                f"torso at {z_m:.3f} m < fall_height_m {c.fall_height_m:.3f} at t={t_s:.3f} s"
            )
        if self.fallen is not None:
            log.error("control: the robot fell (%s): safe mode from now on", self.fallen)

    @staticmethod
    def tilt(state: RobotState) -> float:
        """Torso tilt from vertical, rad."""
        q = state.quat_wxyz
        n = math.sqrt(float(q @ q))
        return tilt_of(q / n) if n > 0 else math.nan
