"""A control session: link + controller + fixed-rate loop + recorder, for a given duration.

Session time starts at 0 at the first tick; the controller and the reference run on it. On a
lockstep link (in-process MuJoCo) the loop uses :class:`~polyhop.control.loop.LockstepClock`
so session time is simulated time; otherwise it uses the wall clock.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from polyhop.control.controller import ControlOutput, HopperController
from polyhop.control.link import RobotLink
from polyhop.control.loop import FixedRateLoop, LockstepClock, LoopStats, WallClock
from polyhop.control.reference import ReferenceSignal
from polyhop.control.state import RobotCommand, RobotState
from polyhop.robot import RobotConfig

__all__ = ["RunLog", "ControlSession", "SessionResult", "STATUS_CODES"]

log = logging.getLogger(__name__)

#: Controller status string → code stored in the log's ``status`` array.
STATUS_CODES = {
    "ok": 0,
    "no_state": 1,
    "non_finite": 2,
    "bad_quaternion": 3,
    "error": 4,
    "fallen": 5,
}

_FIELDS = {  # name: (trailing shape, dtype)
    "t": ((), float),
    "torso_pos": ((3,), float),
    "torso_vel": ((3,), float),
    "quat": ((4,), float),
    "omega": ((3,), float),
    "wheel_speed": ((3,), float),
    "wheel_torque": ((3,), float),
    "wheel_torque_cmd": ((3,), float),
    "foot_compression": ((), float),
    "foot_velocity": ((), float),
    "foot_force_cmd": ((), float),
    "contact": ((), bool),
    "phase": ((), np.int8),
    "status": ((), np.int8),
    "ref_pos": ((2,), float),
    "ref_vel": ((2,), float),
    "ref_acc": ((2,), float),
    "lean": ((2,), float),
    "q_d": ((4,), float),
}


class RunLog:
    """Per-tick record, preallocated and grown by doubling.

    Arrays (``N`` ticks; world frame unless said): ``t`` (N,) s session time; ``torso_pos``
    (N,3) m; ``torso_vel`` (N,3) m/s; ``quat`` (N,4) wxyz; ``omega`` (N,3) rad/s torso frame;
    ``wheel_speed`` (N,3) rad/s; ``wheel_torque`` (N,3) N m applied by the robot;
    ``wheel_torque_cmd`` (N,3) N m sent; ``foot_compression`` (N,) m; ``foot_velocity`` (N,)
    m/s; ``foot_force_cmd`` (N,) N; ``contact`` (N,) bool robot foot switch; ``phase`` (N,)
    int8 detected (0 flight, 1 stance, -1 none); ``status`` (N,) int8 (:data:`STATUS_CODES`);
    ``ref_pos``/``ref_vel``/``ref_acc`` (N,2) reference; ``lean`` (N,2) rad; ``q_d`` (N,4).
    State fields are NaN on ticks without a state.
    """

    def __init__(self, capacity: int = 1024) -> None:
        self.n = 0
        self._a = {k: np.zeros((max(capacity, 16),) + s, dtype=d) for k, (s, d) in _FIELDS.items()}

    def _grow(self) -> None:
        for k, a in self._a.items():
            b = np.zeros((a.shape[0] * 2,) + a.shape[1:], dtype=a.dtype)
            b[: self.n] = a[: self.n]
            self._a[k] = b

    def append(
        self, t: float, state: RobotState | None, out: ControlOutput, sent: RobotCommand
    ) -> None:
        if self.n >= self._a["t"].shape[0]:
            self._grow()
        i, a = self.n, self._a
        a["t"][i] = t
        if state is None:
            for k in (
                "torso_pos",
                "torso_vel",
                "quat",
                "omega",
                "wheel_speed",
                "wheel_torque",
                "foot_compression",
                "foot_velocity",
            ):
                a[k][i] = np.nan
            a["contact"][i] = False
        else:
            a["torso_pos"][i] = state.pos_m
            a["torso_vel"][i] = state.vel_mps
            a["quat"][i] = state.quat_wxyz
            a["omega"][i] = state.omega_radps
            a["wheel_speed"][i] = state.wheel_speed_radps
            a["wheel_torque"][i] = state.wheel_torque_nm
            a["foot_compression"][i] = state.foot_compression_m
            a["foot_velocity"][i] = state.foot_velocity_mps
            a["contact"][i] = state.contact
        a["wheel_torque_cmd"][i] = sent.wheel_torque_nm
        a["foot_force_cmd"][i] = sent.foot_force_n
        a["phase"][i] = out.phase
        a["status"][i] = STATUS_CODES.get(out.status, 127)
        a["ref_pos"][i] = out.ref.pos_m
        a["ref_vel"][i] = out.ref.vel_mps
        a["ref_acc"][i] = out.ref.acc_mps2
        a["lean"][i] = out.lean
        a["q_d"][i] = out.q_d
        self.n += 1

    def arrays(self) -> dict[str, np.ndarray]:
        """The recorded arrays, trimmed to ``N`` (views)."""
        return {k: a[: self.n] for k, a in self._a.items()}

    def __getitem__(self, key: str) -> np.ndarray:
        return self._a[key][: self.n]

    def save(self, path: str | Path) -> None:
        """Write all arrays to an ``.npz`` file (uncompressed: a minute at 1 kHz is written in
        tens of milliseconds, so a process told to stop is done within its deadline)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        # numpy's stub lets a ** mapping's values bind allow_pickle (bool); the names are ours
        np.savez(path, **self.arrays())  # type: ignore[arg-type]


@dataclass
class SessionResult:
    loop: LoopStats
    log: RunLog
    link: dict[str, Any]  # the link's counters (RobotLink.stats.as_dict())
    controller: dict[str, Any]  # the controller's counters


class ControlSession:
    """Run the controller against a link.

    Args:
        robot: Robot config.
        link: An open link.
        controller: Controller to use (default: a new :class:`HopperController`).
        clock: Loop clock; default lockstep for a lockstep link, wall clock otherwise.
        record: Keep a :class:`RunLog`.
    """

    def __init__(
        self,
        robot: RobotConfig,
        link: RobotLink,
        *,
        controller: HopperController | None = None,
        clock: WallClock | LockstepClock | None = None,
        record: bool = True,
    ) -> None:
        self.robot = robot
        self.link = link
        self.controller = controller or HopperController(robot)
        if clock is None:
            clock = (
                LockstepClock(link.time_s())
                if link.lockstep
                else WallClock(spin_s=robot.control.spin_s)
            )
        self.clock = clock
        self.record = record

    def run(
        self,
        reference: ReferenceSignal | None,
        duration_s: float,
        *,
        stop: threading.Event | None = None,
        on_tick: Callable[[float, RobotState | None, ControlOutput], bool | None] | None = None,
    ) -> SessionResult:
        """Run for ``duration_s`` of session time (or until ``stop``/``on_tick`` → False).

        Args:
            reference: What to track (session time); ``None`` keeps the controller's.
            duration_s: Session length, s.
            stop: Set from another thread or a signal handler to end the run early.
            on_tick: Called after each tick with (session time, state, output).
        """
        ctl, link = self.controller, self.link
        if reference is not None:
            ctl.set_reference(reference, 0.0)
        rate = self.robot.control.rate_hz
        rec = RunLog(int(duration_s * rate) + 8) if self.record else None
        loop = FixedRateLoop(rate, self.clock)
        t0 = self.clock.now()

        def tick(k: int, due: float) -> bool | None:
            t = due - t0
            state = link.read_state()
            out = ctl.step(state, t)  # never raises: a failed tick is the safe command, counted
            sent = link.send_command(out.command)
            if rec is not None:
                rec.append(t, state, out, sent)
            if on_tick is not None:
                return on_tick(t, state, out)
            return None

        stats = loop.run(tick, duration_s=duration_s, stop=stop)
        c = ctl.counters
        counters = {
            "ticks": c.ticks,
            "bad_state": dict(c.bad_state),
            "rejected_reference": dict(c.rejected_reference),
            "reference_errors": c.reference_errors,
            "tick_errors": c.tick_errors,
            "lean_clipped": c.lean_clipped,
            "touchdowns": c.touchdowns,
            "liftoffs": c.liftoffs,
        }
        return SessionResult(
            stats, rec if rec is not None else RunLog(16), link.stats.as_dict(), counters
        )
