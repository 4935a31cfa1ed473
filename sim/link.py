"""In-process MuJoCo robot link: the simulator stepped in lockstep with the control loop.

``send_command`` hands the command to the robot side (:class:`~polyhop.sim.robot.SimRobot`:
validation, clipping, wheel speed limit, watchdog) and advances the physics by one control
period; ``read_state`` returns the state now. So a control loop run on the simulated clock
(:class:`polyhop.control.loop.LockstepClock`) runs as fast as the CPU allows, and one run on the
wall clock runs the simulator in real time, both with the same controller code.
"""

from __future__ import annotations

from polyhop.control.link import LinkLimits, MujocoLinkConfig, RobotLink
from polyhop.control.state import RobotCommand, RobotState
from polyhop.planning.scenario import Scenario, load_scenario
from polyhop.robot import RobotConfig
from polyhop.sim.robot import SimRobot
from polyhop.sim.simulator import HopperSim

__all__ = ["MujocoLink"]


class MujocoLink(RobotLink):
    """Lockstep link to an in-process :class:`HopperSim`.

    Args:
        config: :class:`MujocoLinkConfig` (scenario file, obstacle height, watchdog).
        limits: Clipping limits.
        robot: Robot config the model is built from (:func:`polyhop.control.link.make_link`
            passes it).
        scenario: A scenario object to use instead of ``config.scenario`` (no file read).
        rate_hz: Control rate; each command advances the physics by ``1 / rate_hz``.
    """

    lockstep = True
    config: MujocoLinkConfig

    def __init__(
        self,
        config: MujocoLinkConfig,
        limits: LinkLimits,
        *,
        robot: RobotConfig,
        scenario: Scenario | None = None,
        rate_hz: float | None = None,
    ) -> None:
        super().__init__(config, limits)
        self._robot = robot
        self._scenario = scenario
        self._rate_hz = robot.control.rate_hz if rate_hz is None else float(rate_hz)
        self.sim: HopperSim | None = None
        self.robot_side: SimRobot | None = None

    @property
    def steps_per_tick(self) -> int:
        """Physics steps per command (``1 / (rate_hz * timestep_s)``)."""
        self._require_open()
        return self._n

    def _do_open(self) -> None:
        scenario = self._scenario
        if scenario is None and self.config.scenario is not None:
            scenario = load_scenario(self.config.scenario)
        self.sim = HopperSim(self._robot, scenario, obstacle_height_m=self.config.obstacle_height_m)
        n = self._robot.sim.timestep_s * self._rate_hz
        self._n = max(1, round(1.0 / n))
        self.robot_side = SimRobot(self.sim, watchdog_s=self.config.watchdog_s)

    def _do_close(self) -> None:
        if self.sim is not None:
            self.sim.close()

    def time_s(self) -> float:
        self._require_open()
        assert self.sim is not None  # set by open
        return self.sim.time_s

    def _read(self) -> RobotState | None:
        self.stats.states_received += 1
        assert self.robot_side is not None  # set by open
        return self.robot_side.state()

    def _send(self, cmd: RobotCommand) -> bool:
        rs, sim = self.robot_side, self.sim
        assert rs is not None and sim is not None  # set by open
        rs.offer(cmd, sim.time_s)
        rs.tick(sim.time_s, self._n)
        return True
