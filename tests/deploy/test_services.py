"""Planner and MPC services, one tick at a time (inputs fed to the inbox, outputs captured)."""

from __future__ import annotations

import numpy as np
import pytest

from polyhop.config import load_config
from polyhop.deploy.bus import Bus
from polyhop.deploy.messages import GraphPath, Obstacles, State, encode
from polyhop.deploy.mpc_service import GraphFollower, MpcService, MpcServiceConfig
from polyhop.deploy.planner_service import PlannerService, PlannerServiceConfig
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext
from polyhop.planning.scenario import load_scenario

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"


@pytest.fixture
def bus(make_profile):
    b = Bus(make_profile(["planner", "mpc"]), "planner").open()
    yield b
    b.close()


def _capture(svc) -> list:
    out: list = []
    svc.pub.put = out.append
    return out


def _state(t: float, xy=(0.5, 1.25), v=(0.0, 0.0)) -> bytes:
    return encode(State(t_s=t, reduced=[*xy, *v], pos_m=[*xy, 0.4]))


def _obstacles(seq: int, shift: float = 0.0) -> bytes:
    sc = load_scenario(SCENARIO)
    polys = [p + np.array([shift, 0.0]) if i == 0 else p for i, p in enumerate(sc.obstacles)]
    from polyhop.deploy.messages import Header

    return encode(
        Obstacles.from_polygons(polys, source="test", header=Header(seq=seq, stamp_ns=1000 + seq))
    )


def _planner(bus, *overrides: str) -> PlannerService:
    # inputs never go stale by the wall clock here: on a loaded CI machine one plan can take
    # longer than the shipped 0.5 s, and these tests are about what is planned, not when
    cfg = load_config(
        PlannerServiceConfig,
        REPO_ROOT / "configs/services/planner-small.yaml",
        overrides=[
            "state_timeout_s=60",
            "obstacles_timeout_s=60",
            "reference_timeout_s=60",
            *overrides,
        ],
    )
    svc = PlannerService(cfg, ServiceContext(name="planner", bus=bus, scenario=SCENARIO))
    svc.configure()
    return svc


@pytest.fixture
def planner(bus):
    """The shipped small-scenario planner (new states replan only off track)."""
    return _planner(bus)


@pytest.fixture
def stitcher(bus):
    """A planner that replans on every new state, stitched onto what control tracks."""
    return _planner(bus, "replan_on_state=always")


def test_planner_waits_for_inputs_then_plans(planner) -> None:
    out = _capture(planner)
    planner.step(1.0)
    assert out[-1].status == "stale_input" and "state and obstacles" in out[-1].message
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    assert planner.wake.is_set()  # a new obstacle set is urgent
    planner.step(2.0)
    gp: GraphPath = out[-1]
    assert gp.ok and gp.plan_id == 1 and gp.obstacles_seq == 0 and gp.obstacles_stamp_ns == 1000
    np.testing.assert_allclose(gp.nodes[0, :2], [0.5, 1.25])
    np.testing.assert_allclose(gp.nodes[-1, :2], [3.0, 1.25])
    assert gp.trajectory().duration_s > 0


@pytest.mark.parametrize("v, hold", [((0.0, 0.0), 0.3), ((0.1, 0.0), 0.0)])
def test_planner_holds_a_path_from_rest_still_for_rest_hold_s(bus, v, hold) -> None:
    """From a start exactly at rest the path begins with a stationary piece of rest_hold_s,
    then the plan itself; from a moving start it begins at once."""
    cfg = load_config(
        PlannerServiceConfig,
        REPO_ROOT / "configs/services/planner-small.yaml",
        overrides=["rest_hold_s=0.3"],
    )
    svc = PlannerService(cfg, ServiceContext(name="planner", bus=bus, scenario=SCENARIO))
    svc.configure()
    out = _capture(svc)
    svc.inbox.feed("state", _state(0.0, v=v))
    svc.inbox.feed("obstacles", _obstacles(0))
    svc.step(1.0)
    gp: GraphPath = out[-1]
    assert gp.ok, gp.message
    tr = gp.trajectory()
    if hold:
        np.testing.assert_array_equal(tr.control_points[0], np.repeat(gp.nodes[:1, :2], 4, 0))
        assert tr.durations_s[0] == hold and svc.counters["rest_hold"] == 1
        np.testing.assert_array_equal(gp.nodes[0], gp.nodes[1])
    else:
        assert svc.counters["rest_hold"] == 0
        np.testing.assert_allclose(tr.evaluate(0.0, 1), v, atol=1e-9)
    assert svc.metrics["plan_duration_s"] == pytest.approx(tr.duration_s - hold)


def test_planner_ignores_unchanged_obstacles_and_replans_on_change(planner) -> None:
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    planner.wake.clear()
    n = len(out)
    planner.inbox.feed("obstacles", _obstacles(1))  # same polygons, new message
    assert not planner.wake.is_set()
    planner.step(1.01)  # nothing changed, too soon for a state-driven replan
    assert len(out) == n
    planner.inbox.feed("obstacles", _obstacles(2, shift=0.05))
    assert planner.wake.is_set()
    planner.step(1.02)
    assert out[-1].ok and out[-1].obstacles_seq == 2 and out[-1].plan_id == 2


def test_planner_stitches_onto_its_last_path(stitcher) -> None:
    out = _capture(stitcher)
    stitcher.inbox.feed("state", _state(0.0))
    stitcher.inbox.feed("obstacles", _obstacles(0))
    stitcher.step(1.0)
    first = out[-1].trajectory()
    p = first.evaluate(1.0)
    stitcher.inbox.feed("state", _state(1.0, xy=p + 0.02))  # robot 3 cm off its reference
    stitcher.step(2.0)
    second = out[-1]
    np.testing.assert_allclose(second.nodes[0, :2], p, atol=1e-9)  # starts on the old path
    np.testing.assert_allclose(second.nodes[0, 2:], first.evaluate(1.0, 1), atol=1e-9)


def _path(t0: float) -> GraphPath:
    from polyhop.planning.trajectory import BezierTrajectory

    states = np.array([[0.5, 1.25, 0, 0], [0.8, 1.25, 0.2, 0], [1.1, 1.25, 0, 0]])
    tr = BezierTrajectory.from_states(states, 1.5)
    return GraphPath(
        plan_id=7,
        status="ok",
        nodes=states,
        control_points_m=tr.control_points,
        durations_s=tr.durations_s,
        t0_s=t0,
        obstacles_seq=3,
        obstacles_stamp_ns=99,
    )


def test_graph_follower_trims_passed_segments() -> None:
    f = GraphFollower()
    p = _path(10.0)
    out = f.update(10.1, np.zeros(4), p, None).trajectory
    assert out.t0_s == 10.0 and out.n_segments == 2
    assert f.update(10.1, np.zeros(4), p, None).status == "fallback"
    out = f.update(11.6, np.zeros(4), p, None).trajectory
    assert out.t0_s == pytest.approx(11.5) and out.n_segments == 1
    assert f.update(99.0, np.zeros(4), p, None).trajectory.t0_s == pytest.approx(11.5)  # the last
    assert f.update(0.0, np.zeros(4), None, None) is None


@pytest.mark.parametrize("driver", ["graph", "mpc"])
def test_mpc_service_holds_then_follows(bus, driver) -> None:
    svc = MpcService(
        MpcServiceConfig(tube_check=False, driver=driver, settle_s=0.0),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    out = _capture(svc)
    svc.step(0.0)
    assert out == []  # no state yet: control keeps what it has
    svc.inbox.feed("state", _state(10.0))
    svc.step(0.1)
    assert out[-1].status == "hold" and out[-1].plan_id == -1
    np.testing.assert_allclose(out[-1].control_points_m[0], [[0.5, 1.25]] * 4)
    svc.inbox.feed("graph_path", encode(_path(10.0)))
    assert svc.wake.is_set()
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.step(0.2)
    ref = out[-1]
    assert ref.status in ("ok", "fallback") and ref.plan_id == 7
    assert ref.obstacles_seq == 3 and ref.obstacles_stamp_ns == 99 and ref.graph_stamp_ns > 0
    assert ref.t0_s <= 10.0 + 1e-3
    np.testing.assert_allclose(ref.trajectory().evaluate(10.0), [0.5, 1.25], atol=0.05)


def test_mpc_publishes_a_new_path_during_a_solve_and_drops_the_stale_result(bus) -> None:
    """A path for changed obstacles arriving while the MPC solves for the old one is published
    at once (graph first) from the receiving thread; the old solve's result is never published
    after it (control would track a path cut against the old obstacles)."""
    import dataclasses
    import threading

    from polyhop.deploy.mpc_service import DriverReference

    svc = MpcService(
        MpcServiceConfig(tube_check=False, driver="mpc", settle_s=0.0),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    entered, release = threading.Event(), threading.Event()

    class Blocking:
        """Stands in for the MPC: the first solve waits for the test, every one answers the
        path it was given."""

        def __init__(self) -> None:
            self.calls = 0

        def update(self, now_s, state, path, obstacles):
            self.calls += 1
            if self.calls == 1:
                entered.set()
                assert release.wait(10)
            return DriverReference("ok", path.trajectory(), f"solved {path.plan_id}")

    svc.driver = Blocking()
    out = _capture(svc)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("state", _state(10.0))
    svc.inbox.feed("graph_path", encode(_path(10.0)))  # adopted and published on arrival
    assert [r.plan_id for r in out] == [7] and out[-1].status == "fallback"
    loop = threading.Thread(target=svc.step, args=(0.0,))
    loop.start()
    assert entered.wait(10)  # the loop is solving for plan 7 ...
    new = dataclasses.replace(_path(10.0), plan_id=8, obstacles_seq=4)
    svc.inbox.feed("graph_path", encode(new))  # ... when plan 8 arrives for new obstacles
    assert [(r.plan_id, r.obstacles_seq) for r in out] == [(7, 3), (8, 4)]  # at once
    release.set()
    loop.join(10)
    assert [r.plan_id for r in out] == [7, 8]  # plan 7's solve is not published after 8
    assert svc.counters["reference.superseded"] == 1 and svc.wake.is_set()
    svc.step(0.1)
    assert out[-1].plan_id == 8 and out[-1].message == "solved 8"


def test_planner_keeps_a_change_pending_until_it_can_plan(planner) -> None:
    out = _capture(planner)
    planner.inbox.feed("obstacles", _obstacles(0))  # no state yet
    planner.step(1.0)
    assert out[-1].status == "stale_input"
    planner.inbox.feed("state", _state(0.0))
    planner.step(1.01)  # the change is still pending: plans now, whatever replan_on_state says
    assert out[-1].ok and out[-1].obstacles_seq == 0


def test_planner_stitches_onto_the_tracked_reference(stitcher) -> None:
    from polyhop.deploy.messages import Reference

    out = _capture(stitcher)
    stitcher.inbox.feed("state", _state(0.0))
    stitcher.inbox.feed("obstacles", _obstacles(0))
    stitcher.step(1.0)
    # the MPC's reference: a straight line at 0.2 m/s, x = 0.5 + 0.2 t (on the robot clock)
    cp = np.array(
        [[[0.5, 1.25], [0.5 + 0.2 / 3 * 2, 1.25], [0.5 + 0.4 / 3 * 2, 1.25], [0.9, 1.25]]]
    )
    stitcher.inbox.feed(
        "reference",
        encode(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=[2.0])),
    )
    stitcher.inbox.feed("state", _state(1.0, xy=(0.72, 1.26)))
    stitcher.step(2.0)
    np.testing.assert_allclose(out[-1].nodes[0], [0.7, 1.25, 0.2, 0.0], atol=1e-9)
    # in flight behind a braking reference: 0.5 m/s off (the velocity tube is 0.4) but 1 cm
    # from it: still stitched, the tracker corrects the velocity at the next stance
    stitcher.inbox.feed("state", _state(1.2, xy=(0.75, 1.25), v=(0.7, 0.0)))
    stitcher.step(2.5)
    np.testing.assert_allclose(out[-1].nodes[0], [0.74, 1.25, 0.2, 0.0], atol=1e-9)
    assert stitcher.counters["resyncs"] == 0
    stitcher.inbox.feed("state", _state(1.5, xy=(1.2, 1.25)))  # 0.4 m off: resync to the state
    stitcher.step(3.0)
    np.testing.assert_allclose(out[-1].nodes[0, :2], [1.2, 1.25])
    assert stitcher.counters["resyncs"] == 1


def _straight_reference(bus_planner) -> None:
    """The MPC's reference: x = 0.5 + 0.2 t at y = 1.25 for 2 s (robot clock)."""
    from polyhop.deploy.messages import Reference

    cp = np.array(
        [[[0.5, 1.25], [0.5 + 0.2 / 3 * 2, 1.25], [0.5 + 0.4 / 3 * 2, 1.25], [0.9, 1.25]]]
    )
    bus_planner.inbox.feed(
        "reference",
        encode(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=[2.0])),
    )


def _tracking_a_straight_reference(svc) -> list:
    """A first plan at t = 0, then the straight reference tracked; returns the captured paths."""
    out = _capture(svc)
    svc.inbox.feed("state", _state(0.0))
    svc.inbox.feed("obstacles", _obstacles(0))
    svc.step(1.0)
    _straight_reference(svc)
    return out


def test_planner_keeps_the_tracked_motion_for_lead_s(stitcher) -> None:
    out = _tracking_a_straight_reference(stitcher)
    stitcher.inbox.feed("state", _state(1.0, xy=(0.72, 1.26)))
    stitcher.step(2.0)
    gp = out[-1]
    lead = stitcher.config.lead_s
    assert gp.ok and lead > 0 and gp.durations_s[0] == pytest.approx(lead)
    assert stitcher.counters["lead.kept"] >= 1
    np.testing.assert_allclose(gp.nodes[0], [0.7, 1.25, 0.2, 0.0], atol=1e-9)
    np.testing.assert_allclose(gp.nodes[1], [0.7 + 0.2 * lead, 1.25, 0.2, 0.0], atol=1e-9)
    t = np.linspace(0.0, lead, 21)
    tr = gp.trajectory()
    np.testing.assert_allclose(
        tr.evaluate(gp.t0_s + t), np.c_[0.7 + 0.2 * t, np.full_like(t, 1.25)], atol=1e-9
    )  # the reference's own motion, unchanged
    np.testing.assert_allclose(tr.evaluate(gp.t0_s + lead, 1), [0.2, 0.0], atol=1e-9)  # C¹ on


def test_planner_drops_a_lead_that_would_collide(planner) -> None:
    from polyhop.deploy.messages import Header

    out = _tracking_a_straight_reference(planner)
    polys = list(load_scenario(SCENARIO).obstacles)
    polys.append(np.array([[0.85, 1.3], [0.95, 1.3], [0.95, 1.4], [0.85, 1.4]]))  # near x(1.4)
    planner.inbox.feed(
        "obstacles",
        encode(Obstacles.from_polygons(polys, source="test", header=Header(seq=5, stamp_ns=1005))),
    )
    planner.inbox.feed("state", _state(1.0, xy=(0.72, 1.26)))
    planner.step(2.0)
    assert planner.counters["lead.collides"] == 1 and planner.counters["lead.kept"] == 0
    gp = out[-1]
    if gp.ok:  # planned from now instead: the first segment is a graph link, not the lead
        assert not (
            gp.durations_s[0] == pytest.approx(planner.config.lead_s)
            and np.allclose(gp.nodes[1, 2:], [0.2, 0.0])
        )


def test_planner_without_lead_stitches_at_now(bus) -> None:
    cfg = load_config(
        PlannerServiceConfig,
        REPO_ROOT / "configs/services/planner-small.yaml",
        overrides=["lead_s=0", "replan_on_state=always"],
    )
    svc = PlannerService(cfg, ServiceContext(name="planner", bus=bus, scenario=SCENARIO))
    svc.configure()
    out = _tracking_a_straight_reference(svc)
    svc.inbox.feed("state", _state(1.0, xy=(0.72, 1.26)))
    svc.step(2.0)
    assert out[-1].ok and svc.counters["lead.kept"] == 0
    np.testing.assert_allclose(out[-1].nodes[0], [0.7, 1.25, 0.2, 0.0], atol=1e-9)


def test_planner_same_content_keeps_the_set_and_skips_the_cut(planner) -> None:
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    first = planner._obs_set
    planner.inbox.feed("obstacles", _obstacles(1))  # same polygons, new message
    planner.inbox.feed("state", _state(1.0))
    planner.step(2.0)  # state-driven replan
    assert planner._obs_set is first and out[-1].obstacles_seq == 0
    assert planner.counters["cuts.unchanged"] == 1 and planner.counters["cuts.full"] == 1
    planner.inbox.feed("obstacles", _obstacles(2, shift=0.05))  # one obstacle moved
    planner.step(2.01)
    assert out[-1].obstacles_seq == 2 and planner._obs_set is not first
    assert planner.counters["cuts.full"] + planner.counters["cuts.incremental"] == 2


def test_planner_change_arriving_mid_step_is_planned_next(planner, monkeypatch) -> None:
    """An obstacle message that lands after the step read its inbox is neither lost nor
    credited to the path planned with the older set."""
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    planner.inbox.feed("obstacles", _obstacles(1, shift=0.05))
    get = planner.inbox.get
    late = {"fed": False}

    def get_then_receive(name, *a, **k):
        r = get(name, *a, **k)
        if name == "obstacles" and not late["fed"]:
            late["fed"] = True
            planner.inbox.feed("obstacles", _obstacles(2, shift=0.1))  # arrives mid-step
        return r

    monkeypatch.setattr(planner.inbox, "get", get_then_receive)
    planner.step(1.01)
    assert out[-1].ok and out[-1].obstacles_seq == 1  # planned with seq 1, credited to it
    assert planner.wake.is_set()  # the late change woke the loop
    planner.wake.clear()
    planner.step(1.02)  # no new state, too soon for a state-driven replan: the change is planned
    assert out[-1].ok and out[-1].obstacles_seq == 2


def test_planner_state_wakes_a_pending_change(planner) -> None:
    out = _capture(planner)
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.wake.clear()
    planner.step(1.0)  # no state yet: the change waits
    assert out[-1].status == "stale_input" and not planner.wake.is_set()
    planner.inbox.feed("state", _state(0.0))
    assert planner.wake.is_set()


def test_mpc_reference_covers_the_robot_clock_of_a_robot_slower_than_real_time(bus) -> None:
    """The robot clock is not the wall clock: a lockstep sim runs at 0.5-0.8 of real time on a
    busy machine, or stalls while control waits for the CPU. However long ago the newest state
    arrived, the reference must start no later than that state's stamp (control's clock has
    not passed it by less), or control reads its held first point at zero velocity (#5)."""
    import time

    svc = MpcService(
        MpcServiceConfig(
            tube_check=False, driver="mpc", graph_first=False, settle_s=0.0, state_timeout_s=5.0
        ),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    out = _capture(svc)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("graph_path", encode(_path(10.0)))
    for t_robot in (10.0, 10.06):  # 0.3 s of wall time each: real-time factor 0.2 at most
        svc.inbox.feed("state", _state(t_robot))
        time.sleep(0.3)
        svc.step(0.0)
        ref = out[-1]
        assert ref.status in ("ok", "fallback") and ref.plan_id == 7
        assert ref.t0_s <= t_robot + 1e-9, (ref.t0_s, t_robot)
        # at the robot's clock the reference is the curve, moving like the path does
        path = _path(10.0).trajectory()
        np.testing.assert_allclose(
            ref.trajectory().evaluate(t_robot), path.evaluate(t_robot), atol=0.02
        )


def _continuing(
    plan_id: int, ref, t0: float, obstacles_seq: int = 3, shift=(0.0, 0.0), goal=(1.1, 1.25)
) -> GraphPath:
    """A path stitched onto ``ref`` (a Reference message) at ``t0``: a straight run from the
    reference's state there to ``goal`` at rest."""
    from polyhop.planning.trajectory import BezierTrajectory

    tr = ref.trajectory()
    start = np.r_[tr.evaluate(t0) + np.asarray(shift), tr.evaluate(t0, 1)]
    states = np.array([start, [*goal, 0.0, 0.0]])
    path = BezierTrajectory.from_states(states, 5.0)  # slow enough for vmax
    return GraphPath(
        plan_id=plan_id,
        status="ok",
        nodes=states,
        control_points_m=path.control_points,
        durations_s=path.durations_s,
        t0_s=t0,
        obstacles_seq=obstacles_seq,
        obstacles_stamp_ns=99,
    )


def _following_first_path(bus, *, path_refresh_s: float):
    """A graph-driver MPC service that has adopted its first path (plan 7) at robot time 10 s."""
    svc = MpcService(
        MpcServiceConfig(
            tube_check=False, driver="graph", path_refresh_s=path_refresh_s, settle_s=0.0
        ),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    out = _capture(svc)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("state", _state(10.0))
    svc.inbox.feed("graph_path", encode(_path(10.0)))
    svc.step(0.0)
    return svc, out


def test_mpc_defers_paths_that_only_continue_the_followed_one(bus) -> None:
    svc, out = _following_first_path(bus, path_refresh_s=1.0)
    assert out[-1].plan_id == 7 and svc.counters["graph_path.adopted.first"] == 1

    def offer(path, t_robot):
        svc.inbox.feed("graph_path", encode(path))
        svc.inbox.feed("state", _state(t_robot))
        svc.step(0.0)
        return out[-1].plan_id

    # stitched onto the reference, same obstacles and goal: kept for later
    assert offer(_continuing(8, out[-1], 10.2), 10.25) == 7
    assert svc.counters["graph_path.deferred"] == 1
    # off the reference (the planner resynced to the measured state): at once
    assert offer(_continuing(9, out[-1], 10.3, shift=(0.0, 0.05)), 10.35) == 9
    assert svc.counters["graph_path.adopted.resync"] == 1
    # new obstacles: at once, even when it continues the reference
    assert offer(_continuing(10, out[-1], 10.4, obstacles_seq=4), 10.45) == 10
    # a new goal: at once
    assert offer(_continuing(11, out[-1], 10.5, obstacles_seq=4, goal=(1.3, 1.1)), 10.55) == 11
    assert svc.counters["graph_path.adopted.obstacles"] == 1
    assert svc.counters["graph_path.adopted.goal"] == 1
    # a continuation waits until path_refresh_s after the last adoption, then is taken
    assert offer(_continuing(12, out[-1], 10.6, obstacles_seq=4, goal=(1.3, 1.1)), 10.65) == 11
    svc.inbox.feed("state", _state(11.2))
    svc.step(0.0)
    assert out[-1].plan_id == 11  # 0.65 s since the adoption: still deferred
    svc.inbox.feed("state", _state(11.6))
    svc.step(0.0)
    assert out[-1].plan_id == 12 and svc.counters["graph_path.adopted.refresh"] == 1


def test_mpc_adopts_every_path_with_refresh_zero(bus) -> None:
    svc, out = _following_first_path(bus, path_refresh_s=0.0)
    svc.inbox.feed("graph_path", encode(_continuing(8, out[-1], 10.2)))
    svc.step(0.0)
    assert out[-1].plan_id == 8 and svc.counters["graph_path.deferred"] == 0


def test_mpc_holds_a_path_from_rest_until_the_robot_has_settled(bus) -> None:
    """Right after the first state (a sim run drops the hopper), a path that starts at rest is
    shifted to start settle_s later: the reference holds its start until then."""
    svc = MpcService(
        MpcServiceConfig(tube_check=False, driver="graph", settle_s=1.0),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    out = _capture(svc)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("state", _state(10.0))
    svc.step(0.0)  # first state: hold
    svc.inbox.feed("graph_path", encode(_path(10.2)))
    svc.inbox.feed("state", _state(10.2))
    svc.step(0.0)
    ref = out[-1]
    assert ref.plan_id == 7 and ref.t0_s == pytest.approx(11.0)
    path = _path(10.2).trajectory()
    tr = ref.trajectory()
    np.testing.assert_allclose(tr.evaluate(11.7), path.evaluate(10.9), atol=1e-12)  # same curve
    assert svc.counters["graph_path.settle_shifts"] == 1
    # a path from a moving start is never shifted (it continues what is being tracked)
    moving = _continuing(8, ref, 11.5, shift=(0.0, 0.05))
    svc.inbox.feed("graph_path", encode(moving))
    svc.inbox.feed("state", _state(11.5))
    svc.step(0.0)
    assert out[-1].plan_id == 8 and out[-1].t0_s == pytest.approx(11.5)


def test_planner_plans_from_the_state_while_control_holds(planner) -> None:
    """A fresh hold reference (the MPC follows no path yet) means the robot holds where it is:
    the next plan starts at the measured state, not on the planner's own previous path."""
    from polyhop.deploy.messages import Reference

    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    first = out[-1].trajectory()
    assert np.hypot(*first.evaluate(0.5, 1)) > 0.01  # that path is moving by then
    hold = np.repeat(np.array([[[0.5, 1.25]]]), 4, axis=1)
    planner.inbox.feed(
        "reference",
        encode(Reference(status="hold", t0_s=0.0, control_points_m=hold, durations_s=[1.0])),
    )
    planner.inbox.feed("state", _state(0.5, xy=(0.51, 1.25)))
    planner.step(2.0)
    np.testing.assert_allclose(out[-1].nodes[0], [0.51, 1.25, 0.0, 0.0], atol=1e-9)


def test_control_service_realtime_setup_pins_and_validates(bus) -> None:
    import os

    from polyhop.deploy.control_service import ControlService, ControlServiceConfig

    with pytest.raises(ValueError, match="rt_priority"):
        ControlServiceConfig(rt_priority=0)
    with pytest.raises(ValueError, match="cpu"):
        ControlServiceConfig(cpu=-1)
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.sched_getaffinity(0)
    try:
        cpu = max(before)
        svc = ControlService(ControlServiceConfig(cpu=cpu), ServiceContext(name="control", bus=bus))
        svc._realtime_setup()
        assert svc.metrics["pinned_cpu"] == cpu and os.sched_getaffinity(0) == {cpu}
        svc = ControlService(
            ControlServiceConfig(cpu=100_000), ServiceContext(name="control", bus=bus)
        )
        svc._realtime_setup()  # refused: reported, not raised
        assert svc.metrics["pinned_cpu"] == -1.0
    finally:
        os.sched_setaffinity(0, before)


def _goal(x: float, y: float, gid: int) -> bytes:
    from polyhop.deploy.messages import Goal

    return encode(Goal(pos_m=[x, y], goal_id=gid))


def test_planner_acknowledges_goals(planner) -> None:
    """A goal that cannot be used is rejected at once with the reason (the old goal kept), a
    repeat of it gets the answer again, a usable one is answered by the plan to it."""
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    assert out[-1].ok and out[-1].goal_id == -1
    planner.inbox.feed("goal", _goal(1.75, 1.25, 11))  # inside the central block
    planner.step(1.01)
    no = [m for m in out if m.goal_id == 11]
    assert len(no) == 1 and not no[0].goal_accepted and no[0].status == "goal_in_collision"
    assert "keeping goal (3.00, 1.25)" in no[0].message
    planner.inbox.feed("goal", _goal(1.75, 1.25, 11))  # a repeat: answered again
    planner.step(1.02)
    assert len([m for m in out if m.goal_id == 11]) == 2
    planner.inbox.feed("goal", _goal(9.0, 9.0, 12))  # outside the workspace
    planner.step(1.03)
    assert out[-1].goal_id == 12 and out[-1].status == "invalid_input"
    assert not out[-1].goal_accepted
    planner.inbox.feed("goal", _goal(0.6, 0.6, 13))
    planner.step(1.04)
    yes = out[-1]
    assert yes.goal_id == 13 and yes.goal_accepted and yes.ok
    np.testing.assert_allclose(yes.goal_m[:2], [0.6, 0.6])
    planner.inbox.feed("state", _state(1.0))
    planner.step(2.0)  # later plans keep answering with the goal's id
    assert out[-1].goal_id == 13 and out[-1].ok


def test_planner_goal_without_an_id_is_told_apart_by_content(planner) -> None:
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    planner.inbox.feed("goal", _goal(0.6, 0.6, 0))
    planner.step(1.01)
    np.testing.assert_allclose(out[-1].goal_m[:2], [0.6, 0.6])
    planner.inbox.feed("goal", _goal(2.0, 0.8, 0))  # another goal, also without an id
    planner.step(1.02)
    np.testing.assert_allclose(out[-1].goal_m[:2], [2.0, 0.8])
    assert out[-1].goal_accepted and out[-1].ok


def test_planner_off_track_replans_only_when_the_robot_leaves_its_path(planner) -> None:
    """replan_on_state=off_track (the shipped setting): states on the followed path plan
    nothing (its reference, which the hopper has committed its hops to, stays); a state
    outside the tube box plans from the measured state; a hold or stop reference (control is
    not following a path) plans again; and a state past a path that ended at the goal does
    not."""
    from polyhop.deploy.messages import Reference

    assert planner.config.replan_on_state == "off_track"
    out = _capture(planner)
    planner.inbox.feed("state", _state(0.0))
    planner.inbox.feed("obstacles", _obstacles(0))
    planner.step(1.0)
    first = out[-1]
    tr = first.trajectory()
    assert first.ok and first.plan_id == 1
    tube = planner.tube[0]  # per-axis position half-width, m
    # on the path, inside the tube: 1 s later the same plan is republished, not replanned
    p = tr.evaluate(1.0)
    planner.inbox.feed("state", _state(1.0, xy=p + 0.5 * tube, v=tr.evaluate(1.0, 1)))
    planner.step(2.0)
    assert [m.plan_id for m in out] == [1, 1] and planner.counters["plans.ok"] == 1
    # out of the tube: a new plan from the measured state
    planner.inbox.feed("state", _state(1.2, xy=tr.evaluate(1.2) + 2.0 * tube))
    planner.step(3.0)
    assert out[-1].plan_id == 2 and planner.counters["replans.off_track"] == 1
    np.testing.assert_allclose(out[-1].nodes[0, :2], tr.evaluate(1.2) + 2.0 * tube)
    # control brakes on a stop reference: plan again even though the robot is on it
    second = out[-1].trajectory()
    stop = np.repeat(second.evaluate(1.5)[None, None], 4, axis=1)
    planner.inbox.feed(
        "reference",
        encode(Reference(status="stop", t0_s=1.2, control_points_m=stop, durations_s=[1.0])),
    )
    planner.inbox.feed("state", _state(1.5, xy=second.evaluate(1.5)))
    planner.step(4.0)
    assert out[-1].plan_id == 3 and planner.counters["replans.after_stop"] == 1
    # past the end of a path that reached the goal (the MPC following it): nothing to do
    third = out[-1]
    end = third.trajectory().duration_s
    planner.inbox.feed(
        "reference",
        encode(
            Reference(
                status="ok",
                t0_s=third.t0_s,
                control_points_m=third.control_points_m,
                durations_s=third.durations_s,
            )
        ),
    )
    planner.inbox.feed("state", _state(third.t0_s + end + 1.0, xy=third.nodes[-1, :2]))
    planner.step(5.0)
    assert out[-1].plan_id == 3


@pytest.mark.parametrize("mode, plans", [("always", 2), ("never", 1)])
def test_planner_replan_on_state_always_and_never(bus, mode, plans) -> None:
    svc = _planner(bus, f"replan_on_state={mode}")
    out = _capture(svc)
    svc.inbox.feed("state", _state(0.0))
    svc.inbox.feed("obstacles", _obstacles(0))
    svc.step(1.0)
    tr = out[-1].trajectory()
    svc.inbox.feed("state", _state(1.2, xy=tr.evaluate(1.2) + 0.5))  # far off its path
    svc.step(2.0)
    assert svc.counters["plans.ok"] == plans
    svc.inbox.feed("obstacles", _obstacles(2, shift=0.05))  # a change plans in every mode
    svc.step(3.0)
    assert svc.counters["plans.ok"] == plans + 1


def test_planner_rejects_an_unknown_replan_mode(bus) -> None:
    from polyhop.config import ConfigError

    with pytest.raises(ConfigError, match="replan_on_state"):
        _planner(bus, "replan_on_state=true")


def test_mpc_solves_once_per_period_of_the_robot_clock(bus) -> None:
    """The loop runs on the wall clock; a robot slower than real time gets one solve per half
    period of its own clock, not one per wall tick (which took the CPU the lockstep sim needed
    to advance). A new obstacle set or a new path is solved for at once."""
    import dataclasses

    from polyhop.deploy.mpc_service import DriverReference

    svc = MpcService(
        MpcServiceConfig(tube_check=False, driver="mpc", graph_first=False, settle_s=0.0),
        ServiceContext(name="mpc", bus=bus, scenario=SCENARIO),
    )
    svc.configure()
    solves: list[float] = []

    class Counting:
        def update(self, now_s, state, path, obstacles):
            solves.append(now_s)
            return DriverReference("ok", path.trajectory())

    svc.driver = Counting()
    out = _capture(svc)
    svc.inbox.feed("obstacles", _obstacles(3))
    svc.inbox.feed("graph_path", encode(_path(10.0)))
    for k in range(20):  # 1 ms of robot clock per wall tick (real-time factor 0.1 at 100 Hz)
        svc.inbox.feed("state", _state(10.0 + 1e-3 * k))
        svc.step(0.0)
    assert solves == pytest.approx([10.0, 10.005, 10.010, 10.015])
    assert svc.counters["ticks.robot_clock_idle"] == 16 and len(out) == 4
    svc.inbox.feed("obstacles", _obstacles(4, shift=0.01))  # a new set: solved at once
    svc.inbox.feed("state", _state(10.0201))
    svc.step(0.0)
    assert len(solves) == 5
    svc.inbox.feed(
        "graph_path", encode(dataclasses.replace(_path(10.0), plan_id=8, obstacles_seq=4))
    )
    svc.inbox.feed("state", _state(10.0202))
    svc.step(0.0)
    assert len(solves) == 6 and out[-1].plan_id == 8


def test_control_service_acts_on_the_robots_flags(bus, tmp_path) -> None:
    """WATCHDOG: counted, degraded, and when it clears the controller holds where the robot is
    (the reference ran on while the motors were off); REJECTED on more than 50 states in a row:
    health error naming the likely causes. A missing link key is a configuration error."""
    from polyhop.config import ConfigError
    from polyhop.control.link import UdpLinkConfig
    from polyhop.control.protocol import write_key
    from polyhop.control.reference import HoldReference, TrajectoryReference
    from polyhop.control.state import RobotState, StateFlag
    from polyhop.deploy.control_service import ControlService, ControlServiceConfig
    from polyhop.planning.trajectory import BezierTrajectory

    ctx = ServiceContext(name="control", bus=bus)
    svc = ControlService(ControlServiceConfig(link=UdpLinkConfig(bind_port=0)), ctx)
    with pytest.raises(ConfigError, match="link.key_file is not set"):
        svc.configure()
    write_key(tmp_path / "k")
    svc = ControlService(
        ControlServiceConfig(link=UdpLinkConfig(bind_port=0, key_file=tmp_path / "k")), ctx
    )
    svc.configure()
    try:
        traj = BezierTrajectory.from_states(np.array([[0, 0, 0, 0], [1, 0, 0, 0.0]]), 5.0)
        svc.controller.reference = TrajectoryReference(traj)
        wd = RobotState(pos_m=[0.3, 0.1, 0.45], flags=int(StateFlag.WATCHDOG))
        for k in range(3):
            svc._robot_flags(wd, 1.0 + k * 1e-3)
        svc._update_health(True, "ok")
        assert svc.counters["robot_watchdog_events"] == 1
        assert svc.counters["robot_watchdog_ticks"] == 3 and svc.health == "degraded"
        assert isinstance(svc.controller.reference, TrajectoryReference)  # still tracked
        svc._robot_flags(RobotState(pos_m=[0.3, 0.1, 0.45]), 1.01)  # the commands get through
        ref = svc.controller.reference
        assert isinstance(ref, HoldReference)
        np.testing.assert_allclose(ref.sample(2.0).pos_m, [0.3, 0.1])
        rej = RobotState(pos_m=[0.3, 0.1, 0.45], flags=int(StateFlag.REJECTED))
        for k in range(50):
            svc._robot_flags(rej, 2.0 + k * 1e-3)
        svc._update_health(True, "ok")
        assert svc.health == "degraded"  # 50 in a row (and holding): not yet an error ...
        svc._robot_flags(rej, 2.1)
        svc._update_health(True, "ok")
        assert svc.health == "error" and "another link key" in svc.last_error
        svc._robot_flags(RobotState(pos_m=[0.3, 0.1, 0.45]), 2.2)
        assert svc._rejected_run == 0 and svc.counters["robot_rejected"] == 51
    finally:
        svc.link.close()
