"""The refinement MPC: exact dynamics, the reduced QP, solve / blend / check, fallbacks."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.planning import bezier
from polyhop.planning import mpc as mpc_module
from polyhop.planning.cut import segments_hit
from polyhop.planning.mpc import Mpc, MpcStatus
from polyhop.planning.mpc_qp import inputs_from_states, qp_rows, transition_matrices
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.polytope import ReachablePolytope, control_point_maps
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points
from polyhop.robot import MpcConfig, ReferenceLimits

LIM = ReferenceLimits(vmax_mps=1.0, amax_mps2=3.0, margin_m=0.1, tube_position_m=0.05)
BOX = (0.05, 0.05, 2.95, 2.95)
CFG = MpcConfig()
DT = CFG.dt_s


def states_of(traj: BezierTrajectory, dt: float) -> np.ndarray:
    t = np.arange(int(round(traj.duration_s / dt)) + 1) * dt
    return np.concatenate([traj.evaluate(t), traj.evaluate(t, derivative=1)], axis=1)


def sample_limits(traj: BezierTrajectory) -> tuple[float, float]:
    _, _, vel, acc = traj.sample(40)
    return float(np.abs(vel).max()), float(np.abs(acc).max())


# ---------------------------------------------------------------------- dynamics
@settings(deadline=None, max_examples=60)
@given(seed=st.integers(0, 2**31 - 1), dt=st.sampled_from([0.05, 0.1, 0.2]))
def test_bezier_step_is_the_exact_double_integrator_with_linear_input(seed, dt):
    rng = np.random.default_rng(seed)
    x0, x1 = rng.normal(size=4), rng.normal(size=4)
    u = inputs_from_states(np.stack([x0, x1]), dt)[0]  # (end, axis)
    a, b0, b1 = transition_matrices(dt)
    assert np.allclose(a @ x0 + b0 @ u[0] + b1 @ u[1], x1, atol=1e-12)
    t = np.linspace(0.0, dt, 17)[:, None]
    p = x0[:2] + x0[2:] * t + u[0] * t**2 / 2 + (u[1] - u[0]) * t**3 / (6 * dt)
    cp = states_to_control_points(x0, x1, dt)
    assert np.allclose(bezier.evaluate(cp, t[:, 0], dt), p, atol=1e-12)


def test_constant_input_step_is_the_cubic_through_its_end_states():
    """The zero-order hold is the special case u(0) = u(dt) (a claim of the method, checked)."""
    a, b0, b1 = transition_matrices(DT)
    x0, u = np.array([0.3, -0.2, 0.5, 0.1]), np.array([1.5, -0.7])
    x1 = a @ x0 + (b0 + b1) @ u
    ends = inputs_from_states(np.stack([x0, x1]), DT)[0]
    assert np.allclose(ends, [u, u], atol=1e-12)
    cp = states_to_control_points(x0, x1, DT)
    assert np.allclose(bezier.evaluate(cp, np.linspace(0, DT, 9), DT, derivative=2), u)


def test_subdivided_graph_edge_is_not_zero_order_hold():
    """Why the MPC holds the input linearly: a graph edge cut at dt has u(0) != u(dt)."""
    edge = BezierTrajectory.from_states(np.array([[0.0, 0, 0, 0], [0.12, 0.05, 0, 0]]), 0.5)
    x = states_of(edge.subdivide(DT), DT)
    u = inputs_from_states(x, DT)
    assert np.abs(u[:, 0] - u[:, 1]).max() > 1.0
    dp = x[1:, :2] - x[:-1, :2] - (x[:-1, 2:] + x[1:, 2:]) * DT / 2  # ZOH needs this = 0
    assert np.allclose(dp, DT**2 * (u[:, 0] - u[:, 1]) / 12, atol=1e-12)
    assert np.abs(dp).max() > 1e-4


# ---------------------------------------------------------------------- the reduced QP rows
def test_qp_rows_describe_the_same_polytope():
    fr, lo, hi, shared = qp_rows(DT, BOX, LIM.vmax_mps, LIM.amax_mps2)
    full = ReachablePolytope.from_bounds(
        duration_s=DT, position_box=BOX, vmax_mps=LIM.vmax_mps, amax_mps2=LIM.amax_mps2
    )
    pos = control_point_maps(DT)[0].reshape(-1, 8)
    rng = np.random.default_rng(3)
    a, b0, b1 = transition_matrices(DT)
    x0 = np.c_[rng.uniform(-0.2, 3.2, (20000, 2)), rng.uniform(-1.1, 1.1, (20000, 2))]
    u0, u1 = (rng.uniform(-3.3, 3.3, (20000, 2)) for _ in range(2))
    x1 = x0 @ a.T + u0 @ b0.T + u1 @ b1.T
    z = np.c_[x0, x1]
    box_lo, box_hi = np.tile(BOX[:2], 4), np.tile(BOX[2:], 4)
    reduced = np.all((z @ fr.T >= lo) & (z @ fr.T <= hi), axis=1) & np.all(
        (z @ pos.T >= box_lo) & (z @ pos.T <= box_hi), axis=1
    )
    ok = full.contains(x0, x1)
    assert np.array_equal(reduced, ok) and 0.1 < ok.mean() < 0.9
    assert shared.sum() > 0 and len(fr) < len(full.G)


def test_control_points_and_cost_formula():
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=6)
    rng = np.random.default_rng(0)
    x, r = rng.normal(size=(7, 4)), rng.normal(size=(7, 4))
    assert np.allclose(mpc.control_points(x), states_to_control_points(x[:-1], x[1:], DT))
    c = CFG
    q = np.diag([c.tracking_position_weight] * 2 + [c.tracking_velocity_weight] * 2)
    u = inputs_from_states(x, DT)
    direct = sum((x[k] - r[k]) @ q @ (x[k] - r[k]) for k in range(6))
    direct += c.path_length_weight * np.sum((x[1:, :2] - x[:-1, :2]) ** 2)
    direct += c.input_weight * DT / 3 * np.sum(u[:, 0] ** 2 + u[:, 0] * u[:, 1] + u[:, 1] ** 2)
    direct += c.terminal_weight * np.sum((x[6] - r[6]) ** 2)
    const = sum(r[k] @ q @ r[k] for k in range(6)) + c.terminal_weight * r[6] @ r[6]
    assert mpc.cost(x, r) + const == pytest.approx(direct, rel=1e-10)


# ---------------------------------------------------------------------- solving
@pytest.fixture(scope="module")
def detour():
    """A graph-like warm start: rest-to-rest edges around a box, and its obstacles."""
    way = np.array(
        [
            [0.3, 1.0],
            [0.42, 1.0],
            [0.54, 1.05],
            [0.66, 1.12],
            [0.78, 1.2],
            [0.9, 1.3],
            [1.02, 1.38],
            [1.14, 1.42],
            [1.26, 1.42],
            [1.38, 1.38],
            [1.5, 1.3],
            [1.62, 1.2],
            [1.74, 1.12],
            [1.86, 1.05],
            [1.98, 1.0],
        ]
    )
    graph = BezierTrajectory.from_states(np.c_[way, np.zeros_like(way)], 0.5)
    obs = ObstacleSet.from_polygons(
        [polygon_from_rect(0.9, 0.6, 1.5, 1.1), polygon_from_rect(0.2, 1.6, 2.2, 1.9)], LIM.margin_m
    )
    assert not segments_hit(graph.control_points, obs).any()
    return states_of(graph.subdivide(DT), DT), obs


def solve_detour(detour, config=CFG, n=50):
    x, obs = detour
    mpc = Mpc(config, LIM, BOX, horizon_steps=n)
    ref = x[: n + 1]
    return mpc, mpc.solve(ref[0], ref, ref, obs), ref, obs


def test_solve_improves_and_passes_its_checks(detour):
    mpc, res, ref, obs = solve_detour(detour)
    assert res.status is MpcStatus.OK and res.check.ok, res.message
    assert res.cost < res.warm_cost
    assert np.array_equal(res.states[0], ref[0]) and np.array_equal(res.states[-1], ref[-1])
    traj = res.trajectory
    assert traj.n_segments == 50 and np.allclose(traj.durations_s, DT)
    assert max(traj.continuity_error()) < 1e-12
    vmax, amax = sample_limits(traj)
    assert vmax <= LIM.vmax_mps + 1e-9 and amax <= LIM.amax_mps2 + 1e-9
    assert not segments_hit(traj.control_points, obs).any()
    assert res.inputs.shape == (50, 2, 2) and np.abs(res.inputs).max() <= LIM.amax_mps2 + 1e-9
    assert set(res.timings_ms) == {"lines", "solve", "check", "total"}


def test_sqp_iterations_relinearise(detour):
    _, one, _, _ = solve_detour(detour)
    _, three, _, obs = solve_detour(detour, dataclasses.replace(CFG, sqp_iterations=3))
    assert three.status is MpcStatus.OK and three.check.ok
    assert three.sqp_iterations >= 1 and three.cost <= one.cost + 1e-9
    assert not segments_hit(three.trajectory.control_points, obs).any()


def test_structures_are_built_once_and_reused(detour):
    x, obs = detour
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=30)
    ref = x[:31]
    mpc.solve(ref[0], ref, ref, obs)
    solvers = {k: id(s.solver) for k, s in mpc._structures.items()}
    for _ in range(3):
        mpc.solve(ref[0], ref, ref, obs, dual_shift=0)
    assert {k: id(s.solver) for k, s in mpc._structures.items() if k in solvers} == solvers
    assert len(mpc._structures) <= len(mpc._slots)


def test_corridor_between_two_obstacles():
    """Steps with an obstacle on each side: pulled into one wall, the solution stays clear."""
    left = polygon_from_rect(0.5, 0.2, 1.0, 2.8)
    right = polygon_from_rect(1.5, 0.2, 2.0, 2.8)
    obs = ObstacleSet.from_polygons([left, right], LIM.margin_m)
    n = 40
    t = np.arange(n + 1) * DT
    warm = np.c_[np.full(n + 1, 1.25), 0.4 + 0.5 * t, np.zeros(n + 1), np.full(n + 1, 0.5)]
    ref = warm.copy()
    ref[:-1, 0] = 0.8  # inside the left wall: tracking pulls the path into it
    cfg = dataclasses.replace(
        CFG, tracking_position_weight=100.0, path_length_weight=1.0, max_iter=500
    )
    for k in (1, 2, 6):
        mpc = Mpc(dataclasses.replace(cfg, max_lines_per_step=k), LIM, BOX, horizon_steps=n)
        res = mpc.solve(warm[0], ref, warm, obs)
        assert res.status is MpcStatus.OK and res.check.ok, res.message
        cp = res.trajectory.control_points
        assert not segments_hit(cp, obs).any()
        assert cp[:, :, 0].min() < 1.2  # it did move towards the wall ...
        assert cp[:, :, 0].min() > 1.0 + LIM.margin_m  # ... and stopped at the margin
    lines = mpc_module.separating_lines(mpc.control_points(warm), obs, near_m=0.5, max_lines=6)
    both = [set(lines.obstacle[s][lines.active[s]]) == {0, 1} for s in range(n)]
    assert all(both)


# ---------------------------------------------------------------------- failures
def test_solver_failure_returns_the_checked_warm_start(detour, monkeypatch):
    x, obs = detour
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=30)
    ref = x[:31]

    def broken(self, q, l, u, normals, z_warm, y_warm=None):
        z = np.full_like(z_warm, np.nan)
        info = type("Info", (), {"status": "primal infeasible", "iter": 3})()
        return z, np.zeros(self.m), info

    monkeypatch.setattr(mpc_module.QpStructure, "solve", broken)
    res = mpc.solve(ref[0], ref, ref, obs)
    assert res.status is MpcStatus.FALLBACK_SOLVER_FAILED
    assert np.array_equal(res.states, ref) and res.check.ok


def test_failed_check_returns_the_warm_start(detour, monkeypatch):
    x, obs = detour
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=30)
    ref = x[:31]
    real = mpc_module.collisions

    def paranoid(cp, obstacles, only=None):
        out = real(cp, obstacles, only)
        if only is None:  # the candidate's full check: pretend the cut found a hit
            out[len(out) // 2] = True
        return out

    monkeypatch.setattr(mpc_module, "collisions", paranoid)
    res = mpc.solve(ref[0], ref, ref, obs)
    assert res.status is MpcStatus.FALLBACK_CHECK_FAILED
    assert np.array_equal(res.states, ref) and res.check.ok


def test_infeasible_inputs_are_statuses_not_exceptions(detour):
    x, obs = detour
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=30)
    ref = x[:31]
    crash = ref.copy()
    crash[10:14, :2] = [1.2, 0.9]  # through the box
    fast = ref.copy()
    fast[5, 2] = 2.0  # over vmax
    for warm, x0, r in (
        (crash, ref[0], ref),
        (fast, ref[0], ref),
        (ref, ref[1], ref),
        (ref[:10], ref[0], ref),
        (ref, ref[0], np.full_like(ref, np.nan)),
    ):
        res = mpc.solve(x0, r, warm, obs)
        assert res.status is MpcStatus.INFEASIBLE_INPUT and res.trajectory is None
        assert not res.ok and res.message


def test_initial_tube_lets_x0_move(detour):
    x, obs = detour
    mpc = Mpc(CFG, LIM, BOX, horizon_steps=30)
    ref = x[:31]
    tube = np.array([0.05, 0.05, 0.2, 0.2])
    res = mpc.solve(ref[0] + [0.03, 0.0, 0.0, 0.1], ref, ref, obs, initial_tube=tube)
    assert res.ok and res.check.ok
    assert np.all(np.abs(res.states[0] - (ref[0] + [0.03, 0.0, 0.0, 0.1])) <= tube + 1e-12)


def test_blocked_tail_keeps_the_iterates_head(detour):
    """A row violated late in the horizon must not throw the whole iterate away."""
    x, obs = detour
    n = 30
    mpc = Mpc(dataclasses.replace(CFG, max_iter=500), LIM, BOX, horizon_steps=n)
    warm = x[: n + 1]
    good = mpc.solve(warm[0], warm, warm, obs)
    assert good.ok and good.check.ok
    sol = good.states.copy()
    sol[n - 1, 2:] += 0.6  # an unconverged last free state: far outside F_dt near x_N
    cp_w, cp_s = mpc.control_points(warm), mpc.control_points(sol)
    lines = mpc_module.separating_lines(cp_w, obs, near_m=CFG.near_m, max_lines=mpc.K)
    rows_w, rows_s = mpc._rows(warm, cp_w, lines), mpc._rows(sol, cp_s, lines)
    theta = mpc._blend(rows_s, rows_w)
    head, cp_h, rows_h, theta_h = mpc._keep_head(warm, sol, cp_s, rows_s, rows_w, theta, lines)
    assert theta < 0.5 < theta_h <= 1.0
    cand = warm + theta_h * (head - warm)
    assert np.array_equal(cand[0], warm[0]) and np.allclose(cand[-1], warm[-1], atol=0)
    chk = mpc.check(cand, warm[0], warm[0], warm[-1], lines, obs)
    assert chk.ok, chk.summary()
    # the head moved with the solution, the blocked tail stayed with the warm start
    assert (
        np.abs(cand[1:10] - warm[1:10]).max() > 0.5 * np.abs(good.states[1:10] - warm[1:10]).max()
    )
    assert np.array_equal(cand[n - 1], warm[n - 1])


_SIGINT_CHILD = r"""
import signal, sys
import numpy as np
from polyhop.planning.mpc import Mpc
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import MpcConfig, ReferenceLimits

stop = []
signal.signal(signal.SIGINT, lambda *_: stop.append(1))
lim = ReferenceLimits(vmax_mps=1.0, amax_mps2=3.0, margin_m=0.1, tube_position_m=0.05)
way = np.array([[0.3, 1.0], [0.42, 1.0], [0.54, 1.05], [0.66, 1.12], [0.78, 1.2],
                [0.9, 1.3], [1.02, 1.38], [1.14, 1.42], [1.26, 1.42], [1.38, 1.38],
                [1.5, 1.3], [1.62, 1.2], [1.74, 1.12], [1.86, 1.05], [1.98, 1.0]])
graph = BezierTrajectory.from_states(np.c_[way, np.zeros_like(way)], 0.5)
t = np.arange(51) * 0.1
x = np.c_[graph.evaluate(t), graph.evaluate(t, derivative=1)]
obs = ObstacleSet.from_polygons([polygon_from_rect(0.9, 0.6, 1.5, 1.1),
                                 polygon_from_rect(0.2, 1.6, 2.2, 1.9)], lim.margin_m)
mpc = Mpc(MpcConfig(eps_abs=1e-14, eps_rel=1e-14), lim, (0.05, 0.05, 2.95, 2.95),
          horizon_steps=50)
mpc._settings["max_iter"] = 20000  # one long OSQP call per solve (before any structure exists)
res = mpc.solve(x[0], x, x, obs)
assert res.iterations > 1000, (res.status, res.message)  # the time is OSQP's
print("ready", flush=True)
while not stop:  # nearly all of the time inside OSQP's solve
    mpc.solve(x[0], x, x, obs)
print("stopped", flush=True)
"""


def test_sigint_during_an_osqp_solve_reaches_python(tmp_path):
    """OSQP swallows a SIGINT that lands in its solve; the MPC passes it on (a service that
    ignored the launcher's SIGINT had to be SIGTERMed)."""
    import signal
    import subprocess
    import sys

    script = tmp_path / "child.py"
    script.write_text(_SIGINT_CHILD)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        import time

        time.sleep(0.5)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "stopped" in out
