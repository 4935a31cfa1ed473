"""The planner: a fixed Bézier graph, cut per tick against obstacles, searched (Algorithm 1).

``Planner`` is built once per workspace and limits (the expensive part, cached on disk); every
call of :meth:`Planner.plan` only packs the obstacles, cuts, connects start and goal and searches.
Outcomes a robot can meet (no path, start in collision) are statuses, not exceptions.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from dataclasses import dataclass, field
from typing import Literal, Optional, Sequence

import numpy as np
from numpy.typing import ArrayLike

from polyhop.planning import bezier
from polyhop.planning.cut import Cutter, EdgeGeometry, points_hit, segments_hit
from polyhop.planning.cut_incremental import IncrementalCutter
from polyhop.planning.graph import BezierGraph, GraphConfig, NodeIndex, build_graph
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polytope import ReachablePolytope, max_rest_step
from polyhop.planning.retime import RetimeConfig, RetimeResult, retime
from polyhop.planning.safety import Envelope
from polyhop.planning.search import EdgeCSR, shortest_path
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points
from polyhop.robot import ReferenceLimits

__all__ = ["PlanStatus", "PlanResult", "PaperCompatConfig", "PlannerConfig", "Planner"]

log = logging.getLogger(__name__)


class PlanStatus(str, enum.Enum):
    """Outcome of a plan (the plan file's ``status``)."""

    OK = "ok"
    NO_PATH = "no_path"
    INVALID_INPUT = "invalid_input"
    START_IN_COLLISION = "start_in_collision"
    GOAL_IN_COLLISION = "goal_in_collision"


@dataclass(frozen=True, kw_only=True)
class PaperCompatConfig:
    u_max: float = 5.0  # input bound that sets the diamond coefficients c1, c2
    qmax_m: float = 4.0  # |position control point| bound (4 on the 8x8 grid, 6 on 12x8)
    vmax_mps: float = 4.0  # |velocity control point| bound


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    graph: GraphConfig = field(default_factory=GraphConfig)
    polytope: Literal["robot", "paper"] = "robot"  # Theorem 1 rows, or the authors' rows
    paper: PaperCompatConfig = field(default_factory=PaperCompatConfig)  # polytope: paper only
    cut_method: Literal["exact", "paper"] = "exact"  # separating axes, or 3-stage heuristic
    backend: Literal["numpy", "torch"] = "numpy"  # where the cut runs
    device: Optional[str] = None  # torch device ("cpu", "cuda"); None: cuda if available
    # exact method: keep the last cut and update it for the obstacles that changed (no cut at
    # all for the same obstacles); full cut above this share of changed obstacles; 0: always full
    incremental_max_changed: float = 0.05
    # What a plan minimises. "length": the paper's edge weight (the path-length bound), and the
    # trajectory on the graph's clock (plan files refine it with the MPC, which keeps that
    # clock). "time": the graph path with the fewest edges (the least time on the graph), then
    # re-timed: shortcut, corners rounded, time-optimal along it, certified
    # (polyhop.planning.retime). "weighted": edge cost = duration + length_weight * length
    # bound, then re-timed like "time".
    objective: Literal["time", "length", "weighted"] = "weighted"
    length_weight_s_per_m: Optional[float] = None  # weighted: null means 1 / vmax
    retime: RetimeConfig = field(default_factory=RetimeConfig)  # time and weighted

    def __post_init__(self) -> None:
        if self.length_weight_s_per_m is not None and not self.length_weight_s_per_m >= 0:
            raise ValueError(
                f"length_weight_s_per_m must be >= 0 or null, got {self.length_weight_s_per_m!r}"
            )


@dataclass
class PlanResult:
    """What :meth:`Planner.plan` returns.

    Attributes:
        status: outcome.
        message: one line for a person.
        graph_path: ``(K + 1, 4)`` states ``[x, y, vx, vy]`` from start to goal (empty if none).
        graph_trajectory: the chain of graph edges (None if no path).
        trajectory: the reference to track; equals ``graph_trajectory`` until refined.
        edges_after_cut: kept edges this tick.
        cost_m: path-length bound of the graph path, metres.
        timings_ms: ``build`` (graph build or cache load), ``cut``, ``search``, ``refine``.
        keep: ``(E,)`` bool, the edges kept by this tick's cut (None before the cut).
        cut_update: how the cut was got: ``"full"``, ``"incremental"`` (the previous cut updated
            for the changed obstacles) or ``"unchanged"`` (same obstacles: no cut).
        retime: what re-timing did (objective time or weighted; None for length).
    """

    status: PlanStatus
    message: str
    graph_path: np.ndarray = field(default_factory=lambda: np.empty((0, 4)))
    graph_trajectory: Optional[BezierTrajectory] = None
    trajectory: Optional[BezierTrajectory] = None
    edges_after_cut: int = 0
    cost_m: float = float("inf")
    timings_ms: dict[str, float] = field(default_factory=dict)
    keep: Optional[np.ndarray] = None
    cut_update: str = ""
    retime: Optional[RetimeResult] = None

    @property
    def ok(self) -> bool:
        return self.status is PlanStatus.OK


def _finite_state(name: str, x: ArrayLike) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (4,):
        raise ValueError(f"{name} must be [x, y, vx, vy], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or inf: {a.tolist()}")
    return a


class Planner:
    """Holds the fixed graph and everything derived from it; ``plan`` is the per-tick call.

    Args:
        workspace: ``(xmin, ymin, xmax, ymax)`` metres.
        limits: reference limits (vmax, amax, margin, tube) — usually
            ``robot.reference_limits()`` with a scenario's overrides applied.
        config: graph, polytope and cut settings.
    """

    def __init__(
        self,
        workspace: Sequence[float],
        limits: ReferenceLimits,
        config: PlannerConfig = PlannerConfig(),
    ) -> None:
        t0 = time.perf_counter()
        self.workspace = tuple(float(v) for v in workspace)
        self.limits = limits
        self.config = config
        xmin, ymin, xmax, ymax = self.workspace
        e = limits.tube_position_m
        T = config.graph.segment_duration_s
        if config.polytope == "robot":
            self.node_box = (xmin + e, ymin + e, xmax - e, ymax - e)
            self.polytope = ReachablePolytope.from_bounds(
                duration_s=T,
                position_box=self.node_box,
                vmax_mps=limits.vmax_mps,
                amax_mps2=limits.amax_mps2,
            )
        else:
            pc = config.paper
            q = pc.qmax_m
            self.node_box = (max(xmin, -q), max(ymin, -q), min(xmax, q), min(ymax, q))
            self.polytope = ReachablePolytope.paper_compat(
                duration_s=T, u_max=pc.u_max, qmax_m=q, vmax_mps=pc.vmax_mps
            )
            c2 = 1.0 / (2.0 * (np.sqrt(1.0 + pc.u_max) - 1.0))
            # The authors' rows bound |a| by 1/c2 (at the source node) and |v| by vmax: those
            # are the limits such a plan honours, and the ones the plan file reports.
            self.limits = dataclasses.replace(limits, vmax_mps=pc.vmax_mps, amax_mps2=1.0 / c2)
        # binding rows decide it: amax T²/6 (acceleration) or vmax T/2 (velocity), whichever is less
        centre = (
            0.5 * (self.node_box[0] + self.node_box[2]),
            0.5 * (self.node_box[1] + self.node_box[3]),
        )
        rest_step = min(
            max_rest_step(self.polytope, centre, 0), max_rest_step(self.polytope, centre, 1)
        )
        self.graph: BezierGraph = build_graph(
            config.graph,
            self.polytope,
            self.node_box,
            vmax_mps=self.limits.vmax_mps,
            rest_step_m=rest_step,
        )
        self.index = NodeIndex(self.graph.nodes, self.polytope)
        self.geometry = EdgeGeometry.from_control_points(self.graph.control_points)
        full = Cutter(
            self.geometry, method=config.cut_method, backend=config.backend, device=config.device
        )
        # the per-tick cut: incremental where it is exact (the same answer as the full cut)
        self.cutter: Cutter | IncrementalCutter = full
        if config.cut_method == "exact" and config.incremental_max_changed > 0:
            self.cutter = IncrementalCutter(full, config.incremental_max_changed)
        self.csr = EdgeCSR.from_edges(
            self.graph.n_nodes, self.graph.src, self.graph.dst, self._cost(self.graph.weights)
        )
        self.envelope = Envelope.from_limits(self.limits, self.node_box)
        self.build_ms = 1e3 * (time.perf_counter() - t0)

    # -- per tick ---------------------------------------------------------------------------
    def plan(
        self,
        start: ArrayLike,
        goal: ArrayLike,
        obstacles: ObstacleSet | Sequence[np.ndarray],
    ) -> PlanResult:
        """Cut the graph against ``obstacles`` and search from ``start`` to ``goal``.

        Args:
            start: ``[x, y, vx, vy]`` metres, m/s.
            goal: ``[x, y, vx, vy]``.
            obstacles: an :class:`ObstacleSet` (already inflated by ``limits.margin_m``) or
                convex polygons ``(k_i, 2)`` in the world frame, metres.

        Returns:
            A :class:`PlanResult`; never raises for bad states (status ``invalid_input``).
        """
        timings = {"build": self.build_ms, "cut": 0.0, "search": 0.0, "refine": 0.0}
        try:
            s = _finite_state("start", start)
            g = _finite_state("goal", goal)
            obs = (
                obstacles
                if isinstance(obstacles, ObstacleSet)
                else ObstacleSet.from_polygons(list(obstacles), self.limits.margin_m)
            )
        except ValueError as exc:
            return PlanResult(PlanStatus.INVALID_INPUT, str(exc), timings_ms=timings)
        for name, x in (("start", s), ("goal", g)):
            bad = self._state_problem(x)
            if bad:
                return PlanResult(PlanStatus.INVALID_INPUT, f"{name} {bad}", timings_ms=timings)
        # Everything about start and goal is one exact hit test (one call, one pass over the
        # obstacles): the two points, their candidate links and the direct start→goal edge.
        tl0 = time.perf_counter()
        s_to, s_cand = self._link_candidates(s, None)
        g_from, g_cand = self._link_candidates(None, g)
        direct_cp = states_to_control_points(s, g, self.polytope.duration_s)[None]
        # the direct edge (usually long: its box meets many obstacles) only where it is feasible
        direct_feasible = bool(self.polytope.contains(s[None], g[None])[0])
        points = np.repeat(np.stack([s, g])[:, None, :2], 4, axis=1)
        hits = segments_hit(
            np.concatenate([points, s_cand, g_cand] + ([direct_cp] if direct_feasible else [])), obs
        )
        for name, x, hit, status in (
            ("start", s, hits[0], PlanStatus.START_IN_COLLISION),
            ("goal", g, hits[1], PlanStatus.GOAL_IN_COLLISION),
        ):
            if hit:
                return PlanResult(
                    status,
                    f"{name} ({x[0]:.3f}, {x[1]:.3f}) is inside an obstacle "
                    f"inflated by the margin {self.limits.margin_m:g} m",
                    timings_ms=timings,
                )
        a, b = 2, 2 + len(s_cand)
        s_free, g_free = ~hits[a:b], ~hits[b : b + len(g_cand)]
        s_to, s_cp = s_to[s_free], s_cand[s_free]
        g_from, g_cp = g_from[g_free], g_cand[g_free]
        s_w = self._cost(bezier.path_length_bound(s_cp))
        g_w = self._cost(bezier.path_length_bound(g_cp))
        direct_ok = direct_feasible and not hits[-1]
        direct_w = (
            float(self._cost(bezier.path_length_bound(direct_cp))[0]) if direct_ok else np.inf
        )
        link_s = time.perf_counter() - tl0

        t0 = time.perf_counter()
        cut = self.cutter.cut(obs)
        keep = cut.keep
        t1 = time.perf_counter()
        res = shortest_path(self.csr, keep, s_to, s_w, g_from, g_w, direct_w)
        t2 = time.perf_counter()
        timings["cut"] = 1e3 * (t1 - t0)
        timings["search"] = 1e3 * (t2 - t1 + link_s)  # linking start/goal + Dijkstra
        n_kept = int(np.count_nonzero(keep))
        if not res.found:
            why = self._why_no_path(s, g, len(s_to), len(g_from))
            return PlanResult(
                PlanStatus.NO_PATH,
                why,
                edges_after_cut=n_kept,
                timings_ms=timings,
                keep=keep,
                cut_update=cut.update,
            )
        if res.goal_link < 0:  # the direct edge
            states = np.stack([s, g])
            cps = direct_cp
        else:
            states = np.vstack([s, self.graph.nodes[res.nodes], g])
            cps = np.concatenate(
                [
                    s_cp[res.start_link][None],
                    self.graph.control_points[res.edges],
                    g_cp[res.goal_link][None],
                ]
            )
        traj = BezierTrajectory(cps, np.full(len(cps), self.polytope.duration_s))
        length = float(bezier.path_length_bound(cps).sum())
        msg = (
            f"path of {len(cps)} edges, length bound {length:.2f} m, "
            f"{traj.duration_s:.1f} s; {n_kept}/{self.graph.n_edges} edges kept"
        )
        out = PlanResult(
            PlanStatus.OK, msg, states, traj, traj, n_kept, length, timings, keep, cut.update
        )
        if self.config.objective != "length":
            tr = time.perf_counter()
            rt = retime(traj, states, obs, self.envelope, self.config.retime)
            timings["refine"] = 1e3 * (time.perf_counter() - tr)
            out.trajectory, out.retime = rt.trajectory, rt
            out.message = f"{msg}; {rt.message}"
        return out

    def _cost(self, length_bound: np.ndarray) -> np.ndarray:
        """Edge weights for the search: the objective's cost of edges of this length bound."""
        lb = np.asarray(length_bound, dtype=np.float64)
        t = self.polytope.duration_s
        obj = self.config.objective
        if obj == "length":
            return lb
        if obj == "time":
            # every edge lasts T: the least time is the fewest edges; a hair of length breaks
            # ties so that equal-time paths are the shorter one
            return t + 1e-6 * lb
        w = self.config.length_weight_s_per_m
        w = 1.0 / self.limits.vmax_mps if w is None else w
        return t + w * lb

    def goal_problem(
        self, goal: ArrayLike, obstacles: ObstacleSet | Sequence[ArrayLike]
    ) -> Optional[tuple[PlanStatus, str]]:
        """Why ``goal`` cannot be planned to at all, whatever the start: ``(status, message)``
        (``invalid_input``: not finite, outside the plannable box, too fast;
        ``goal_in_collision``: inside an inflated obstacle); ``None`` when it can."""
        try:
            g = _finite_state("goal", goal)
        except ValueError as exc:
            return PlanStatus.INVALID_INPUT, str(exc)
        bad = self._state_problem(g)
        if bad:
            return PlanStatus.INVALID_INPUT, f"goal {bad}"
        obs = (
            obstacles
            if isinstance(obstacles, ObstacleSet)
            else ObstacleSet.from_polygons(list(obstacles), self.limits.margin_m)
        )
        if points_hit(g[None, :2], obs)[0]:
            return (
                PlanStatus.GOAL_IN_COLLISION,
                f"goal ({g[0]:.3f}, {g[1]:.3f}) is inside an obstacle inflated by the margin "
                f"{self.limits.margin_m:g} m",
            )
        return None

    # -- helpers ----------------------------------------------------------------------------
    def _state_problem(self, x: np.ndarray) -> str:
        xmin, ymin, xmax, ymax = self.node_box
        if not (xmin <= x[0] <= xmax and ymin <= x[1] <= ymax):
            return (
                f"position ({x[0]:.3f}, {x[1]:.3f}) is outside the plannable box "
                f"{tuple(round(v, 3) for v in self.node_box)} (workspace shrunk by the "
                f"tracking tube)"
            )
        vmax = self.limits.vmax_mps  # the paper polytope's vmax when polytope is "paper"
        if np.any(np.abs(x[2:]) > vmax):
            return f"velocity ({x[2]:.3f}, {x[3]:.3f}) exceeds vmax {vmax:g} m/s on an axis"
        return ""

    def _link_candidates(
        self, start: Optional[np.ndarray], goal: Optional[np.ndarray]
    ) -> tuple[np.ndarray, np.ndarray]:
        """Feasible edges start→node (``goal`` None) or node→goal (``start`` None).

        Returns:
            ``(node ids (L,), control points (L, 4, 2))`` satisfying ``F, G`` (not yet cut).
        """
        nodes = self.graph.nodes
        if goal is None:
            assert start is not None  # one end is given
            other = self.index.successors(start)
            a, b = np.repeat(start[None], len(other), axis=0), nodes[other]
        else:
            other = self.index.predecessors(goal)
            a, b = nodes[other], np.repeat(goal[None], len(other), axis=0)
        ok = self.polytope.contains(a, b)
        return other[ok], states_to_control_points(a[ok], b[ok], self.polytope.duration_s)

    def _links(
        self, start: Optional[np.ndarray], goal: Optional[np.ndarray], obs: ObstacleSet
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Feasible, collision-free links: ``(node ids, weights, control points)``."""
        other, cp = self._link_candidates(start, goal)
        free = ~segments_hit(cp, obs) if len(cp) else np.zeros(0, bool)
        cp = cp[free]
        return other[free], bezier.path_length_bound(cp), cp

    def _why_no_path(self, s: np.ndarray, g: np.ndarray, n_out: int, n_in: int) -> str:
        if n_out == 0:
            return "no feasible collision-free edge leaves the start state"
        if n_in == 0:
            return "no feasible collision-free edge reaches the goal state"
        # Would the graph connect them with no obstacles at all? (only computed on failure)
        empty = ObstacleSet.from_polygons([], self.limits.margin_m)
        s_to, s_w, _ = self._links(s, None, empty)
        g_from, g_w, _ = self._links(None, g, empty)
        free = shortest_path(self.csr, np.ones(self.graph.n_edges, bool), s_to, s_w, g_from, g_w)
        if not free.found:
            log.warning(
                "start and goal are disconnected in the graph before any cut: "
                "add nodes (graph.density_per_m2 / graph.n_nodes) or a finer rest grid"
            )
            return (
                "start and goal are disconnected in the graph even without obstacles; "
                "the graph is too sparse (raise graph.n_nodes or density_per_m2)"
            )
        return "the obstacles cut every path between start and goal"
