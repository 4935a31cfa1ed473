"""Certification and the certified stop (planning/safety.py), against independent references.

Collision reference: the inflated obstacle is shapely's convex hull of the polygon's vertices
shifted to the four corners of the margin square (exactly ``O ⊕ square``), and dense samples of
the curve are tested against it. Dynamics reference: dense samples of velocity and acceleration
(finite differences of positions are not needed: the curve's own derivative is sampled by
``BezierTrajectory.sample``, which the Bézier tests check against finite differences).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polytope import ReachablePolytope
from polyhop.planning.safety import (
    Envelope,
    braking_segment,
    certified_stop,
    check,
    piece_violations,
    state_at,
    stop_from_state,
    window,
)
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points

CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], max_examples=60)
ENV = Envelope(0.4, 1.64)
MARGIN = 0.12


def inflated(poly: np.ndarray, margin: float) -> shapely.Geometry:
    return shapely.MultiPoint(
        (poly[:, None, :] + margin * CORNERS[None]).reshape(-1, 2)
    ).convex_hull


def samples_inside(
    traj: BezierTrajectory, polys: list[np.ndarray], margin: float, per_segment: int = 40
) -> bool:
    _, pos, _, _ = traj.sample(per_segment)
    pts = shapely.points(pos)
    return any(shapely.intersects(inflated(p, margin), pts).any() for p in polys)


def reference(rng: np.random.Generator, n: int = 30, dt: float = 0.1) -> BezierTrajectory:
    """A random C¹ chain within ENV (random accelerations, integrated and clipped)."""
    x = np.zeros((n + 1, 4))
    x[0, :2] = rng.uniform(0.5, 1.5, 2)
    v = rng.uniform(-0.3, 0.3, 2)
    x[0, 2:] = v
    for k in range(n):
        a = rng.uniform(-1.0, 1.0, 2)
        v1 = np.clip(x[k, 2:] + a * dt, -0.35, 0.35)
        x[k + 1, 2:] = v1
        x[k + 1, :2] = x[k, :2] + 0.5 * (x[k, 2:] + v1) * dt
    return BezierTrajectory.from_states(x, dt)


def box(cx: float, cy: float, h: float) -> np.ndarray:
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


STRAIGHT = BezierTrajectory.from_states(
    np.array([[0.03 * k, 0.0, 0.3, 0.0] for k in range(51)]), 0.1
)  # 0.3 m/s along x for 5 s


def test_check_finds_the_first_colliding_piece_and_its_time() -> None:
    obs = ObstacleSet.from_polygons([box(1.1, 0.0, 0.1)], MARGIN)
    v = check(STRAIGHT.starting_at(10.0), 10.5, obs, ENV)
    assert not v.ok and v.reason == "collision"
    # the inflated box starts at x = 0.88: the piece [0.87, 0.90] (t = 12.9 s) is the first
    assert v.t_fail_s == pytest.approx(12.9)
    assert check(
        STRAIGHT.starting_at(10.0), 10.5, obs, ENV, horizon_s=1.0
    ).ok  # x <= 0.45 within 1 s


def test_check_catches_each_dynamics_bound() -> None:
    none = ObstacleSet.from_polygons([], MARGIN)
    assert check(STRAIGHT, 0.0, none, Envelope(0.29, 1.64)).reason == "velocity"
    fast_turn = BezierTrajectory(
        states_to_control_points(np.array([0, 0, 0.3, 0.0]), np.array([0, 0, -0.3, 0.0]), 0.1)[
            None
        ],
        np.array([0.1]),
    )
    assert check(fast_turn, 0.0, none, ENV).reason == "acceleration"
    assert check(STRAIGHT, 0.0, none, Envelope(0.4, 1.64, (-1, -1, 1.0, 1))).reason == "workspace"


def test_check_covers_the_held_points_outside_the_curve() -> None:
    traj = BezierTrajectory.from_states(np.array([[0, 0, 0, 0], [0.5, 0, 0, 0.0]]), 2.0)
    end_box = ObstacleSet.from_polygons([box(0.5, 0.0, 0.01)], 0.0)
    # long after the end the robot holds (0.5, 0): that point is checked
    assert check(traj, 100.0, end_box, ENV).reason == "collision"
    start_box = ObstacleSet.from_polygons([box(0.0, 0.0, 0.01)], 0.0)
    # long before the start it holds (0, 0): a short horizon still sees it
    assert check(traj.starting_at(50.0), 0.0, start_box, ENV, horizon_s=1.0).reason == "collision"
    assert check(traj.starting_at(50.0), 0.0, end_box, ENV, horizon_s=1.0).ok


@given(st.integers(0, 2**32 - 1), st.floats(0.0, 3.5), st.floats(0.05, 3.0))
@settings(**SETTINGS)
def test_window_is_the_reference_on_the_interval(seed: int, a: float, length: float) -> None:
    traj = reference(np.random.default_rng(seed))
    t0 = 7.0
    part = window(traj.starting_at(t0), t0 + a, t0 + a + length)
    if a >= traj.duration_s - 1e-9:  # nothing (or a rounding sliver) left
        assert part is None
        return
    assert part is not None
    pieces = part
    assert pieces.t0_s == pytest.approx(t0 + a)
    assert pieces.duration_s == pytest.approx(min(length, traj.duration_s - a))
    t = np.linspace(0.0, pieces.duration_s, 97)
    np.testing.assert_allclose(pieces.evaluate(t0 + a + t), traj.evaluate(a + t), atol=1e-9)
    np.testing.assert_allclose(pieces.evaluate(t0 + a + t, 1), traj.evaluate(a + t, 1), atol=1e-8)


@given(st.integers(0, 2**32 - 1))
@settings(**SETTINGS)
def test_piece_violations_are_the_reachable_polytope_rows(seed: int) -> None:
    """The control-point form of the dynamics rows agrees with ReachablePolytope.from_bounds."""
    rng = np.random.default_rng(seed)
    t = float(rng.choice([0.1, 0.37, 0.8, 1.5]))
    x0 = rng.uniform([-1, -1, -0.5, -0.5], [1, 1, 0.5, 0.5], (200, 4))
    x1 = rng.uniform([-1, -1, -0.5, -0.5], [1, 1, 0.5, 0.5], (200, 4))
    bx = (-0.9, -0.9, 0.9, 0.9)
    poly = ReachablePolytope.from_bounds(
        duration_s=t, position_box=bx, vmax_mps=0.4, amax_mps2=1.64
    )
    inside = poly.contains(x0, x1)
    cp = states_to_control_points(x0, x1, t)
    v, a, w = piece_violations(cp, np.full(200, t), Envelope(0.4, 1.64, bx))
    mine = (v <= 1e-12) & (a <= 1e-12) & (w <= 1e-12)
    far = (np.abs(v) > 1e-6) & (np.abs(a) > 1e-6) & (np.abs(w) > 1e-6)  # away from a boundary
    assert np.array_equal(mine[far], inside[far])


@given(st.integers(0, 2**32 - 1))
@settings(**SETTINGS)
def test_a_certified_reference_is_free_by_dense_samples(seed: int) -> None:
    """Soundness against shapely: ok means no sample of the curve is in an inflated obstacle,
    and a sample inside means the check fails."""
    rng = np.random.default_rng(seed)
    traj = reference(rng)
    polys = [box(*rng.uniform(0.0, 2.5, 2), rng.uniform(0.03, 0.2)) for _ in range(6)]
    obs = ObstacleSet.from_polygons(polys, MARGIN)
    now = float(rng.uniform(0.0, 2.0))
    v = check(traj, now, obs, ENV)
    rest = window(traj, now)
    hit = samples_inside(rest, polys, MARGIN)
    if v.ok:
        assert not hit
    if hit:
        assert not v.ok and v.reason == "collision"


def test_braking_segment_is_the_stop_at_the_acceleration_limit() -> None:
    cp, t = braking_segment(np.array([1.0, 2.0, 0.4, -0.2]), 1.6)
    assert t == pytest.approx(0.25)
    traj = BezierTrajectory(cp[None], np.array([t]))
    ts, pos, vel, acc = traj.sample(50)
    np.testing.assert_allclose(acc, np.tile([-1.6, 0.8], (50, 1)), atol=1e-9)  # constant
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-12)
    np.testing.assert_allclose(pos[-1], [1.0 + 0.4**2 / 3.2, 2.0 - 0.2 * 0.25 / 2], atol=1e-12)
    cp0, t0 = braking_segment(np.array([1.0, 2.0, 0.0, 0.0]), 1.6)
    assert t0 > 0 and np.all(cp0 == [1.0, 2.0])  # from rest: a hold


def _assert_stop(
    stop,
    traj: BezierTrajectory,
    t0: float,
    now: float,
    polys,
    env: Envelope,
    margin: float = MARGIN,
) -> None:
    s = stop.trajectory
    assert s.t0_s == now
    traj = traj.starting_at(t0)
    np.testing.assert_allclose(state_at(s, now), state_at(traj, now), atol=1e-9)
    assert max(s.continuity_error()) < 1e-9
    _, pos, vel, acc = s.sample(60)
    assert np.abs(vel).max() <= env.vmax_mps + 1e-9
    assert np.abs(acc).max() <= env.amax_mps2 + 1e-9
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-12)  # at rest at its end
    # the prefix is the reference itself up to the braking instant
    tp = np.linspace(now, stop.brake_s, 25)
    np.testing.assert_allclose(s.evaluate(tp), [state_at(traj, t)[:2] for t in tp], atol=1e-9)
    if stop.certified:
        assert not samples_inside(s, polys, margin)


@given(st.integers(0, 2**32 - 1), st.sampled_from(["earliest", "latest"]))
@settings(**SETTINGS)
def test_certified_stop_properties(seed: int, prefer: str) -> None:
    rng = np.random.default_rng(seed)
    traj = reference(rng)
    polys = [box(*rng.uniform(0.0, 2.5, 2), rng.uniform(0.03, 0.2)) for _ in range(6)]
    obs = ObstacleSet.from_polygons(polys, MARGIN)
    t0 = 3.0
    now = t0 + float(rng.uniform(-0.5, 3.2))
    stop = certified_stop(traj.starting_at(t0), now, obs, ENV, prefer=prefer)
    _assert_stop(stop, traj, t0, now, polys, ENV)


def test_earliest_brakes_now_and_latest_keeps_the_certified_prefix() -> None:
    obs = ObstacleSet.from_polygons([box(1.1, 0.0, 0.1)], MARGIN)  # hit at t = 2.9 s
    early = certified_stop(STRAIGHT, 0.5, obs, ENV)
    assert early.certified and early.brake_s == 0.5
    late = certified_stop(STRAIGHT, 0.5, obs, ENV, prefer="latest", max_delay_s=3.0)
    # the last braking point whose stop ends before the inflated box (x = 0.88): from x = 0.84
    assert late.certified and late.brake_s == pytest.approx(2.8)
    _assert_stop(late, STRAIGHT, 0.0, 0.5, [box(1.1, 0.0, 0.1)], ENV)


def test_stop_brakes_later_when_braking_now_would_hit() -> None:
    """Braking straight now runs into a low wall ahead; following the reference, which turns
    away from it, for one more step first is the certified stop."""
    v, r = 0.3, 0.075  # 1.2 m/s^2 of lateral acceleration: within ENV
    t = np.arange(0.0, 0.31, 0.01)
    th = v * t / r
    x = np.c_[r * np.sin(th), r * (1 - np.cos(th)), v * np.cos(th), v * np.sin(th)]
    traj = BezierTrajectory.from_states(x, 0.01)
    wall = np.array([[0.02, -0.2], [0.3, -0.2], [0.3, 0.0008], [0.02, 0.0008]])
    obs = ObstacleSet.from_polygons([wall], 0.0)
    assert check(traj, 0.0, obs, ENV).ok  # the reference itself passes above the wall
    brake_now, _ = braking_segment(x[0], ENV.amax_mps2)
    assert not check(
        BezierTrajectory(brake_now[None], np.ones(1)), 0.0, obs, Envelope(10.0, 100.0)
    ).ok
    stop = certified_stop(traj, 0.0, obs, ENV, step_s=0.05)
    assert stop.certified, stop.detail
    assert stop.brake_s == pytest.approx(0.05)
    _assert_stop(stop, traj, 0.0, 0.0, [wall], ENV, 0.0)


def test_no_certified_stop_is_said_and_still_brakes() -> None:
    on_top = ObstacleSet.from_polygons([box(0.2, 0.0, 0.5)], MARGIN)
    stop = certified_stop(STRAIGHT, 0.5, on_top, ENV)
    assert not stop.certified and "no certified stop" in stop.detail
    assert stop.brake_s == 0.5
    np.testing.assert_allclose(state_at(stop.trajectory, 10.0)[2:], 0.0)


def test_stop_before_the_reference_starts_and_after_it_ends_is_a_hold() -> None:
    none = ObstacleSet.from_polygons([], MARGIN)
    before = certified_stop(STRAIGHT.starting_at(5.0), 1.0, none, ENV)
    assert before.certified
    np.testing.assert_allclose(before.trajectory.control_points, 0.0, atol=1e-12)
    after = certified_stop(STRAIGHT, 100.0, none, ENV)
    np.testing.assert_allclose(after.trajectory.control_points[-1, -1], [1.5, 0.0])


def test_stop_from_state_says_when_it_clipped_the_velocity() -> None:
    none = ObstacleSet.from_polygons([], MARGIN)
    s = stop_from_state(np.array([0.0, 0.0, 0.6, 0.0]), 2.0, none, ENV)
    assert s.certified and "clipped" in s.detail
    assert s.trajectory.t0_s == 2.0 and math.isclose(s.trajectory.evaluate(2.0, 1)[0], 0.4)
    blocked = ObstacleSet.from_polygons([box(0.0, 0.0, 0.05)], MARGIN)
    assert not stop_from_state(np.zeros(4), 2.0, blocked, ENV).certified


def test_non_finite_reference_is_refused_not_raised() -> None:
    none = ObstacleSet.from_polygons([], MARGIN)
    cp = np.array(STRAIGHT.control_points)
    traj = BezierTrajectory(cp, STRAIGHT.durations_s)
    v = check(traj, 0.0, none, ENV)
    assert v.ok
    with pytest.raises(ValueError):
        BezierTrajectory(np.full((1, 4, 2), np.nan), np.ones(1))  # cannot even be built


def test_a_reference_at_the_acceleration_limit_passes_at_any_instant():
    """The MPC's references sit on amax. Split a millisecond before a knot, the remaining
    sliver's acceleration points were Δ²p/du² of rounding noise and failed the bound: the
    derivatives are checked on the whole segment instead (review of issue #11)."""
    a = 1.64
    x = [np.array([0.0, 0.0, 0.0, 0.0])]
    for k in range(20):  # constant acceleration a along x for 2 s, then -a
        acc = a if k < 10 else -a
        p, v = x[-1][:2], x[-1][2:]
        x.append(
            np.r_[p + v * 0.1 + 0.5 * np.array([acc, 0.0]) * 0.01, v + np.array([acc, 0.0]) * 0.1]
        )
    traj = BezierTrajectory.from_states(np.array(x), 0.1)
    env = Envelope(0.4 * 10, a)  # velocity is not the point here
    none = ObstacleSet.from_polygons([], MARGIN)
    assert check(traj, 0.0, none, env).ok
    bad = [
        now
        for knot in np.arange(1, 20) * 0.1
        for now in knot - np.array([1e-6, 1e-4, 1e-3])
        if not check(traj, float(now), none, env, horizon_s=1.0).ok
    ]
    assert bad == []
    for now in (0.0999, 0.999, 1.4999):
        stop = certified_stop(traj, now, none, env, step_s=0.05)
        assert stop.certified, (now, stop.detail)


@given(st.integers(0, 2**32 - 1), st.sampled_from([1e4, 1e6, 3e7]), st.floats(-0.5, 3.5))
@settings(**SETTINGS)
def test_robot_scale_clocks_give_the_same_verdicts_and_stops(seed, t0, dt) -> None:
    """The kernel on a reference started at a robot clock of days (t0 up to 3e7 s) decides as
    on the same reference started at 0: same verdict and failure time, same certified flag,
    braking instant and stop curve (shifted), to the clock's rounding."""
    rng = np.random.default_rng(seed)
    traj = reference(rng)
    polys = [box(*rng.uniform(0.0, 2.5, 2), rng.uniform(0.03, 0.2)) for _ in range(6)]
    obs = ObstacleSet.from_polygons(polys, MARGIN)
    late = traj.starting_at(t0)
    dt = (t0 + dt) - t0  # the offset both clocks can represent (no sub-ulp difference)
    a, b = check(traj, dt, obs, ENV), check(late, t0 + dt, obs, ENV)
    assert (a.ok, a.reason) == (b.ok, b.reason)
    if not a.ok:
        assert b.t_fail_s - t0 == pytest.approx(a.t_fail_s, abs=1e-6)
    s0, s1 = certified_stop(traj, dt, obs, ENV), certified_stop(late, t0 + dt, obs, ENV)
    assert s0.certified == s1.certified
    assert s1.brake_s - t0 == pytest.approx(s0.brake_s, abs=1e-6)
    tt = np.linspace(0.0, s0.trajectory.duration_s, 41)
    np.testing.assert_allclose(
        s1.trajectory.evaluate(s1.trajectory.t0_s + tt), s0.trajectory.evaluate(dt + tt), atol=1e-6
    )
