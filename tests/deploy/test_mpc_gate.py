"""The MPC service's gate: every reference it publishes is checked against the obstacles of now.

Inputs are fed to the service's inbox, the published references captured. The independent
check of what was published is the graph cut's exact test (``segments_hit``) against the
*newest* obstacles, and dense samples against the dynamics bounds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from polyhop.deploy.bus import Bus
from polyhop.deploy.messages import GraphPath, Header, Obstacles, State, encode
from polyhop.deploy.mpc_service import MpcService, MpcServiceConfig
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext
from polyhop.planning.cut import segments_hit
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.scenario import load_scenario
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import load_robot

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"
POLYS = [np.asarray(p) for p in load_scenario(SCENARIO).obstacles]


@pytest.fixture
def bus(make_profile):
    b = Bus(make_profile(["mpc"]), "mpc").open()
    yield b
    b.close()


def _svc(bus, **cfg) -> tuple[MpcService, list]:
    svc = MpcService(
        MpcServiceConfig(settle_s=0.0, **cfg),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    out: list = []
    svc.pub.put = out.append
    return svc, out


def _following(bus, **cfg) -> tuple[MpcService, list]:
    """An MPC service following path 7 (from 10.0 s) at robot time 10.5 s, obstacle set 3."""
    svc, out = _svc(bus, **cfg)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("graph_path", _path(10.0))
    svc.inbox.feed("state", _state(10.5))
    svc.step(0.0)
    return svc, out


def _obstacles(seq: int, extra=()) -> bytes:
    return encode(
        Obstacles.from_polygons(
            POLYS + [np.asarray(p) for p in extra],
            source="test",
            header=Header(seq=seq, stamp_ns=1000 + seq),
        )
    )


def _box(cx: float, cy: float, h: float) -> np.ndarray:
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


# a straight graph path along y = 1.25: rest at 0.5, 0.25 m/s through 0.9, rest at 1.3 (6 s)
_STATES = np.array([[0.5, 1.25, 0, 0], [0.9, 1.25, 0.25, 0], [1.3, 1.25, 0, 0]])
MARGIN = load_robot().reference_limits().margin_m
_TRAJ = BezierTrajectory.from_states(_STATES, 3.0)


def _path(t0: float, plan_id: int = 7, obstacles_seq: int = 3) -> bytes:
    return encode(
        GraphPath(
            plan_id=plan_id,
            status="ok",
            nodes=_STATES,
            control_points_m=_TRAJ.control_points,
            durations_s=_TRAJ.durations_s,
            t0_s=t0,
            obstacles_seq=obstacles_seq,
            obstacles_stamp_ns=99,
        )
    )


def _state(t: float, t0: float = 10.0, offset=(0.0, 0.0)) -> bytes:
    """The robot exactly on the path at robot time t (plus an offset)."""
    tau = min(max(t - t0, 0.0), _TRAJ.duration_s)
    p = _TRAJ.evaluate(tau) + np.asarray(offset)
    v = _TRAJ.evaluate(tau, 1)
    return encode(State(t_s=t, reduced=[*p, *v], pos_m=[*p, 0.4]))


def _assert_safe(ref, polys, now: float) -> None:
    """What was published misses the given (raw) obstacles from now on and keeps the limits."""
    from polyhop.planning.safety import window

    tr = ref.trajectory()
    rest = window(tr, now)
    if rest is None:
        return
    obs = ObstacleSet.from_polygons(polys, MARGIN)
    assert not segments_hit(rest.control_points, obs).any()
    _, _, vel, acc = rest.sample(40)
    assert np.abs(vel).max() <= 0.4 + 1e-9 and np.abs(acc).max() <= 1.64 + 1e-9


@pytest.mark.parametrize("driver", ["graph", "mpc"])
def test_every_reference_expires_and_is_certified(bus, driver) -> None:
    svc, out = _svc(bus, driver=driver)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("graph_path", _path(10.0))
    for k in range(20):
        t = 10.0 + 0.05 * k
        svc.inbox.feed("state", _state(t))
        svc.step(0.0)
        ref = out[-1]
        assert ref.status in ("ok", "fallback"), ref.message
        assert ref.certified and ref.expires_s == pytest.approx(t + 0.5)
        _assert_safe(ref, POLYS, t)


@pytest.mark.parametrize("driver", ["graph", "mpc"])
def test_a_box_dropped_ahead_gives_a_certified_stop_not_a_colliding_fallback(bus, driver) -> None:
    """The warm start (auto) or the graph path (graph) goes through a 0.1 m box dropped on the
    path 2.5 s ahead: what is published is a certified stop along the tracked reference that
    misses the box, never the old reference."""
    svc, out = _svc(bus, driver=driver)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("graph_path", _path(10.0))
    for t in (10.0, 10.5, 11.0):
        svc.inbox.feed("state", _state(t))
        svc.step(0.0)
    before = out[-1]
    assert before.status in ("ok", "fallback")
    ahead = _TRAJ.evaluate(1.0 + 2.5)  # on the path 2.5 s ahead of the robot
    box = _box(*ahead, 0.05)
    svc.inbox.feed("obstacles", _obstacles(4, extra=[box]))
    svc.inbox.feed("state", _state(11.01))
    svc.step(0.0)
    ref = out[-1]
    assert ref.status == "stop" and ref.certified, ref.message
    assert "collision" in ref.message or "meets obstacle" in ref.message
    assert svc.counters["stop.collision"] == 1
    _assert_safe(ref, POLYS + [box], 11.01)
    # it continues what control tracks at now (C1: no jump for the tracker)
    tr_b, tr_r = before.trajectory(), ref.trajectory()
    for d in (0, 1):
        np.testing.assert_allclose(tr_r.evaluate(11.01, d), tr_b.evaluate(11.01, d), atol=1e-9)
    # and ends at rest before the box
    end = tr_r.evaluate(tr_r.end_s)
    assert np.abs(tr_r.evaluate(tr_r.end_s, 1)).max() < 1e-9
    assert end[0] < box[0, 0] - MARGIN


def test_after_a_stop_the_next_path_is_adopted_at_once(bus) -> None:
    svc, out = _following(bus, driver="graph")
    box = _box(*_TRAJ.evaluate(4.5), 0.05)  # on the path, 1.2 m along
    svc.inbox.feed("obstacles", _obstacles(4, extra=[box]))
    svc.inbox.feed("state", _state(10.6))
    svc.step(0.0)
    assert out[-1].status == "stop"
    # the planner's next path (same obstacle seq as the one followed: it would otherwise only
    # be deferred as a continuation) is taken at once; here it detours (a fresh plan)
    detour = np.array([[*_TRAJ.evaluate(0.6), *_TRAJ.evaluate(0.6, 1)], [1.0, 0.9, 0.0, 0.0]])
    tr = BezierTrajectory.from_states(detour, 3.0)
    svc.inbox.feed(
        "graph_path",
        encode(
            GraphPath(
                plan_id=8,
                status="ok",
                nodes=detour,
                control_points_m=tr.control_points,
                durations_s=tr.durations_s,
                t0_s=10.6,
                obstacles_seq=3,
                obstacles_stamp_ns=99,
            )
        ),
    )
    svc.inbox.feed("state", _state(10.62))
    svc.step(0.0)
    assert out[-1].plan_id == 8 and out[-1].status in ("ok", "fallback"), out[-1].message
    assert svc.counters["graph_path.adopted.after_stop"] == 1


def _state_v(t: float, dv) -> bytes:
    """The robot on the path at robot time t, its velocity off by ``dv``."""
    tau = t - 10.0
    p, v = _TRAJ.evaluate(tau), _TRAJ.evaluate(tau, 1) + np.asarray(dv)
    return encode(State(t_s=t, reduced=[*p, *v], pos_m=[*p, 0.4]))


def test_a_velocity_error_alone_is_counted_but_does_not_resync(bus) -> None:
    svc, out = _following(bus, driver="graph")
    svc.inbox.feed("state", _state_v(10.6, (0.5, 0.0)))  # the velocity tube is 0.4 m/s
    svc.step(0.0)
    assert svc.counters["tube_exits"] == 1
    svc.inbox.feed("graph_path", _path(10.62, plan_id=8))  # a continuation: deferred as usual
    svc.inbox.feed("state", _state_v(10.63, (0.5, 0.0)))
    svc.step(0.0)
    assert svc.counters["graph_path.adopted.resync"] == 0
    assert svc.counters["graph_path.deferred"] == 1


def test_a_robot_outside_its_tube_resyncs_and_far_outside_gets_a_stop(bus) -> None:
    svc, out = _following(bus, driver="graph")
    assert out[-1].status == "fallback"
    # 8 cm off (the tube is 7 cm): counted, the reference stands, the next path is taken
    svc.inbox.feed("state", _state(10.6, offset=(0.0, 0.08)))
    svc.step(0.0)
    assert out[-1].status == "fallback" and svc.counters["tube_exits"] == 1
    svc.inbox.feed("state", _state(10.62, offset=(0.0, 0.08)))
    svc.step(0.0)
    assert svc.counters["tube_exits"] == 1 and svc.counters["tube_exit_ticks"] == 2
    svc.inbox.feed("graph_path", _path(10.62, plan_id=8))  # a continuation, would be deferred
    svc.inbox.feed("state", _state(10.63, offset=(0.0, 0.08)))
    svc.step(0.0)
    assert out[-1].plan_id == 8 and svc.counters["graph_path.adopted.resync"] == 1
    # 15 cm off (beyond two tubes): the reference does not say where the robot goes
    svc.inbox.feed("state", _state(10.7, t0=10.62, offset=(0.0, 0.15)))
    svc.step(0.0)
    ref = out[-1]
    assert ref.status == "stop" and "off the reference" in ref.message
    assert svc.counters["stop.tube"] == 1
    tr = ref.trajectory()
    measured = _TRAJ.evaluate(0.08) + [0.0, 0.15]
    np.testing.assert_allclose(tr.evaluate(tr.t0_s), measured, atol=1e-12)  # from the robot
    np.testing.assert_allclose(tr.evaluate(tr.t0_s, 1), _TRAJ.evaluate(0.08, 1), atol=1e-12)
    np.testing.assert_allclose(tr.evaluate(tr.end_s, 1), 0.0, atol=1e-12)


def test_stale_obstacles_give_a_stop(bus, monkeypatch) -> None:
    svc, out = _following(bus, driver="graph", obstacles_timeout_s=0.05)
    assert out[-1].status == "fallback"
    import time

    time.sleep(0.1)
    svc.inbox.feed("state", _state(10.55))
    svc.step(0.0)
    ref = out[-1]
    assert ref.status == "stop" and "old" in ref.message
    assert svc.counters["stop.stale_obstacles"] == 1
    assert ref.certified
    _assert_safe(ref, POLYS, 10.55)


def test_without_obstacles_only_an_uncertified_hold_is_published(bus) -> None:
    svc, out = _svc(bus, driver="graph")
    svc.inbox.feed("graph_path", _path(10.0))
    svc.inbox.feed("state", _state(10.0))
    svc.step(0.0)
    ref = out[-1]
    assert ref.status == "hold" and not ref.certified and "obstacle" in ref.message
    tr = ref.trajectory()
    np.testing.assert_allclose(tr.evaluate(tr.t0_s, 1), 0.0)


def test_graph_first_publication_goes_through_the_gate_too(bus) -> None:
    """A new path published on arrival (zenoh's thread) is vetted like the loop's output."""
    svc, out = _svc(bus, driver="mpc")
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("state", _state(10.0))
    svc.inbox.feed("graph_path", _path(10.0))  # adopted and published on arrival
    assert out and out[-1].plan_id == 7 and out[-1].status == "fallback"
    # a path that crosses an obstacle (the planner would never send it: a stale or buggy one)
    bad = dataclasses.replace(
        GraphPath(
            plan_id=9,
            status="ok",
            nodes=_STATES,
            control_points_m=_TRAJ.control_points + [0.9, 0.0],
            durations_s=_TRAJ.durations_s,
            t0_s=10.0,
            obstacles_seq=5,
            obstacles_stamp_ns=99,
        )
    )
    svc.inbox.feed("graph_path", encode(bad))
    assert out[-1].status == "stop", out[-1].message
    _assert_safe(out[-1], POLYS, 10.0)


def test_no_silent_downgrade_of_the_mpc(bus, monkeypatch) -> None:
    """An MPC that cannot be built is a configuration error naming the reason; following the
    graph path unrefined happens only when asked for, and then shows (health degraded,
    driver_is_mpc 0, and in `polyhop status`)."""
    import polyhop.planning.receding as receding
    from polyhop.commands.status import format_status
    from polyhop.config import ConfigError
    from polyhop.deploy.messages import Status

    def broken(*a, **k):
        raise ImportError("No module named 'osqp'")

    monkeypatch.setattr(receding, "make_driver", broken)
    with pytest.raises(ConfigError, match="osqp.*driver: graph"):
        _svc(bus, driver="mpc")
    monkeypatch.undo()
    from polyhop.config import load_config

    with pytest.raises(ConfigError, match="driver"):  # the old silent choice is gone
        load_config(MpcServiceConfig, None, overrides=["driver=auto"])
    svc, out = _following(bus, driver="graph")
    assert svc.health == "degraded" and svc.metrics["driver_is_mpc"] == 0.0
    line = format_status(Status(service="mpc", health=svc.health, metrics=svc.metrics))
    assert "degraded" in line and "graph follower" in line
