"""Reachable polytope F, G: Theorem 1's bounds on dense samples, and the paper's edge counts."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.planning import bezier
from polyhop.planning.graph import candidate_pairs, edges_from_nodes
from polyhop.planning.polytope import ReachablePolytope, max_rest_step
from polyhop.planning.trajectory import states_to_control_points
from polyhop.robot import load_robot


def rest_grid(xs, ys):
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    n = np.zeros((gx.size, 4))
    n[:, 0], n[:, 1] = gx.ravel(), gy.ravel()
    return n


@pytest.mark.parametrize(
    "xs, ys, qmax, expected",
    [
        (np.linspace(-4, 4, 71), np.linspace(-4, 4, 71), 4.0, 39_480),
        (
            -6 + np.sqrt(96 / 7000) * np.arange(103),
            -4 + np.sqrt(96 / 7000) * np.arange(69),
            6.0,
            55_828,
        ),
        (np.linspace(-6, 6, 103), np.linspace(-4, 4, 69), 6.0, 0),
    ],
)
def test_paper_compat_edge_counts(xs, ys, qmax, expected):
    poly = ReachablePolytope.paper_compat(qmax_m=qmax, vmax_mps=qmax)
    src, dst, _ = edges_from_nodes(rest_grid(xs, ys), poly)
    assert len(src) == expected


def test_paper_compat_largest_rest_step():
    c1 = 1 / np.sqrt(20)
    sigma2 = 2 * (np.sqrt(6) - 1)
    assert 0.25 * sigma2**2 + sigma2 == pytest.approx(5.0)
    step = 1 / (c1 + 24 / sigma2)
    assert step == pytest.approx(0.117614, abs=1e-6)
    poly = ReachablePolytope.paper_compat()
    zero = np.zeros((1, 4))
    for d, ok in ((step * (1 - 1e-9), True), (step * (1 + 1e-9), False)):
        x1 = zero.copy()
        x1[0, 0] = d
        assert poly.contains(zero, x1)[0] == ok


ROBOT = load_robot()
LIM = ROBOT.reference_limits()
BOX = (
    0.0 + LIM.tube_position_m,
    0.0 + LIM.tube_position_m,
    3.0 - LIM.tube_position_m,
    3.0 - LIM.tube_position_m,
)
T = 0.5
POLY = ReachablePolytope.from_bounds(
    duration_s=T, position_box=BOX, vmax_mps=LIM.vmax_mps, amax_mps2=LIM.amax_mps2
)


def _feasible_pairs(seed, n=4000):
    rng = np.random.default_rng(seed)
    nodes = np.hstack(
        [rng.uniform(BOX[:2], BOX[2:], (n, 2)), rng.uniform(-LIM.vmax_mps, LIM.vmax_mps, (n, 2))]
    )
    # include rest states and states at the velocity bound (corner cases of the box)
    nodes[: n // 4, 2:] = 0.0
    nodes[n // 4 : n // 3, 2:] = np.sign(nodes[n // 4 : n // 3, 2:]) * LIM.vmax_mps
    src, dst, _ = edges_from_nodes(nodes, POLY)
    pick = rng.permutation(len(src))[:3000]
    return nodes[src[pick]], nodes[dst[pick]]


@given(seed=st.integers(0, 10_000))
@settings(max_examples=20, deadline=None)
def test_every_feasible_edge_respects_theorem1_bounds_on_dense_samples(seed):
    x0, x1 = _feasible_pairs(seed)
    assert len(x0) > 50
    cp = states_to_control_points(x0, x1, T)  # (E, 4, 2)
    t = np.linspace(0, T, 101)
    pos = bezier.evaluate(cp, t, T)
    vel = bezier.evaluate(cp, t, T, 1)
    acc = bezier.evaluate(cp, t, T, 2)
    tol = 1e-9
    # state bound: |v| + tube <= robot's state bound
    assert np.abs(vel).max() + ROBOT.tube.velocity_mps <= ROBOT.reduced_order.vmax_state_mps + tol
    # input bound: for every error e in the tube box, |K_fb e + K_ff a| <= u_max
    k = ROBOT.tracker
    e_p, e_v = ROBOT.tube.position_m, ROBOT.tube.velocity_mps
    worst = (
        k.kp_rad_per_m * e_p
        + k.kv_rad_per_mps * e_v
        + k.kvff_rad_per_mps * np.abs(vel).max()
        + k.kff_rad_per_mps2 * np.abs(acc).max()
    )
    assert worst <= k.tilt_max_rad + tol
    # workspace shrunk by the tube holds every control point (hence the curve)
    lo, hi = np.array(BOX[:2]), np.array(BOX[2:])
    assert (cp >= lo - tol).all() and (cp <= hi + tol).all()
    assert (pos >= lo - tol).all() and (pos <= hi + tol).all()


def test_polytope_rejects_violations():
    zero = np.array([[1.0, 1.0, 0.0, 0.0]])
    fast = zero.copy()
    fast[0, 2] = LIM.vmax_mps * 1.01
    assert not POLY.contains(zero, fast)[0]
    far = zero.copy()
    step = min(LIM.amax_mps2 * T**2 / 6, LIM.vmax_mps * T / 2)  # acceleration or velocity binds
    assert max_rest_step(POLY, (1.0, 1.0)) == pytest.approx(step, rel=1e-9)
    far[0, 0] += step * 1.01  # just beyond the rest-to-rest step
    assert not POLY.contains(zero, far)[0]
    near = zero.copy()
    near[0, 0] += step * 0.99
    assert POLY.contains(zero, near)[0]
    outside = np.array([[BOX[0] - 1e-3, 1.0, 0.0, 0.0]])
    assert not POLY.contains(outside, zero)[0]


def test_search_radii_never_miss_a_feasible_pair():
    rng = np.random.default_rng(1)
    n = 1500
    nodes = np.hstack(
        [
            rng.uniform(BOX[:2], BOX[2:], (n, 2)) * 0.3 + 1.0,
            rng.uniform(-LIM.vmax_mps, LIM.vmax_mps, (n, 2)),
        ]
    )
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i, j = i.ravel(), j.ravel()
    brute = POLY.contains(nodes[i], nodes[j]) & (i != j)
    ci, cj = candidate_pairs(nodes, nodes, POLY)
    found = set(zip(ci.tolist(), cj.tolist()))
    missing = [(a, b) for a, b in zip(i[brute].tolist(), j[brute].tolist()) if (a, b) not in found]
    assert brute.sum() > 100
    assert missing == []


def test_bad_bounds_raise():
    with pytest.raises(ValueError, match="empty"):
        ReachablePolytope.from_bounds(
            duration_s=T, position_box=(1, 0, 0, 1), vmax_mps=1, amax_mps2=1
        )
    with pytest.raises(ValueError, match="vmax_mps"):
        ReachablePolytope.from_bounds(
            duration_s=T, position_box=(0, 0, 1, 1), vmax_mps=0, amax_mps2=1
        )


def test_robot_limits_derivation_and_config_errors():
    lim = ROBOT.reference_limits()
    r = ROBOT
    assert lim.vmax_mps == pytest.approx(r.reduced_order.vmax_state_mps - r.tube.velocity_mps)
    # the tilt budget left once the tube error (and the velocity feed-forward) took its share
    assert lim.amax_mps2 == pytest.approx(
        (
            r.tracker.tilt_max_rad
            - r.tracker.kp_rad_per_m * r.tube.position_m
            - r.tracker.kv_rad_per_mps * r.tube.velocity_mps
            - r.tracker.kvff_rad_per_mps * lim.vmax_mps
        )
        / r.tracker.kff_rad_per_mps2
    )
    # the margin covers the whole body; for ARCHER the foot, 0.36 m below the torso, sets it
    foot = r.leg.length_m * math.sin(r.tube.tilt_rad) + r.leg.foot_radius_m
    assert r.body_cover_m() == pytest.approx(foot, abs=1e-6)
    assert lim.margin_m == pytest.approx(r.body_cover_m() + r.tube.position_m)
    # upright, the wheel discs reach farthest: their centres 0.0776 m out, radius 0.045 m,
    # each in the plane normal to its centre vector (35 deg above horizontal)
    upright = dataclasses.replace(r, tube=dataclasses.replace(r.tube, tilt_rad=0.0))
    c = np.array(r.wheels.centres_m[0])
    tilt_up = math.atan2(c[2], math.hypot(c[0], c[1]))
    wheel = math.hypot(c[0], c[1]) + r.sim.wheel_radius_m * math.sin(tilt_up)
    assert upright.body_cover_m() == pytest.approx(wheel, abs=2e-4)
    assert upright.body_cover_m() > r.body.radius_m
    with pytest.raises(ValueError, match="tilt budget"):
        dataclasses.replace(
            r,
            tube=dataclasses.replace(
                r.tube, velocity_mps=0.5 * r.reduced_order.vmax_state_mps, position_m=100.0
            ),
        )
