"""One trajectory type: a chain of Bézier segments that can be evaluated, split and serialised."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from numpy.typing import NDArray

from polyhop.planning import bezier

__all__ = ["BezierTrajectory", "states_to_control_points"]

_F64 = NDArray[np.float64]


def states_to_control_points(
    x0: _F64, x1: _F64, duration_s: float, relative_degree: int = 2
) -> _F64:
    """Lemma 1 for a batch of boundary-state pairs.

    Args:
        x0: ``(..., γ m)`` start states ``[q (m), q' (m), ..., q^(γ-1) (m)]``.
        x1: ``(..., γ m)`` end states, same layout.
        duration_s: segment duration ``T``.
        relative_degree: ``γ``.

    Returns:
        ``(..., 2γ, m)`` position control points of the unique degree-``2γ-1`` curves.
    """
    x0 = np.asarray(x0, dtype=float)
    x1 = np.asarray(x1, dtype=float)
    g = relative_degree
    n = x0.shape[-1]
    if n % g or x1.shape[-1] != n:
        raise ValueError(f"state length {n} (and {x1.shape[-1]}) must be a multiple of γ={g}")
    m = n // g
    d = bezier.boundary_matrix(g, duration_s)
    beta = np.concatenate(
        [x0.reshape(x0.shape[:-1] + (g, m)), x1.reshape(x1.shape[:-1] + (g, m))], axis=-2
    )  # (..., 2γ, m)
    cp: _F64 = np.matmul(d, beta)  # (2γ, 2γ) @ (..., 2γ, m); 2.5x faster than einsum here
    return cp


@dataclass(frozen=True)
class BezierTrajectory:
    """A C⁰ chain of same-degree Bézier segments over the clock interval
    ``[t0_s, t0_s + Σ durations_s]``.

    The trajectory knows its time span (Drake's habit): every time it takes or returns is on
    the clock its ``t0_s`` is on (the robot clock for a reference, plan time 0 for a plan), so
    a curve and its start time never travel apart.

    Attributes:
        control_points: ``(S, p + 1, dim)`` float64, metres, world frame.
        durations_s: ``(S,)`` float64 seconds, each > 0.
        t0_s: clock time at which the first segment starts, seconds (default 0).
    """

    control_points: _F64
    durations_s: _F64
    t0_s: float = 0.0

    def __post_init__(self) -> None:
        cp = np.ascontiguousarray(self.control_points, dtype=float)
        du = np.ascontiguousarray(self.durations_s, dtype=float).reshape(-1)
        if cp.ndim != 3 or cp.shape[1] < 1:
            raise ValueError(f"control_points must be (S, p+1, dim), got shape {cp.shape}")
        if du.shape[0] != cp.shape[0]:
            raise ValueError(f"{du.shape[0]} durations for {cp.shape[0]} segments")
        if not (np.all(np.isfinite(cp)) and np.all(np.isfinite(du))):
            raise ValueError("trajectory contains NaN or inf")
        if np.any(du <= 0):
            raise ValueError(f"segment durations must be > 0, got min {du.min()!r}")
        if not math.isfinite(self.t0_s):
            raise ValueError(f"t0_s must be finite, got {self.t0_s!r}")
        cp.setflags(write=False)
        du.setflags(write=False)
        object.__setattr__(self, "control_points", cp)
        object.__setattr__(self, "durations_s", du)
        object.__setattr__(self, "t0_s", float(self.t0_s))

    # -- constructors ---------------------------------------------------------------------
    @classmethod
    def from_states(
        cls,
        states: _F64,
        duration_s: float,
        relative_degree: int = 2,
        *,
        t0_s: float = 0.0,
    ) -> "BezierTrajectory":
        """Chain the unique minimal-degree curves through consecutive states.

        Args:
            states: ``(K + 1, γ m)`` boundary states (e.g. ``[x, y, vx, vy]``), ``K >= 1``.
            duration_s: duration of every segment.
            t0_s: clock time of the first state.

        Raises:
            ValueError: fewer than two states.
        """
        s = np.asarray(states, dtype=float)
        if s.ndim != 2 or s.shape[0] < 2:
            raise ValueError(f"need at least two states of shape (K+1, n), got {s.shape}")
        cp = states_to_control_points(s[:-1], s[1:], duration_s, relative_degree)
        return cls(cp, np.full(cp.shape[0], float(duration_s)), t0_s)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], t0_s: float = 0.0) -> "BezierTrajectory":
        """Inverse of :meth:`to_dict` (the plan-file ``trajectory`` object), started at
        ``t0_s``."""
        segs = data["segments"]
        if not segs:
            raise ValueError("trajectory has no segments")
        cp = np.array([s["control_points"] for s in segs], dtype=float)
        du = np.array([s["duration"] for s in segs], dtype=float)
        return cls(cp, du, t0_s)

    def starting_at(self, t0_s: float) -> "BezierTrajectory":
        """The same curve started at clock time ``t0_s``."""
        return BezierTrajectory(self.control_points, self.durations_s, t0_s)

    # -- properties -------------------------------------------------------------------------
    @property
    def degree(self) -> int:
        return int(self.control_points.shape[1]) - 1

    @property
    def n_segments(self) -> int:
        return int(self.control_points.shape[0])

    @property
    def start_times_s(self) -> _F64:
        """``(S,)`` clock time at which each segment starts (the first at ``t0_s``)."""
        cache = self.__dict__
        if "_starts" not in cache:
            starts = self.t0_s + np.concatenate([[0.0], np.cumsum(self.durations_s)[:-1]])
            starts.setflags(write=False)
            cache["_starts"] = starts
        out: _F64 = cache["_starts"]
        return out

    @property
    def duration_s(self) -> float:
        return float(self.durations_s.sum())

    @property
    def end_s(self) -> float:
        """Clock time at which the last segment ends."""
        return self.t0_s + self.duration_s

    def path_length_bound_m(self) -> float:
        """Σ of the control-polygon lengths (Property 2), metres."""
        return float(bezier.path_length_bound(self.control_points).sum())

    # -- evaluation -------------------------------------------------------------------------
    def locate(self, t: _F64) -> tuple[NDArray[np.intp], _F64]:
        """Segment index and time into it for clock times ``t`` (clamped to the ends)."""
        t = np.asarray(t, dtype=float)
        starts = self.start_times_s
        idx = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, self.n_segments - 1)
        local = np.clip(t - starts[idx], 0.0, self.durations_s[idx])
        return idx, local

    def derivative_points(self, order: int) -> _F64:
        """``(S, p - order + 1, dim)`` control points of every segment's ``order``-th derivative
        in its natural degree (zeros of degree 0 beyond the curve's degree); computed once."""
        cache: dict[int, _F64] = self.__dict__.setdefault("_derivatives", {})
        if order not in cache:
            cp = self.control_points
            du = self.durations_s[:, None, None]
            for _ in range(order):
                q = cp.shape[1] - 1
                cp = q * np.diff(cp, axis=1) / du if q >= 1 else np.zeros_like(cp[:, :1])
            cp = np.ascontiguousarray(cp)
            cp.setflags(write=False)
            cache[order] = cp
        return cache[order]

    def evaluate(self, t: _F64 | float, derivative: int = 0) -> _F64:
        """Value (or derivative) at clock times ``t`` (s): ``(S, dim)`` or ``(dim,)``.

        Times outside ``[t0_s, end_s]`` are held at the end points (derivatives of the end
        segment are evaluated at its boundary, not zeroed). Vectorised over the samples: one
        Bernstein basis and one batched product, whatever segments they fall in.
        """
        scalar = np.ndim(t) == 0
        tt = np.atleast_1d(np.asarray(t, dtype=float))
        idx, local = self.locate(tt)
        cp = self.derivative_points(derivative)
        z = bezier.bernstein(cp.shape[1] - 1, local / self.durations_s[idx])
        out: _F64 = np.einsum("nj,njd->nd", z, cp[idx])
        return out[0] if scalar else out

    def state(self, t_s: float) -> _F64:
        """``(2 dim,)`` position and velocity ``[x, y, vx, vy]`` at clock time ``t_s`` (held at
        the end points' values outside the time span, velocity included)."""
        return np.concatenate([self.evaluate(t_s), self.evaluate(t_s, 1)])

    def sample(self, per_segment: int = 50) -> tuple[_F64, _F64, _F64, _F64]:
        """Dense samples of every segment including both ends.

        Returns:
            ``t (S*n,)``, position, velocity, acceleration ``(S*n, dim)``; vectorised over segments.
        """
        s = np.linspace(0.0, 1.0, per_segment)
        p = self.degree
        z = bezier.bernstein(p, s)
        pos = np.einsum("nj,sjd->snd", z, self.control_points)
        vel = np.zeros_like(pos)
        acc = np.zeros_like(pos)
        if p >= 1:
            # derivative control points scaled per segment duration
            q1 = p * np.diff(self.control_points, axis=1) / self.durations_s[:, None, None]
            vel = np.einsum("nj,sjd->snd", bezier.bernstein(p - 1, s), q1)
            if p >= 2:
                q2 = (p - 1) * np.diff(q1, axis=1) / self.durations_s[:, None, None]
                acc = np.einsum("nj,sjd->snd", bezier.bernstein(p - 2, s), q2)
        t = self.start_times_s[:, None] + s[None, :] * self.durations_s[:, None]
        d = self.control_points.shape[2]
        return t.reshape(-1), pos.reshape(-1, d), vel.reshape(-1, d), acc.reshape(-1, d)

    def subdivide(self, dt_s: float) -> "BezierTrajectory":
        """Split every segment into equal pieces no longer than ``dt_s`` (Property 3).

        Raises:
            ValueError: a segment duration is not an integer multiple of ``dt_s``
                (within 1e-9 relative), so the pieces would not all last ``dt_s``.
        """
        pieces = self.durations_s / dt_s
        n = np.rint(pieces).astype(int)
        if np.any(np.abs(pieces - n) > 1e-9 * np.maximum(1.0, pieces)) or np.any(n < 1):
            raise ValueError(
                f"segment durations {np.unique(self.durations_s)} are not "
                f"multiples of dt_s={dt_s!r}"
            )
        # One batched subdivision per distinct piece count (a graph path has one or two: its
        # edge duration and the planner's lead), each piece written to its place in the chain.
        # A loop over segments cost 20 ms for a 140 s path, on every path the MPC adopts.
        first = np.concatenate([[0], np.cumsum(n)[:-1]])
        cp = self.control_points
        out = np.empty((int(n.sum()),) + cp.shape[1:])
        for k in np.unique(n):
            seg = np.flatnonzero(n == k)
            rows = (first[seg, None] + np.arange(k)[None, :]).ravel()
            out[rows] = bezier.subdivide_uniform(cp[seg], int(k)).reshape((-1,) + cp.shape[1:])
        return BezierTrajectory(out, np.repeat(self.durations_s / n, n), self.t0_s)

    def continuity_error(self) -> tuple[float, float]:
        """Max position and velocity jump between consecutive segments (0 for a C¹ chain)."""
        if self.n_segments < 2:
            return 0.0, 0.0
        cp = self.control_points
        p = self.degree
        dpos = np.abs(cp[1:, 0] - cp[:-1, -1]).max()
        v_end = p * (cp[:-1, -1] - cp[:-1, -2]) / self.durations_s[:-1, None]
        v_start = p * (cp[1:, 1] - cp[1:, 0]) / self.durations_s[1:, None]
        return float(dpos), float(np.abs(v_end - v_start).max())

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """The plan-file form: ``{"segments": [{"duration": T, "control_points": [[x, y], ...]}]}``.

        The plan file's trajectory starts at plan time 0 (its contract has no start time):
        ``t0_s`` is not written; :meth:`from_dict` takes it back as an argument."""
        return {
            "segments": [
                {"duration": float(d), "control_points": c.tolist()}
                for d, c in zip(self.durations_s, self.control_points)
            ]
        }
