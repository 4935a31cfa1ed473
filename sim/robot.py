"""The robot side of the link for the simulated hopper: what its firmware would do.

:class:`SimRobot` sits between commands and the physics: it validates each command (finite
numbers, known mode), clips torques and force to the hardware limits, applies the wheel speed
limit (no torque that spins a wheel faster than ``speed_max_radps``), runs the command watchdog
(no valid command for ``watchdog_s`` → the safe command) and reports the state with the robot's
flags. Both the in-process MuJoCo link and the UDP HIL server use it, so they behave alike.
Nothing here raises for a bad command; it is counted in :attr:`SimRobot.counters`.
"""

from __future__ import annotations

import collections
from dataclasses import dataclass, field

import numpy as np

from polyhop.control.protocol import UNAUTHENTICATED
from polyhop.control.state import Mode, RobotCommand, RobotState, StateFlag
from polyhop.sim.simulator import HopperSim

__all__ = ["SimRobot", "RobotSideCounters"]


@dataclass
class RobotSideCounters:
    """What the robot side has seen (all counts since start)."""

    commands_accepted: int = 0
    commands_rejected: collections.Counter = field(default_factory=collections.Counter)
    commands_clipped: int = 0
    speed_limited: int = 0  # ticks where the wheel speed limit removed some torque
    watchdog_trips: int = 0  # transitions into the safe command for lack of commands
    safe_ticks: int = 0  # ticks spent applying the safe command (watchdog or mode SAFE)

    def as_dict(self) -> dict:
        return {
            "commands_accepted": self.commands_accepted,
            "commands_rejected": dict(self.commands_rejected),
            "commands_clipped": self.commands_clipped,
            "speed_limited": self.speed_limited,
            "watchdog_trips": self.watchdog_trips,
            "safe_ticks": self.safe_ticks,
        }


class SimRobot:
    """Firmware stand-in around a :class:`HopperSim`.

    Args:
        sim: The simulator (owned by the caller).
        watchdog_s: Longest time without a valid command before the safe command.
        wait_for_command: Hold the physics (robot "on the stand") until the first valid
            command, as the HIL server does so a controller can connect at leisure.
    """

    def __init__(
        self, sim: HopperSim, *, watchdog_s: float = 0.02, wait_for_command: bool = False
    ) -> None:
        self.sim = sim
        r = sim.robot
        self.torque_max_nm = r.wheels.torque_max_nm
        self.speed_max_radps = r.wheels.speed_max_radps
        self.force_max_n = r.leg.force_max_n
        self.watchdog_s = float(watchdog_s)
        self.wait_for_command = wait_for_command
        self.counters = RobotSideCounters()
        self.reset()

    def reset(self) -> None:
        self._cmd = RobotCommand.safe()
        self._last_valid_s: float | None = None  # robot-clock time of the last valid command
        self._run_seen = False  # a valid RUN command arrived (ends the wait on the stand)
        self._tripped = False
        self._rejected_since_state = False
        self._clipped = False
        self._applied = np.zeros(3)
        self._seq = 0

    @property
    def waiting(self) -> bool:
        """No valid RUN command yet (and configured to wait for one): a SAFE command, such as
        the controller's handshake, leaves the robot on its stand."""
        return self.wait_for_command and not self._run_seen

    def offer(self, cmd: RobotCommand, now_s: float) -> bool:
        """A command arrived at robot time ``now_s``: accept (clipped) or reject it. Which
        packets get here at all (authenticated, from the controller's session, sequence
        forward) is the transport's :class:`polyhop.control.protocol.SessionGuard`.

        Returns:
            Whether it was accepted.
        """
        if not cmd.finite():
            self.counters.commands_rejected["non_finite"] += 1
            self._rejected_since_state = True
            return False
        cmd, self._clipped = cmd.clipped(self.torque_max_nm, self.force_max_n)
        self.counters.commands_clipped += self._clipped
        self.counters.commands_accepted += 1
        self._cmd = cmd
        self._last_valid_s = now_s
        self._run_seen |= cmd.mode is Mode.RUN
        return True

    def note_rejected(self, reason: str) -> None:
        """Count a packet the link refused (by reason); REJECTED in the next state when it
        passed the MAC (the controller's own command, refused): junk anyone can send
        (:data:`~polyhop.control.protocol.UNAUTHENTICATED`) must not raise it."""
        self.counters.commands_rejected[reason] += 1
        if reason not in UNAUTHENTICATED:
            self._rejected_since_state = True

    def _effective(self, now_s: float) -> tuple[np.ndarray, float, bool]:
        stale = self._last_valid_s is None or now_s - self._last_valid_s > self.watchdog_s
        safe = stale or self._cmd.mode is Mode.SAFE
        if stale and self._last_valid_s is not None and not self._tripped:
            self.counters.watchdog_trips += 1
        self._tripped = stale and self._last_valid_s is not None
        if safe:
            self.counters.safe_ticks += 1
            return np.zeros(3), 0.0, True
        tau = self._cmd.wheel_torque_nm
        w = self.sim.wheel_speeds()
        wmax = self.speed_max_radps
        if any(abs(wi) >= wmax and ti * wi > 0 for wi, ti in zip(w.tolist(), tau.tolist())):
            tau = np.where((np.abs(w) >= wmax) & (tau * w > 0), 0.0, tau)
            self.counters.speed_limited += 1
        return tau, self._cmd.foot_force_n, False

    def tick(self, now_s: float, n_steps: int = 1) -> None:
        """Apply the effective command for ``n_steps`` physics steps (unless waiting)."""
        if self.waiting:
            return
        tau, force, _ = self._effective(now_s)
        self._applied = tau
        self.sim.step(tau, force, n_steps)

    def state(self) -> RobotState:
        """The state packet contents now, with this side's flags."""
        flags = StateFlag.NONE
        if self._tripped:
            flags |= StateFlag.WATCHDOG
        if self.waiting:
            flags |= StateFlag.WAITING
        if self._clipped:
            flags |= StateFlag.CLIPPED
        if self._rejected_since_state:
            flags |= StateFlag.REJECTED
        self._rejected_since_state = False
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self.sim.measure(
            self._seq,
            wheel_torque_nm=self._applied,
            flags=int(flags),
            last_command_seq=self._cmd.seq,
        )
