"""``polyhop service mpc``: receding-horizon refinement of the graph path, ≥ 100 Hz.

Inputs (latest value): ``graph_path`` (planner), ``state`` (control), ``obstacles``. Output:
``reference`` every tick, on the robot clock. A new graph path that replaces the followed one
(below) is published as the reference on arrival, from zenoh's thread, while the tick in
progress may still be solving for the old one (``graph_first``; the solve releases the GIL).
That solve's result is then dropped (``reference.superseded``), never published after the new
path, and the loop is woken to refine the new path at once.

The refinement itself is a :class:`RecedingDriver` — the small interface below: with
``driver: mpc`` (the default) the MPC of :mod:`polyhop.planning.receding`
(``make_driver(robot, limits, config, workspace)``; if it cannot be built, e.g. OSQP is missing,
the service stops with a configuration error saying why: never a silent downgrade). Only
``driver: graph``, asked for explicitly, uses :class:`GraphFollower`, which publishes the
remaining part of the latest good graph path unchanged (status ``fallback``): dynamically
feasible and collision-free by construction of the graph (paper Theorem 1 + cut), only not
shortened by the MPC; the service then logs a warning and reports health ``degraded`` with
``driver_is_mpc`` 0 (``polyhop status`` shows "graph follower"). The same
follower stands in whenever a driver returns ``None`` for a path it was given: counted as
``graph_fallbacks`` (the receding driver itself returns the graph path, status ``fallback``,
while it has no certified chain of a new path yet, e.g. when its first solve failed).

Which graph path is followed: the planner replans at up to 10 Hz, stitching each new path onto
the published reference at the newest state's time. Such a path continues the reference C¹ but
its near future differs from the reference's (a fresh graph path, then a fresh MPC solve of it,
typically decelerating right after its anchor towards the graph's average progress), and the
next one arrives before that future is reached. Control's feed-forward previews the reference
up to 0.3 s ahead, so it kept reading a future that never came: measured in the stack, the
tracking error of ~0.06-0.09 m that remained this way fell to ~0.05 m with continuations
adopted once a second (each adoption is such a switch) and, after the start, to ~0.013 m
(what tracking one refined plan offline gives) with none. So a continuation is adopted at most
every ``path_refresh_s`` (default never: with the same obstacles and goal the planner solves
the same problem, and the time to goal was the same); a path cut against a changed obstacle
set, for a new goal, or starting off the reference (the planner resynced to the measured
state: the robot left its tube) replaces the current one at once. Deferring is safe: the
current path was cut against the same obstacle set and stays valid.

The robot clock "now" is the stamp of the newest state, ``state.t_s``, not extrapolated with
the wall clock. It is a lower bound of the controller's clock whenever this tick's reference
reaches it (control stamps states with its own clock, which only moves forward), so the
reference, which starts at or before "now", always covers the instant control evaluates it.
Adding the wall time since the state arrived over-estimates the robot clock whenever the robot
runs slower than real time (the lockstep sim at a real-time factor of 0.5-0.8 on a loaded
machine, or stalled while control waits for the CPU): the reference then started up to
0.25 s in the robot's future, where control reads its held first point at zero velocity. The
price of the lower bound is an anchor a few milliseconds behind on a real-time robot.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from typing import Literal, Optional, Protocol

import numpy as np

from polyhop.deploy.messages import GraphPath, Obstacles, Reference, State
from polyhop.deploy.service import Service, ServiceContext, percentiles
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.receding import DriverReference
from polyhop.planning.safety import (
    Envelope,
    resync_needed,
    state_at,
    stop_from_state,
    tube_excess,
    vet,
)
from polyhop.planning.trajectory import BezierTrajectory

__all__ = [
    "MpcServiceConfig",
    "MpcService",
    "RecedingDriver",
    "DriverReference",
    "GraphFollower",
    "continues",
]

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True, kw_only=True)
class MpcServiceConfig:
    rate_hz: float = 100.0  # reference publication rate
    # mpc: the receding-horizon MPC (a configuration error if it cannot be built); graph: follow
    # the graph path unrefined (explicitly only: logged, health degraded)
    driver: Literal["mpc", "graph"] = "mpc"
    state_timeout_s: float = 0.5  # no fresh state: publish nothing (control's expiry acts)
    obstacles_timeout_s: float = 2.0  # obstacles older than this: publish a certified stop
    # Every published reference expires this long (robot clock) after the state it was made
    # from: control brakes along it if no newer one arrived by then (a dead or frozen mpc).
    reference_expiry_s: float = 0.5
    # A reference that fails its check against the obstacles of now becomes a certified stop
    # along what control tracks: braking points every stop_step_s, the latest certified one
    # within reference_expiry_s (it will expire then anyway).
    stop_step_s: float = 0.1
    # The robot in its tube box around the reference (robot config `tube`) is what certifies
    # it. Outside (counted as tube_exits) with its position (a velocity error alone is the
    # tracker's to correct at the next stance: planning.safety.resync_needed) the MPC resyncs:
    # the next path, which the planner plans from the measured state, is adopted at once. Farther than stop_tube_scale tubes
    # the reference no longer says where the robot goes: a stop from the measured state is
    # published instead (control refuses references that far from the robot, too).
    tube_check: bool = True
    stop_tube_scale: float = 2.0
    max_segments: int = 400  # longest reference published (segments beyond are cut off)
    # On a new graph path, publish it at once (it is cut against the newest obstacles, so it
    # is already a safe answer to an obstacle change) before the MPC refines it in the same
    # tick: the obstacle-change -> reference latency then does not include the MPC solve.
    graph_first: bool = True
    # A new graph path that only *continues* the one being followed (same obstacle set and
    # goal, starting on the published reference: the planner's 10 Hz stitched replans) is
    # adopted at most this often, robot clock (None: never); one with new obstacles or goal, or
    # one that starts off the reference (the planner resynced to the measured state), at once.
    # Adopting every continuation replaced the reference's near future 10 times a second
    # before the tracker got to it (issue #5, module docstring). 0: adopt every new path.
    path_refresh_s: Optional[float] = None
    continue_tol_m: float = 0.01  # a start this close to the reference (position) ...
    continue_tol_mps: float = 0.1  # ... and velocity, per axis, at the path's t0 continues it
    # A path that starts at rest is not started before the robot clock is settle_s past the
    # first state seen (it is shifted in time: hold the start, then go): the hopper is dropped
    # at the start of a sim run and needs a few hops to settle into its gait, as the offline
    # track runs give it (their lead_s). Moving off at once lagged the reference by ~0.07 m.
    settle_s: float = 1.0
    rest_tol_mps: float = 0.05  # a start this slow (per axis) counts as at rest for settle_s

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if self.path_refresh_s is not None and not self.path_refresh_s >= 0:
            raise ValueError(f"path_refresh_s must be >= 0 or None, got {self.path_refresh_s!r}")
        for name in ("continue_tol_m", "continue_tol_mps", "settle_s", "rest_tol_mps"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.max_segments >= 1:
            raise ValueError(f"max_segments must be >= 1, got {self.max_segments!r}")
        for name in ("reference_expiry_s", "stop_step_s", "obstacles_timeout_s", "stop_tube_scale"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")


class RecedingDriver(Protocol):
    """The interface the MPC service drives (one call per tick, bounded time, never raises for
    an outcome: a failed solve returns its warm start with status ``fallback``)."""

    def update(
        self,
        now_s: float,
        state: np.ndarray,
        path: Optional[GraphPath],
        obstacles: Optional[ObstacleSet],
    ) -> Optional[DriverReference]:
        """Args: robot-clock time (s); reduced state ``(4,)`` ``[x, y, vx, vy]``; the latest
        *good* graph path (``None`` before the first); the obstacles inflated by the limits'
        margin when a new set arrived, else ``None`` (keep the previous set).
        Returns ``None`` when it has nothing."""


class GraphFollower:
    """Publishes the rest of the latest good graph path as it is (see module docstring)."""

    def __init__(self) -> None:
        self._path: Optional[GraphPath] = None
        self._traj: Optional[BezierTrajectory] = None

    def update(
        self,
        now_s: float,
        state: np.ndarray,
        path: Optional[GraphPath],
        obstacles: Optional[ObstacleSet],
    ) -> Optional[DriverReference]:
        if path is None:
            return None
        if path is not self._path or self._traj is None:
            self._path, self._traj = path, path.trajectory()
        traj = self._traj
        # drop segments that ended before now (keep the last one: it holds the goal)
        k = int(traj.locate(np.array([now_s]))[0][0])
        rest = BezierTrajectory(
            traj.control_points[k:], traj.durations_s[k:], float(traj.start_times_s[k])
        )
        return DriverReference("fallback", rest, f"graph path {path.plan_id} (no MPC)")


def _start_of(path: GraphPath) -> np.ndarray:
    """``(4,)`` the first state ``[x, y, vx, vy]`` of a path."""
    if path.nodes.shape[0]:
        return np.asarray(path.nodes[0], dtype=float)
    cp, du = path.control_points_m[0], path.durations_s[0]
    return np.concatenate([cp[0], 3.0 * (cp[1] - cp[0]) / du])


def _goal_of(path: GraphPath) -> np.ndarray:
    """``(4,)`` the last state of a path (its goal)."""
    if path.nodes.shape[0]:
        return np.asarray(path.nodes[-1], dtype=float)
    cp, du = path.control_points_m[-1], path.durations_s[-1]
    return np.concatenate([cp[-1], 3.0 * (cp[-1] - cp[-2]) / du])


def continues(
    reference: Optional[BezierTrajectory], path: GraphPath, tol_m: float, tol_mps: float
) -> bool:
    """Whether ``path`` starts on ``reference``: its first state is within ``tol_m`` /
    ``tol_mps`` (per axis) of the reference's at the path's ``t0_s`` (robot clock), which is
    how the planner stitches a replan onto the tracked reference. False without a reference
    or when ``t0_s`` is outside it (then nothing says the path continues it)."""
    if reference is None or not reference.t0_s <= path.t0_s <= reference.end_s:
        return False
    e = np.abs(reference.state(path.t0_s) - _start_of(path))
    return bool(np.all(e[:2] <= tol_m) and np.all(e[2:] <= tol_mps))


def _load_mpc_driver(ctx: ServiceContext, scenario_limits, workspace) -> RecedingDriver:
    """The MPC driver of :mod:`polyhop.planning.receding`.

    Raises:
        ConfigError: it cannot be imported or built (the reason, e.g. a missing solver).
    """
    from polyhop.config import ConfigError

    try:
        from polyhop.planning.receding import make_driver
        from polyhop.robot import load_robot

        return make_driver(load_robot(ctx.robot_config), scenario_limits, None, workspace)
    except (ImportError, ValueError) as e:
        raise ConfigError(
            f"the MPC cannot be built ({type(e).__name__}: {e}); fix that, or "
            f"set driver: graph to follow the graph path unrefined",
            source="mpc service",
            path="driver",
        ) from None


class MpcService(Service):
    """See the module docstring; every reference goes out through :meth:`_publish`, the gate."""

    NAME = "mpc"
    CONFIG = MpcServiceConfig
    WAKE_ON_INPUT = True

    def __init__(self, config: MpcServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.driver: Optional[RecedingDriver] = None
        self._follower = GraphFollower()
        self._good: Optional[GraphPath] = None  # the path being followed
        self._offered: Optional[GraphPath] = None  # the newest path not adopted yet
        self._adopted_t = -np.inf  # robot clock when _good was adopted
        self._deferred_id = -1  # plan_id of the last path counted as deferred
        self._t_first = None  # robot clock of the first state seen
        # the recent references published (the planner stitches onto one of them)
        self._recent: collections.deque[BezierTrajectory] = collections.deque(maxlen=64)
        self._hold: Optional[DriverReference] = None  # the hold before the first path
        self._tracked: Optional[BezierTrajectory] = None  # the last one published
        self._stopped = False  # the last published reference was a stop: adopt the next path
        self._resync = False  # the robot left its tube: adopt the next path
        self._obs_set: Optional[ObstacleSet] = None  # the newest obstacles, inflated
        self._obs_key: Optional[tuple] = None
        self._driver_obs: Optional[ObstacleSet] = None  # the set the driver was last given
        self._solve_ms: list[float] = []
        self._gate_ms: list[float] = []
        # the followed path, its generation and everything published are shared by the loop
        # and the graph_path hook on zenoh's thread (which adopts and publishes a new path
        # while the loop's MPC solve, which releases the GIL, is still running)
        self._lock = threading.Lock()
        self._gen = 0  # +1 per adopted path: a solve for an older one is not published
        self._solved_t, self._solved_gen = -math.inf, -1  # robot clock, path of the last solve

    def configure(self) -> None:
        from polyhop.robot import load_robot

        c = self.config
        robot = load_robot(self.ctx.robot_config)
        limits, workspace = robot.reference_limits(), None
        if self.ctx.scenario is not None or self.ctx.site is not None:
            world = self.ctx.world(robot)  # the scenario's (sim, replay) or the site's (hardware)
            limits, workspace = world.limits, world.workspace
        box = None
        if workspace is not None:
            e = limits.tube_position_m
            box = (workspace[0] + e, workspace[1] + e, workspace[2] - e, workspace[3] - e)
        self.envelope = Envelope.from_limits(limits, box)
        self.margin_m = float(limits.margin_m)
        self.tube = (float(robot.tube.position_m), float(robot.tube.velocity_mps))
        self._follower = GraphFollower()
        if c.driver == "mpc":
            self.driver = _load_mpc_driver(self.ctx, limits, workspace)
        else:
            self.driver = self._follower
            self.health = "degraded"
            log.warning(
                "mpc: driver: graph: the graph path is followed unrefined (no MPC); health degraded"
            )
        self.metrics["driver_is_mpc"] = float(self.driver is not self._follower)
        log.info("mpc: driver %s", type(self.driver).__name__)
        bus = self.ctx.bus
        bus.subscribe(
            self.inbox,
            "graph_path",
            GraphPath,
            timeout_s=float("inf"),
            on_message=self._on_graph_path,
        )
        bus.subscribe(self.inbox, "state", State, timeout_s=c.state_timeout_s)
        bus.subscribe(self.inbox, "obstacles", Obstacles, timeout_s=c.obstacles_timeout_s)
        self.pub = bus.publisher(Reference, realtime=True)

    def _on_graph_path(self, msg: GraphPath, received_ns: int) -> None:
        """zenoh's thread: a new path that replaces the followed one is adopted and, with
        ``graph_first``, published at once, not after the tick in progress (its MPC solve
        releases the GIL, so this runs meanwhile; the solve's result, for the older path, is
        then dropped). The loop is woken to refine the new path."""
        try:
            with self._lock:
                self._offer(msg)
                if self.config.graph_first and self.driver is not self._follower:
                    st = self.inbox.get("state", mark=False)
                    if st.fresh:
                        self._adopt_offered(st.msg)
        except Exception as e:  # counted like a step error; the loop's tick tries again
            self.counters["errors"] += 1
            text = f"graph_path hook: {type(e).__name__}: {e}"
            if text != self.last_error:  # logged once per distinct error
                log.exception("mpc: adopting graph path %s on arrival failed", msg.plan_id)
            self.last_error = text
        finally:
            self.wake.set()

    def _offer(self, msg: GraphPath) -> None:
        if msg.ok and (self._good is None or msg.plan_id != self._good.plan_id):
            self._offered = msg  # a republished plan (same plan_id) changes nothing
        elif not msg.ok:
            self.counters[f"graph_path.{msg.status}"] += 1

    def _adopt_offered(self, state: State) -> None:
        """Adopt the offered path if it replaces the followed one now (``_adoption``); with
        ``graph_first`` publish it at once. Holds ``_lock``."""
        t_robot = state.t_s
        if self._t_first is None:
            self._t_first = t_robot
        if self._offered is None:
            return
        why = self._adoption(self._offered, t_robot)
        if why is None:
            return
        self._good, self._offered = self._settled(self._offered), None
        self._adopted_t = t_robot
        self._gen += 1
        self.counters[f"graph_path.adopted.{why}"] += 1
        if self.config.graph_first and self.driver is not self._follower:
            first = self._follower.update(t_robot, np.asarray(state.reduced), self._good, None)
            if first is not None:
                first.message = f"{first.message}; MPC refinement follows"
                self._publish(first, state, 0.0)
                self.counters["graph_first"] += 1

    def _obstacles_now(self) -> tuple[Optional[ObstacleSet], float]:
        """The newest obstacle message as an inflated set (built once per message) and its age
        in seconds (``inf`` before the first). Called by the loop and by the graph_path hook
        (with ``_lock`` held): whichever publishes first builds it."""
        obs = self.inbox.get("obstacles", mark=False)
        if obs.msg is None:
            return None, math.inf
        key = (obs.msg.header.seq, obs.msg.header.stamp_ns)
        if key != self._obs_key:
            self._obs_set = ObstacleSet.from_flat(obs.msg.vertices_m, obs.msg.counts, self.margin_m)
            self._obs_key = key
        return self._obs_set, obs.age_s

    def step(self, now_s: float) -> None:
        st = self.inbox.get("state")
        self.inbox.get("graph_path")  # offers are taken by _on_graph_path
        with self._lock:
            obs_set, _ = self._obstacles_now()
        new_obs = obs_set if obs_set is not self._driver_obs else None  # only a new set
        if not st.fresh:
            self.health = "degraded"
            return  # nothing to anchor the robot clock on; control's expiry brakes it
        state: State = st.msg
        t_robot = state.t_s  # a lower bound of control's clock (module docstring)
        with self._lock:
            self._adopt_offered(state)  # a deferred continuation, or one offered without state
            good, gen = self._good, self._gen
        if self._robot_clock_idle(t_robot, gen, new_obs):
            return
        self._solved_t, self._solved_gen = t_robot, gen
        t0 = time.perf_counter()
        out = self.driver.update(t_robot, np.asarray(state.reduced), good, new_obs)
        self._driver_obs = obs_set  # handed over (not before: a stale-state tick skips it)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        self._solve_ms.append(solve_ms)
        with self._lock:
            if gen != self._gen:  # a newer path was adopted and published during the solve
                self.counters["reference.superseded"] += 1
                return
            if out is None and good is not None and self.driver is not self._follower:
                # the MPC has nothing certified yet for this path (e.g. its first solve
                # failed): the graph path itself is feasible and collision-free by construction
                self.counters["graph_fallbacks"] += 1
                out = self._follower.update(t_robot, np.asarray(state.reduced), good, None)
            if out is None:
                out = self._hold_output(state, t_robot)
            self._publish(out, state, solve_ms)
        if len(self._solve_ms) % 100 == 0:
            p = percentiles(self._solve_ms[-1000:])
            g = percentiles(self._gate_ms[-1000:])
            self.metrics.update(
                {
                    "solve_ms_p50": p["p50"],
                    "solve_ms_p99": p["p99"],
                    "gate_ms_p50": g["p50"],
                    "gate_ms_p99": g["p99"],
                }
            )

    def _robot_clock_idle(self, t_robot: float, gen: int, new_obs) -> bool:
        """Whether this tick has nothing to do: the robot clock moved less than half a period
        since the last solve, and neither the path nor the obstacles changed, nor are they
        stale. The loop runs on the wall clock; a robot slower than real time (the lockstep sim
        on a loaded machine) would otherwise get several solves per robot period, each taking
        the CPU the simulation needs to advance, so the slower it ran the more the MPC took
        (measured on 2 cores: 94 % of a core at a real-time factor of 0.1). Skipped ticks are
        counted (``ticks.robot_clock_idle``); on a real-time robot none is skipped."""
        if gen != self._solved_gen or new_obs is not None or self._stopped:
            return False
        if t_robot - self._solved_t >= 0.5 / self.config.rate_hz - 1e-9:
            return False
        if self.inbox.get("obstacles", mark=False).age_s > self.config.obstacles_timeout_s:
            return False
        self.counters["ticks.robot_clock_idle"] += 1
        return True

    def _settled(self, path: GraphPath) -> GraphPath:
        """``path``, or for one that starts at rest before the robot has settled, the same path
        shifted to start at ``settle_s`` (holding its start until then is feasible: at rest; a
        start planned from the measured state of the hopper hopping in place moves at a few
        mm/s, within ``rest_tol_mps``, which the reference then steps to at ``settle_s``)."""
        t_go = self._t_first + self.config.settle_s
        if path.t0_s >= t_go or np.any(np.abs(_start_of(path)[2:]) > self.config.rest_tol_mps):
            return path
        self.counters["graph_path.settle_shifts"] += 1
        return dataclasses.replace(path, t0_s=t_go)

    def _adoption(self, path: GraphPath, t_robot: float) -> Optional[str]:
        """Why ``path`` replaces the followed one now (``None``: it only continues it and the
        last adoption is younger than ``path_refresh_s``; see the module docstring)."""
        c, cur = self.config, self._good
        if cur is None:
            return "first"
        if self._stopped:  # the followed path failed its check: take the next one at once
            self._resync = False
            return "after_stop"
        if self._resync:  # the robot left its tube: the planner's next path starts where it is
            self._resync = False
            return "resync"
        if path.obstacles_seq != cur.obstacles_seq:
            return "obstacles"
        if not np.array_equal(_goal_of(path), _goal_of(cur)):
            return "goal"
        if c.path_refresh_s is not None and t_robot - self._adopted_t >= c.path_refresh_s:
            return "refresh"
        if path.plan_id != self._deferred_id:  # checked and counted once per path
            if not any(
                continues(r, path, c.continue_tol_m, c.continue_tol_mps)
                for r in reversed(self._recent)
                if r.t0_s <= path.t0_s
            ):
                return "resync"
            self._deferred_id = path.plan_id
            self.counters["graph_path.deferred"] += 1
        return None

    # -- the gate ------------------------------------------------------------------------
    def _publish(self, out: DriverReference, state: State, solve_ms: float) -> None:
        """Vet ``out`` against the obstacles of now and the robot's tube, then publish it, or
        the certified stop that replaces it (:func:`polyhop.planning.safety.vet`). Holds
        ``_lock`` (the loop and the graph_path hook both publish)."""
        c = self.config
        t_robot = state.t_s
        tg = time.perf_counter()
        cand = out.trajectory
        if cand.n_segments > c.max_segments:
            cand = BezierTrajectory(
                cand.control_points[: c.max_segments], cand.durations_s[: c.max_segments], cand.t0_s
            )
        status, message, certified = out.status, out.message, out.certified
        obs_set, obs_age = self._obstacles_now()
        if obs_set is None:  # nothing to certify against: hold, and say so
            if out.status != "hold":
                out = self._hold_output(state, t_robot)
                cand = out.trajectory
            status, certified = "hold", False
            message = "waiting for the first obstacle set: hold (not certified)"
            self.counters["hold.no_obstacles"] += 1
        else:
            stale = obs_age > c.obstacles_timeout_s
            tube = None
            if c.tube_check and out.status != "hold":
                self._count_tube_exit(state, cand)
                tube = (c.stop_tube_scale * self.tube[0], c.stop_tube_scale * self.tube[1])
            v = vet(
                cand,
                t_robot,
                obs_set,
                self.envelope,
                tracked=self._tracked,
                state=np.asarray(state.reduced),
                tube=tube,
                stop_delay_s=c.reference_expiry_s,
                prefer="earliest" if stale else "latest",
                step_s=c.stop_step_s,
                force_stop=f"obstacles {obs_age:.1f} s old" if stale else None,
            )
            if not v.passed:
                reason = "stale_obstacles" if stale else v.reason
                self.counters[f"stop.{reason}"] += 1
                if not v.certified:
                    self.counters["stop.uncertified"] += 1
                text = f"{v.detail} (instead of {out.status} reference)"
                if reason != self._last_stop_reason:
                    log.warning("mpc: %s", text)
                self._last_stop_reason = reason
                status, certified, message = "stop", v.certified, text
                cand = v.trajectory
            else:
                self._last_stop_reason = ""
        self._gate_ms.append(1e3 * (time.perf_counter() - tg))
        if status == "stop":
            self._stopped = True
            self.health = "degraded"
        elif status != "hold":
            self._stopped = False
            self._hold = None  # a path is followed: a later hold starts where the robot is then
            # driver: graph was asked for, but it is not the stack at its best
            self.health = "ok" if self.driver is not self._follower else "degraded"
        else:
            self.health = "degraded"
        src = self._good if status not in ("hold",) else None
        self.pub.put(
            Reference(
                header=self.pub.header(),
                plan_id=src.plan_id if src else -1,
                status=status,
                message=message[:4000],
                t0_s=cand.t0_s,
                control_points_m=cand.control_points,
                durations_s=cand.durations_s,
                obstacles_seq=src.obstacles_seq if src else -1,
                obstacles_stamp_ns=src.obstacles_stamp_ns if src else -1,
                graph_stamp_ns=src.header.stamp_ns if src else -1,
                solve_ms=solve_ms,
                expires_s=t_robot + c.reference_expiry_s,
                certified=certified,
            )
        )
        self.counters[f"reference.{status}"] += 1
        self._tracked = cand
        if status != "hold":
            self._recent.append(cand)

    _last_stop_reason = ""
    _in_tube = True

    def _count_tube_exit(self, state: State, ref: BezierTrajectory) -> None:
        """Count the robot leaving its tube box around ``ref`` (one exit per excursion) and,
        when its position is outside (:func:`~polyhop.planning.safety.resync_needed`), resync:
        the next offered path is adopted at once (the planner plans it from the measured state
        while the robot is outside). A velocity error alone is counted only."""
        measured, ref_state = np.asarray(state.reduced), state_at(ref, state.t_s)
        ep, ev = tube_excess(measured, ref_state, *self.tube)
        inside = ep <= 0.0 and ev <= 0.0
        if not inside:
            self.counters["tube_exit_ticks"] += 1
            if resync_needed(measured, ref_state, self.tube[0]):
                self._resync = True
            if self._in_tube:
                self.counters["tube_exits"] += 1
                log.info(
                    "mpc: robot left its tube by %.3f m / %.3f m/s%s",
                    max(ep, 0.0),
                    max(ev, 0.0),
                    ": resync" if self._resync else " (velocity only)",
                )
        self._in_tube = inside

    def _hold_output(self, state: State, t_robot: float) -> DriverReference:
        """Before the first path: stay where the robot was when holding began (a stop from the
        measured state then, kept: the hold does not creep with the hopping robot)."""
        if self._hold is None:
            empty = (
                self._obs_set
                if self._obs_set is not None
                else ObstacleSet.from_polygons([], self.margin_m)
            )
            stop = stop_from_state(np.asarray(state.reduced), t_robot, empty, self.envelope)
            self._hold = DriverReference(
                "hold", stop.trajectory, "no graph path yet: hold position", stop.certified
            )
        return self._hold

    def report(self) -> dict:
        return {
            "solve_ms": percentiles(self._solve_ms),
            "gate_ms": percentiles(self._gate_ms),
            "ticks": len(self._solve_ms),
            "driver": type(self.driver).__name__ if self.driver else None,
        }
