"""``polyhop service mpc``: receding-horizon refinement of the graph path, ≥ 100 Hz.

Inputs (latest value): ``graph_path`` (planner; a new one wakes the loop at once), ``state``
(control), ``obstacles``. Output: ``reference`` every tick, on the robot clock.

The refinement itself is a :class:`RecedingDriver` — the small interface below. The service
uses the MPC of :mod:`polyhop.planning.receding` when that module provides
``make_driver(robot, limits, config, workspace) -> RecedingDriver``; without it (or with
``driver: graph``) it uses :class:`GraphFollower`, which publishes the remaining part of the
latest good graph path unchanged (status ``fallback``): dynamically feasible and collision-free
by construction of the graph (paper Theorem 1 + cut), only not shortened by the MPC. The same
follower stands in whenever the MPC driver has no certified reference for the current path yet
(``None``, e.g. its first solve after a new path failed): counted as ``graph_fallbacks``.

The robot clock "now" is estimated as ``state.t_s + (time since that state arrived)``.
"""

from __future__ import annotations

import importlib
import logging
import time
from dataclasses import dataclass
from typing import Literal, Optional, Protocol

import numpy as np

from polyhop.deploy.messages import GraphPath, Obstacles, Reference, State
from polyhop.deploy.service import Service, ServiceContext, percentiles

__all__ = ["MpcServiceConfig", "MpcService", "RecedingDriver", "DriverOutput", "GraphFollower"]

log = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class MpcServiceConfig:
    rate_hz: float = 100.0  # reference publication rate
    driver: Literal["auto", "mpc", "graph"] = "auto"  # auto: the MPC if available, else graph
    state_timeout_s: float = 0.5  # a state older than this: publish a hold reference
    obstacles_timeout_s: float = 2.0  # obstacles older than this are ignored by the driver
    hold_duration_s: float = 1.0  # duration of the single segment of a hold reference
    max_segments: int = 400  # longest reference published (segments beyond are cut off)
    # On a new graph path, publish it at once (it is cut against the newest obstacles, so it
    # is already a safe answer to an obstacle change) before the MPC refines it in the same
    # tick: the obstacle-change -> reference latency then does not include the MPC solve.
    graph_first: bool = True

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if not self.max_segments >= 1:
            raise ValueError(f"max_segments must be >= 1, got {self.max_segments!r}")


@dataclass
class DriverOutput:
    """One tick of a :class:`RecedingDriver`.

    Attributes:
        status: ``ok`` (refined), ``fallback`` (warm start / graph path), ``hold`` (no plan).
        control_points_m: ``(S, 4, 2)`` float64, metres, world frame.
        durations_s: ``(S,)`` float64.
        t0_s: robot clock at which the first segment starts.
        message: one line for a person.
    """

    status: str
    control_points_m: np.ndarray
    durations_s: np.ndarray
    t0_s: float
    message: str = ""


class RecedingDriver(Protocol):
    """The interface the MPC service drives (one call per tick, bounded time, never raises for
    an outcome: a failed solve returns its warm start with status ``fallback``)."""

    def update(self, now_s: float, state: np.ndarray, path: Optional[GraphPath],
               obstacles: Optional[list[np.ndarray]]) -> Optional[DriverOutput]:
        """Args: robot-clock time (s); reduced state ``(4,)`` ``[x, y, vx, vy]``; the latest
        *good* graph path (``None`` before the first); obstacle polygons ``(k_i, 2)`` (world,
        metres, not inflated) when a new set arrived, else ``None`` (keep the previous set).
        Returns ``None`` when it has nothing."""


class GraphFollower:
    """Publishes the rest of the latest good graph path as it is (see module docstring)."""

    def __init__(self) -> None:
        self._path: Optional[GraphPath] = None
        self._starts = np.zeros(0)

    def update(self, now_s: float, state: np.ndarray, path: Optional[GraphPath],
               obstacles: Optional[list[np.ndarray]]) -> Optional[DriverOutput]:
        if path is None:
            return None
        if path is not self._path:
            self._path = path
            self._starts = path.t0_s + np.concatenate([[0.0], np.cumsum(path.durations_s)])
        # drop segments that ended before now (keep the last one: it holds the goal)
        k = int(np.clip(np.searchsorted(self._starts, now_s, side="right") - 1, 0,
                        len(path.durations_s) - 1))
        return DriverOutput("fallback", path.control_points_m[k:], path.durations_s[k:],
                            float(self._starts[k]), f"graph path {path.plan_id} (no MPC)")


def _load_mpc_driver(ctx: ServiceContext, scenario_limits, workspace
                     ) -> Optional[RecedingDriver]:
    try:
        mod = importlib.import_module("polyhop.planning.receding")
    except ImportError:
        return None
    make = getattr(mod, "make_driver", None)
    if make is None:
        log.warning("mpc: polyhop.planning.receding has no make_driver(robot, limits, config); "
                    "using the graph follower")
        return None
    from polyhop.robot import load_robot

    return make(load_robot(ctx.robot_config), scenario_limits, None, workspace)


class MpcService(Service):
    NAME = "mpc"
    CONFIG = MpcServiceConfig
    WAKE_ON_INPUT = True

    def __init__(self, config: MpcServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.driver: Optional[RecedingDriver] = None
        self._follower = GraphFollower()
        self._good: Optional[GraphPath] = None
        self._hold_xy: Optional[np.ndarray] = None
        self._solve_ms: list[float] = []

    def configure(self) -> None:
        c = self.config
        if c.driver in ("auto", "mpc"):
            limits, workspace = None, None
            if self.ctx.scenario is not None:
                from polyhop.planning.planfile import resolve_limits
                from polyhop.planning.scenario import load_scenario
                from polyhop.robot import load_robot

                scenario = load_scenario(self.ctx.scenario)
                limits = resolve_limits(load_robot(self.ctx.robot_config), scenario)
                workspace = scenario.workspace
            self.driver = _load_mpc_driver(self.ctx, limits, workspace)
            if self.driver is None and c.driver == "mpc":
                raise RuntimeError("driver: mpc, but polyhop.planning.receding.make_driver is "
                                   "not available")
        self._follower = GraphFollower()
        if self.driver is None:
            self.driver = self._follower
        self.metrics["driver_is_mpc"] = float(self.driver is not self._follower)
        log.info("mpc: driver %s", type(self.driver).__name__)
        bus = self.ctx.bus
        bus.subscribe(self.inbox, "graph_path", GraphPath, timeout_s=float("inf"),
                      on_message=self.wake_on)
        bus.subscribe(self.inbox, "state", State, timeout_s=c.state_timeout_s)
        bus.subscribe(self.inbox, "obstacles", Obstacles, timeout_s=c.obstacles_timeout_s)
        self.pub = bus.publisher(Reference, realtime=True)

    def step(self, now_s: float) -> None:
        st = self.inbox.get("state")
        gp = self.inbox.get("graph_path")
        fresh_path = False
        if gp.new and gp.msg is not None:
            if gp.msg.ok and (self._good is None or gp.msg.plan_id != self._good.plan_id):
                self._good = gp.msg  # a republished plan (same plan_id) changes nothing
                fresh_path = True
            elif not gp.msg.ok:
                self.counters[f"graph_path.{gp.msg.status}"] += 1
        if not st.fresh:
            self.health = "degraded"
            return  # nothing to anchor the robot clock on; control holds its last reference
        state: State = st.msg
        t_robot = state.t_s + st.age_s
        if fresh_path and self.config.graph_first and self.driver is not self._follower:
            first = self._follower.update(t_robot, np.asarray(state.reduced), self._good, None)
            if first is not None:
                first.message = f"{first.message}; MPC refinement follows"
                self._publish(first, 0.0)
                self.counters["graph_first"] += 1
        obs = self.inbox.get("obstacles")
        # only a new set is handed over; None tells the driver to keep the set it has
        polys = obs.msg.polygons if obs.new and obs.fresh and obs.msg is not None else None
        t0 = time.perf_counter()
        out = self.driver.update(t_robot, np.asarray(state.reduced), self._good, polys)
        solve_ms = 1e3 * (time.perf_counter() - t0)
        self._solve_ms.append(solve_ms)
        if out is None and self._good is not None and self.driver is not self._follower:
            # the MPC has nothing certified yet for this path (e.g. its first solve failed):
            # the graph path itself is feasible and collision-free by construction
            self.counters["graph_fallbacks"] += 1
            out = self._follower.update(t_robot, np.asarray(state.reduced), self._good, None)
        if out is None:
            out = self._hold(state, t_robot)
        else:
            self._hold_xy = None
        self.health = "ok" if out.status != "hold" else "degraded"
        self._publish(out, solve_ms)
        if len(self._solve_ms) % 100 == 0:
            p = percentiles(self._solve_ms[-1000:])
            self.metrics.update({"solve_ms_p50": p["p50"], "solve_ms_p99": p["p99"]})

    def _publish(self, out: DriverOutput, solve_ms: float) -> None:
        cp = out.control_points_m[: self.config.max_segments]
        du = out.durations_s[: self.config.max_segments]
        src = self._good if out.status != "hold" else None
        self.pub.put(Reference(
            header=self.pub.header(), plan_id=src.plan_id if src else -1, status=out.status,
            message=out.message[:4000], t0_s=out.t0_s, control_points_m=cp, durations_s=du,
            obstacles_seq=src.obstacles_seq if src else -1,
            obstacles_stamp_ns=src.obstacles_stamp_ns if src else -1,
            graph_stamp_ns=src.header.stamp_ns if src else -1, solve_ms=solve_ms))
        self.counters[f"reference.{out.status}"] += 1

    def _hold(self, state: State, t_robot: float) -> DriverOutput:
        if self._hold_xy is None:
            self._hold_xy = np.array(state.reduced[:2], dtype=float)
        cp = np.repeat(self._hold_xy[None, None, :], 4, axis=1)
        return DriverOutput("hold", cp, np.array([self.config.hold_duration_s]), t_robot,
                            "no graph path yet: hold position")

    def report(self) -> dict:
        return {"solve_ms": percentiles(self._solve_ms), "ticks": len(self._solve_ms),
                "driver": type(self.driver).__name__ if self.driver else None}
