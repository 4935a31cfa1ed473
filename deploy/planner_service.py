"""``polyhop service planner``: the fixed Bézier graph, cut and searched on every new input.

Inputs (latest value): ``obstacles`` (perception or the sim's ground truth), ``state`` (control),
``goal`` (user / launcher; the scenario's or the site config's goal until one arrives; a site
without a goal: ``no_goal`` answers until the first), ``reference`` (mpc: what control tracks,
for stitching). Output: ``graph_path``. The workspace is the scenario's (sim, replay) or the
site config's (hardware, ``--site``).

It replans when something changed: an obstacle set whose content differs from the previous one,
or a new goal, wakes the loop at once (urgent: this dominates the obstacle-change → reference
latency); a new state replans at most at ``rate_hz``. Identical obstacle sets (perception and the
sim republish at their own rate) cost nothing: the same :class:`ObstacleSet` is kept, so a
state-driven replan does no cut at all, and a changed set costs only the incremental cut
(:mod:`polyhop.planning.cut_incremental`). Whether the set changed is decided in ``step`` from
the message it actually plans with (the zenoh thread only wakes the loop), so a change that
arrives during a replan is never marked as planned. Each path carries the seq and stamp of the
obstacle message that first carried the planned content, for the latency figure measured at
control.

The start is the tracked reference (the MPC's newest, else this planner's previous path) at the
state's time while the robot is inside its tube around it (``|e_p|∞ <= tube.position_m`` of the
robot config; stitching: a velocity error alone is the tracker's to correct, see
:func:`polyhop.planning.safety.resync_needed`), else the measured reduced state (a resync,
counted); it is clamped into the plannable box and its
velocity clipped to ``start_vmax_fraction`` of the reference limit (the graph's temporary start
node must satisfy the polytope). Failures are published as statuses (``no_path``,
``start_in_collision``, ``stale_input``, …); the MPC keeps the last good path.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import math
import time
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from polyhop.config import ConfigError, load_config
from polyhop.deploy.messages import GraphPath, Obstacles, Reference, State
from polyhop.deploy.registry import resolve_path
from polyhop.deploy.service import Service, ServiceContext, percentiles
from polyhop.planning.cut import segments_hit
from polyhop.planning.polytope import ReachablePolytope
from polyhop.planning.safety import resync_needed
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points

__all__ = ["PlannerServiceConfig", "PlannerService"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class PlannerServiceConfig:
    rate_hz: float = 20.0  # replans driven by new states happen at most this often
    # graph / cut settings; relative: to the current directory, or a shipped configs/... file
    planner_config: str = "configs/planner/default.yaml"
    planner_overrides: tuple[str, ...] = ()  # "graph.n_nodes=1500"-style edits of that file
    state_timeout_s: float = 0.5  # a state older than this is stale: no plan
    obstacles_timeout_s: float = 2.0  # obstacles older than this are stale: no plan
    # what a new state may trigger (obstacle and goal changes are always planned at once):
    # always: a replan on every state (at most rate_hz), stitched onto what control tracks;
    # off_track: only when the robot has left its tube box around it, when control follows no
    # path (none yet, the last answer failed, or control holds or brakes on a "hold" or "stop"
    # reference), or when the tracked path ended short of the goal; never: states plan nothing. A replan changes the reference
    # beyond the lead, which the hopper meets one hop late: on re-timed plans, replanning on
    # every state doubled the worst tracking error (0.04-0.08 m against 0.02-0.04 m)
    replan_on_state: Literal["always", "off_track", "never"] = "off_track"
    # reference: start from what control tracks (the newest reference, else the previous path)
    # at the state's time (stitching: the new path continues it C¹ and the tracker absorbs the
    # error) while the robot's position is inside its tube around it (the robot config's
    # tube.position_m per axis; planning.safety.resync_needed); state: always from the
    # measured state.
    start_from: Literal["reference", "state"] = "reference"
    reference_timeout_s: float = 0.5  # an older reference is not stitched onto
    start_vmax_fraction: float = 1.0  # start velocity clipped to this fraction of vmax
    republish_s: float = 0.5  # publish the current answer at least this often
    # (reference only) keep the tracked motion for this long before the new path leaves it:
    # the path starts with one cubic through the tracked reference's states now and lead_s
    # later (checked against F and the obstacles; else no lead), so a replan never changes the
    # next lead_s that the hopper has already committed its hops to. 0: no lead. A multiple of
    # the MPC's dt (graph segment durations must be).
    lead_s: float = 0.4
    # a path whose start is exactly at rest (stitched onto a reference that holds still, or a
    # state at rest) and has no lead holds still this long first, so that control's
    # feed-forward previews the start coming instead of meeting a step in acceleration one hop
    # late (measured under load: worst tracking error 0.011-0.053 -> 0.014-0.035 m) (0: off)
    rest_hold_s: float = 0.3

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if not (math.isfinite(self.rest_hold_s) and self.rest_hold_s >= 0):
            raise ValueError(f"rest_hold_s must be finite and >= 0, got {self.rest_hold_s!r}")
        if not (math.isfinite(self.lead_s) and self.lead_s >= 0):
            raise ValueError(f"lead_s must be finite and >= 0, got {self.lead_s!r}")
        if not 0 < self.start_vmax_fraction <= 1:
            raise ValueError(
                f"start_vmax_fraction must be in (0, 1], got {self.start_vmax_fraction!r}"
            )


def _prepend(
    traj: BezierTrajectory, nodes: np.ndarray, a: np.ndarray, b: np.ndarray, duration_s: float
) -> tuple[BezierTrajectory, np.ndarray]:
    """``traj`` after one cubic from state ``a`` to ``b`` (``b`` its start) over ``duration_s``,
    and its node states ``(K + 2, 4)``. The result is a plan: it starts at plan time 0 (the
    message's ``t0_s`` places it on the robot clock), whatever ``traj.t0_s`` was."""
    first = states_to_control_points(a, b, duration_s)[None]
    return (
        BezierTrajectory(
            np.concatenate([first, traj.control_points]),
            np.concatenate([[duration_s], traj.durations_s]),
        ),
        np.concatenate([np.asarray(a, dtype=float)[None], nodes]),
    )


def _keeping(goal: Optional[np.ndarray]) -> str:
    """The end of a goal rejection's message: the goal planned to instead."""
    if goal is None:
        return "no goal until one is accepted"
    return f"keeping goal ({goal[0]:.2f}, {goal[1]:.2f})"


def _knot_states(traj: BezierTrajectory) -> np.ndarray:
    """``(S + 1, 4)`` states ``[x, y, vx, vy]`` at the piece boundaries of a cubic chain."""
    t = np.r_[traj.start_times_s, traj.end_s]
    return np.concatenate([traj.evaluate(t), traj.evaluate(t, 1)], axis=1)


class PlannerService(Service):
    NAME = "planner"
    CONFIG = PlannerServiceConfig
    WAKE_ON_INPUT = True
    # a change is planned at once, however soon after the previous step (wakes come only from
    # content changes, goals and states while a change waits, so this cannot spin)
    MIN_INTERVAL_S = 0.0

    def __init__(self, config: PlannerServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.planner = None
        self.inbox = ctx.inbox()
        self.goal: Optional[np.ndarray] = None
        self._goal_id = -1  # Goal.goal_id of self.goal (-1: the scenario's)
        self._candidate: Optional[tuple[np.ndarray, int]] = None  # a new goal, not planned yet
        self._rejected: Optional[GraphPath] = None  # the answer to the last rejected goal
        self._obs_key: Optional[tuple] = None  # (seq, stamp) of the last obstacle message seen
        self._obs_set = None  # the ObstacleSet planned with (same object while content is equal)
        self._set_digest = b""  # content digest of _obs_set
        self._packed: Optional[tuple] = None  # (set, counts, flat vertices, owner) last packed
        self._plan_id = 0
        self._last_pub = -np.inf
        self._last_msg: Optional[GraphPath] = None
        self._good: Optional[GraphPath] = None  # last ok path (the stitching reference)
        self._good_traj = None
        self._ref_key: Optional[tuple] = None
        self._ref_traj = None
        self._obs_digest = b""  # zenoh thread: digest of the last message received
        # zenoh thread: (digest, seq, stamp_ns, received_ns) of the first message with the
        # current content
        self._first_with: tuple = (b"", -1, -1, 0)
        self._obs_change = (-1, -1)  # (seq, stamp_ns) of the message that changed _obs_set
        self._change_recv_ns = 0  # when that message was received (0: not yet planned for)
        self._step_ns = 0  # wall clock at the start of the current step
        # obstacle change -> graph path, per change planned: transport (stamp -> received),
        # wait (received -> the step that plans it), pack (step start -> plan), plan, total
        self._change_ms: dict[str, list[float]] = {
            k: [] for k in ("transport", "wait", "pack", "plan", "total")
        }
        self._pending = False  # a change (obstacles, goal) not planned for yet
        self._last_plan = -np.inf
        self._period = 1.0 / config.rate_hz
        self._replan_ms: list[float] = []
        self._cut_ms: list[float] = []
        self._cut_search_ms: list[float] = []

    @classmethod
    def check(cls, config, *, mode, scenario, site) -> None:
        """The planner config with its overrides, and the site for the robot
        (:func:`polyhop.deploy.site.check_site_for_robot`): what ``configure`` refuses before
        its graph is built."""
        from polyhop.planning.planner import PlannerConfig
        from polyhop.robot import load_robot

        load_config(
            PlannerConfig,
            resolve_path(config.planner_config),
            overrides=list(config.planner_overrides),
        )
        if site is not None:
            from polyhop.deploy.site import check_site_for_robot, load_site

            check_site_for_robot(load_site(site), load_robot(), source=str(site))

    def configure(self) -> None:
        from polyhop.planning.planner import Planner, PlannerConfig
        from polyhop.robot import load_robot

        robot = load_robot(self.ctx.robot_config)
        world = self.ctx.world(robot)  # the scenario's (sim, replay) or the site's (hardware)
        limits = world.limits
        pcfg = load_config(
            PlannerConfig,
            resolve_path(self.config.planner_config),
            overrides=list(self.config.planner_overrides),
        )
        t0 = time.perf_counter()
        try:
            self.planner = Planner(world.workspace, limits, pcfg)
        except ValueError as e:  # e.g. a workspace whose graph exceeds graph.max_nodes
            raise ConfigError(str(e), source=str(self.ctx.scenario or self.ctx.site)) from None
        log.info(
            "planner: graph of %d nodes, %d edges ready in %.0f ms",
            self.planner.graph.n_nodes,
            self.planner.graph.n_edges,
            1e3 * (time.perf_counter() - t0),
        )
        # the scenario's goal, the site's, or none (a site without one: `polyhop goal X Y`)
        self.goal = np.asarray(world.goal, dtype=float) if world.goal is not None else None
        self.tube = (float(robot.tube.position_m), float(robot.tube.velocity_mps))
        self.vmax = limits.vmax_mps if pcfg.polytope == "robot" else pcfg.paper.vmax_mps
        # the lead's cubic is checked against the robot's F (the paper polytope has others)
        self._lead_poly = None
        self._lead_ok = pcfg.polytope == "robot"
        bus = self.ctx.bus
        c = self.config
        bus.subscribe(
            self.inbox,
            "obstacles",
            Obstacles,
            timeout_s=c.obstacles_timeout_s,
            on_message=self._on_obstacles,
        )
        bus.subscribe(
            self.inbox, "state", State, timeout_s=c.state_timeout_s, on_message=self._on_state
        )
        bus.subscribe(self.inbox, "goal", "goal", timeout_s=float("inf"), on_message=self.wake_on)
        bus.subscribe(self.inbox, "reference", Reference, timeout_s=c.reference_timeout_s)
        self.pub = bus.publisher(GraphPath, realtime=True)  # on the obstacle -> reference path
        self.metrics["graph_nodes"] = self.planner.graph.n_nodes
        self.metrics["graph_edges"] = self.planner.graph.n_edges

    @staticmethod
    def _digest(msg: Obstacles) -> bytes:
        return hashlib.blake2b(
            msg.counts.tobytes() + msg.vertices_m.tobytes(), digest_size=16
        ).digest()

    def _on_obstacles(self, msg: Obstacles, recv_ns: int) -> None:
        """Zenoh thread: a set whose content differs from the last one received is a *change*:
        it wakes the loop at once and is remembered as the first message with that content (the
        provenance of the paths planned with it). ``step`` decides what to plan from the inbox."""
        digest = self._digest(msg)
        if digest != self._obs_digest:
            self._obs_digest = digest
            self._first_with = (digest, msg.header.seq, msg.header.stamp_ns, recv_ns)  # atomic
            self.wake_on()

    def _on_state(self, _msg: State, _recv_ns: int) -> None:
        """Zenoh thread: a change waiting for a fresh state is planned as soon as one arrives."""
        if self._pending:
            self.wake_on()

    # -- per tick ----------------------------------------------------------------------------
    def step(self, now_s: float) -> None:
        self._step_ns = time.time_ns()
        obs = self.inbox.get("obstacles")
        st = self.inbox.get("state")
        goal = self.inbox.get("goal")
        if goal.new and goal.msg is not None:
            self._take_goal(goal.msg, now_s)
        # an obstacle or goal change stays pending until a plan has actually been made
        if obs.msg is not None:
            self._pending |= self._update_obstacles(obs.msg, obs.received_ns)
        changed = self._pending or (
            st.new
            # a step exactly one period later is due (1e-9: 10.2 - 10.1 < 0.1 in floats)
            and now_s - self._last_plan >= self._period - 1e-9
            and self._state_wants_plan(st.msg)
        )
        if not changed and now_s - self._last_pub < self.config.republish_s:
            return
        if self.goal is None and self._candidate is None:
            # nothing to plan to yet (a site config without a goal): said every republish_s;
            # nothing is pending (states would wake the loop for it), a goal plans at once
            self._pending = False
            if now_s - self._last_pub < self.config.republish_s:
                return
            self.health = "ok"
            self._publish(
                GraphPath(
                    header=self.pub.header(),
                    plan_id=self._plan_id,
                    status="no_goal",
                    message="no goal yet: give one with `polyhop goal X Y`",
                    goal_id=self._goal_id,
                ),
                now_s,
            )
            return
        if not (st.fresh and obs.fresh):
            missing = [n for n, x in (("state", st), ("obstacles", obs)) if not x.fresh]
            self.health = "degraded"
            self._publish(
                GraphPath(
                    header=self.pub.header(),
                    plan_id=self._plan_id,
                    status="stale_input",
                    message=f"waiting for fresh {' and '.join(missing)}",
                    goal_id=self._goal_id,
                    goal_m=self.goal if self.goal is not None else np.zeros(0),
                ),
                now_s,
            )
            return
        if not changed:  # nothing new: republish the current answer for late joiners
            if self._last_msg is not None:
                self._publish(self._republished(), now_s)
            return
        self._last_plan = now_s
        self._pending = False
        self._plan(st.msg, obs.msg, now_s)

    def _state_wants_plan(self, state: State) -> bool:
        """Whether a new state calls for a replan (``replan_on_state``)."""
        mode = self.config.replan_on_state
        if mode != "off_track":
            return mode == "always"
        last = self._last_msg
        if last is None or not last.ok or self.goal is None:
            return True  # nothing (good) to follow yet: keep trying
        ref = self.inbox.get("reference", mark=False)
        if ref.fresh and ref.msg is not None and ref.msg.status in ("hold", "stop"):
            self.counters["replans.after_stop"] += 1
            return True  # control holds or brakes (the MPC's stop): not following a path
        traj, off = self._on_reference(state)
        if traj is not None:
            return False  # on track: the path being followed stays
        if off:
            self.counters["replans.off_track"] += 1
            return True
        tr = self._tracked()
        if tr is None:
            return True  # control holds: plan from the state
        # before or past the tracked path: replan unless it has ended at the goal
        return not (
            state.t_s > tr.end_s and np.allclose(tr.evaluate(tr.end_s), self.goal[:2], atol=1e-6)
        )

    def _take_goal(self, g, now_s: float) -> None:
        """A goal message: a repeat of the goal planned to changes nothing; a repeat of a
        rejected goal gets the rejection again (its one answer may have been lost); a goal that
        cannot be planned to at all (inside an obstacle, outside the workspace) is rejected at
        once, whatever the start; any other becomes the candidate the next plan answers. A goal
        without an id (0) is told apart by its content."""
        gid = g.goal_id
        same = np.array_equal(g.state, self.goal) if self.goal is not None else False
        if (gid and gid == self._goal_id) or (not gid and same and self._goal_id <= 0):
            return
        rejected = self._rejected
        if rejected is not None and (
            (gid and gid == rejected.goal_id)
            or (not gid and np.array_equal(g.state, rejected.goal_m))
        ):
            self.pub.put(dataclasses.replace(rejected, header=self.pub.header()))
            return
        obs = self.inbox.get("obstacles", mark=False)
        if obs.msg is not None and self.planner is not None:
            bad = self.planner.goal_problem(g.state, self._obstacle_set(obs.msg))
            if bad is not None:
                self._reject(g, bad[0].value, bad[1], now_s)
                return
        self._candidate = (np.asarray(g.state, dtype=float), gid)
        self._pending = True
        log.info("planner: new goal (%.2f, %.2f), id %d", g.pos_m[0], g.pos_m[1], gid)

    def _reject(self, g, status: str, why: str, now_s: float) -> None:
        self.counters["goals.rejected"] += 1
        text = f"goal ({g.pos_m[0]:.2f}, {g.pos_m[1]:.2f}) rejected: {why}; {_keeping(self.goal)}"
        log.warning("planner: %s", text)
        msg = GraphPath(
            header=self.pub.header(),
            plan_id=self._plan_id,
            status=status,
            message=text[:4000],
            goal_id=g.goal_id,
            goal_m=g.state,
            goal_accepted=False,
        )
        self._rejected = msg
        self._publish(msg, now_s)

    def _update_obstacles(self, msg: Obstacles, received_ns: int = 0) -> bool:
        """Make ``msg`` the set planned with; True if its content differs from the current set.

        A message with the same content keeps the current :class:`ObstacleSet` object (the
        planner's cut then sees the very same set: no cut at all).
        """
        key = (msg.header.seq, msg.header.stamp_ns)
        if key == self._obs_key:
            return False
        self._obs_key = key
        digest = self._digest(msg)
        if digest == self._set_digest and self._obs_set is not None:
            return False
        self._obs_set = self._pack(msg)
        self._set_digest = digest
        first = self._first_with
        if first[0] == digest:
            self._obs_change, self._change_recv_ns = (first[1], first[2]), first[3]
        else:  # its hook has not run yet
            self._obs_change, self._change_recv_ns = key, received_ns
        return True

    def _pack(self, msg: Obstacles):
        """The message's polygons as an inflated :class:`ObstacleSet`
        (:meth:`~polyhop.planning.obstacles.ObstacleSet.from_flat`); when the vertex counts are
        those of the previously packed message and only a few polygons differ, only those are
        re-packed (:meth:`~polyhop.planning.obstacles.ObstacleSet.with_replaced`, the same set
        bit for bit)."""
        from polyhop.planning.obstacles import ObstacleSet

        margin = self.planner.limits.margin_m
        counts = np.asarray(msg.counts, dtype=np.int64)
        verts = np.asarray(msg.vertices_m, dtype=np.float64)
        prev = self._packed
        if (
            prev is not None
            and prev[0].margin_m == margin
            and prev[1].shape == counts.shape
            and np.array_equal(prev[1], counts)
            and prev[2].shape == verts.shape
        ):
            owner = prev[3]  # polygon of each vertex
            changed = np.unique(owner[(verts != prev[2]).any(axis=1)])
            if changed.size <= max(1, counts.size // 20):
                out = prev[0].with_replaced(changed, verts, counts)
                self._packed = (out, counts, verts, owner)
                return out
        out = ObstacleSet.from_flat(verts, counts, margin)
        self._packed = (
            (out, counts, verts, np.repeat(np.arange(counts.size), counts)) if counts.size else None
        )
        return out

    def _obstacle_set(self, msg: Obstacles):
        """The set to plan with (``step`` has already made ``msg`` current)."""
        if self._obs_set is None or (msg.header.seq, msg.header.stamp_ns) != self._obs_key:
            self._update_obstacles(msg)
        return self._obs_set

    def _tracked(self) -> Optional[BezierTrajectory]:
        """What control tracks (robot clock): the newest reference if fresh, else
        this planner's last good path (``None`` if neither, or if the fresh reference is a
        hold: control holds the measured position, there is no motion to continue)."""
        ref = self.inbox.get("reference", mark=False)
        if ref.fresh and ref.msg is not None and ref.msg.status == "hold":
            return None
        if ref.fresh and ref.msg is not None:
            key = (ref.msg.header.seq, ref.msg.header.stamp_ns)
            if key != self._ref_key:
                self._ref_key, self._ref_traj = key, ref.msg.trajectory()
            return self._ref_traj
        if self._good is not None:
            return self._good_traj
        return None

    def _on_reference(self, state: State, span_s: float = 0.0):
        """Where the plan may stitch onto what control tracks (``start_from: reference``).

        Returns:
            ``(traj, off)``: the tracked trajectory when it covers ``[t, t + span_s]`` (``t``
            the state's robot-clock time) and the robot is inside its tube around ``traj(t)``
            (:func:`~polyhop.planning.safety.resync_needed`); else ``traj`` None, with ``off``
            True when it was only the robot outside its tube (a resync).
        """
        traj = self._tracked() if self.config.start_from == "reference" else None
        if traj is None:
            return None, False
        t = state.t_s
        if t < traj.t0_s or t + span_s > traj.end_s:
            return None, False
        if resync_needed(np.asarray(state.reduced, dtype=float), traj.state(t), self.tube[0]):
            return None, True
        return traj, False

    def _start(self, state: State) -> np.ndarray:
        """The start state of the next plan (see ``start_from``)."""
        traj, off = self._on_reference(state)
        if traj is None:
            if off:
                self.counters["resyncs"] += 1
            return np.array(state.reduced, dtype=float)
        return traj.state(state.t_s)

    def _lead(self, state: State, obs_set) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """``(x(now), x(now + lead_s))`` of the tracked reference when the one cubic between them
        is a feasible, collision-free first segment (None: plan from :meth:`_start`, which also
        counts a resync)."""
        lead = self.config.lead_s
        if lead <= 0 or not self._lead_ok:
            return None
        traj, _ = self._on_reference(state, lead)
        if traj is None:
            return None
        a, b = traj.state(state.t_s), traj.state(state.t_s + lead)
        if not np.array_equal(self._clamp(b.copy()), b):
            self.counters["lead.clamped"] += 1
            return None  # the path could not start exactly there
        if self._lead_poly is None:
            self._lead_poly = ReachablePolytope.from_bounds(
                duration_s=lead,
                position_box=self.planner.node_box,
                vmax_mps=self.vmax,
                amax_mps2=float(self.planner.limits.amax_mps2),
            )
        if not self._lead_poly.contains(a[None], b[None])[0]:
            self.counters["lead.infeasible"] += 1
            return None
        cp = states_to_control_points(a, b, lead)[None]
        if segments_hit(cp, obs_set).any():
            self.counters["lead.collides"] += 1
            return None
        return a, b

    def _clamp(self, start: np.ndarray) -> np.ndarray:
        """Position into the plannable box, velocity into the graph's vmax (both per axis);
        a start that had to be moved is counted (``start.clamped``): the new path then does
        not continue the tracked reference exactly (the MPC adopts it as a resync)."""
        xmin, ymin, xmax, ymax = self.planner.node_box
        before = start.copy()
        start[0] = min(max(start[0], xmin), xmax)
        start[1] = min(max(start[1], ymin), ymax)
        v = self.config.start_vmax_fraction * self.vmax
        start[2:] = np.clip(start[2:], -v, v)
        if not np.array_equal(before, start):
            self.counters["start.clamped"] += 1
            log.debug("planner: start %s clamped to %s", before.round(4), start.round(4))
        return start

    def _plan(self, state: State, obstacles: Obstacles, now_s: float) -> None:
        t0 = time.perf_counter()
        t0_ns = time.time_ns()
        obs_set = self._obstacle_set(obstacles)
        candidate, self._candidate = self._candidate, None
        previous = (self.goal, self._goal_id)
        if candidate is not None:
            self.goal, self._goal_id = candidate
        lead = self._lead(state, obs_set)
        result = None
        if lead is not None:
            result = self.planner.plan(lead[1], self.goal, obs_set)
            if not result.ok:
                lead, result = None, None  # e.g. no path from the lead's end: plan from now
        if result is None:
            start = self._clamp(self._start(state))
            result = self.planner.plan(start, self.goal, obs_set)
        if result.status.value == "start_in_collision" and self._good is not None:
            # the stitched start may sit in a newly moved obstacle: try the measured state
            self.counters["restarts_from_state"] += 1
            result = self.planner.plan(
                self._clamp(np.array(state.reduced, dtype=float)), self.goal, obs_set
            )
        accepted = True
        goal_fault = result.status.value == "goal_in_collision" or (
            result.status.value == "invalid_input" and result.message.startswith("goal")
        )
        if candidate is not None and goal_fault:
            # the goal itself is unusable (inside an obstacle, outside the workspace): say so
            # in this answer (goal_accepted False) and keep planning to the previous goal
            accepted = False
            self.counters["goals.rejected"] += 1
            log.warning(
                "planner: goal (%.2f, %.2f) rejected (%s): %s; %s",
                candidate[0][0],
                candidate[0][1],
                result.status.value,
                result.message,
                _keeping(previous[0]),
            )
        elif candidate is not None:
            self.counters["goals.accepted"] += 1
        ms = 1e3 * (time.perf_counter() - t0)
        self._replan_ms.append(ms)
        self._cut_ms.append(float(result.timings_ms.get("cut", 0.0)))
        self._cut_search_ms.append(
            float(result.timings_ms.get("cut", 0.0)) + float(result.timings_ms.get("search", 0.0))
        )
        self._plan_id += 1
        self.counters[f"plans.{result.status.value}"] += 1
        if result.cut_update:
            self.counters[f"cuts.{result.cut_update}"] += 1  # full / incremental / unchanged
        self.health = "ok" if result.ok else "degraded"
        # what the robot is to track: the re-timed trajectory (objective time / weighted), else
        # the graph path; nodes are the states at its piece boundaries
        traj = result.trajectory if result.ok else None
        nodes = _knot_states(traj) if traj is not None else None
        if traj is not None and "plan_duration_s" not in self.metrics:
            # the first plan, from the start: what the run's time to goal is compared with
            self.metrics["plan_duration_s"] = float(traj.duration_s)
            self.metrics["graph_duration_s"] = float(result.graph_trajectory.duration_s)
        if traj is not None and lead is not None:
            traj, nodes = _prepend(traj, nodes, lead[0], lead[1], self.config.lead_s)
            self.counters["lead.kept"] += 1
        elif traj is not None and self.config.rest_hold_s > 0 and not np.any(nodes[0, 2:]):
            # a stationary piece at the start (inside F, at a free position: the path's own)
            traj, nodes = _prepend(traj, nodes, nodes[0], nodes[0], self.config.rest_hold_s)
            self.counters["rest_hold"] += 1
        msg = GraphPath(
            header=self.pub.header(),
            plan_id=self._plan_id,
            status=result.status.value,
            message=result.message[:4000],
            nodes=nodes if nodes is not None else np.zeros((0, 4)),
            control_points_m=traj.control_points if traj is not None else np.zeros((0, 4, 2)),
            durations_s=traj.durations_s if traj is not None else np.zeros(0),
            t0_s=state.t_s,
            obstacles_seq=self._obs_change[0],
            obstacles_stamp_ns=self._obs_change[1],
            cut_ms=float(result.timings_ms.get("cut", 0.0)),
            search_ms=float(result.timings_ms.get("search", 0.0)),
            goal_id=self._goal_id,
            goal_m=self.goal,
            goal_accepted=accepted,
        )
        if not accepted:
            msg = dataclasses.replace(
                msg,
                message=(
                    f"goal ({self.goal[0]:.2f}, {self.goal[1]:.2f}) rejected: {result.message}; "
                    f"{_keeping(previous[0])}"
                )[:4000],
            )
            self.goal, self._goal_id = previous
            self._rejected = msg
            self._pending = True  # plan to the kept goal next
        self._publish(msg, now_s)
        if self._change_recv_ns and self._obs_change[1] > 0:  # the first plan for a change
            c, recv, step = self._change_ms, self._change_recv_ns, self._step_ns
            c["transport"].append((recv - self._obs_change[1]) / 1e6)
            c["wait"].append((step - recv) / 1e6)
            c["pack"].append((t0_ns - step) / 1e6)
            c["plan"].append(ms)
            c["total"].append((msg.header.stamp_ns - self._obs_change[1]) / 1e6)
        self._change_recv_ns = 0
        if len(self._replan_ms) % 20 == 0:
            p = percentiles(self._replan_ms[-200:])
            self.metrics.update(
                {
                    "replan_ms_p50": p["p50"],
                    "replan_ms_p99": p["p99"],
                    "edges_after_cut": result.edges_after_cut,
                    "obstacles": len(obstacles.counts),
                }
            )

    def _republished(self) -> GraphPath:
        m = self._last_msg
        return dataclasses.replace(m, header=self.pub.header())

    def _publish(self, msg: GraphPath, now_s: float) -> None:
        self.pub.put(msg)
        self._last_pub = now_s
        if msg.status != "stale_input" and msg.goal_accepted:
            self._last_msg = msg
        if msg.ok and msg is not self._good:
            if self._good is None or msg.plan_id != self._good.plan_id:
                self._good, self._good_traj = msg, msg.trajectory()
                self._log_path(msg)

    _paths_log = None

    def _log_path(self, msg: GraphPath) -> None:
        """With a run directory: every new good path to ``paths.jsonl`` (one JSON object per
        line: ``plan_id``, ``t0_s`` robot clock, ``durations_s``, ``control_points_m``), the
        plans drawn in the run's ``run.png``."""
        if self.ctx.run_dir is None:
            return
        import json

        if self._paths_log is None:
            self._paths_log = open(self.ctx.output_path("paths.jsonl"), "w")
        doc = {
            "plan_id": int(msg.plan_id),
            "t0_s": float(msg.t0_s),
            "durations_s": np.round(msg.durations_s, 6).tolist(),
            "control_points_m": np.round(msg.control_points_m, 5).tolist(),
        }
        self._paths_log.write(json.dumps(doc) + "\n")
        self._paths_log.flush()

    def shutdown(self) -> None:
        if self._paths_log is not None:
            self._paths_log.close()
            self._paths_log = None
        super().shutdown()

    def report(self) -> dict:
        return {
            "replan_ms": percentiles(self._replan_ms),
            "cut_ms": percentiles(self._cut_ms),
            "cut_search_ms": percentiles(self._cut_search_ms),
            "replans": len(self._replan_ms),
            "change_stages_ms": {k: percentiles(v) for k, v in self._change_ms.items()},
            "changes_planned": len(self._change_ms["total"]),
            "obstacles": int(self.metrics.get("obstacles", 0)),
            "graph": {
                "nodes": self.planner.graph.n_nodes if self.planner else 0,
                "edges": self.planner.graph.n_edges if self.planner else 0,
            },
        }
