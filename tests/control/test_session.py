"""ControlSession on the fake link: recording, lost link, and the last-line safety net."""

from __future__ import annotations

import numpy as np

from polyhop.control.controller import HopperController
from polyhop.control.link import FakeLink, FakeLinkConfig, LinkLimits
from polyhop.control.loop import LockstepClock
from polyhop.control.session import STATUS_CODES, ControlSession


class _Clock:
    """Shared virtual time for the loop and the fake link's watchdog."""

    def __init__(self) -> None:
        self.loop = LockstepClock()

    def __call__(self) -> float:
        return self.loop.t


def test_session_records_and_survives_a_lost_link_and_a_crashing_controller(robot):
    clock = _Clock()
    link = FakeLink(FakeLinkConfig(), LinkLimits.of(robot), clock=clock)

    class Flaky(HopperController):  # a bug inside the tick's computation
        def _step(self, state, t_s):
            if 0.03 <= t_s < 0.035:
                raise RuntimeError("bug")
            return super()._step(state, t_s)

    def on_tick(t, state, out):
        if t >= 0.05:
            link.sever()  # robot stops sending states

    with link:
        link.push(link.read_state())
        session = ControlSession(robot, link, controller=Flaky(robot), clock=clock.loop)
        res = session.run(None, 0.1, on_tick=on_tick)
    a = res.log.arrays()
    assert a["t"].shape == (100,) and res.loop.ticks == 100
    assert res.controller["tick_errors"] == 5
    assert np.count_nonzero(a["status"] == STATUS_CODES["error"]) == 5
    down = a["status"] == STATUS_CODES["no_state"]
    assert down.any() and np.all(np.isnan(a["torso_pos"][down]))
    assert res.link["link_down_events"] == 1
    # every tick sent something; the bad ones sent the safe command
    assert len(link.sent) == 100
    assert all(c.mode == 0 for c, s in zip(link.sent, a["status"]) if s != 0)


def test_a_raising_tick_is_the_safe_command_in_every_loop() -> None:
    """ControlService.step and ControlSession.run both call HopperController.step, the one
    error policy: a raising tick sends the safe command, counted."""
    from polyhop.robot import load_robot

    robot = load_robot()

    class Broken(HopperController):
        def _step(self, state, t_s):
            raise RuntimeError("bug")

    ctl = Broken(robot)
    out = ctl.step(None, 1.0)
    assert out.status == "error" and out.command.mode == 0 and ctl.counters.tick_errors == 1
    assert ctl.step(None, 1.001).status == "error" and ctl.counters.tick_errors == 2
