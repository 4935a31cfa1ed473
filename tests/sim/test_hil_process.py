"""`polyhop sim hil` as a real subprocess, driven by the controller over loopback UDP.

The process is always terminated in the fixture's ``finally``; the test itself only checks
behaviour (no timing assertions: CI machines are shared).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from polyhop.control.link import UdpLinkConfig, make_link
from polyhop.control.protocol import write_key
from polyhop.control.reference import HoldReference
from polyhop.control.session import ControlSession
from polyhop.control.state import StateFlag
from polyhop.sim.evaluate import hop_stats, tilt_series
from polyhop.tools.bench_control import free_udp_port, start_hil, stop_process


@pytest.fixture
def hil(tmp_path):
    robot_port, controller_port = free_udp_port(), free_udp_port()
    stats = tmp_path / "hil.json"
    key = tmp_path / "link.key"
    write_key(key)
    proc = start_hil(robot_port, controller_port, key, duration_s=60.0, stats_path=stats)
    try:
        yield proc, robot_port, controller_port, stats, key
    finally:
        stop_process(proc)


def test_controller_hops_the_hil_robot_over_udp(robot, hil):
    proc, robot_port, controller_port, stats_path, key = hil
    link = make_link(
        UdpLinkConfig(robot_port=robot_port, bind_port=controller_port, key_file=key), robot
    )
    with link:
        first = None
        t0 = time.monotonic()
        while first is None and time.monotonic() - t0 < 30.0 and proc.poll() is None:
            first = link.read_state()
            time.sleep(0.005)
        assert first is not None, "the HIL process sent no state"
        assert first.flags & StateFlag.WAITING  # on its stand until the first command
        session = ControlSession(robot, link)
        session.controller.reset(0.0, hold_xy=np.zeros(2))
        res = session.run(HoldReference(np.zeros(2)), 4.0)
    a = res.log.arrays()
    ok = a["status"] == 0
    assert ok.mean() > 0.9  # a loaded machine may drop a few states; never many
    h = hop_stats(a, t_from_s=1.0)
    assert h["hops"] >= 6
    assert np.nanmax(tilt_series(a["quat"][ok])) < 0.3
    assert np.nanmin(a["torso_pos"][ok, 2]) > 0.25
    assert res.link["states_rejected"] == {}
    time.sleep(0.2)  # commands have stopped: the robot side's 20 ms watchdog must trip
    out = stop_process(proc)
    assert proc.returncode == 0, out  # SIGTERM: clean shutdown, stats written
    stats = json.loads(stats_path.read_text())
    rs = stats["robot_side"]
    assert rs["commands_accepted"] > 500 and rs["commands_rejected"] == {}
    assert rs["watchdog_trips"] >= 1  # the controller went away before the server did
    assert stats["sim_time_s"] > 2.0  # the HIL keeps simulated time up with the wall clock
