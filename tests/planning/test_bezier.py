"""Bézier algebra against closed forms and finite differences."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from polyhop.planning import bezier
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points

finite = st.floats(-5, 5, allow_nan=False, allow_infinity=False)


def cps(p, dim=2):
    return arrays(np.float64, (p + 1, dim), elements=finite)


def test_bernstein_closed_form_and_partition_of_unity():
    s = np.linspace(0, 1, 11)
    z = bezier.bernstein(3, s)
    ref = np.stack([(1 - s) ** 3, 3 * s * (1 - s) ** 2, 3 * s**2 * (1 - s), s**3], axis=1)
    np.testing.assert_allclose(z, ref, atol=1e-15)
    for p in range(0, 8):
        np.testing.assert_allclose(bezier.bernstein(p, s).sum(axis=1), 1.0, atol=1e-13)
        assert bezier.bernstein(p, 0.3).shape == (p + 1,)


@pytest.mark.parametrize("p", [1, 2, 3, 4, 6])
@pytest.mark.parametrize("T", [0.3, 1.0, 2.5])
def test_derivative_matrix_matches_finite_differences(p, T):
    rng = np.random.default_rng(p)
    P = rng.normal(size=(p + 1, 2))
    t = np.linspace(0.05, 0.95, 7) * T
    h = 1e-6
    fd = (bezier.evaluate(P, t + h, T) - bezier.evaluate(P, t - h, T)) / (2 * h)
    Q = bezier.derivative_matrix(p, T) @ P
    np.testing.assert_allclose(bezier.evaluate(Q, t, T), fd, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(bezier.evaluate(P, t, T, derivative=1), fd, rtol=1e-6, atol=1e-6)


@given(P=cps(3), s=st.floats(0, 1))
def test_elevation_preserves_the_curve(P, s):
    E = bezier.elevation_matrix(3)
    np.testing.assert_allclose(
        bezier.evaluate(E @ P, s, 1.0), bezier.evaluate(P, s, 1.0), atol=1e-9
    )


@pytest.mark.parametrize("order", [0, 1, 2, 3])
def test_hodograph_powers_are_derivatives_in_degree_p(order):
    rng = np.random.default_rng(order)
    T = 0.7
    P = rng.normal(size=(6, 2))
    Hk = bezier.hodograph_matrix(5, T, order)
    t = np.linspace(0, T, 9)
    np.testing.assert_allclose(
        bezier.evaluate(Hk @ P, t, T), bezier.evaluate(P, t, T, derivative=order), atol=1e-9
    )


def test_boundary_matrix_cubic_closed_forms():
    T = 0.5
    q0, v0, q1, v1 = 0.3, -0.7, 1.1, 0.4
    P = bezier.boundary_matrix(2, T) @ np.array([q0, v0, q1, v1])
    np.testing.assert_allclose(P, [q0, q0 + v0 * T / 3, q1 - v1 * T / 3, q1], atol=1e-14)
    d = q1 - q0
    V = bezier.hodograph_matrix(3, T) @ P
    np.testing.assert_allclose(
        V, [v0, 2 * d / T - (v0 + 2 * v1) / 3, 2 * d / T - (2 * v0 + v1) / 3, v1], atol=1e-12
    )
    A = bezier.hodograph_matrix(3, T, 2) @ P
    np.testing.assert_allclose(
        A[[0, -1]],
        [6 * d / T**2 - (4 * v0 + 2 * v1) / T, -6 * d / T**2 + (2 * v0 + 4 * v1) / T],
        atol=1e-12,
    )


@pytest.mark.parametrize("gamma", [1, 2, 3, 4])
def test_boundary_matrix_meets_boundary_conditions_any_relative_degree(gamma):
    rng = np.random.default_rng(gamma)
    T = 0.8
    beta = rng.normal(size=2 * gamma)
    P = bezier.boundary_matrix(gamma, T) @ beta
    assert P.shape == (2 * gamma,)
    for k in range(gamma):
        np.testing.assert_allclose(bezier.evaluate(P[:, None], 0.0, T, k)[0], beta[k], atol=1e-9)
        np.testing.assert_allclose(
            bezier.evaluate(P[:, None], T, T, k)[0], beta[gamma + k], atol=1e-9
        )


@given(P=cps(3), s=st.floats(0.01, 0.99))
def test_de_casteljau_pieces_trace_the_curve(P, s):
    left, right = bezier.de_casteljau_split(P, s)
    u = np.linspace(0, 1, 7)
    np.testing.assert_allclose(
        bezier.evaluate(left, u, 1.0), bezier.evaluate(P, s * u, 1.0), atol=1e-9
    )
    np.testing.assert_allclose(
        bezier.evaluate(right, u, 1.0), bezier.evaluate(P, s + (1 - s) * u, 1.0), atol=1e-9
    )


def test_subdivide_uniform_and_bad_split():
    rng = np.random.default_rng(3)
    P = rng.normal(size=(4, 2))
    pieces = bezier.subdivide_uniform(P, 5)
    assert pieces.shape == (5, 4, 2)
    for k in range(5):
        u = np.linspace(0, 1, 4)
        np.testing.assert_allclose(
            bezier.evaluate(pieces[k], u, 1.0), bezier.evaluate(P, (k + u) / 5, 1.0), atol=1e-12
        )
    with pytest.raises(ValueError, match="split point"):
        bezier.de_casteljau_split(P, 1.0)
    with pytest.raises(ValueError, match="duration_s"):
        bezier.boundary_matrix(2, 0.0)


@given(P=cps(3))
@settings(max_examples=60)
def test_path_length_bound_bounds_arc_length(P):
    t = np.linspace(0, 1, 2001)
    pts = bezier.evaluate(P, t, 1.0)
    arc = np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()
    assert bezier.path_length_bound(P) >= arc - 1e-9


def test_trajectory_from_states_is_c1_and_roundtrips():
    rng = np.random.default_rng(0)
    states = rng.uniform(-1, 1, size=(6, 4))
    traj = BezierTrajectory.from_states(states, 0.5)
    dp, dv = traj.continuity_error()
    assert dp < 1e-12 and dv < 1e-12
    np.testing.assert_allclose(traj.evaluate(traj.start_times_s), states[:-1, :2], atol=1e-12)
    np.testing.assert_allclose(traj.evaluate(traj.start_times_s, 1), states[:-1, 2:], atol=1e-12)
    back = BezierTrajectory.from_dict(traj.to_dict())
    np.testing.assert_array_equal(back.control_points, traj.control_points)
    sub = traj.subdivide(0.1)
    assert sub.n_segments == 25
    t = np.linspace(0, traj.duration_s, 77)
    np.testing.assert_allclose(sub.evaluate(t), traj.evaluate(t), atol=1e-12)
    np.testing.assert_allclose(sub.evaluate(t, 2), traj.evaluate(t, 2), atol=1e-9)
    ts, pos, vel, acc = traj.sample(11)
    np.testing.assert_allclose(pos, traj.evaluate(ts), atol=1e-12)
    np.testing.assert_allclose(vel, traj.evaluate(ts, 1), atol=1e-9)
    with pytest.raises(ValueError, match="multiples"):
        traj.subdivide(0.3)


@settings(max_examples=40, deadline=None)
@given(pieces=st.lists(st.integers(1, 15), min_size=1, max_size=12), seed=st.integers(0, 1000))
def test_subdivide_mixed_durations_is_the_same_curve_piece_by_piece(pieces, seed):
    """Segments of different durations (the planner's 0.4 s lead before 1.4 s edges): every
    piece lies at its place in the chain, the same curve as the original."""
    rng = np.random.default_rng(seed)
    dt = 0.1
    cp = rng.uniform(-2, 2, (len(pieces), 4, 2))
    cp[1:, 0] = cp[:-1, 3]  # a C0 chain: a time on a boundary evaluates the same either side
    traj = BezierTrajectory(cp, dt * np.array(pieces))
    sub = traj.subdivide(dt)
    assert sub.n_segments == sum(pieces)
    np.testing.assert_allclose(sub.durations_s, dt)
    t = np.linspace(0.0, traj.duration_s, 301)
    np.testing.assert_allclose(sub.evaluate(t), traj.evaluate(t), atol=1e-12)
    # piece starts are the original curve at the multiples of dt
    np.testing.assert_allclose(
        sub.control_points[:, 0], traj.evaluate(sub.start_times_s), atol=1e-12
    )


def test_trajectory_rejects_nan_and_bad_durations():
    cp = np.zeros((1, 4, 2))
    with pytest.raises(ValueError, match="NaN"):
        BezierTrajectory(cp + np.nan, np.ones(1))
    with pytest.raises(ValueError, match="> 0"):
        BezierTrajectory(cp, np.zeros(1))


def test_states_to_control_points_batch():
    x0 = np.array([[0, 0, 1, 0], [1, 1, 0, 0]], float)
    x1 = np.array([[0.5, 0, 1, 0], [1, 1.1, 0, 0]], float)
    cp = states_to_control_points(x0, x1, 0.5)
    assert cp.shape == (2, 4, 2)
    np.testing.assert_allclose(cp[0, :, 0], [0, 0.5 / 3, 0.5 - 0.5 / 3, 0.5])


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-1e3, 1e3))
def test_trajectory_carries_its_start_time(seed, t0):
    """A curve started at ``t0`` is the same curve shifted in time: evaluation, states, segment
    starts, the end, subdivision and the plan-file round trip all keep the start time."""
    rng = np.random.default_rng(seed)
    states = np.c_[rng.uniform(0, 3, (5, 2)), rng.uniform(-0.3, 0.3, (5, 2))]
    base = BezierTrajectory.from_states(states, 0.5)
    moved = base.starting_at(t0)
    assert moved.t0_s == t0 and moved.end_s == pytest.approx(t0 + base.duration_s)
    tau = np.linspace(-0.2, base.duration_s + 0.2, 53)  # past both ends too: held there
    for d in range(3):
        np.testing.assert_allclose(moved.evaluate(t0 + tau, d), base.evaluate(tau, d), atol=1e-9)
    np.testing.assert_allclose(moved.state(t0 + 0.7), base.state(0.7), atol=1e-9)
    np.testing.assert_allclose(moved.start_times_s, t0 + base.start_times_s, atol=1e-12)
    sub = moved.subdivide(0.1)
    assert sub.t0_s == t0
    np.testing.assert_allclose(sub.evaluate(t0 + tau), base.evaluate(tau), atol=1e-9)
    t, pos, _, _ = moved.sample(5)
    assert t[0] == pytest.approx(t0) and t[-1] == pytest.approx(moved.end_s)
    again = BezierTrajectory.from_dict(moved.to_dict(), t0)
    np.testing.assert_array_equal(again.control_points, moved.control_points)
    assert again.t0_s == t0
    assert BezierTrajectory.from_states(states, 0.5, t0_s=t0).t0_s == t0
    with pytest.raises(ValueError, match="t0_s"):
        base.starting_at(float("nan"))
