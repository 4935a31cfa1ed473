"""Receding-horizon refinement of a graph path (paper §III-D, Theorem 2), and of a whole plan.

**Timing.** The reference is the graph trajectory ``g`` on its own clock: knot ``k`` of a solve
anchored at graph time ``τ_a`` has reference ``r_k = g(τ_a + k dt)``, and beyond the end of the
path the goal held at rest. Solves are anchored on the ``dt`` grid of the path
(``τ_a = j dt``; the graph's segment duration is a multiple of ``dt``), which is what makes every
warm start *exactly* feasible and Theorem 2's argument go through as written:

* the first warm start is the graph path from ``τ_a``, subdivided at ``dt`` (Property 3: the
  pieces' control points are convex combinations of the edge's, so ``F_dt`` holds and the hulls
  stay inside the collision-free edge hulls);
* later ones are the previous solution shifted by the ``m`` grid steps that have passed,
  extended by the next ``m`` graph pieces (the previous solution ends at ``x_N = r_N``, a graph
  state, from which the graph continues).

The terminal constraint ``x_N = r_N`` pins progress to the graph's timing, so the MPC shortens
the path (its dominant path-length term straightens it and evens out the speed, removing the
graph's stops at rest nodes) but does not make it faster. Re-timing the reference by progress
was considered and left out: a re-timed reference is not a chain of ``dt`` pieces of the graph,
so no warm start would be feasible by construction and the recursive-feasibility proof (the
graph path is the certificate) would be lost. What *can* be re-timed exactly is a finished,
checked chain as a whole: :func:`time_scale` shrinks every segment's duration by a common factor
within the velocity and acceleration limits (same control points, so the same clearance). It is
reported in the benchmarks and not used by the driver; it rarely helps, because the refined
chain starts and stops at the acceleration limit.

**Driver.** :class:`RecedingHorizon` is what the MPC service calls at its own rate: it anchors
the solve at the first grid knot at or after "now", re-solves the same window between grid
points (new obstacles, one more SQP iteration) and shifts at a grid point. The reference it
returns starts one step before the anchor (the segment being tracked now), so the value at "now"
never jumps, and always passed its checks; when a solve fails, the checked warm start is returned
instead (status ``fallback``), and when no chain can be certified the last reference of this
path is kept, or, before there is one, the graph path itself is returned (status ``fallback``:
feasible and collision-free by construction), so once a path is set it never returns None.
The measured state is not fed back (tube MPC: the tracker keeps the robot in its tube around
the reference; the planner replans from the measured state). :func:`make_driver` adapts it to
the service's messages.

**Whole plans.** :func:`refine_trajectory` runs the same receding horizon on the exact double
integrator from start to goal, keeping ``refine_stride_steps`` steps per solve and, from the
solve whose window reaches the goal, all of them; every kept piece was checked, consecutive
pieces share their boundary state, and the last one ends at ``x_N = r_N`` = the goal exactly.
A single solve over the whole path was the alternative; it needs a QP structure per plan length
and, with hundreds of steps, many more ADMM iterations, while the receding solves reuse the
50-step structure the robot runs.

The mathematics and what differs from the paper: docs/design.md §5.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from typing import Any, Optional, Sequence

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.mpc import Mpc, MpcResult, MpcStatus
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import MpcConfig, ReferenceLimits, RobotConfig

__all__ = [
    "graph_knots",
    "ReferenceWindow",
    "DriverReference",
    "RecedingHorizon",
    "RefineResult",
    "refine_plan",
    "refine_trajectory",
    "offline_config",
    "time_scale",
    "arc_length",
    "make_driver",
]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]


def graph_knots(graph: BezierTrajectory, dt_s: float) -> _F64:
    """States of the graph trajectory at every multiple of ``dt``.

    Args:
        graph: the graph trajectory (cubic segments whose durations are multiples of ``dt``).
        dt_s: step, seconds.

    Returns:
        ``(M + 1, 4)`` float64 ``[x, y, vx, vy]`` at ``t = 0, dt, ..., M dt`` (``M dt`` = the
        duration). The chain of cubics through them *is* the subdivided graph trajectory.

    Raises:
        ValueError: a segment duration is not a multiple of ``dt`` (from ``subdivide``).
    """
    sub = graph.subdivide(dt_s)
    cp, du = sub.control_points, sub.durations_s[:, None]
    p = sub.degree
    states = np.empty((sub.n_segments + 1, 4))
    states[:-1, :2] = cp[:, 0]
    states[:-1, 2:] = p * (cp[:, 1] - cp[:, 0]) / du
    states[-1, :2] = cp[-1, -1]
    states[-1, 2:] = p * (cp[-1, -1] - cp[-1, -2]) / du[-1]
    return states


@dataclasses.dataclass(frozen=True)
class ReferenceWindow:
    """The graph path as seen by the MPC: its knots and the goal held after its end.

    Attributes:
        knots: ``(M + 1, 4)`` float64 graph states at multiples of ``dt``.
        dt_s: the step.
        holds: whether the goal is at rest (so it can be held after the end).
    """

    knots: _F64
    dt_s: float
    holds: bool

    @classmethod
    def from_graph(cls, graph: BezierTrajectory, dt_s: float) -> "ReferenceWindow":
        """Knots of ``graph`` at ``dt``; a final speed below 1e-9 m/s (rounding of the
        subdivision) is snapped to rest."""
        knots = graph_knots(graph, dt_s)
        holds = bool(np.all(np.abs(knots[-1, 2:]) <= 1e-9))
        if holds:
            knots[-1, 2:] = 0.0
        knots.setflags(write=False)
        return cls(knots, float(dt_s), holds)

    @property
    def steps(self) -> int:
        """``M``, grid steps of the path."""
        return int(self.knots.shape[0]) - 1

    def states(self, j: int, count: int) -> Optional[_F64]:
        """Knots ``j .. j + count - 1`` (``(count, 4)``), padded with the goal at rest.

        Returns:
            None when the window runs past the end of a path whose goal is not at rest.
        """
        m = self.steps
        if j + count - 1 > m and not self.holds:
            return None
        idx = np.minimum(np.arange(j, j + count), m)
        return self.knots[idx]


@dataclasses.dataclass
class DriverReference:
    """One tick of a receding-horizon driver: what it hands the tracker (through the MPC
    service's gate, which re-checks it against the obstacles of now).

    Attributes:
        status: ``ok`` (refined), ``fallback`` (a checked warm start, the previous reference or
            the graph path), ``hold`` (no plan: hold a point).
        trajectory: ``(S, 4, 2)`` cubic pieces, metres, world frame, started at its ``t0_s``
            on the robot clock (one step before the anchor for the MPC's).
        message: one line for a person.
        certified: it passed its checks (a driver returns only checked references).
        mpc: the MPC result behind it (None when no solve ran).
    """

    status: str
    trajectory: BezierTrajectory
    message: str = ""
    certified: bool = True
    mpc: Optional[MpcResult] = None


class RecedingHorizon:
    """Receding-horizon MPC over the latest graph path, anchored on the path's ``dt`` grid.

    Args:
        mpc: the MPC (its horizon ``N``, step ``dt`` and weights).
        resolve_within_step: between grid points, re-solve the current window (new obstacles,
            one more SQP iteration) instead of returning the last reference unchanged.
    """

    def __init__(
        self, mpc: Mpc, *, resolve_within_step: bool = True, tube: Optional[_F64] = None
    ) -> None:
        self.mpc = mpc
        self.resolve_within_step = resolve_within_step
        # MPC_ic (paper eq. MPC_ic, MpcConfig.initial_constraint "measured"): the tube E as
        # (4,) half-widths [e_p, e_p, e_v, e_v]; None: the nominal MPC (x_0 = the warm start's)
        self.tube = None if tube is None else np.broadcast_to(np.asarray(tube, float), (4,))
        self.window: Optional[ReferenceWindow] = None
        self.path_t0_s = 0.0
        self._j = -1  # grid index of the current anchor
        self._states: Optional[_F64] = None  # (N + 1, 4) checked chain from the anchor
        self._prefix: Optional[_F64] = None  # (2, 4) the step ending at the anchor
        self._last: Optional[DriverReference] = None
        self.counts: dict[str, int] = {}

    @property
    def chain_states(self) -> Optional[_F64]:
        """``(N + 1, 4)`` the current checked chain from the anchor (the next warm start)."""
        return self._states

    # -- inputs --------------------------------------------------------------------------
    def set_path(self, graph: BezierTrajectory) -> None:
        """Start following a new graph path (from its ``t0_s`` on the clock).

        Raises:
            ValueError: its segment durations are not multiples of ``dt``.
        """
        self.window = ReferenceWindow.from_graph(graph, self.mpc.dt)
        self.path_t0_s = graph.t0_s
        self._j, self._states, self._prefix, self._last = -1, None, None, None

    # -- one tick ------------------------------------------------------------------------
    def anchor_index(self, now_s: float) -> int:
        """Grid index of the first knot at or after ``now_s`` (never moves backwards)."""
        j = math.ceil((now_s - self.path_t0_s) / self.mpc.dt - 1e-9)
        return max(j, self._j, 0)

    def _initial_box(
        self, j: int, measured: Optional[tuple[float, _F64]]
    ) -> tuple[Optional[_F64], Optional[_F64]]:
        """MPC_ic: ``(x_init, half-widths)`` of the box ``x_0`` may take at anchor ``j``: the
        measured state moved to the anchor's time ``t_j`` at constant velocity, widened by the
        tube and by what that prediction can miss (``amax δ²/2``, ``amax δ``). ``(None, None)``:
        nominal (no measurement, or the option off)."""
        if self.tube is None or measured is None:
            return None, None
        t_meas, x = measured
        x = np.asarray(x, dtype=float)
        delta = max(self.path_t0_s + j * self.mpc.dt - t_meas, 0.0)
        a = float(self.mpc.limits.amax_mps2)
        pred = np.concatenate([x[:2] + x[2:] * delta, x[2:]])
        slack = np.array([0.5 * a * delta**2] * 2 + [a * delta] * 2)
        return pred, self.tube + slack

    def step(
        self, now_s: float, obstacles: ObstacleSet, measured: Optional[tuple[float, _F64]] = None
    ) -> Optional[DriverReference]:
        """Refine the path for clock time ``now_s`` against this tick's obstacles.

        Args:
            now_s: clock time.
            obstacles: inflated obstacles.
            measured: ``(t_s, (4,) state)`` the robot's measured reduced state; used by MPC_ic
                (``tube`` given): ``x_0`` is then free in the box around it (paper eq.
                MPC_ic) instead of pinned to the warm start's ``x_0``. The step being tracked
                now (from the knot before the anchor to ``x_0``) must stay feasible and
                collision-free for the new ``x_0``; where it does not, this tick solves the
                nominal problem (counted ``ic_nominal``). A warm start outside the box (the
                robot out of its tube) is not certified: ``ic_outside`` and the nominal solve.

        Returns:
            The reference (a checked chain, or the graph path while none is certified yet),
            or None before any path was set.
        """
        window = self.window
        if window is None:
            return None
        mpc, n = self.mpc, self.mpc.N
        j = self.anchor_index(now_s)
        shift = j - self._j if self._states is not None else None
        if shift == 0 and not self.resolve_within_step and self._last is not None:
            return self._last
        warm, prefix = self._warm(window, j, shift)
        ref = window.states(j, n + 1)
        if warm is None or ref is None:
            return self._keep(
                window, j, "the window passes the end of a path whose goal is not at rest"
            )
        if prefix is not None and self._states is None and not self._feasible(prefix, obstacles):
            return self._keep(window, j, "the graph step being tracked now is not feasible")
        res = None
        x_init, box = self._initial_box(j, measured)
        if x_init is not None:
            if np.all(np.abs(warm[0] - x_init) <= box):
                res = mpc.solve(x_init, ref, warm, obstacles, initial_tube=box, dual_shift=shift)
                if res.trajectory is None:
                    self._count("ic_nominal")  # solve the nominal problem instead
                    res = None
                elif prefix is not None and not np.array_equal(res.states[0], warm[0]):
                    moved = np.stack([prefix[0], res.states[0]])
                    if not self._feasible(moved, obstacles):
                        self._count("ic_nominal")  # the step being tracked would break
                        res = None
                    else:
                        prefix = moved
            else:
                self._count("ic_outside")  # the robot is not in its tube around x_0
        if res is None:
            res = mpc.solve(warm[0], ref, warm, obstacles, dual_shift=shift)
        self.counts[res.status.value] = self.counts.get(res.status.value, 0) + 1
        if res.trajectory is None:
            return self._keep(window, j, f"MPC input infeasible ({res.message})", res)
        self._j, self._states, self._prefix = j, res.states, prefix
        status = "ok" if res.status is MpcStatus.OK else "fallback"
        self._last = self._output(status, res.message, res, res.trajectory)
        return self._last

    def _count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def _warm(
        self, window: ReferenceWindow, j: int, shift: Optional[int]
    ) -> tuple[Optional[_F64], Optional[_F64]]:
        """Warm start ``(N + 1, 4)`` for anchor ``j`` and the step ``(2, 4)`` before it
        (``shift``: grid steps since the last anchor, None when there is no chain yet)."""
        n = self.mpc.N
        states = self._states
        if shift is None or states is None or shift > n:
            warm = window.states(j, n + 1)
            prefix = window.states(j - 1, 2) if j > 0 else None
            return warm, prefix
        tail = window.states(self._j + n + 1, shift) if shift else np.empty((0, 4))
        if tail is None:
            return None, None
        warm = np.concatenate([states[shift:], tail])
        prefix = states[shift - 1 : shift + 1] if shift else self._prefix
        return warm, prefix

    def _feasible(self, states: _F64, obstacles: ObstacleSet) -> bool:
        """Whether the chain through ``states`` meets ``F_dt`` and misses every obstacle."""
        return self.mpc.feasible(states, obstacles)

    def _output(
        self, status: str, message: str, res: MpcResult, trajectory: BezierTrajectory
    ) -> DriverReference:
        """The reference of a solve (``trajectory``: its chain, ``res.trajectory``)."""
        cp = trajectory.control_points
        t_anchor = self.path_t0_s + self._j * self.mpc.dt
        if self._prefix is not None:
            cp = np.concatenate([self.mpc.control_points(self._prefix), cp])
            t_anchor -= self.mpc.dt
        return DriverReference(
            status,
            BezierTrajectory(cp, np.full(cp.shape[0], self.mpc.dt), t_anchor),
            message,
            mpc=res,
        )

    def _keep(
        self, window: ReferenceWindow, j: int, why: str, res: Optional[MpcResult] = None
    ) -> DriverReference:
        """No new certified chain: the last reference of this path stays valid (it was
        checked); before there is one (the first solve after :meth:`set_path` failed), the
        graph path itself from the step containing ``now`` (anchor ``j``), which is feasible and
        collision-free by construction (Theorem 1 + cut). It is not remembered as the last
        reference, so the next tick tries to certify a chain of this path again."""
        self.counts["kept"] = self.counts.get("kept", 0) + 1
        log.debug("receding: %s", why)
        if self._last is not None:
            return dataclasses.replace(
                self._last, status="fallback", message=f"{why}; keeping the last reference", mpc=res
            )
        self.counts["graph"] = self.counts.get("graph", 0) + 1
        knots = window.knots
        k = min(max(j - 1, 0), knots.shape[0] - 2)  # the step being tracked now
        cp = self.mpc.control_points(knots[k:])
        return DriverReference(
            "fallback",
            BezierTrajectory(
                cp, np.full(cp.shape[0], self.mpc.dt), self.path_t0_s + k * self.mpc.dt
            ),
            f"{why}; following the graph path",
            mpc=res,
        )


# ------------------------------------------------------------------------ whole plans
def arc_length(traj: BezierTrajectory, per_segment: int = 64) -> float:
    """Arc length of a trajectory by dense sampling (metres)."""
    _, pos, _, _ = traj.sample(per_segment)
    return float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())


@dataclasses.dataclass
class RefineResult:
    """A refined whole plan.

    Attributes:
        trajectory: the refined chain (segments of ``dt``), or the graph trajectory when the
            refinement did not shorten it or failed.
        refined: whether ``trajectory`` is the MPC's.
        status: the MPC status, or why the graph trajectory was kept.
        length_m: arc length of ``trajectory``.
        graph_length_m: arc length of the graph trajectory.
        solves: MPC solves run.
        elapsed_ms: wall time.
    """

    trajectory: BezierTrajectory
    refined: bool
    status: str
    length_m: float
    graph_length_m: float
    solves: int
    elapsed_ms: float


def refine_trajectory(
    graph: BezierTrajectory, mpc: Mpc, obstacles: ObstacleSet, *, stride: Optional[int] = None
) -> RefineResult:
    """Refine a whole graph trajectory, start to goal, with the receding-horizon MPC.

    The driver runs on the exact double integrator: each solve keeps its first ``stride``
    steps (they become the plan), the next solve starts from the state they end at, and the
    solve whose window reaches the end of the path keeps all its steps, ending exactly at the
    goal (``x_N = r_N``). Every kept step passed its solve's check, and consecutive pieces
    share their boundary state, so the result is C¹ and satisfies the plan contract. Paths
    shorter than the horizon are solved once with a horizon of their own length.

    Args:
        graph: the graph trajectory (start → goal; durations multiples of ``dt``).
        mpc: the MPC (``N`` steps); a shorter MPC is built for a shorter path.
        obstacles: inflated obstacles.
        stride: steps kept per solve (clipped to ``1..N``; default the config's
            ``refine_stride_steps``).

    Returns:
        The :class:`RefineResult`; the graph trajectory is kept (subdivided at ``dt``) if
        anything fails or the refined path would be longer.
    """
    t0 = time.perf_counter()
    window = ReferenceWindow.from_graph(graph, mpc.dt)
    m, n = window.steps, mpc.N
    if m < n:
        mpc = Mpc(mpc.config, mpc.limits, mpc.position_box, horizon_steps=m)
        n = m
    stride = int(min(max(mpc.config.refine_stride_steps if stride is None else stride, 1), n))
    kept = [window.knots[:1]]
    j, j_prev, states, solves, status, res = 0, 0, None, 0, "ok", None
    while True:
        ref = window.states(j, n + 1)
        # never None: n <= m and j <= m - n, so the window ends at or before the path's end
        assert ref is not None
        if states is None:
            warm = ref
        else:  # the previous solution from this anchor on, then the graph (exactly feasible)
            shift = j - j_prev
            warm = np.concatenate([states[shift:], window.states(j_prev + n + 1, shift)])
        res = mpc.solve(
            warm[0], ref, warm, obstacles, dual_shift=None if states is None else j - j_prev
        )
        solves += 1
        if res.trajectory is None:  # not for a feasible graph path; keep the graph then
            status = res.status.value
            break
        if res.status is not MpcStatus.OK:
            status = res.status.value
        states = res.states
        if j + n >= m:
            kept.append(states[1:])
            break
        nxt = min(j + stride, m - n)
        kept.append(states[1 : nxt - j + 1])
        j_prev, j = j, nxt
    graph_len = arc_length(graph)
    elapsed = 1e3 * (time.perf_counter() - t0)
    if res is not None and res.trajectory is not None:
        chain = np.concatenate(kept)
        chain[0], chain[-1] = window.knots[0], window.knots[-1]
        traj = BezierTrajectory.from_states(chain, mpc.dt)
        length = arc_length(traj)
        if length <= graph_len * (1.0 + 1e-9):
            return RefineResult(traj, True, status, length, graph_len, solves, elapsed)
        status = f"refined path longer ({length:.4f} m > {graph_len:.4f} m)"
    sub = graph.subdivide(mpc.dt)
    return RefineResult(sub, False, status, graph_len, graph_len, solves, elapsed)


def offline_config(config: MpcConfig) -> MpcConfig:
    """The MPC settings for refining a whole plan: no real-time budget, so the ``refine_*``
    iteration limits replace the per-tick ones."""
    return dataclasses.replace(
        config, max_iter=config.refine_max_iter, sqp_iterations=config.refine_sqp_iterations
    )


def refine_plan(
    result: Any,
    planner: Any,
    obstacles: ObstacleSet | Sequence[_F64],
    robot: RobotConfig,
    *,
    stride: Optional[int] = None,
) -> RefineResult:
    """Refine a :class:`~polyhop.planning.planner.PlanResult` in place (``trajectory``).

    Args:
        result: an ``ok`` plan; its ``trajectory`` and ``timings_ms["refine"]`` are set.
        planner: the planner that made it (limits and the plannable box).
        obstacles: the obstacles it was planned against (inflated set or raw polygons).
        robot: robot config (its ``mpc`` section, with the ``refine_*`` settings).
        stride: see :func:`refine_trajectory`.

    Returns:
        The :class:`RefineResult`.
    """
    t0 = time.perf_counter()
    graph = result.graph_trajectory
    obs = (
        obstacles
        if isinstance(obstacles, ObstacleSet)
        else ObstacleSet.from_polygons(list(obstacles), planner.limits.margin_m)
    )
    try:
        mpc = Mpc(offline_config(robot.mpc), planner.limits, planner.node_box)
        out = refine_trajectory(graph, mpc, obs, stride=stride)
    except ValueError as exc:  # e.g. edge durations that are not multiples of dt
        log.warning("refine_plan: keeping the graph trajectory: %s", exc)
        length = arc_length(graph)
        out = RefineResult(
            graph, False, str(exc), length, length, 0, 1e3 * (time.perf_counter() - t0)
        )
    result.trajectory = out.trajectory
    result.timings_ms["refine"] = out.elapsed_ms
    return out


def time_scale(traj: BezierTrajectory, limits: ReferenceLimits) -> tuple[BezierTrajectory, float]:
    """Traverse a chain faster by a common factor, exactly within the limits.

    Dividing every duration by ``σ`` keeps the control points (so every clearance and the
    hulls are unchanged) and multiplies velocity control points by ``σ`` and acceleration ones
    by ``σ²``, so ``σ = min(vmax / max|V|, sqrt(amax / max|A|))`` keeps both limits. Velocities
    at the ends scale too, so only a chain that starts and ends at rest is scaled.

    Returns:
        ``(scaled trajectory, σ >= 1)``; ``σ = 1`` and the input when it does not apply.
    """
    cp, du = traj.control_points, traj.durations_s[:, None, None]
    p = traj.degree
    vel = p * np.diff(cp, axis=1) / du
    acc = (p - 1) * np.diff(vel, axis=1) / du
    if np.abs(vel[0, 0]).max() > 0.0 or np.abs(vel[-1, -1]).max() > 0.0:
        return traj, 1.0
    vm, am = float(np.abs(vel).max()), float(np.abs(acc).max())
    sigma = min(
        limits.vmax_mps / vm if vm > 0 else np.inf,
        math.sqrt(limits.amax_mps2 / am) if am > 0 else np.inf,
    )
    sigma = float(sigma * (1.0 - 1e-12))
    if not np.isfinite(sigma) or sigma <= 1.0:
        return traj, 1.0
    return BezierTrajectory(cp, traj.durations_s / sigma, traj.t0_s), sigma


# ------------------------------------------------------------------------ the MPC service
class MpcDriver:
    """Adapter from the MPC service's messages to :class:`RecedingHorizon`.

    Implements ``update(now_s, state, path, obstacles)`` of
    :class:`polyhop.deploy.mpc_service.RecedingDriver`: ``path`` is the latest good
    ``GraphPath`` message (its ``trajectory()``, on the robot clock), ``obstacles`` the
    set inflated by the limits' margin when a new one arrived, or None (the last set is kept).
    The measured state is not fed back (tube MPC: the tracker keeps the robot within its
    tube of the reference; the planner replans from the measured state).
    """

    def __init__(self, horizon: RecedingHorizon, margin_m: float) -> None:
        self.horizon = horizon
        self.margin_m = float(margin_m)
        self._path_key: Optional[tuple[object, float, int]] = None
        self._obstacles: Optional[ObstacleSet] = None

    def update(
        self, now_s: float, state: _F64, path: Any, obstacles: Optional[ObstacleSet]
    ) -> Optional[DriverReference]:
        if path is None:
            return None
        key = (getattr(path, "plan_id", None), float(path.t0_s), id(path))
        if key != self._path_key:
            try:
                self.horizon.set_path(path.trajectory())
            except ValueError as exc:
                log.warning("mpc driver: cannot follow graph path: %s", exc)
                return None
            self._path_key = key
        if obstacles is not None:
            if obstacles.margin_m != self.margin_m:
                raise ValueError(
                    f"obstacles inflated by {obstacles.margin_m!r} m, the driver's "
                    f"margin is {self.margin_m!r} m"
                )
            self._obstacles = obstacles
        if self._obstacles is None:
            self._obstacles = ObstacleSet.from_polygons([], self.margin_m)
        return self.horizon.step(now_s, self._obstacles, (now_s, np.asarray(state, float)))


def make_driver(
    robot: RobotConfig,
    limits: Optional[ReferenceLimits] = None,
    config: Optional[MpcConfig] = None,
    workspace: Optional[Sequence[float]] = None,
) -> MpcDriver:
    """The MPC service's driver (see :mod:`polyhop.deploy.mpc_service`).

    Args:
        robot: robot config (limits and, unless ``config`` is given, the ``mpc`` section).
        limits: reference limits (default ``robot.reference_limits()``).
        config: MPC settings (default ``robot.mpc``).
        workspace: ``(xmin, ymin, xmax, ymax)`` metres; shrunk by the tube it bounds every
            control point. Without it the box is effectively unbounded (±1e4 m), and only the
            obstacles and the graph path keep the reference in place.
    """
    limits = limits or robot.reference_limits()
    config = config or robot.mpc
    if workspace is None:
        box = (-1e4, -1e4, 1e4, 1e4)
    else:
        e = limits.tube_position_m
        box = (workspace[0] + e, workspace[1] + e, workspace[2] - e, workspace[3] - e)
    tube = None
    if config.initial_constraint == "measured":
        t = robot.tube
        tube = np.array([t.position_m, t.position_m, t.velocity_mps, t.velocity_mps])
    return MpcDriver(RecedingHorizon(Mpc(config, limits, box), tube=tube), limits.margin_m)
