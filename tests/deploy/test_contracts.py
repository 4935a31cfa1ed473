"""Contract tests of the stack's services: messages in, messages out, over the memory bus.

Each service is built as ``polyhop service NAME`` builds it (its config, a
:class:`~polyhop.deploy.service.ServiceContext`), but its bus is a
:class:`~polyhop.deploy.memory_bus.MemoryBus`: the real bus code (typed publishers, the wire
format, the inbox) over an in-memory network, so every input is encoded, delivered and decoded
as on zenoh, and every output is read back from the bytes the service put. A test plays the
other processes with a bus of its own (``tool``), drives ``step`` with explicit times and
judges what was published with checks of its own: Bernstein sampling written here (not
``planning.trajectory``), shapely's distances to the obstacles, the limits of the scenario.
Nothing here calls a service's private methods; the services' inputs stay fresh by raising
their timeouts (wall clock) where a loaded machine could otherwise make them stale.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest
import shapely

from polyhop.config import load_config
from polyhop.deploy.memory_bus import MemoryBus, MemoryNetwork
from polyhop.deploy.messages import (
    Camera,
    Goal,
    GraphPath,
    Obstacles,
    Reference,
    State,
    Status,
    decode,
)
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import Runner, RunnerConfig, ServiceContext
from polyhop.planning.limits import resolve_limits
from polyhop.planning.scenario import load_scenario
from polyhop.robot import load_robot

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"
SC = load_scenario(SCENARIO)
POLYS = [np.asarray(p, dtype=float) for p in SC.obstacles]
LIMITS = resolve_limits(load_robot(), SC)
RUN = 0x5EED_0000_0000_0001
STALE_NEVER = "60"  # seconds: inputs never go stale by the wall clock within a test


# ----------------------------------------------------------------- independent curve checks


def _bernstein(n: int, s: np.ndarray) -> np.ndarray:
    """``(len(s), n + 1)`` Bernstein basis of degree ``n``."""
    i = np.arange(n + 1)
    c = np.array([math.comb(n, k) for k in i], dtype=float)
    return c * s[:, None] ** i * (1.0 - s[:, None]) ** (n - i)


def _evaluate(cp: np.ndarray, du: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Position, velocity, acceleration ``(len(t), 2)`` of the Bézier chain at chain times
    ``t`` (clipped to the chain; each sample from the segment it falls in)."""
    cp, du = np.asarray(cp, float), np.asarray(du, float)
    ends = np.cumsum(du)
    t = np.clip(np.asarray(t, float), 0.0, ends[-1])
    k = np.minimum(np.searchsorted(ends, t, side="right"), len(du) - 1)
    s = (t - (ends[k] - du[k])) / du[k]
    p = cp.shape[1] - 1
    pos, vel, acc = (np.zeros((len(t), 2)) for _ in range(3))
    for j in np.unique(k):
        m = k == j
        c, T = cp[j], du[j]
        pos[m] = _bernstein(p, s[m]) @ c
        d1 = p * np.diff(c, axis=0) / T
        vel[m] = _bernstein(p - 1, s[m]) @ d1
        if p >= 2:
            acc[m] = _bernstein(p - 2, s[m]) @ ((p - 1) * np.diff(d1, axis=0) / T)
    return pos, vel, acc


def _assert_valid_curve(cp, du, polygons, *, t_from: float = 0.0, per_segment: int = 60) -> None:
    """A chain the robot may be given: finite, C¹ at every junction, within the scenario's
    vmax/amax per axis and its workspace, and never closer than the margin to an obstacle
    (from chain time ``t_from`` on)."""
    cp, du = np.asarray(cp, float), np.asarray(du, float)
    assert cp.ndim == 3 and cp.shape[0] == du.shape[0] >= 1 and cp.shape[2] == 2
    assert np.all(np.isfinite(cp)) and np.all(du > 0)
    p = cp.shape[1] - 1
    np.testing.assert_allclose(cp[1:, 0], cp[:-1, -1], atol=1e-9)  # C0
    v_end = p * (cp[:-1, -1] - cp[:-1, -2]) / du[:-1, None]
    v_start = p * (cp[1:, 1] - cp[1:, 0]) / du[1:, None]
    np.testing.assert_allclose(v_start, v_end, atol=1e-6)  # C1
    total = float(du.sum())
    t = np.linspace(min(t_from, total), total, per_segment * len(du))
    pos, vel, acc = _evaluate(cp, du, t)
    tol = 1e-6
    assert np.abs(vel).max() <= LIMITS.vmax_mps + tol, np.abs(vel).max()
    assert np.abs(acc).max() <= LIMITS.amax_mps2 + tol, np.abs(acc).max()
    x0, y0, x1, y1 = SC.workspace
    assert np.all((pos[:, 0] >= x0) & (pos[:, 0] <= x1) & (pos[:, 1] >= y0) & (pos[:, 1] <= y1))
    pts = shapely.points(pos)
    for i, poly in enumerate(polygons):
        d = shapely.distance(pts, shapely.Polygon(poly)).min()
        assert d >= LIMITS.margin_m - tol, f"obstacle {i} at {d:.4f} m < margin {LIMITS.margin_m}"


def _clearance(cp, du, polygons) -> float:
    pos, _, _ = _evaluate(cp, du, np.linspace(0.0, float(np.sum(du)), 400))
    pts = shapely.points(pos)
    return min(float(shapely.distance(pts, shapely.Polygon(p)).min()) for p in polygons)


def _square(center, half: float = 0.1) -> np.ndarray:
    x, y = center
    return np.array(
        [[x - half, y - half], [x + half, y - half], [x + half, y + half], [x - half, y + half]]
    )


# ------------------------------------------------------------------------------ the harness


class Tool:
    """The processes around a service: publishers of its inputs, recorders of its outputs."""

    def __init__(self, net: MemoryNetwork) -> None:
        self.bus = net.bus("tool", run_id=RUN)
        self._pubs: dict = {}

    def put(self, msg, sub=None):
        """Publish ``msg`` with a proper header (seq, stamp, run) and return what was sent."""
        kind = type(msg)
        pub = self._pubs.get((kind, sub))
        if pub is None:
            pub = self._pubs[(kind, sub)] = self.bus.publisher(kind, sub)
        import dataclasses

        sent = dataclasses.replace(msg, header=pub.header())
        pub.put(sent)
        return sent

    def record(self, kind, sub=None):
        return self.bus.record(kind, sub)


@pytest.fixture
def net() -> MemoryNetwork:
    return MemoryNetwork()


@pytest.fixture
def tool(net) -> Tool:
    return Tool(net)


def _ctx(net: MemoryNetwork, name: str, **kw) -> ServiceContext:
    return ServiceContext(name=name, bus=MemoryBus(net, name, run_id=RUN).open(), **kw)


def _obstacles(polygons=POLYS, t_s: float = -1.0) -> Obstacles:
    return Obstacles.from_polygons(list(polygons), source="test", t_s=t_s)


def _state(t_s: float, xy=(0.5, 1.25), v=(0.0, 0.0), z: float = 0.4) -> State:
    return State(t_s=t_s, reduced=[*xy, *v], pos_m=[*xy, z], vel_mps=[*v, 0.0])


# ------------------------------------------------------------------------------ planner


def _planner(net, *overrides):
    from polyhop.deploy.planner_service import PlannerService, PlannerServiceConfig

    cfg = load_config(
        PlannerServiceConfig,
        REPO_ROOT / "configs/services/planner-small.yaml",
        overrides=[
            f"state_timeout_s={STALE_NEVER}",
            f"obstacles_timeout_s={STALE_NEVER}",
            f"reference_timeout_s={STALE_NEVER}",
            *overrides,
        ],
    )
    svc = PlannerService(cfg, _ctx(net, "planner", scenario=SCENARIO))
    svc.configure()
    return svc


def test_planner_contract_answers_obstacles_state_and_goals(net, tool) -> None:
    """stale_input until it has a state and obstacles; then a valid, collision-free path from
    the state to the scenario's goal, carrying the obstacle message's provenance; a moved
    obstacle gives a new path clear of it; a goal inside an obstacle is rejected (the goal is
    kept), a free one is planned to."""
    planner = _planner(net)
    paths = tool.record(GraphPath)

    planner.step(0.0)
    (gp,) = paths.messages(GraphPath)
    assert gp.status == "stale_input" and "state and obstacles" in gp.message
    assert gp.header.run_id == RUN and gp.goal_id == -1
    np.testing.assert_array_equal(gp.goal_m, SC.goal)

    # a state of another run is not this stack's robot: still waiting
    other = MemoryBus(net, "intruder", run_id=RUN + 1).open().publisher(State)
    other.put(State(header=other.header(), t_s=0.0, reduced=[0.5, 1.25, 0, 0]))
    obs = tool.put(_obstacles())
    assert planner.wake.is_set()  # an obstacle change is urgent (Service.WAKE_ON_INPUT)
    planner.step(0.01)
    assert paths.messages(GraphPath)[-1].status == "stale_input"
    assert "state" in paths.messages(GraphPath)[-1].message
    assert _heartbeat(planner).counters["dropped.foreign_run"] == 1

    st = tool.put(_state(10.0))
    planner.step(0.02)
    gp = paths.messages(GraphPath)[-1]
    assert gp.ok, gp.message
    assert gp.t0_s == st.t_s and gp.goal_accepted
    assert (gp.obstacles_seq, gp.obstacles_stamp_ns) == (obs.header.seq, obs.header.stamp_ns)
    assert gp.header.seq == 2 and gp.plan_id >= 1
    np.testing.assert_allclose(gp.nodes[0], [0.5, 1.25, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(gp.nodes[-1], SC.goal, atol=1e-9)
    np.testing.assert_allclose(gp.control_points_m[-1, -1], SC.goal[:2], atol=1e-9)
    assert len(gp.nodes) == len(gp.durations_s) + 1
    _assert_valid_curve(gp.control_points_m, gp.durations_s, POLYS)
    first = gp

    # an obstacle dropped onto that path (not near the start or the goal)
    pos, _, _ = _evaluate(
        first.control_points_m, first.durations_s, [0.55 * first.durations_s.sum()]
    )
    moved = [*POLYS, _square(pos[0])]
    assert _clearance(first.control_points_m, first.durations_s, moved) < LIMITS.margin_m
    obs2 = tool.put(_obstacles(moved))
    assert planner.wake.is_set()
    planner.step(0.03)
    gp = paths.messages(GraphPath)[-1]
    assert gp.ok and gp.plan_id > first.plan_id, gp.message
    assert gp.obstacles_seq == obs2.header.seq
    _assert_valid_curve(gp.control_points_m, gp.durations_s, moved)

    # a goal inside an obstacle: rejected at once, the scenario's goal kept
    tool.put(Goal(pos_m=POLYS[0].mean(axis=0), goal_id=41))
    planner.step(0.04)
    bad = paths.messages(GraphPath)[-1]
    assert bad.goal_id == 41 and not bad.goal_accepted
    assert bad.status == "goal_in_collision", bad.status
    assert "rejected" in bad.message
    # a free goal: planned to, with its id
    n = len(paths)
    tool.put(Goal(pos_m=[2.2, 0.75], goal_id=42))
    planner.step(0.05)
    answers = paths.messages(GraphPath)[n:]
    assert answers, "no answer to a new goal"
    gp = answers[-1]
    assert gp.ok and gp.goal_accepted and gp.goal_id == 42, gp.message
    np.testing.assert_allclose(gp.nodes[-1], [2.2, 0.75, 0.0, 0.0], atol=1e-9)
    _assert_valid_curve(gp.control_points_m, gp.durations_s, moved)


def test_planner_contract_republishes_for_late_joiners(net, tool) -> None:
    """Nothing new: the current answer again after republish_s (same plan, new header)."""
    planner = _planner(net, "republish_s=0.5")
    paths = tool.record(GraphPath)
    tool.put(_obstacles())
    tool.put(_state(10.0))
    planner.step(1.0)
    planner.step(1.2)  # nothing changed, too soon
    assert len(paths) == 1
    planner.step(1.6)
    a, b = paths.messages(GraphPath)
    assert b.ok and b.plan_id == a.plan_id and b.header.seq == a.header.seq + 1
    np.testing.assert_array_equal(b.control_points_m, a.control_points_m)


# ---------------------------------------------------------------------------------- mpc


def _hermite(states: np.ndarray, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Bézier segments through ``(K + 1, 4)`` states, ``duration_s`` each."""
    a, b = states[:-1], states[1:]
    T = duration_s
    cp = np.stack([a[:, :2], a[:, :2] + a[:, 2:] * T / 3, b[:, :2] - b[:, 2:] * T / 3, b[:, :2]], 1)
    return cp, np.full(len(a), T)


PATH_STATES = np.array([[0.5, 1.25, 0, 0], [0.8, 1.25, 0.3, 0], [1.1, 1.25, 0, 0]], dtype=float)


def _graph_path(t0_s: float, plan_id: int = 7, obstacles_seq: int = 0) -> GraphPath:
    cp, du = _hermite(PATH_STATES, 1.5)
    return GraphPath(
        plan_id=plan_id,
        status="ok",
        nodes=PATH_STATES,
        control_points_m=cp,
        durations_s=du,
        t0_s=t0_s,
        obstacles_seq=obstacles_seq,
        obstacles_stamp_ns=12345,
        goal_m=PATH_STATES[-1],
    )


def _mpc(net, **over):
    from polyhop.deploy.mpc_service import MpcService, MpcServiceConfig

    cfg = load_config(
        MpcServiceConfig,
        REPO_ROOT / "configs/services/mpc.yaml",
        overrides=[
            f"state_timeout_s={STALE_NEVER}",
            f"obstacles_timeout_s={STALE_NEVER}",
            "settle_s=0.0",
            *(f"{k}={v}" for k, v in over.items()),
        ],
    )
    svc = MpcService(cfg, _ctx(net, "mpc", scenario=SCENARIO))
    svc.configure()
    return svc


def _assert_reference(ref: Reference, now_s: float, polygons, expiry_s: float = 0.5) -> None:
    """A reference control may follow: certified, covering ``now``, expiring after its state,
    and valid from ``now`` on (what certification covers)."""
    assert ref.certified, (ref.status, ref.message)
    assert ref.t0_s <= now_s + 1e-9
    assert ref.expires_s == pytest.approx(now_s + expiry_s)
    _assert_valid_curve(ref.control_points_m, ref.durations_s, polygons, t_from=now_s - ref.t0_s)


def test_mpc_contract_holds_then_publishes_certified_references(net, tool) -> None:
    mpc = _mpc(net)
    refs = tool.record(Reference)
    mpc.step(0.0)
    assert len(refs) == 0  # no state: nothing to anchor the robot clock on

    tool.put(_state(10.0))
    mpc.step(0.01)
    hold = refs.messages(Reference)[-1]
    # nothing to certify against yet: a hold, and it says it is not certified
    assert hold.status == "hold" and not hold.certified and hold.plan_id == -1
    pos, vel, _ = _evaluate(hold.control_points_m, hold.durations_s, [0.0, 1.0])
    np.testing.assert_allclose(pos, [[0.5, 1.25]] * 2, atol=1e-9)

    obs = tool.put(_obstacles())
    tool.put(_state(10.01))
    mpc.step(0.02)
    assert refs.messages(Reference)[-1].status == "hold" and refs.messages(Reference)[-1].certified

    n = len(refs)
    gp = tool.put(_graph_path(10.0, obstacles_seq=obs.header.seq))
    # graph_first: the new path goes out on arrival, before any step
    assert len(refs) == n + 1
    first = refs.messages(Reference)[-1]
    assert first.plan_id == 7 and first.status in ("ok", "fallback")
    assert first.graph_stamp_ns == gp.header.stamp_ns and first.obstacles_stamp_ns == 12345
    _assert_reference(first, 10.01, POLYS)

    t = 10.01
    for i in range(10):  # the robot follows the path exactly
        t = round(t + 0.01, 6)
        pos, vel, _ = _evaluate(gp.control_points_m, gp.durations_s, [t - 10.0])
        tool.put(_state(t, xy=pos[0], v=vel[0]))
        mpc.step(0.03 + 0.01 * i)
        ref = refs.messages(Reference)[-1]
        assert ref.status in ("ok", "fallback") and ref.plan_id == 7, ref.message
        assert ref.header.run_id == RUN
        _assert_reference(ref, t, POLYS)
    assert {r.status for r in refs.messages(Reference)[n:]} & {"ok"}, "the MPC never refined"


def test_mpc_contract_stops_short_of_an_obstacle_dropped_on_the_reference(net, tool) -> None:
    mpc = _mpc(net)
    refs = tool.record(Reference)
    tool.put(_obstacles())
    tool.put(_state(10.0))
    tool.put(_graph_path(10.0))
    mpc.step(0.0)
    assert refs.messages(Reference)[-1].status in ("ok", "fallback")

    blocked = [*POLYS, _square((1.0, 1.25), 0.05)]  # on the path, 0.3 m ahead of x(0.5 s)
    tool.put(_obstacles(blocked))
    pos, vel, _ = _evaluate(*_hermite(PATH_STATES, 1.5), [0.5])
    tool.put(_state(10.5, xy=pos[0], v=vel[0]))
    mpc.step(0.5)
    ref = refs.messages(Reference)[-1]
    assert ref.status == "stop", (ref.status, ref.message)
    _assert_reference(ref, 10.5, blocked)
    end_pos, end_vel, _ = _evaluate(ref.control_points_m, ref.durations_s, [ref.durations_s.sum()])
    np.testing.assert_allclose(end_vel[0], [0.0, 0.0], atol=1e-9)  # it ends at rest
    assert end_pos[0, 0] < 1.0 - 0.05 - LIMITS.margin_m + 1e-6


def test_planner_and_mpc_contract_on_one_network(net, tool) -> None:
    """The planner's paths are the MPC's input and the MPC's references the planner's
    (stitching): a path from the planner becomes a certified reference at once (graph_first);
    a replan stitched onto that reference starts on it at the state's time; the MPC defers such
    a continuation (same obstacles and goal: ``path_refresh_s`` null) and keeps refining the
    path it follows."""
    planner = _planner(net, "replan_on_state=always")
    mpc = _mpc(net)
    paths, refs = tool.record(GraphPath), tool.record(Reference)
    tool.put(_obstacles())
    tool.put(_state(10.0))
    planner.step(0.0)
    (gp,) = paths.messages(GraphPath)
    assert gp.ok, gp.message
    (first,) = refs.messages(Reference)  # published on arrival of the path
    assert first.plan_id == gp.plan_id and first.graph_stamp_ns == gp.header.stamp_ns
    _assert_reference(first, 10.0, POLYS)

    t = 10.0
    for k in range(1, 31):  # the robot on its reference; the MPC at 100 Hz, the planner at 10
        t = round(10.0 + 0.01 * k, 6)
        ref = refs.messages(Reference)[-1]
        pos, vel, _ = _evaluate(ref.control_points_m, ref.durations_s, [t - ref.t0_s])
        tool.put(_state(t, xy=pos[0], v=vel[0]))
        mpc.step(t)
        _assert_reference(refs.messages(Reference)[-1], t, POLYS)
        if k % 10 == 0:
            n, n_refs, followed = len(paths), len(refs), refs.messages(Reference)[-1]
            planner.step(0.011 * k)  # its own clock: > 1 / rate_hz since its last plan
            assert len(paths) == n + 1
            assert len(refs) == n_refs  # a continuation: deferred, nothing published for it
            new = paths.messages(GraphPath)[-1]
            assert new.ok and new.plan_id > gp.plan_id and new.t0_s == t, new.message
            # it starts on what control tracks: the newest reference at the state's time
            at, v_at, _ = _evaluate(
                followed.control_points_m, followed.durations_s, [t - followed.t0_s]
            )
            np.testing.assert_allclose(new.nodes[0, :2], at[0], atol=1e-6)
            np.testing.assert_allclose(new.nodes[0, 2:], v_at[0], atol=1e-6)
            _assert_valid_curve(new.control_points_m, new.durations_s, POLYS)
    assert {r.plan_id for r in refs.messages(Reference)} == {gp.plan_id}  # continuations deferred
    assert _heartbeat(mpc).counters["graph_path.deferred"] == 3


# ------------------------------------------------------------------------------ control


def _control(net, link, **over):
    from polyhop.deploy.control_service import ControlService, ControlServiceConfig

    cfg = ControlServiceConfig(link=link, record=False, **over)
    svc = ControlService(cfg, _ctx(net, "control"))
    svc.configure()
    return svc


def _heartbeat(svc) -> Status:
    """The heartbeat the runner would publish for ``svc`` now (its counters and health)."""
    return Runner(svc, RunnerConfig(rate_hz=svc.rate_hz)).status()


def _robot_state(seq: int, t: float, xy=(0.5, 1.25), v=(0.0, 0.0)):
    from polyhop.control.state import RobotState

    return RobotState(
        seq=seq,
        stamp_s=t,
        pos_m=[*xy, 0.42],
        quat_wxyz=[1.0, 0.0, 0.0, 0.0],
        vel_mps=[*v, 0.0],
        wheel_speed_radps=[1.0, -2.0, 3.0],
        foot_compression_m=0.01,
        foot_velocity_mps=-0.2,
        contact=True,
    )


def test_control_contract_publishes_link_states_and_sends_commands(net, tool) -> None:
    """Fake robot link: each state pushed becomes a State on the bus (field for field) and a
    command to the robot stamped with its time; a reference is refused before any obstacle
    set, accepted after; a severed link is published as link_ok false, with safe commands."""
    from polyhop.control.link import FakeLinkConfig
    from polyhop.control.state import Mode

    ctl = _control(net, FakeLinkConfig(watchdog_s=0.05), state_hz=1e6)  # a State every tick
    states = tool.record(State)
    link = ctl.link
    for i in range(1, 6):
        link.push(_robot_state(i, 0.001 * i))
        ctl.step(0.0)
    got = states.messages(State)
    assert len(got) == 5
    s = got[-1]
    assert s.t_s == pytest.approx(0.005) and s.link_ok and s.in_contact
    np.testing.assert_allclose(s.reduced, [0.5, 1.25, 0.0, 0.0])
    np.testing.assert_allclose(s.pos_m, [0.5, 1.25, 0.42])
    np.testing.assert_allclose(s.joint_pos, [0.01])
    np.testing.assert_allclose(s.joint_vel, [-0.2, 1.0, -2.0, 3.0])
    assert [m.header.seq for m in got] == list(range(5)) and s.header.run_id == RUN
    cmds = link.sent
    assert len(cmds) == 5 and [c.stamp_s for c in cmds] == pytest.approx(
        [0.001 * i for i in range(1, 6)]
    )
    assert all(c.mode == Mode.RUN and c.finite() for c in cmds)
    assert len({c.seq for c in cmds}) == 5

    ref = Reference(
        plan_id=3,
        status="ok",
        t0_s=0.0,
        control_points_m=_hermite(PATH_STATES, 1.5)[0],
        durations_s=_hermite(PATH_STATES, 1.5)[1],
    )
    tool.put(ref)
    link.push(_robot_state(6, 0.006))
    ctl.step(0.0)
    hb = _heartbeat(ctl)
    assert hb.counters.get("references", 0) == 0  # no obstacles of its own yet: refused
    assert sum(v for k, v in hb.counters.items() if k.startswith("reference_rejected")) == 1
    tool.put(_obstacles())
    tool.put(ref)
    link.push(_robot_state(7, 0.007))
    ctl.step(0.0)
    hb = _heartbeat(ctl)
    assert hb.counters["references"] == 1 and hb.counters["received.reference"] == 2
    assert ctl.health == "ok" and hb.service == "control"

    # not renewed within reference_timeout_s (robot clock): control brakes along it
    link.push(_robot_state(8, 0.007 + 1.0 + 0.002))
    ctl.step(0.0)
    assert _heartbeat(ctl).counters["brakes.expired"] == 1
    assert ctl.health == "degraded" and "expired" in ctl.last_error

    link.sever()
    deadline = _deadline(5.0)
    while states.messages(State)[-1].link_ok:
        assert not deadline(), "the severed link was never published as down"
        ctl.step(0.0)
    assert states.messages(State)[-1].t_s == pytest.approx(1.009)  # the last state heard
    assert link.sent[-1].mode == Mode.SAFE
    assert ctl.health == "degraded"


def _next_state(link, last, timeout_s: float = 5.0):
    """The next state (a new seq) the link takes in, waiting on its socket (bounded)."""
    deadline = _deadline(timeout_s)
    while True:
        link.wait(0.05)
        s = link.read_state()
        if s is not None and s.seq != last.seq:
            return s
        assert not deadline(), "no new state from the sim"


def _deadline(seconds: float):
    end = time.monotonic() + seconds
    return lambda: time.monotonic() > end


def test_control_contract_tracks_a_reference_in_the_lockstep_sim(net, tool) -> None:
    """The MuJoCo link in lockstep (1 ms of simulated time per tick): the robot hops in place
    until a reference arrives, then follows it; what control publishes is where it goes."""
    from polyhop.control.link import MujocoLinkConfig
    from polyhop.control.monitor import MonitorConfig

    monitor = MonitorConfig(obstacles_timeout_s=float(STALE_NEVER))
    # one reference for the whole run (the MPC would renew it every 10 ms)
    ctl = _control(
        net,
        MujocoLinkConfig(scenario=SCENARIO),
        monitor=monitor,
        reference_timeout_s=10.0,
        state_hz=1e6,  # a State every tick (1 ms of robot clock)
    )
    states = tool.record(State)
    tool.put(_obstacles())
    for _ in range(300):
        ctl.step(0.0)
    s0 = states.messages(State)[-1]
    assert s0.t_s == pytest.approx(0.299) and s0.link_ok
    np.testing.assert_allclose(s0.reduced[:2], [0.5, 1.25], atol=0.03)  # in place
    t0 = s0.t_s
    cp, du = _hermite(PATH_STATES, 1.5)
    tool.put(Reference(plan_id=1, status="ok", t0_s=t0, control_points_m=cp, durations_s=du))
    for _ in range(3300):  # 3 s of reference, then 0.3 s to settle
        ctl.step(0.0)
    # every 10th state and the last (decoding all 3600 would cost more than the run)
    got = [decode(State, p) for _, p in states.samples[::10] + states.samples[-1:]]
    end = got[-1]
    assert end.t_s == pytest.approx(3.599) and len(states) == 3600
    assert _heartbeat(ctl).counters["references"] == 1
    assert ctl.health == "ok", ctl.last_error
    np.testing.assert_allclose(end.reduced[:2], [1.1, 1.25], atol=0.035)  # half a tube
    # on the way, within the robot's tube (position, per axis) of the reference
    tube = load_robot().tube.position_m
    on = [m for m in got if t0 + 0.3 <= m.t_s]
    want, _, _ = _evaluate(cp, du, np.array([m.t_s - t0 for m in on]))
    err = np.abs(np.array([m.reduced[:2] for m in on]) - want).max()
    assert err <= tube, err


# ---------------------------------------------------------------------------------- sim


@pytest.fixture
def link_key(tmp_path) -> Path:
    from polyhop.control.protocol import write_key

    path = tmp_path / "link.key"
    write_key(path)
    return path


def _sim(net, link_key, run_dir=None, **over):
    from polyhop.deploy.sim_service import RobotEndConfig, SimService, SimServiceConfig
    from tests.deploy.conftest import free_ports

    robot_port, controller_port = free_ports(2, kind=__import__("socket").SOCK_DGRAM)
    cfg = SimServiceConfig(
        link=RobotEndConfig(
            robot_port=robot_port, controller_port=controller_port, key_file=link_key
        ),
        **over,
    )
    svc = SimService(cfg, _ctx(net, "sim", scenario=SCENARIO, run_dir=run_dir))
    svc.configure()
    return svc, cfg


def test_sim_contract_publishes_ground_truth_and_camera(net, tool, link_key, tmp_path) -> None:
    """Its obstacles (with a scripted move applied) and overhead camera frames, as configured."""
    from polyhop.deploy.sim_service import MoveSpec

    obstacles, frames = tool.record(Obstacles), tool.record(Camera)
    sim, _ = _sim(
        net,
        link_key,
        run_dir=tmp_path,
        camera_hz=1000.0,
        camera_format="rgb8",
        moves=(MoveSpec(t_s=0.0, index=3, xy_m=(2.2, 0.75)),),
    )
    try:
        sim.step(0.0)
        (ob,) = obstacles.messages(Obstacles)
        assert ob.source == "sim_truth" and ob.t_s == 0.0 and ob.header.run_id == RUN
        polys = ob.polygons
        assert len(polys) == len(POLYS)
        np.testing.assert_allclose(polys[3].mean(axis=0), [2.2, 0.75], atol=1e-6)
        for i in (0, 1, 2, 4):  # the others where the scenario has them
            diff = shapely.Polygon(polys[i]).symmetric_difference(shapely.Polygon(POLYS[i]))
            assert diff.area < 1e-9, i
        (cam,) = frames.messages(Camera)
        robot = load_robot()
        assert cam.format == "rgb8" and cam.t_s == 0.0
        assert (cam.width, cam.height) == (robot.sim.camera_width_px, robot.sim.camera_height_px)
        img = cam.image()
        assert img.shape == (cam.height, cam.width, 3) and img.std() > 1.0  # a picture, not a fill
    finally:
        sim.shutdown()
    log = (tmp_path / "obstacles.jsonl").read_text().splitlines()
    assert len(log) >= 2 and '"move 3"' in log[1]


def test_sim_contract_replay_config_publishes_nothing_and_takes_the_planners_goal(
    net, tool, link_key
) -> None:
    obstacles, frames = tool.record(Obstacles), tool.record(Camera)
    sim, _ = _sim(net, link_key, publish_obstacles=False)
    try:
        gp = _graph_path(0.0, plan_id=2)
        import dataclasses

        tool.put(dataclasses.replace(gp, goal_id=9, goal_m=[2.2, 0.75, 0.0, 0.0]))
        for _ in range(3):
            sim.step(0.0)
        assert len(obstacles) == 0 and len(frames) == 0
        hb = _heartbeat(sim)
        assert (hb.metrics["goal_x"], hb.metrics["goal_y"]) == (2.2, 0.75)
        assert hb.metrics["goal_reached"] == 0.0 and hb.metrics["sim_time_s"] == 0.0  # waiting
    finally:
        sim.shutdown()


def test_sim_contract_robot_end_in_lockstep_over_udp(net, link_key) -> None:
    """The robot end of the link: a state per tick to the controller's port; physics waits for
    the first command, then advances one step per command computed from the state before."""
    from polyhop.control.link import UdpLinkConfig, make_link
    from polyhop.control.state import Mode, RobotCommand, StateFlag

    sim, cfg = _sim(net, link_key, watchdog_s=0.5)
    link = make_link(
        UdpLinkConfig(
            robot_port=cfg.link.robot_port,
            bind_port=cfg.link.controller_port,
            key_file=link_key,
            watchdog_s=0.5,
        ),
        load_robot(),
    ).open()
    try:
        sim.step(time.monotonic())
        assert _heartbeat(sim).metrics["sim_time_s"] == 0.0
        # the handshake: the link answers the first state with a SAFE command, after which
        # the sim's states answer its session
        deadline = _deadline(5.0)
        while (s := link.read_state()) is None:
            assert not deadline(), "no state from the sim"
            link.wait(0.05)
            sim.step(time.monotonic())
        assert s.stamp_s == 0.0 and StateFlag(s.flags) & StateFlag.WAITING
        np.testing.assert_allclose(s.pos_m[:2], [0.5, 1.25], atol=1e-9)
        for i in range(3):  # SAFE commands leave the robot on its stand: no physics
            link.send_command(RobotCommand.safe(seq=i + 1, stamp_s=s.stamp_s))
            sim.step(time.monotonic())
            s = _next_state(link, s)
        assert s.stamp_s == 0.0 and StateFlag(s.flags) & StateFlag.WAITING
        stamps = []
        for i in range(20):  # RUN commands: one physics step each, computed from the last state
            link.send_command(RobotCommand(seq=10 + i, stamp_s=s.stamp_s, mode=Mode.RUN))
            sim.step(time.monotonic())  # lockstep: waits (bounded) for that command
            s = _next_state(link, s)
            stamps.append(s.stamp_s)
        np.testing.assert_allclose(stamps, 0.001 * np.arange(1, 21), atol=1e-9)
        assert not StateFlag(s.flags) & StateFlag.WAITING
        hb = _heartbeat(sim)
        assert hb.metrics["sim_time_s"] == pytest.approx(stamps[-1])
        assert hb.counters.get("lockstep_timeouts", 0) == 0
    finally:
        link.close()
        sim.shutdown()


# ---------------------------------------------------------------------------------- viz


def test_viz_contract_records_what_it_receives(net, tool, tmp_path) -> None:
    from rerun.chunk import RrdReader

    from polyhop.deploy.viz_service import VizService, VizServiceConfig

    # every message decoded (input_sampling off: a burst of states in one millisecond would be
    # sampled to one; the sampling has its own test in tests/deploy/test_viz.py)
    viz = VizService(
        VizServiceConfig(timeout_s=60.0, input_sampling=False), _ctx(net, "viz", run_dir=tmp_path)
    )
    viz.configure()
    try:
        tool.put(_obstacles())
        tool.put(Goal(pos_m=[3.0, 1.25], goal_id=1))
        tool.put(_graph_path(0.0))
        cp, du = _hermite(PATH_STATES, 1.5)
        tool.put(Reference(status="ok", t0_s=0.0, control_points_m=cp, durations_s=du))
        tool.put(
            Status(service="planner", health="ok", rate_hz=9.5, metrics={"latency_ms_p50": 12.0}),
            "planner",
        )
        for i in range(3):
            tool.put(_state(0.1 * i, xy=(0.5 + 0.01 * i, 1.25)))
            viz.step(1.0 + i)
    finally:
        viz.shutdown()
    path = tmp_path / "recording.rrd"
    assert path.is_file() and path.stat().st_size > 0
    chunks = RrdReader(path).stream().to_chunks()
    entities = {str(c.entity_path) for c in chunks}
    for e in (
        "/world/robot",
        "/world/obstacles",
        "/world/goal",
        "/world/graph_path",
        "/world/reference",
        "/rates/planner",
        "/latency/planner/latency_ms_p50",
        "/robot/vx",
    ):
        assert e in entities, (e, sorted(entities))
    rows = sum(c.num_rows for c in chunks if str(c.entity_path) == "/world/robot")
    assert rows == 3
