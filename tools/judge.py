"""An independent judge of planar trajectories: any planner's, polyhop's or a peer's.

It shares no code with the planner's own certification (:mod:`polyhop.planning.safety`, the
exact cut, the reachable polytopes): a trajectory is sampled densely in time and each sample is
measured directly —

* the distance from the position to the nearest *original* (not inflated) obstacle, by
  shapely (GEOS) through an STR-tree, against the margin;
* per-axis speed and acceleration from the trajectory's own derivatives, against the limits;
* position and velocity jumps across every piece boundary (left and right limits);
* the start and goal states, and the workspace.

Sampling cannot see between samples: the report carries ``clearance_lower_bound_m``, the
smallest sampled distance less half the largest step between samples (the distance to a set is
1-Lipschitz, so no point between two samples is closer than that). The pass test is on the
samples themselves (``min_clearance_m >= margin - tol``) with samples at most ``max_step_m``
apart, by default 1 mm.

shapely is used rather than polyhop's own polygon code so that the two can disagree: it is in
the ``dev`` and ``bench`` extras (it is not needed to run the stack).
"""

from __future__ import annotations

import dataclasses
from typing import Optional, Protocol, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["Sampleable", "Judgement", "judge"]

_F64 = NDArray[np.float64]


class Sampleable(Protocol):
    """What the judge needs of a trajectory: its span and its derivatives at any time."""

    @property
    def duration_s(self) -> float: ...

    def evaluate(self, t: NDArray[np.float64], derivative: int = 0) -> _F64:
        """``(n, 2)`` derivative of the position at the times ``t`` (the judge's are
        ``(n,)`` float64), seconds on the trajectory's clock: from its start, plus its
        ``t0_s`` where it has one (:class:`~polyhop.planning.trajectory.BezierTrajectory`)."""
        ...


@dataclasses.dataclass
class Judgement:
    """The judge's findings for one trajectory (all SI units).

    Attributes:
        ok: every check passed.
        failures: one line per failed check.
        length_m: arc length (by the samples).
        duration_s: the trajectory's span.
        min_clearance_m: smallest sampled distance to an original obstacle (inf: none).
        clearance_lower_bound_m: a bound below every point's distance (module docstring).
        max_speed_mps: largest per-axis ``|v|`` sampled; ``max_accel_mps2`` likewise ``|a|``.
        position_jump_m, velocity_jump_mps: largest jump across a piece boundary.
        start_error, goal_error: ``max |state - wanted|`` over ``(x, y, vx, vy)``.
        samples: how many times were sampled.
    """

    ok: bool
    failures: list[str]
    length_m: float
    duration_s: float
    min_clearance_m: float
    clearance_lower_bound_m: float
    max_speed_mps: float
    max_accel_mps2: float
    position_jump_m: float
    velocity_jump_mps: float
    start_error: float
    goal_error: float
    samples: int

    def as_dict(self) -> dict:
        return {
            k: (round(v, 6) if isinstance(v, float) and np.isfinite(v) else v)
            for k, v in dataclasses.asdict(self).items()
        }


def judge(
    trajectory: Sampleable,
    *,
    obstacles: Sequence[ArrayLike],
    margin_m: float,
    vmax_mps: float,
    amax_mps2: float,
    start: Sequence[float],
    goal: Sequence[float],
    workspace: Optional[Sequence[float]] = None,
    breaks_s: Optional[ArrayLike] = None,
    max_step_m: float = 1e-3,
    tol: float = 1e-6,
    state_tol: float = 1e-4,
) -> Judgement:
    """Judge ``trajectory`` against the original obstacles and the limits (module docstring).

    Args:
        trajectory: any :class:`Sampleable` (a ``BezierTrajectory``, an adapter around a
            peer's object, e.g. scipy's ``PPoly`` behind ``evaluate``).
        obstacles: original convex (or any simple) polygons ``(k_i, 2)``, metres.
        margin_m: the distance every position must keep from them, metres.
        vmax_mps, amax_mps2: per-axis limits.
        start, goal: wanted ``(x, y, vx, vy)`` at the ends.
        workspace: ``(xmin, ymin, xmax, ymax)`` every position must stay in (None: unchecked).
        breaks_s: interior piece boundaries, seconds from the start, where the continuity is
            checked (None: the knots of a trajectory with ``durations_s``, a
            ``BezierTrajectory``; else none).
        max_step_m: largest distance between consecutive samples, metres.
        tol: absolute tolerance of the clearance, limit, workspace and continuity checks (SI
            units).
        state_tol: largest ``|state - wanted|`` at the start and the goal (m, m/s).
    """
    import shapely  # the bench and dev extras; see the module docstring

    T = float(trajectory.duration_s)
    t0 = float(getattr(trajectory, "t0_s", 0.0))  # a trajectory that knows its start time

    def at(times: _F64, derivative: int = 0) -> _F64:
        return trajectory.evaluate(t0 + times, derivative)

    failures: list[str] = []
    if not np.isfinite(T) or T <= 0:
        return Judgement(
            False,
            [f"duration {T!r} is not positive"],
            0.0,
            T,
            float("nan"),
            float("nan"),
            float("nan"),
            float("nan"),
            float("nan"),
            float("nan"),
            float("nan"),
            float("nan"),
            0,
        )
    # sample times: first coarse, to find the speed, then fine enough for max_step_m
    coarse = np.linspace(0.0, T, 2001)
    speed = float(np.abs(at(coarse, 1)).max()) * np.sqrt(2.0)
    n = int(min(max(2001, np.ceil(1.5 * speed * T / max_step_m) + 1), 2_000_000))
    t = np.linspace(0.0, T, n)
    p, v, a = at(t), at(t, 1), at(t, 2)
    steps = np.hypot(*np.diff(p, axis=0).T)
    length = float(steps.sum())
    if steps.max(initial=0.0) > max_step_m * 1.0001:  # the speed estimate missed a peak
        failures.append(f"samples {steps.max():.2g} m apart (more than {max_step_m:g} m)")

    polys = [shapely.Polygon(np.asarray(o, dtype=float)) for o in obstacles]
    if polys:
        tree = shapely.STRtree(polys)
        _, dist = tree.query_nearest(shapely.points(p), return_distance=True, all_matches=False)
        clear = float(dist.min())
    else:
        clear = float("inf")
    lower = clear - 0.5 * float(steps.max(initial=0.0))
    if clear < margin_m - tol:
        k = int(np.argmin(dist))
        failures.append(
            f"{clear:.4f} m from an obstacle (margin {margin_m:g} m) at "
            f"t = {t[k]:.3f} s, ({p[k, 0]:.3f}, {p[k, 1]:.3f})"
        )
    vm = float(np.abs(v).max())
    am = float(np.abs(a).max())
    if vm > vmax_mps + tol:
        failures.append(f"per-axis speed {vm:.4f} m/s above {vmax_mps:g}")
    if am > amax_mps2 + tol:
        failures.append(f"per-axis acceleration {am:.4f} m/s² above {amax_mps2:g}")
    if workspace is not None:
        xmin, ymin, xmax, ymax = (float(w) for w in workspace)
        out = (
            (p[:, 0] < xmin - tol)
            | (p[:, 0] > xmax + tol)
            | (p[:, 1] < ymin - tol)
            | (p[:, 1] > ymax + tol)
        )
        if out.any():
            failures.append(f"{int(out.sum())} samples outside the workspace")

    if breaks_s is None:
        durations = getattr(trajectory, "durations_s", None)
        if durations is not None:
            breaks_s = np.cumsum(np.asarray(durations, dtype=float))[:-1]
    b = np.asarray([] if breaks_s is None else breaks_s, dtype=float)
    pj = vj = 0.0
    if b.size:
        eps = 1e-11 * max(T, 1.0)
        lo, hi = np.clip(b - eps, 0, T), np.clip(b + eps, 0, T)
        pj = float(np.abs(at(hi) - at(lo)).max())
        vj = float(np.abs(at(hi, 1) - at(lo, 1)).max())
        # what the derivatives themselves move over 2 eps is far below tol
        if pj > tol:
            failures.append(f"position jumps {pj:.3g} m at a piece boundary")
        if vj > tol:
            failures.append(f"velocity jumps {vj:.3g} m/s at a piece boundary")

    s_err = float(np.abs(np.r_[p[0], v[0]] - np.asarray(start, dtype=float)).max())
    g_err = float(np.abs(np.r_[p[-1], v[-1]] - np.asarray(goal, dtype=float)).max())
    if s_err > state_tol:
        failures.append(f"starts {s_err:.3g} from the start state")
    if g_err > state_tol:
        failures.append(f"ends {g_err:.3g} from the goal state")
    return Judgement(
        not failures, failures, length, T, clear, lower, vm, am, pj, vj, s_err, g_err, n
    )
