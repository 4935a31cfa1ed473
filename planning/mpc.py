"""The refinement MPC (paper §III-D, eq. MPC) on OSQP, safe by construction.

Decision variables are the states ``x_0..x_N`` (``x = [p_x, p_y, v_x, v_y]``, world frame, m and
m/s). Step ``k`` is the cubic Bézier through ``(x_k, x_{k+1})`` over ``dt`` (Lemma 1); it is the
exact motion of the double integrator ``p̈ = u`` under the input that varies linearly over the
step from ``u_k(0)`` to ``u_k(dt)``:

    x_{k+1} = A x_k + B_0 u_k(0) + B_1 u_k(dt),   A = [[I, dt I], [0, I]],
    B_0 = [dt²/3 I; dt/2 I],   B_1 = [dt²/6 I; dt/2 I],

and the two inputs are fixed by the two states, so the dynamics hold exactly for *any* state
sequence and the inputs are reported, not optimised
(:func:`~polyhop.planning.mpc_qp.inputs_from_states`).

Why a first-order hold and not a constant input per step: with a constant input the step is a
quadratic (the cubic through its end states with equal end accelerations), which forces
``Δp = (v_k + v_{k+1}) dt / 2``. The graph path subdivided at ``dt`` is a chain of general cubics
(edge accelerations are linear in time), which violates that by ``dt² (a(0) - a(dt)) / 12`` per
piece (≈ 1 mm on a rest-to-rest edge), so it would *not* be a feasible point of a zero-order-hold
MPC and Theorem 2's first step (the graph path is a feasible warm start) would fail. With the
linear hold the subdivided graph path, and every shifted solution extended by a graph piece, is
exactly feasible, so the proof of recursive feasibility goes through as written. A constant
input is the special case ``u_k(0) = u_k(dt)``.

Cost (``Q``, ``W``, ``R``, ``V`` from :class:`~polyhop.robot.MpcConfig`)::

    Σ_{k<N} |x_k - r_k|²_Q + |p_{k+1} - p_k|²_W + R ∫_step |u|² dt  +  |x_N - r_N|²_V

Constraints: ``x_0`` in the box ``x_init ± tube`` (equality with a zero tube), ``x_N = r_N``,
``F_dt [x_k; x_{k+1}] <= G_dt`` (Theorem 1 for one step), every control point of step ``k`` in
its trust box and on the free side of the separating line of every obstacle in that box
(:mod:`polyhop.planning.separating`), which makes any feasible point collision-free.

Solving: the QP is set up once per horizon structure, i.e. per ``(N, K)`` with ``K`` line slots
per step (:class:`~polyhop.planning.mpc_qp.QpStructure`; the smallest ``K`` in 2, 4, …,
``max_lines_per_step`` that holds the step's lines is used), then only ``q``, ``l``, ``u`` and
the line entries of ``A`` change (OSQP refactors after the latter). It is posed in deviations
from the warm start, which also warm-starts the primal; the duals of the previous solve, shifted
like the states, warm-start the dual. Every inequality row is tightened by a little more than
OSQP's tolerance can violate it by, and OSQP runs in chunks of 25 iterations up to ``max_iter``,
stopping as soon as its iterate needs (almost) no repair.

Safety: the iterate is snapped to the equalities and blended towards the warm start just far
enough that every linear row holds exactly (all rows are linear and the warm start satisfies
them, so the blend is feasible, and for the convex cost no worse than the warm start); then it
is checked (:meth:`Mpc.check`: dynamics residual, ``F_dt`` rows, lines, trust boxes, and the
exact separating-axis test against *all* obstacles). An iterate that needs a blend below 0.5
counts as a solver failure ("hit its iteration limit with violations"); a failed solver or check
returns the checked warm start with a ``fallback_*`` status; a warm start that is not feasible
is ``infeasible_input`` with no trajectory. A trajectory that failed its check is never returned.

The mathematics and what differs from the paper: docs/design.md §5.
"""

from __future__ import annotations

import dataclasses
import enum
import logging
import time
from typing import Any, Optional

import numpy as np
from numpy.typing import NDArray

from polyhop.planning.mpc_qp import (
    NX,
    TIGHTEN_Z,
    OsqpSettings,
    QpStructure,
    cost_matrix,
    inputs_from_states,
    qp_rows,
    transition_matrices,
)
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polytope import ReachablePolytope
from polyhop.planning.separating import SeparatingLines, collisions, separating_lines
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points
from polyhop.robot import MpcConfig, ReferenceLimits

__all__ = ["MpcStatus", "MpcResult", "ChainCheck", "Mpc"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]
_TOL = 1e-9  # check tolerance of the linear rows (relative to 1 + |bound| for F_dt)
_CERTAIN_M = 1e-9  # a warm-start line slack above this certifies separation without the cut
_OSQP_OK = {"solved", "solved inaccurate", "maximum iterations reached", "run time limit reached"}
_MIN_BLEND = 0.5  # an iterate that must be blended below this is treated as a failed solve
_CHUNK_ITER = 25  # OSQP runs in chunks of this many iterations ...
_GOOD_BLEND = 0.95  # ... until its iterate needs no blend below this (or max_iter is spent)
_HEAD_RAMPS = (1, 4, 12)  # steps over which a kept head tapers into the warm start's tail


class MpcStatus(str, enum.Enum):
    """Outcome of one MPC step."""

    OK = "ok"  # a checked solution (possibly blended towards the warm start)
    FALLBACK_SOLVER_FAILED = "fallback_solver_failed"  # OSQP failed: the checked warm start
    FALLBACK_CHECK_FAILED = "fallback_check_failed"  # the solution failed its check: warm start
    INFEASIBLE_INPUT = "infeasible_input"  # the warm start is not feasible: no trajectory


@dataclasses.dataclass(frozen=True)
class ChainCheck:
    """Measured constraint violations of a state chain (``<= 0`` or ``0`` means satisfied).

    Attributes:
        initial: largest distance of ``x_0`` outside its box (m or m/s).
        terminal: ``max |x_N - r_N|``.
        polytope: largest ``(F_dt z_k - G_dt) / (1 + |G_dt|)`` over steps and rows.
        lines_m: largest separating-line violation, metres.
        box_m: largest trust-box violation, metres.
        dynamics: largest one-step residual of the exact discretisation driven by the recovered
            inputs (m or m/s).
        collisions: segments whose control-point hull meets an inflated obstacle (exact cut).
    """

    initial: float
    terminal: float
    polytope: float
    lines_m: float
    box_m: float
    dynamics: float
    collisions: int

    @property
    def ok(self) -> bool:
        return (
            self.initial <= _TOL
            and self.terminal <= _TOL
            and self.polytope <= _TOL
            and self.lines_m <= _TOL
            and self.box_m <= _TOL
            and self.dynamics <= 1e-8
            and self.collisions == 0
        )

    def summary(self) -> str:
        return (
            f"initial {self.initial:.2e}, terminal {self.terminal:.2e}, polytope "
            f"{self.polytope:.2e}, lines {self.lines_m:.2e} m, box {self.box_m:.2e} m, "
            f"dynamics {self.dynamics:.2e}, {self.collisions} colliding segments"
        )


@dataclasses.dataclass
class MpcResult:
    """One MPC step.

    Attributes:
        status: outcome.
        message: one line for a person.
        trajectory: the checked chain of ``N`` cubic segments of ``dt`` starting at ``x_0``
            (None only for ``infeasible_input``).
        states: ``(N + 1, 4)`` float64 knot states ``[x, y, vx, vy]`` (m, m/s, world frame).
        inputs: ``(N, 2, 2)`` float64 m/s²: ``[step, start/end, axis]`` (linear over a step).
        solver_status: OSQP's status text of the last solve ("" if none ran).
        iterations: OSQP iterations, summed over the SQP iterations.
        sqp_iterations: solutions accepted (each after the first re-linearises the lines).
        blend: ``θ`` of the last accepted solution (1: OSQP's solution as it came).
        cost: objective of the returned states (the QP's, without its constant term).
        warm_cost: objective of the warm start.
        n_lines: separating lines of the last QP.
        line_slots: ``K`` of the QP structure used last.
        timings_ms: ``lines``, ``solve`` (update + OSQP), ``check`` (blend + checks), ``total``.
        check: the returned chain's :class:`ChainCheck` (None for ``infeasible_input``).
    """

    status: MpcStatus
    message: str
    trajectory: Optional[BezierTrajectory]
    states: _F64
    inputs: _F64
    solver_status: str = ""
    iterations: int = 0
    sqp_iterations: int = 0
    blend: float = 0.0
    cost: float = float("nan")
    warm_cost: float = float("nan")
    n_lines: int = 0
    line_slots: int = 0
    timings_ms: dict[str, float] = dataclasses.field(default_factory=dict)
    check: Optional[ChainCheck] = None

    @property
    def ok(self) -> bool:
        return self.status is MpcStatus.OK


class Mpc:
    """The MPC for one horizon length: set up once, then :meth:`solve` every step.

    QP structures (one OSQP instance each) exist for line-slot counts ``K`` = 2, 4, …,
    ``max_lines_per_step``; each solve uses the smallest that holds its lines, so sparse scenes
    do not pay for empty slots. Each is set up the first time it is needed and then only
    updated.

    Args:
        config: weights, horizon, solver settings.
        limits: reference limits (``vmax``, ``amax``); obstacles arrive already inflated.
        position_box: ``(xmin, ymin, xmax, ymax)`` metres that every position control point
            must lie in (the planner's ``node_box``: the workspace shrunk by the tube).
        horizon_steps: ``N`` (default ``config.horizon_steps``).
        max_iter: OSQP iteration limit (default ``config.max_iter``).

    Raises:
        ValueError: a bad box, limits or horizon.
    """

    def __init__(
        self,
        config: MpcConfig,
        limits: ReferenceLimits,
        position_box: tuple[float, float, float, float],
        *,
        horizon_steps: Optional[int] = None,
        max_iter: Optional[int] = None,
    ) -> None:
        self.config = config
        self.limits = limits
        self.N = int(horizon_steps if horizon_steps is not None else config.horizon_steps)
        if self.N < 1:
            raise ValueError(f"horizon_steps must be >= 1, got {horizon_steps!r}")
        self.dt = float(config.dt_s)
        self.K = int(config.max_lines_per_step)
        xmin, ymin, xmax, ymax = (float(v) for v in position_box)
        self.position_box = (xmin, ymin, xmax, ymax)
        self._max_iter = int(max_iter if max_iter is not None else config.max_iter)
        self.polytope = ReachablePolytope.from_bounds(
            duration_s=self.dt,
            position_box=self.position_box,
            vmax_mps=limits.vmax_mps,
            amax_mps2=limits.amax_mps2,
        )
        self._poly = qp_rows(
            self.dt, self.position_box, float(limits.vmax_mps), float(limits.amax_mps2)
        )
        self._P, self._Q, self._V = cost_matrix(config, self.N)
        self._g_scale = 1.0 / (1.0 + np.abs(self.polytope.G))
        self._ws_lo = np.array(self.position_box[:2])
        self._ws_hi = np.array(self.position_box[2:])
        self._settings: OsqpSettings = dict(
            verbose=False,
            eps_abs=config.eps_abs,
            eps_rel=config.eps_rel,
            rho=config.rho,
            max_iter=min(_CHUNK_ITER, self._max_iter),
            polishing=False,
            warm_starting=True,
            adaptive_rho=True,
            check_termination=10,
        )
        if config.time_limit_s > 0:
            self._settings["time_limit"] = float(config.time_limit_s)
        self._slots = sorted({min(self.K, 2**i) for i in range(1, 8)} | {self.K})
        self._structures: dict[int, QpStructure] = {}
        self._dual: Optional[tuple[dict[str, _F64], NDArray[np.int64]]] = None
        self._row_steps_cache: dict[int, NDArray[np.int64]] = {}

    def structure(self, lines_needed: int) -> QpStructure:
        """The QP structure with the fewest line slots ``>= lines_needed`` (built on first use)."""
        k = next(s for s in self._slots if s >= lines_needed)
        if k not in self._structures:
            self._structures[k] = QpStructure(
                self.N, k, self.dt, self._P, self._poly, self._settings
            )
        return self._structures[k]

    # ------------------------------------------------------------------ chain evaluation
    def control_points(self, states: _F64) -> _F64:
        """``(N, 4, 2)`` position control points of the chain through ``(N + 1, 4)`` states
        (Lemma 1: :func:`~polyhop.planning.trajectory.states_to_control_points`)."""
        x = np.asarray(states, dtype=float)
        return states_to_control_points(x[:-1], x[1:], self.dt)

    def cost(self, states: _F64, reference: _F64, *, _q: Optional[_F64] = None) -> float:
        """The QP objective ``½ zᵀ P z + qᵀ z`` (without its constant) of a state chain."""
        z = np.asarray(states, dtype=float).ravel()
        q = self._q(reference) if _q is None else _q
        return float(0.5 * z @ (self._P @ z) + q @ z)

    def _q(self, reference: _F64) -> _F64:
        r = np.asarray(reference, dtype=float)
        q = np.empty((self.N + 1, NX))
        q[:-1] = -2.0 * r[:-1] @ self._Q
        q[-1] = -2.0 * r[-1] @ self._V
        return q.ravel()

    def _rows(self, states: _F64, cp: _F64, lines: SeparatingLines) -> _F64:
        """Every linear inequality row minus its bound, flat (``<= 0`` when satisfied).

        Args:
            states: ``(N + 1, 4)``; cp: their ``(N, 4, 2)`` control points.

        Returns:
            ``(N (R + 4K + 16),)``: ``F_dt z - G_dt`` (``(N, R)`` rows), ``n·P - c``
            (``(N, K, 4)``, ``-inf`` for unused slots), ``box lo - P`` and ``P - box hi``
            (``(N, 4, 2)`` each), in this order (:meth:`_families` splits them).
        """
        w = np.concatenate([states[:-1], states[1:]], axis=1)
        poly = w @ self.polytope.F.T - self.polytope.G
        nx, ny = lines.normals[:, :, 0:1], lines.normals[:, :, 1:2]
        ln = nx * cp[:, None, :, 0] + ny * cp[:, None, :, 1] - lines.offsets[:, :, None]
        ln[~lines.active] = -np.inf
        return np.concatenate(
            [
                poly.ravel(),
                ln.ravel(),
                (lines.box_lo[:, None, :] - cp).ravel(),
                (cp - lines.box_hi[:, None, :]).ravel(),
            ]
        )

    def _families(self, rows: _F64, k: int) -> tuple[_F64, _F64, _F64]:
        """Split :meth:`_rows` into ``(F_dt rows, line rows, box rows)`` for ``k`` line slots."""
        a = self.N * self.polytope.G.size
        b = a + 4 * self.N * k
        return rows[:a], rows[a:b], rows[b:]

    def check(
        self,
        states: _F64,
        initial_lo: _F64,
        initial_hi: _F64,
        terminal: _F64,
        lines: SeparatingLines,
        obstacles: ObstacleSet,
        exact: Optional[NDArray[np.bool_]] = None,
        *,
        _cp: Optional[_F64] = None,
        _rows: Optional[_F64] = None,
    ) -> ChainCheck:
        """Measure a chain against every constraint of this MPC and the exact cut.

        Args:
            states: ``(N + 1, 4)`` float64.
            initial_lo, initial_hi: ``(4,)`` box for ``x_0``.
            terminal: ``(4,)`` the imposed ``x_N``.
            lines: the separating lines and trust boxes of the QP.
            obstacles: inflated obstacles (all of them, not only those with a line).
            exact: ``(N,)`` bool, segments to run the exact cut on (default all).
        """
        x = np.asarray(states, dtype=float)
        if x.shape != (self.N + 1, NX) or not np.all(np.isfinite(x)):
            return ChainCheck(np.inf, np.inf, np.inf, np.inf, np.inf, np.inf, self.N)
        cp = self.control_points(x) if _cp is None else _cp
        rows = self._rows(x, cp, lines) if _rows is None else _rows
        poly, ln, box = self._families(rows, lines.max_lines)
        a, b0, b1 = transition_matrices(self.dt)
        u = inputs_from_states(x, self.dt)
        dyn = x[1:] - (x[:-1] @ a.T + u[:, 0] @ b0.T + u[:, 1] @ b1.T)
        return ChainCheck(
            initial=float(max(np.max(initial_lo - x[0]), np.max(x[0] - initial_hi), 0.0)),
            terminal=float(np.abs(x[-1] - terminal).max()),
            polytope=float((poly.reshape(self.N, -1) * self._g_scale).max()),
            lines_m=float(ln.max()) if ln.size else -np.inf,
            box_m=float(max(box.max(), 0.0)),
            dynamics=float(np.abs(dyn).max()),
            collisions=int(collisions(cp, obstacles, exact).sum()),
        )

    def feasible(self, states: _F64, obstacles: ObstacleSet) -> bool:
        """Whether the chain through ``(S + 1, 4)`` states (any ``S``) meets ``F_dt`` (up to the
        check tolerance) and misses every obstacle (exact cut)."""
        x = np.asarray(states, dtype=float)
        w = np.concatenate([x[:-1], x[1:]], axis=1)
        rows = (w @ self.polytope.F.T - self.polytope.G) * self._g_scale
        return bool(
            np.all(np.isfinite(x))
            and rows.max(initial=-np.inf) <= _TOL
            and not collisions(self.control_points(x), obstacles).any()
        )

    @staticmethod
    def _blend(sol_rows: _F64, warm_rows: _F64) -> float:
        """Largest ``θ <= 1`` with ``warm + θ (sol - warm)`` satisfying every inequality row.

        Every row is linear in the states and the warm start satisfies it, so the blend is
        feasible, and for the convex cost no worse than the warm start when ``sol`` is not.
        """
        bad = sol_rows > 0.0
        if not bad.any():
            return 1.0
        slack = np.maximum(-warm_rows[bad], 0.0)
        theta = min(1.0, float((slack / (slack + sol_rows[bad])).min()))
        return max(0.0, theta * (1.0 - 1e-12))

    def _row_steps(self, k: int) -> NDArray[np.int64]:
        """Step of every row of :meth:`_rows` for ``k`` line slots (cached)."""
        cache = self._row_steps_cache
        if k not in cache:
            s = np.arange(self.N)
            cache[k] = np.concatenate(
                [
                    np.repeat(s, self.polytope.G.size),
                    np.repeat(s, 4 * k),
                    np.repeat(s, 8),
                    np.repeat(s, 8),
                ]
            )
        return cache[k]

    def _keep_head(
        self,
        warm: _F64,
        sol: _F64,
        cp_s: _F64,
        rows_s: _F64,
        rows_w: _F64,
        theta: float,
        lines: SeparatingLines,
    ) -> tuple[_F64, _F64, _F64, float]:
        """A better blend when rows late in the horizon block the plain one.

        The plain blend moves every state by the same ``θ``; one row that the warm start meets
        with (almost) no slack and the iterate violates forces ``θ ≈ 0`` for the whole chain.
        That happens where the warm start sits on a limit, typically its last graph piece at
        ``amax`` next to the pinned ``x_N``, which OSQP's early iterates overshoot a little.
        This keeps the iterate's *head*: ``d = τ ⊙ (sol - warm)`` with
        ``τ_k = clip((s - k) / r, 0, 1)``, ``s`` the first step with a blocking row, so ``τ`` is 1
        well before ``s``, tapers over ``r`` steps (each of ``_HEAD_RAMPS`` is tried) and is 0
        from ``x_s`` on (those steps are exactly the warm start's); the best of these directions
        is blended along instead of ``sol - warm``. Every row is still linear in
        the blend and holds at the warm start, so the result is feasible; it is checked like any
        other candidate. The receding horizon executes the head, where the improvement matters.

        Returns:
            ``(states, control points, rows, θ)`` of the better of the two directions (the
            states at ``θ = 1``; the caller blends).
        """
        bad = rows_s > 0.0
        slack = np.maximum(-rows_w[bad], 0.0)
        ratio = slack / (slack + rows_s[bad])
        blocking = ratio < max(2.0 * theta, _MIN_BLEND)
        if not blocking.any():
            return sol, cp_s, rows_s, theta
        first = int(self._row_steps(lines.max_lines)[np.flatnonzero(bad)[blocking]].min())
        if first < 1:
            return sol, cp_s, rows_s, theta
        best = (sol, cp_s, rows_s, theta)
        k = np.arange(self.N + 1)[:, None]
        for ramp in _HEAD_RAMPS:
            tau = np.clip((first - k) / ramp, 0.0, 1.0)
            head = warm + tau * (sol - warm)
            cp_h = self.control_points(head)
            rows_h = self._rows(head, cp_h, lines)
            th_h = self._blend(rows_h, rows_w)
            if th_h > best[3]:
                best = (head, cp_h, rows_h, th_h)
        return best

    def _bounds(
        self, st: QpStructure, lo0: _F64, hi0: _F64, terminal: _F64, lines: SeparatingLines
    ) -> tuple[_F64, _F64]:
        """``l, u`` for this solve: the true bounds, every inequality row tightened by
        ``max(TIGHTEN_Z · ‖row‖₁, 2 eps_abs)``.

        ``TIGHTEN_Z · ‖row‖₁`` is the largest change of the row that a per-variable error of
        ``TIGHTEN_Z`` can cause, and a converged OSQP iterate violates a row by at most about
        ``eps_abs`` (the QP is posed in deviations from the warm start, see
        :meth:`QpStructure.solve`), so such iterates satisfy the true rows and need no blend.
        The tightening does not depend on the warm start: a warm start on an active bound would
        otherwise get no tightening and every solution near it would have to be blended away.
        """
        l, u = st.l0.copy(), st.u0.copy()
        l[st.r_init : st.r_init + NX], u[st.r_init : st.r_init + NX] = lo0, hi0
        l[st.r_term : st.r_term + NX] = u[st.r_term : st.r_term + NX] = terminal
        a, b = st.r_poly, st.r_poly + st.n_poly
        l[a:b] += st.tighten_poly
        u[a:b] -= st.tighten_poly
        blo = np.maximum(lines.box_lo, self._ws_lo)[:, None, :] + st.tighten_box
        bhi = np.minimum(lines.box_hi, self._ws_hi)[:, None, :] - st.tighten_box
        a, b = st.r_box, st.r_box + 8 * self.N
        l[a:b] = blo.ravel()
        u[a:b] = bhi.ravel()
        k = st.k
        act = lines.active[:, :k, None]
        nrm = np.abs(lines.normals[:, :k])
        l1 = nrm[:, :, 0:1] * st.line_l1[0] + nrm[:, :, 1:2] * st.line_l1[1]  # (N, k, 4)
        a, b = st.r_line, st.r_line + 4 * self.N * k
        tl = np.where(st.tighten_line > 0.0, np.maximum(TIGHTEN_Z * l1, st.tighten_line), 0.0)
        u[a:b] = np.where(
            act, lines.offsets[:, :k, None] - tl, u[a:b].reshape(act.shape[0], k, 4)
        ).ravel()
        return l, u

    # ------------------------------------------------------------------ solve
    def _lines(
        self, cp: _F64, obstacles: ObstacleSet, timings: dict[str, float]
    ) -> SeparatingLines:
        t = time.perf_counter()
        lines = separating_lines(cp, obstacles, near_m=self.config.near_m, max_lines=self.K)
        timings["lines"] += 1e3 * (time.perf_counter() - t)
        return lines

    def _dual_guess(
        self, st: QpStructure, lines: SeparatingLines, shift: Optional[int]
    ) -> Optional[_F64]:
        """Duals of the last accepted solve moved ``shift`` steps earlier (None: no guess)."""
        if shift is None or self._dual is None or shift >= self.N:
            return None
        old, old_obs = self._dual
        return st.shifted_dual(old, old_obs, lines.obstacle[:, : st.k], shift)

    def solve(
        self,
        x_init: _F64,
        reference: _F64,
        warm_states: _F64,
        obstacles: ObstacleSet,
        *,
        initial_tube: Optional[_F64] = None,
        dual_shift: Optional[int] = None,
    ) -> MpcResult:
        """One MPC step.

        Args:
            x_init: ``(4,)`` state ``[x, y, vx, vy]`` the step starts from.
            reference: ``(N + 1, 4)`` reference states ``r_k`` at the knots; ``x_N = r_N``.
            warm_states: ``(N + 1, 4)`` a feasible chain (the graph path subdivided at ``dt``,
                or the shifted previous solution extended by the graph): ``x_0`` in the initial
                box, ``x_N = r_N``, ``F_dt`` rows satisfied, collision-free.
            obstacles: inflated obstacles (world frame, metres).
            initial_tube: ``(4,)`` half-widths of the box around ``x_init`` that ``x_0`` may take
                (the paper's ``x_0 ∈ Π(x(0)) ⊕ E``); default zero, ``x_0 = x_init``.
            dual_shift: the warm start is the last accepted solution shifted by this many steps
                (0: the same window again): its duals, shifted alike, warm-start OSQP too.
                None: no dual guess.

        Returns:
            The :class:`MpcResult`; it never raises for an infeasible or failed problem.
        """
        t_start = time.perf_counter()
        n = self.N
        timings = {"lines": 0.0, "solve": 0.0, "check": 0.0}
        x_init = np.asarray(x_init, dtype=float).reshape(-1)
        ref = np.asarray(reference, dtype=float)
        warm = np.array(warm_states, dtype=float)
        tube = (
            np.zeros(NX)
            if initial_tube is None
            else np.broadcast_to(np.asarray(initial_tube, dtype=float), (NX,))
        )

        def result(status: MpcStatus, msg: str, states: Optional[_F64], **kw: Any) -> MpcResult:
            timings["total"] = 1e3 * (time.perf_counter() - t_start)
            if states is None:
                return MpcResult(
                    status,
                    msg,
                    None,
                    np.empty((0, NX)),
                    np.empty((0, 2, 2)),
                    timings_ms=timings,
                    **kw,
                )
            traj = BezierTrajectory(self.control_points(states), np.full(n, self.dt))
            return MpcResult(
                status,
                msg,
                traj,
                states,
                inputs_from_states(states, self.dt),
                timings_ms=timings,
                **kw,
            )

        if not (
            x_init.shape == (NX,)
            and ref.shape == (n + 1, NX)
            and warm.shape == ref.shape
            and all(np.all(np.isfinite(a)) for a in (x_init, ref, warm, tube))
        ):
            return result(
                MpcStatus.INFEASIBLE_INPUT,
                f"need finite x_init (4,), reference and warm start ({n + 1}, 4), got "
                f"{x_init.shape}, {ref.shape}, {warm.shape}",
                None,
            )
        lo0, hi0 = x_init - tube, x_init + tube
        terminal = ref[n]
        cp_w = self.control_points(warm)
        lines = self._lines(cp_w, obstacles, timings)
        tc = time.perf_counter()
        rows_w = self._rows(warm, cp_w, lines)
        # The lines' separating axes certify the warm start where its clearance is far above
        # rounding; the rest (and steps whose box held more obstacles than slots) go through the
        # exact cut.
        unsure = (lines.uncovered > 0) | np.any(lines.active & (lines.gap_m <= _CERTAIN_M), axis=1)
        warm_check = self.check(
            warm, lo0, hi0, terminal, lines, obstacles, unsure, _cp=cp_w, _rows=rows_w
        )
        timings["check"] += 1e3 * (time.perf_counter() - tc)
        if not warm_check.ok or lines.collided.any():
            return result(
                MpcStatus.INFEASIBLE_INPUT,
                f"warm start is not feasible: {warm_check.summary()}",
                None,
                check=warm_check,
            )
        q = self._q(ref)
        warm_cost = self.cost(warm, ref, _q=q)
        best, best_check, best_cost, best_lines = warm, warm_check, warm_cost, lines
        accepted, iterations, theta, solver_status, failure, slots = 0, 0, 0.0, "", None, 0
        settled = False
        for it in range(self.config.sqp_iterations):
            if it > 0:  # re-linearise the lines (and re-centre the trust boxes) around best
                cp_w = self.control_points(best)
                lines = self._lines(cp_w, obstacles, timings)
                if lines.collided.any():
                    break
                rows_w = self._rows(best, cp_w, lines)
            ts = time.perf_counter()
            st = self.structure(int(lines.active.sum(axis=1).max(initial=0)))
            slots = st.k
            l, u = self._bounds(st, lo0, hi0, terminal, lines)
            z, y, info = st.solve(
                q,
                l,
                u,
                lines.normals[:, : st.k],
                best.ravel(),
                self._dual_guess(st, lines, dual_shift if it == 0 else 0),
            )
            used = int(info.iter)
            resumes = 0
            while True:
                solver_status = str(info.status)
                sol = z.reshape(n + 1, NX)
                if solver_status not in _OSQP_OK or not np.all(np.isfinite(sol)):
                    th = -1.0
                    break
                sol[0] = np.clip(sol[0], lo0, hi0)
                sol[n] = terminal
                cp_s = self.control_points(sol)
                rows_s = self._rows(sol, cp_s, lines)
                th = self._blend(rows_s, rows_w)
                if (
                    th >= _GOOD_BLEND
                    or solver_status.startswith("solved")
                    or used + _CHUNK_ITER > self._max_iter
                    or resumes > self._max_iter // _CHUNK_ITER
                ):
                    break
                z, y, info = st.resume()  # anytime: more iterations only where needed
                resumes += 1
                # a resume that makes no iteration (e.g. OSQP's time limit already spent) would
                # otherwise spin here for ever: count it as the whole budget
                used += int(info.iter) if int(info.iter) > 0 else self._max_iter
            iterations += used
            timings["solve"] += 1e3 * (time.perf_counter() - ts)
            tc = time.perf_counter()
            if 0.0 <= th < _MIN_BLEND:
                sol, cp_s, rows_s, th = self._keep_head(best, sol, cp_s, rows_s, rows_w, th, lines)
            if th < 0.0:
                failure = failure or (MpcStatus.FALLBACK_SOLVER_FAILED, f"OSQP: {solver_status}")
                break
            if th < _MIN_BLEND:
                failure = failure or (
                    MpcStatus.FALLBACK_SOLVER_FAILED,
                    f"OSQP: {solver_status}, iterate violates its constraints (blend {th:.3f})",
                )
                timings["check"] += 1e3 * (time.perf_counter() - tc)
                break
            if th == 1.0:  # OSQP's iterate as it came: its rows are already known
                cand, cp_c, rows_c = sol, cp_s, rows_s
            else:
                cand = best + th * (sol - best)
                cand[0] = np.clip(cand[0], lo0, hi0)
                cand[n] = terminal
                cp_c = self.control_points(cand)
                rows_c = self._rows(cand, cp_c, lines)
            chk = self.check(cand, lo0, hi0, terminal, lines, obstacles, _cp=cp_c, _rows=rows_c)
            c_cost = self.cost(cand, ref, _q=q)
            timings["check"] += 1e3 * (time.perf_counter() - tc)
            if not chk.ok:
                failure = failure or (
                    MpcStatus.FALLBACK_CHECK_FAILED,
                    f"solution failed its check: {chk.summary()}",
                )
                log.debug("mpc: %s", failure[1])
                break
            if c_cost > best_cost - 1e-12 * (1.0 + abs(best_cost)):
                settled = True  # the warm start is (numerically) optimal already: keep it
                if accepted == 0 and np.all(np.isfinite(y)):
                    self._dual = (st.split_dual(y, len(self._poly[0])), lines.obstacle[:, : st.k])
                break
            best, best_check, best_cost, best_lines, theta = cand, chk, c_cost, lines, th
            rows_w = rows_c
            accepted += 1
            if np.all(np.isfinite(y)):
                self._dual = (st.split_dual(y, len(self._poly[0])), lines.obstacle[:, : st.k])
        common = dict(
            solver_status=solver_status,
            iterations=iterations,
            warm_cost=warm_cost,
            n_lines=best_lines.n_pairs,
            line_slots=slots,
            check=best_check,
            cost=best_cost,
        )
        if accepted == 0 and not settled:
            self._dual = None  # the next warm start is this one shifted: no duals match it
        if accepted == 0 and settled:
            return result(
                MpcStatus.OK,
                f"OSQP: {solver_status}; the warm start is optimal",
                warm,
                blend=0.0,
                **common,
            )
        if accepted == 0:
            status, why = failure or (MpcStatus.FALLBACK_SOLVER_FAILED, "no improving solution")
            return result(status, f"{why}; returning the warm start", warm, blend=0.0, **common)
        msg = (
            f"{accepted} SQP iteration(s), {iterations} OSQP iterations, cost "
            f"{warm_cost:.6g} -> {best_cost:.6g}, blend {theta:.3f}"
        )
        return result(MpcStatus.OK, msg, best, sqp_iterations=accepted, blend=theta, **common)
