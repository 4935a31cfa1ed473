"""Peer planners for ``polyhop bench quality``: Drake's GCS, fastpathplanning and OMPL's BIT*.

Every adapter is a function ``(scenario, limits, boxes) -> PeerResult`` (:data:`ADAPTERS`):
the scenario and limits are the ones polyhop plans with, ``boxes`` the free boxes of
:mod:`polyhop.tools.free_boxes` (the safe set of the two box-based peers; BIT* ignores it).
Each peer runs in a child Python process so that its solve can be stopped at a time limit,
its memory capped (:data:`MEMORY_CAP_BYTES`) and its libraries never load into the bench
itself; the child reports when its preprocessing
is done, and the limit counts from then. The trajectory comes back as Bézier pieces wrapped in
:class:`BezierPieces`, which is the judge's :class:`~polyhop.tools.judge.Sampleable` (with
``durations_s``, so the judge checks continuity at the piece boundaries, as it does polyhop's).

The peers, as set up here:

* ``drake_gcs`` — ``pydrake.planning.GcsTrajectoryOptimization``: one ``HPolyhedron`` box per
  free box, cubic Bézier curves (order 3) in each, the edges of the boxes' positive-area
  overlaps, source and target order-0 points with zero velocity on their edges
  (``AddZeroDerivativeConstraints(1)``), ``AddVelocityBounds(±vmax)``,
  ``AddNonlinearDerivativeBounds(±amax, 2)`` and C1 continuity of ``q(t)``
  (``AddContinuityConstraints(1)``; both are nonlinear in the restriction, with convex
  surrogates in the relaxation), cost ``AddTimeCost(1) + AddPathLengthCost(1)``; solved by
  ``SolvePath`` with the convex relaxation and up to 5 rounded paths (Drake's defaults).
* ``fastpathplanning`` — ``fpp.SafeSet(L, U)`` (preprocessing: box intersections, line graph,
  representative points) then ``fpp.plan`` with ``alpha = [0, 0, 1]`` (its README's jerk
  weights) and zero initial and final velocity. fpp has no velocity or acceleration limits:
  its total time is free, so the curve is retimed uniformly afterwards (``t -> k t``, the path
  unchanged) to the smallest ``k`` at which the per-axis limits hold on dense samples, times
  1.001.
* ``ompl_bitstar`` — OMPL's BIT* on a 2-D ``RealVectorStateSpace`` over the workspace, path
  length objective, a fixed time budget; states and motions are checked exactly against the
  original obstacles with shapely (distance ``>= margin``, a segment as one ``LineString``).
  The path is geometric; it is timed here rest to rest along each segment, per-axis
  bang-bang (trapezoidal) at the limits, so the judge can check every condition; that duration
  is a conservative bound, not BIT*'s own (it has none).

Missing peers are reported ``skipped: <module> is not installed (pip install '.[peers]')``.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import os
import pickle
import select
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from typing import Any, Optional

import numpy as np
from numpy.typing import ArrayLike, NDArray

from polyhop.planning.scenario import Limits, Scenario
from polyhop.tools.free_boxes import FreeBoxes

__all__ = [
    "PEERS",
    "ADAPTERS",
    "PeerResult",
    "BezierPieces",
    "rest_to_rest",
    "missing",
    "MEMORY_CAP_BYTES",
    "drake_gcs",
    "fastpathplanning",
    "ompl_bitstar",
    "DEFAULT_TIME_LIMIT_S",
    "DEFAULT_BITSTAR_BUDGET_S",
    "settings",
]

_F64 = NDArray[np.float64]

#: peer name -> the module that must be importable
PEERS: dict[str, str] = {
    "drake_gcs": "pydrake",
    "fastpathplanning": "fastpathplanning",
    "ompl_bitstar": "ompl",
}
DEFAULT_TIME_LIMIT_S = 120.0  # per peer and scenario, from the end of its preprocessing
DEFAULT_BITSTAR_BUDGET_S = 2.0
_SETUP_LIMIT_S = 600.0  # a child's imports and preprocessing
MEMORY_CAP_BYTES = 10 << 30  # address space of a peer's process (RLIMIT_AS)
_FPP_ALPHA = (0.0, 0.0, 1.0)
_GCS_H_MIN_S = 0.01  # shortest piece; Drake's 1e-6 default lets SNOPT's tolerance show (below)
_GCS_FEASIBILITY_TOL = 1e-9
_RETIME_SAFETY = 1.001


def _find_spec(module: str):  # a seam for the tests (CI has no peers)
    return importlib.util.find_spec(module)


def missing(name: str) -> Optional[str]:
    """The skip line for peer ``name`` when its module is not importable, else None."""
    module = PEERS[name]
    try:
        spec = _find_spec(module)
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return f"skipped: {module} is not installed (pip install '.[peers]')"
    return None


@dataclasses.dataclass
class PeerResult:
    """One peer's answer on one scenario.

    Attributes:
        status: ``ok``, ``failed``, ``timeout`` or ``skipped``.
        message: why, when not ok (and notes when ok).
        trajectory: the peer's trajectory (a :class:`BezierPieces`), None unless ok.
        online_ms: the solve's wall time, milliseconds (None when it did not run).
        preprocessing_ms: named preparation steps (free boxes, region or graph build), ms.
        info: peer-specific facts (solver, sizes, the geometric length BIT* reports, ...).
    """

    status: str
    message: str = ""
    trajectory: Optional["BezierPieces"] = None
    online_ms: Optional[float] = None
    preprocessing_ms: dict[str, float] = dataclasses.field(default_factory=dict)
    info: dict[str, Any] = dataclasses.field(default_factory=dict)


# ----------------------------------------------------------------------------- trajectories


def _elevate(points: _F64, degree: int) -> _F64:
    """Bézier control points ``(n + 1, d)`` raised to ``degree >= n`` (the same curve)."""
    p = np.asarray(points, dtype=float)
    while p.shape[0] - 1 < degree:
        n = p.shape[0]  # new degree is n
        i = np.arange(1, n)[:, None] / n
        p = np.vstack([p[:1], i * p[:-1] + (1 - i) * p[1:], p[-1:]])
    return p


class BezierPieces:
    """A piecewise Bézier curve in the plane, for the judge (:class:`Sampleable`).

    Args:
        breaks_s: ``(m + 1,)`` increasing piece boundaries, seconds (shifted to start at 0).
        control_points: ``m`` arrays ``(n_i + 1, 2)``, metres; lower degrees are elevated to
            the highest.
    """

    def __init__(self, breaks_s: ArrayLike, control_points: Sequence[ArrayLike]) -> None:
        from scipy.interpolate import BPoly

        b = np.asarray(breaks_s, dtype=float)
        if b.ndim != 1 or b.size != len(control_points) + 1 or b.size < 2:
            raise ValueError(f"BezierPieces: {b.size} breaks for {len(control_points)} pieces")
        if np.any(np.diff(b) <= 0):
            raise ValueError("BezierPieces: breaks must increase")
        deg = max(np.asarray(c).shape[0] - 1 for c in control_points)
        c = np.stack([_elevate(np.asarray(p, dtype=float), deg) for p in control_points], axis=1)
        self.breaks_s = b - b[0]
        self.control_points = c  # (deg + 1, m, 2), BPoly's layout
        self._bp = BPoly(c, self.breaks_s)
        self._deriv: dict[int, Any] = {0: self._bp}

    @property
    def duration_s(self) -> float:
        return float(self.breaks_s[-1])

    @property
    def durations_s(self) -> _F64:
        return np.diff(self.breaks_s)

    @property
    def degree(self) -> int:
        return int(self.control_points.shape[0] - 1)

    def evaluate(self, t: ArrayLike, derivative: int = 0) -> _F64:
        if derivative not in self._deriv:
            self._deriv[derivative] = self._bp.derivative(derivative)
        tt = np.clip(np.asarray(t, dtype=float), 0.0, self.duration_s)
        return np.asarray(self._deriv[derivative](tt), dtype=float)

    def retimed(self, k: float) -> "BezierPieces":
        """The same path traversed ``k`` times slower (``t -> k t``)."""
        pieces = [self.control_points[:, i, :] for i in range(self.control_points.shape[1])]
        return BezierPieces(self.breaks_s * float(k), pieces)

    def to_payload(self) -> dict:
        return {"breaks_s": self.breaks_s, "control_points": self.control_points}

    @classmethod
    def from_payload(cls, d: dict) -> "BezierPieces":
        c = np.asarray(d["control_points"], dtype=float)
        return cls(d["breaks_s"], [c[:, i, :] for i in range(c.shape[1])])


def rest_to_rest(points: ArrayLike, vmax_mps: float, amax_mps2: float) -> BezierPieces:
    """Time a polyline ``(n, 2)`` (metres) rest to rest along each segment: per-axis limits,
    so along a unit direction ``u`` the speed and acceleration bounds are ``vmax / max|u_i|``
    and ``amax / max|u_i|``; a trapezoid (or a triangle when the segment is short). Every
    piece is a quadratic Bézier (constant acceleration)."""
    p = np.asarray(points, dtype=float).reshape(-1, 2)
    keep = np.r_[True, np.hypot(*np.diff(p, axis=0).T) > 1e-12]
    p = p[keep]
    if p.shape[0] < 2:
        raise ValueError("rest_to_rest: fewer than two distinct points")
    breaks = [0.0]
    pieces: list[_F64] = []

    def piece(x0: _F64, v0: _F64, x1: _F64, tau: float) -> None:
        pieces.append(np.array([x0, x0 + 0.5 * tau * v0, x1]))
        breaks.append(breaks[-1] + tau)

    for a, b in zip(p[:-1], p[1:]):
        d = b - a
        length = float(np.hypot(*d))
        u = d / length
        w = float(np.abs(u).max())
        vs, as_ = vmax_mps / w, amax_mps2 / w
        if length >= vs * vs / as_:  # trapezoid
            ta, da = vs / as_, 0.5 * vs * vs / as_
            tc = (length - 2 * da) / vs
            x1 = a + da * u
            piece(a, 0 * u, x1, ta)
            if tc > 1e-12:
                x2 = b - da * u
                piece(x1, vs * u, x2, tc)
                x1 = x2
            piece(x1, vs * u, b, ta)
        else:  # triangle
            ta = math.sqrt(length / as_)
            xm = a + 0.5 * length * u
            piece(a, 0 * u, xm, ta)
            piece(xm, as_ * ta * u, b, ta)
    return BezierPieces(np.asarray(breaks), pieces)


def _limits_scale(traj: BezierPieces, vmax: float, amax: float, samples: int = 200_000) -> float:
    """The smallest ``k`` at which ``traj.retimed(k)`` keeps the per-axis limits (sampled)."""
    t = np.linspace(0.0, traj.duration_s, samples)
    t = np.union1d(t, traj.breaks_s)
    vm = float(np.abs(traj.evaluate(t, 1)).max())
    am = float(np.abs(traj.evaluate(t, 2)).max())
    return max(vm / vmax, math.sqrt(am / amax))


# ----------------------------------------------------------------------------- child processes


def _child_entry(fd: int) -> None:  # pragma: no cover - runs in the child process
    """The child's main: ``(target, kwargs)`` pickled on stdin; messages ("ready", ms dict)
    when the peer's preprocessing is done, then ("done", result dict), length-prefixed pickles
    on ``fd``."""
    import resource

    # a peer that outgrows the cap fails alone instead of sending the machine into the OOM
    # killer (GCS on forest-500 reached 24 GB)
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_CAP_BYTES, MEMORY_CAP_BYTES))
    out = os.fdopen(fd, "wb")

    def send(kind: str, payload: dict) -> None:
        data = pickle.dumps((kind, payload), protocol=pickle.HIGHEST_PROTOCOL)
        out.write(struct.pack("<Q", len(data)) + data)
        out.flush()

    try:
        target, kwargs = pickle.load(sys.stdin.buffer)
        result = globals()[target](lambda prep: send("ready", prep), **kwargs)
    except MemoryError as e:
        result = {
            "status": "failed",
            "message": f"MemoryError (capped at {MEMORY_CAP_BYTES >> 30} GiB): {e}",
        }
    except BaseException as e:  # noqa: BLE001 - whatever a peer raises is its failure
        result = {"status": "failed", "message": f"{type(e).__name__}: {e}"}
    try:
        send("done", result)
        out.close()
    finally:
        sys.stderr.flush()
        # skip interpreter teardown: nanobind (OMPL) reports "leaked" objects there
        os._exit(0)


def _run_isolated(
    target: str, kwargs: dict, *, time_limit_s: float, setup_limit_s: float = _SETUP_LIMIT_S
) -> dict:
    """``target(report, **kwargs)`` in a child Python (``sys.executable``), its solve bounded by
    ``time_limit_s`` counted from its "ready" message, the imports and preprocessing before it
    by ``setup_limit_s``. Returns the child's result dict (or a failed / timeout one) with
    ``preprocessing_ms`` from the ready message. The child's stdout (peers print progress) is
    dropped; the tail of its stderr is quoted when it fails."""
    rfd, wfd = os.pipe()
    err = tempfile.TemporaryFile()
    code = (
        "import sys; from polyhop.tools.bench_peers import _child_entry; "
        "_child_entry(int(sys.argv[1]))"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(wfd)],
        stdin=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        stderr=err,
        pass_fds=(wfd,),
    )
    os.close(wfd)
    assert proc.stdin is not None  # stdin=PIPE
    prep: dict = {}
    buf = b""
    stage = "setup"
    deadline = time.monotonic() + setup_limit_s

    def tail() -> str:
        err.seek(0)
        lines = [ln for ln in err.read().decode(errors="replace").splitlines() if ln.strip()]
        return (": " + " | ".join(lines[-3:])) if lines else ""

    try:
        proc.stdin.write(pickle.dumps((target, kwargs), protocol=pickle.HIGHEST_PROTOCOL))
        proc.stdin.close()
        while True:
            while len(buf) >= 8 and len(buf) >= 8 + struct.unpack("<Q", buf[:8])[0]:
                n = struct.unpack("<Q", buf[:8])[0]
                kind, payload = pickle.loads(buf[8 : 8 + n])
                buf = buf[8 + n :]
                if kind == "ready":
                    prep, stage = payload, "solve"
                    deadline = time.monotonic() + time_limit_s
                    continue
                payload.setdefault("preprocessing_ms", prep)
                if payload.get("status") == "failed" and not payload.get("message"):
                    payload["message"] = "failed" + tail()
                return payload
            left = deadline - time.monotonic()
            if left <= 0:
                if stage == "solve":
                    msg = f"no answer within {time_limit_s:g} s (solve time limit)"
                else:
                    msg = f"not ready within {setup_limit_s:g} s (imports and preprocessing)"
                return {"status": "timeout", "preprocessing_ms": prep, "message": msg}
            ready, _, _ = select.select([rfd], [], [], min(left, 1.0))
            if ready:
                chunk = os.read(rfd, 1 << 20)
                if not chunk:
                    proc.wait(5)
                    return {
                        "status": "failed",
                        "preprocessing_ms": prep,
                        "message": f"the peer's process ended (exit code {proc.returncode}; "
                        f"its memory is capped at {MEMORY_CAP_BYTES >> 30} GiB)" + tail(),
                    }
                buf += chunk
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(10)
        os.close(rfd)
        err.close()


def _gcs_child(
    report: Callable[[dict], None],
    *,
    start: list,
    goal: list,
    lower: _F64,
    upper: _F64,
    edges: NDArray[np.int64],
    vmax: float,
    amax: float,
    order: int = 3,
) -> dict:  # pragma: no cover - needs pydrake
    from pydrake.geometry.optimization import GraphOfConvexSetsOptions, HPolyhedron, Point
    from pydrake.planning import GcsTrajectoryOptimization
    from pydrake.solvers import SnoptSolver, SolverOptions

    t0 = time.perf_counter()
    regions = [HPolyhedron.MakeBox(lo, hi) for lo, hi in zip(lower, upper)]
    pairs = [(int(i), int(j)) for i, j in edges] + [(int(j), int(i)) for i, j in edges]
    # the longest a piece may last: a cubic from rest to rest across a box keeps its velocity
    # control points (order (P_i+1 - P_i) / h, per axis) within vmax only if h >= order L / vmax
    # for the box's longest side L (the maze's corridors end in corners, where the thin boxes
    # leave almost no speed), plus a stop and a start; with diagonal / vmax GCS found the
    # maze's relaxation infeasible
    h_max = float(order * (upper - lower).max() / vmax + 2 * vmax / amax + 1.0)
    gcs = GcsTrajectoryOptimization(2)
    free = gcs.AddRegions(regions, pairs, order, _GCS_H_MIN_S, h_max, "free")
    source = gcs.AddRegions([Point(np.asarray(start[:2], dtype=float))], 0, name="start")
    target = gcs.AddRegions([Point(np.asarray(goal[:2], dtype=float))], 0, name="goal")
    e_src = gcs.AddEdges(source, free)
    e_dst = gcs.AddEdges(free, target)
    e_src.AddZeroDerivativeConstraints(1)  # the scenarios start and end at rest
    e_dst.AddZeroDerivativeConstraints(1)
    gcs.AddTimeCost(1.0)
    gcs.AddPathLengthCost(1.0)
    v = np.full(2, vmax)
    a = np.full(2, amax)
    gcs.AddVelocityBounds(-v, v)
    gcs.AddNonlinearDerivativeBounds(-a, a, 2)
    gcs.AddContinuityConstraints(1)
    options = GraphOfConvexSetsOptions()
    options.convex_relaxation = True
    options.preprocessing = True
    options.max_rounded_paths = 5
    # the restriction's nonlinear constraints (C1 of q(t), the acceleration bounds) hold to
    # SNOPT's feasibility tolerance times the pieces' durations: tighter than its 1e-6 default
    # so that velocity jumps stay under the judge's 1e-6 m/s
    snopt = SolverOptions()
    snopt.SetOption(SnoptSolver.id(), "Major feasibility tolerance", _GCS_FEASIBILITY_TOL)
    options.restriction_solver_options = snopt
    build_ms = 1e3 * (time.perf_counter() - t0)
    report({"gcs_build": round(build_ms, 1)})
    t1 = time.perf_counter()
    traj, result = gcs.SolvePath(source, target, options)
    online_ms = 1e3 * (time.perf_counter() - t1)
    info = {
        "regions": len(regions),
        "edges": len(pairs) + len(e_src.Edges()) + len(e_dst.Edges()),
        "h_max_s": round(h_max, 2),
        "solver": result.get_solver_id().name(),
        "solution_result": str(result.get_solution_result()),
    }
    if not result.is_success():
        return {
            "status": "failed",
            "online_ms": online_ms,
            "info": info,
            "message": f"SolvePath: {result.get_solution_result()}",
        }
    breaks: list[float] = []
    pts: list[np.ndarray] = []
    for i in range(traj.get_number_of_segments()):
        seg = traj.segment(i)
        cp = np.asarray(seg.control_points(), dtype=float).T
        if cp.shape[0] < 2:  # the order-0 source and target points (h_min long, constant)
            continue
        if not breaks:
            breaks.append(seg.start_time())
        pts.append(cp)
        breaks.append(seg.end_time())
    return {
        "status": "ok",
        "online_ms": online_ms,
        "info": info,
        "trajectory": {"breaks_s": np.asarray(breaks), "pieces": pts},
    }


def _fpp_child(
    report: Callable[[dict], None],
    *,
    start: list,
    goal: list,
    lower: _F64,
    upper: _F64,
    vmax: float,
) -> dict:  # pragma: no cover - needs fastpathplanning
    import fastpathplanning as fpp

    t0 = time.perf_counter()
    safe = fpp.SafeSet(np.asarray(lower), np.asarray(upper), verbose=False)
    report({"safe_set": round(1e3 * (time.perf_counter() - t0), 1)})
    p0 = np.asarray(start[:2], dtype=float)
    p1 = np.asarray(goal[:2], dtype=float)
    zero = np.zeros(2)
    # the total time only scales the answer (one cost term): any value, retimed afterwards
    total = max(1.0, 2.0 * float(np.hypot(*(p1 - p0))) / vmax)
    info: dict[str, object] = {
        "boxes": int(len(lower)),
        "line_graph_vertices": int(safe.G.number_of_nodes()),
        "line_graph_edges": int(safe.G.number_of_edges()),
    }
    t1 = time.perf_counter()
    try:
        path = fpp.plan(
            safe,
            p0,
            p1,
            total,
            list(_FPP_ALPHA),
            der_init={1: zero},
            der_term={1: zero},
            verbose=False,
        )
        reverse = False
    except KeyError as e:
        # fpp 0.1.2's box-sequence reconstruction (LineGraph._succ_to_box_sequence) can step
        # onto the goal's own node and raise KeyError; the problem reversed is the same one
        info["note"] = (
            f"fpp.plan raised KeyError {e} start->goal (its box-sequence "
            f"reconstruction); planned goal->start and reversed"
        )
        path = fpp.plan(
            safe,
            p1,
            p0,
            total,
            list(_FPP_ALPHA),
            der_init={1: zero},
            der_term={1: zero},
            verbose=False,
        )
        reverse = True
    online_ms = 1e3 * (time.perf_counter() - t1)
    breaks = np.asarray([path.beziers[0].a] + [b.b for b in path.beziers], dtype=float)
    pts = [np.asarray(b.points, dtype=float) for b in path.beziers]
    if reverse:  # t -> T - t: the same curve backwards, still at rest at both ends
        breaks = breaks[-1] - breaks[::-1]
        pts = [p[::-1] for p in pts[::-1]]
    info["pieces"] = len(pts)
    return {
        "status": "ok",
        "online_ms": online_ms,
        "info": info,
        "trajectory": {"breaks_s": breaks, "pieces": pts},
    }


def _ompl_child(
    report: Callable[[dict], None],
    *,
    workspace: list,
    obstacles: list,
    start: list,
    goal: list,
    margin: float,
    budget_s: float,
) -> dict:  # pragma: no cover - needs ompl
    import shapely
    from ompl import base as ob
    from ompl import geometric as og
    from ompl import util as ou

    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    t0 = time.perf_counter()
    tree = shapely.STRtree([shapely.Polygon(np.asarray(o, dtype=float)) for o in obstacles])
    clear = margin + 1e-9
    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    for i in range(2):
        bounds.setLow(i, float(workspace[i]))
        bounds.setHigh(i, float(workspace[i + 2]))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)

    def valid(s) -> bool:
        return tree.query(shapely.Point(s[0], s[1]), predicate="dwithin", distance=clear).size == 0

    class Segments(ob.MotionValidator):
        """Exact: the whole segment keeps the margin (not states at a resolution)."""

        checked = 0

        def checkMotion(self, s1, s2) -> bool:  # noqa: N802 - OMPL's name
            Segments.checked += 1
            line = shapely.LineString([(s1[0], s1[1]), (s2[0], s2[1])])
            return tree.query(line, predicate="dwithin", distance=clear).size == 0

    si.setStateValidityChecker(valid)
    validator = Segments(si)
    si.setMotionValidator(validator)
    si.setup()
    setup = og.SimpleSetup(si)
    s0, s1 = space.allocState(), space.allocState()
    for i in range(2):
        s0[i] = float(start[i])
        s1[i] = float(goal[i])
    setup.setStartAndGoalStates(s0, s1)
    setup.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    setup.setPlanner(og.BITstar(si))
    setup.setup()
    report({"space_setup": round(1e3 * (time.perf_counter() - t0), 1)})
    t1 = time.perf_counter()
    status = setup.solve(float(budget_s))
    online_ms = 1e3 * (time.perf_counter() - t1)
    info = {
        "budget_s": budget_s,
        "planner_status": str(status),
        "motions_checked": Segments.checked,
    }
    if not setup.haveExactSolutionPath():
        return {
            "status": "failed",
            "online_ms": online_ms,
            "info": info,
            "message": f"BIT* found no exact solution in {budget_s:g} s ({status})",
        }
    path = setup.getSolutionPath()
    pts = np.array([[s[0], s[1]] for s in path.getStates()], dtype=float)
    info["geometric_length_m"] = round(float(path.length()), 4)
    info["vertices"] = int(pts.shape[0])
    return {"status": "ok", "online_ms": online_ms, "info": info, "polyline": pts}


# ----------------------------------------------------------------------------- adapters


def _result(out: dict, boxes: Optional[FreeBoxes]) -> PeerResult:
    prep = dict(out.get("preprocessing_ms") or {})
    if boxes is not None:
        prep = {"free_boxes": round(boxes.build_ms, 1), **prep}
    r = PeerResult(
        status=out.get("status", "failed"),
        message=out.get("message", ""),
        online_ms=(None if out.get("online_ms") is None else round(float(out["online_ms"]), 1)),
        preprocessing_ms=prep,
        info=dict(out.get("info") or {}),
    )
    if boxes is not None:
        r.info.setdefault("boxes", len(boxes))
    tr = out.get("trajectory")
    if r.status == "ok" and tr is not None:
        try:
            r.trajectory = BezierPieces(tr["breaks_s"], tr["pieces"])
        except ValueError as e:
            r.status, r.message = "failed", f"unusable trajectory: {e}"
    return r


def _boxes_usable(scenario: Scenario, boxes: Optional[FreeBoxes]) -> Optional[str]:
    if boxes is None or len(boxes) == 0:
        return "no free boxes"
    for what, p in (("start", scenario.start), ("goal", scenario.goal)):
        if boxes.containing(p[:2]).size == 0:
            return f"the {what} {tuple(p[:2])} is in no free box"
    return None


def _set(limits: Limits) -> tuple[float, float, float]:
    """``(vmax, amax, margin)``: the peers plan to the limits given, every one of them set."""
    v, a, m = limits.vmax_mps, limits.amax_mps2, limits.margin_m
    if v is None or a is None or m is None:
        raise ValueError(f"the peers need vmax, amax and margin set, got {limits}")
    return v, a, m


def drake_gcs(
    scenario: Scenario,
    limits: Limits,
    boxes: FreeBoxes,
    *,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
) -> PeerResult:
    """Drake's ``GcsTrajectoryOptimization`` through the free boxes (module docstring)."""
    skip = missing("drake_gcs")
    if skip:
        return PeerResult("skipped", skip)
    bad = _boxes_usable(scenario, boxes)
    if bad:
        return PeerResult("failed", bad, preprocessing_ms={"free_boxes": round(boxes.build_ms, 1)})
    vmax, amax, _ = _set(limits)
    t0 = time.perf_counter()
    edges = boxes.overlaps()
    overlap_ms = 1e3 * (time.perf_counter() - t0)
    out = _run_isolated(
        "_gcs_child",
        dict(
            start=list(scenario.start),
            goal=list(scenario.goal),
            lower=boxes.lower,
            upper=boxes.upper,
            edges=edges,
            vmax=float(vmax),
            amax=float(amax),
        ),
        time_limit_s=time_limit_s,
    )
    r = _result(out, boxes)
    r.preprocessing_ms = {
        "free_boxes": r.preprocessing_ms.pop("free_boxes"),
        "box_overlaps": round(overlap_ms, 1),
        **r.preprocessing_ms,
    }
    r.info.setdefault("regions", len(boxes))
    r.info.setdefault("region_edges", 2 * int(len(edges)))  # both directions, start/goal apart
    return r


def fastpathplanning(
    scenario: Scenario,
    limits: Limits,
    boxes: FreeBoxes,
    *,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
) -> PeerResult:
    """fastpathplanning through the free boxes, retimed uniformly to the limits (module
    docstring)."""
    skip = missing("fastpathplanning")
    if skip:
        return PeerResult("skipped", skip)
    bad = _boxes_usable(scenario, boxes)
    if bad:
        return PeerResult("failed", bad, preprocessing_ms={"free_boxes": round(boxes.build_ms, 1)})
    vmax, amax, _ = _set(limits)
    out = _run_isolated(
        "_fpp_child",
        dict(
            start=list(scenario.start),
            goal=list(scenario.goal),
            lower=boxes.lower,
            upper=boxes.upper,
            vmax=float(vmax),
        ),
        time_limit_s=time_limit_s,
    )
    r = _result(out, boxes)
    if r.trajectory is not None:
        k = _limits_scale(r.trajectory, vmax, amax) * _RETIME_SAFETY
        r.info["retimed_by"] = round(k, 4)
        r.info["duration_before_retiming_s"] = round(r.trajectory.duration_s, 3)
        r.trajectory = r.trajectory.retimed(k)
    return r


def ompl_bitstar(
    scenario: Scenario,
    limits: Limits,
    boxes: Optional[FreeBoxes] = None,
    *,
    time_limit_s: float = DEFAULT_TIME_LIMIT_S,
    budget_s: float = DEFAULT_BITSTAR_BUDGET_S,
) -> PeerResult:
    """OMPL BIT*, a geometric reference timed rest to rest per segment (module docstring).
    ``boxes`` is not used."""
    skip = missing("ompl_bitstar")
    if skip:
        return PeerResult("skipped", skip)
    vmax, amax, margin = _set(limits)
    out = _run_isolated(
        "_ompl_child",
        dict(
            workspace=list(scenario.workspace),
            obstacles=[np.asarray(o) for o in scenario.obstacles],
            start=list(scenario.start),
            goal=list(scenario.goal),
            margin=float(margin),
            budget_s=float(budget_s),
        ),
        time_limit_s=max(time_limit_s, budget_s + 30.0),
    )
    r = _result(out, None)
    if r.status == "ok":
        r.trajectory = rest_to_rest(out["polyline"], vmax, amax)
        r.info["timing"] = "rest to rest per segment, per-axis bang-bang at the limits"
    return r


#: peer name -> adapter
ADAPTERS: dict[str, Callable[..., PeerResult]] = {
    "drake_gcs": drake_gcs,
    "fastpathplanning": fastpathplanning,
    "ompl_bitstar": ompl_bitstar,
}


def settings(time_limit_s: "float | dict[str, float]", budget_s: float) -> dict[str, str]:
    """One line per peer: how it is set up (for the report); ``time_limit_s`` per peer or
    for all."""
    lim = (
        time_limit_s if isinstance(time_limit_s, dict) else {n: float(time_limit_s) for n in PEERS}
    )
    return {
        "drake_gcs": (
            f"GcsTrajectoryOptimization over the free boxes, order 3, AddTimeCost(1) + "
            f"AddPathLengthCost(1), velocity bounds, nonlinear acceleration bounds, C1 "
            f"(AddContinuityConstraints(1)), zero velocity at source/target, convex "
            f"relaxation + up to 5 rounded paths (Clarabel, then SNOPT); solve limit "
            f"{lim['drake_gcs']:g} s"
        ),
        "fastpathplanning": (
            f"fpp.SafeSet(free boxes) + fpp.plan, alpha {list(_FPP_ALPHA)}, zero "
            f"end velocities; retimed uniformly to the limits (x "
            f"{_RETIME_SAFETY:g}); solve limit {lim['fastpathplanning']:g} s"
        ),
        "ompl_bitstar": (
            f"BIT*, path length objective, {budget_s:g} s budget, exact shapely "
            f"state and segment checks; timed rest to rest per segment at the "
            f"limits (a bound, BIT* has no timing)"
        ),
    }
