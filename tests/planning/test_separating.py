"""Separating lines and trust boxes for the MPC, and the per-pair exact cut test.

The reference for collisions is :func:`polyhop.planning.cut.hit_matrix` (itself tested against
shapely). Safety is tested the way the MPC uses the lines: any control points inside a step's
trust box that satisfy all of its lines must be collision-free against *every* obstacle.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from polyhop.planning.cut import hit_matrix, pair_hits, segments_hit
from polyhop.planning.obstacles import ObstacleSet
from polyhop.planning.polygon import polygon_from_rect
from polyhop.planning.separating import _GRID_MIN_SEGMENTS, collisions, separating_lines

SETTINGS = dict(deadline=None, max_examples=40, suppress_health_check=[HealthCheck.too_slow])


def random_convex(rng: np.random.Generator, center, radius: float) -> np.ndarray:
    n = int(rng.integers(3, 7))
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, n))
    while np.min(np.diff(np.r_[ang, ang[0] + 2 * np.pi])) < 0.3:
        ang = np.sort(rng.uniform(0.0, 2 * np.pi, n))
    poly = np.asarray(center) + radius * np.c_[np.cos(ang), np.sin(ang)]
    return poly[::-1] if rng.random() < 0.5 else poly


def strictly_convex(p: np.ndarray) -> bool:
    d = np.roll(p, -1, axis=0) - p
    cross = d[:, 0] * np.roll(d[:, 1], -1) - d[:, 1] * np.roll(d[:, 0], -1)
    return bool(np.all(cross > 1e-9) or np.all(cross < -1e-9))


def scene(
    seed: int, n_obs: int = 12, n_seg: int = 30, field: float = 4.0, dyadic: bool = False
) -> tuple[np.ndarray, list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    polys = [
        random_convex(rng, rng.uniform(0, field, 2), rng.uniform(0.1, 0.4)) for _ in range(n_obs)
    ]
    cp = rng.uniform(0, field, (n_seg, 1, 2)) + rng.normal(0, 0.05, (n_seg, 4, 2))
    if dyadic:  # touching configurations become exact and common
        cp = np.round(cp * 32) / 32
        polys = [np.round(p * 32) / 32 for p in polys]
        polys = [p for p in polys if strictly_convex(p)]
    return cp, polys


def sample_inside(rng, lines, s: int, count: int) -> np.ndarray:
    """Control-point quadruples in step ``s``'s trust box that satisfy all of its lines."""
    lo, hi = lines.box_lo[s], lines.box_hi[s]
    pts = rng.uniform(lo, hi, (count * 40, 2))
    act = lines.active[s]
    if act.any():
        n, c = lines.normals[s, act], lines.offsets[s, act]
        pts = pts[np.all(pts @ n.T <= c, axis=1)]
    if len(pts) < 4:
        return np.zeros((0, 4, 2))
    idx = rng.integers(0, len(pts), (count, 4))
    return pts[idx]


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1), margin=st.sampled_from([0.0, 0.1, 0.125]), dyadic=st.booleans()
)
def test_pair_hits_of_every_pair_is_the_hit_matrix(seed, margin, dyadic):
    """The MPC's per-pair form (its own broad phase, the six-line axes) against the cut's
    matrix form (the hull's own edges); both are checked against shapely in test_cut.py."""
    cp, polys = scene(seed, dyadic=dyadic)
    obs = ObstacleSet.from_polygons(polys, margin)
    ref = hit_matrix(cp, obs)
    s, o = np.nonzero(np.ones_like(ref))
    assert np.array_equal(pair_hits(cp, obs, s, o).reshape(ref.shape), ref)


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1),
    margin=st.sampled_from([0.0, 0.1]),
    dyadic=st.booleans(),
    many=st.booleans(),
)
def test_collisions_is_the_exact_cut_on_both_broad_phases(seed, margin, dyadic, many):
    """Few segments take the chunked scan, many the uniform grid: both give the cut's answer
    (any obstacle meeting the segment's hull), ``only`` included."""
    n_seg = _GRID_MIN_SEGMENTS + 40 if many else 30
    cp, polys = scene(seed, n_obs=40, n_seg=n_seg, field=6.0, dyadic=dyadic)
    obs = ObstacleSet.from_polygons(polys, margin)
    ref = hit_matrix(cp, obs).any(axis=1)
    # a scene where no segment (or every one) is hit says nothing about the broad phases: a
    # rare draw (seed 1094 with 30 segments), skipped rather than failed
    assume(ref.any() and not ref.all())
    assert np.array_equal(collisions(cp, obs), ref)
    only = np.random.default_rng(seed).random(n_seg) < 0.5
    assert np.array_equal(collisions(cp, obs, only), ref & only)


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1),
    margin=st.sampled_from([0.05, 0.1]),
    near=st.sampled_from([0.1, 0.3, 0.6]),
    k=st.integers(1, 6),
)
def test_lines_separate_and_any_point_satisfying_them_is_safe(seed, margin, near, k):
    cp, polys = scene(seed, n_obs=25)
    obs = ObstacleSet.from_polygons(polys, margin)
    lines = separating_lines(cp, obs, near_m=near, max_lines=k)
    hits = hit_matrix(cp, obs).any(axis=1)
    covered = lines.uncovered == 0
    # the separating-axis candidates decide collision of the warm start exactly (no touching here)
    assert np.array_equal(lines.collided[covered], hits[covered])
    assert np.all(lines.active.sum(axis=1) <= k)
    assert np.all(lines.trust_m <= near) and np.all(lines.trust_m >= 0.0)
    inflated = obs.inflated_polygons()
    for s in np.flatnonzero(~hits):
        for i in np.flatnonzero(lines.active[s]):
            n, c = lines.normals[s, i], lines.offsets[s, i]
            assert abs(np.linalg.norm(n) - 1.0) < 1e-12
            assert np.max(cp[s] @ n) <= c  # the warm start is on the free side ...
            q = inflated[lines.obstacle[s, i]]
            assert np.min(q @ n) > c  # ... and the obstacle strictly on the other
    rng = np.random.default_rng(seed)
    for s in np.flatnonzero(~hits & covered)[:8]:
        trial = sample_inside(rng, lines, s, 50)
        if len(trial):
            assert not segments_hit(trial, obs).any()


def test_two_obstacles_on_both_sides_of_a_step():
    """A step in a corridor: both walls get a line; the nearest one alone would not do."""
    left = polygon_from_rect(0.0, 0.0, 1.0, 1.0)
    right = polygon_from_rect(1.5, 0.0, 2.5, 1.0)
    obs = ObstacleSet.from_polygons([left, right], 0.1)
    x = np.array([1.23, 1.25, 1.27, 1.29])
    cp = np.stack([x, np.array([0.40, 0.45, 0.50, 0.55])], axis=1)[None]  # closer to the left
    lines = separating_lines(cp, obs, near_m=0.5, max_lines=4)
    assert sorted(lines.obstacle[0][lines.active[0]].tolist()) == [0, 1]
    rng = np.random.default_rng(0)
    trial = sample_inside(rng, lines, 0, 500)
    assert len(trial) > 100 and not segments_hit(trial, obs).any()
    # with only the nearest obstacle's line, points inside the box reach the other wall
    i_near = int(np.flatnonzero(lines.obstacle[0] == 0)[0])
    n, c = lines.normals[0, i_near], lines.offsets[0, i_near]
    pts = rng.uniform(lines.box_lo[0], lines.box_hi[0], (4000, 2))
    pts = pts[pts @ n <= c]
    assert segments_hit(np.repeat(pts[:, None], 4, axis=1), obs).any()


def test_crowded_step_shrinks_its_trust_box():
    polys = [
        polygon_from_rect(x, y, x + 0.1, y + 0.1)
        for x in np.arange(-0.6, 0.7, 0.3)
        for y in np.arange(-0.6, 0.7, 0.3)
        if max(abs(x + 0.05), abs(y + 0.05)) > 0.2
    ]
    obs = ObstacleSet.from_polygons(polys, 0.02)
    cp = np.full((1, 4, 2), 0.0) + np.array([[0.0, 0.0], [0.01, 0.0], [0.02, 0.0], [0.03, 0.0]])
    lines = separating_lines(cp, obs, near_m=0.5, max_lines=3)
    assert lines.trust_m[0] < 0.5
    assert lines.active[0].sum() <= 3
    rng = np.random.default_rng(1)
    trial = sample_inside(rng, lines, 0, 300)
    assert len(trial) and not segments_hit(trial, obs).any()


def test_colliding_warm_start_is_reported():
    obs = ObstacleSet.from_polygons([polygon_from_rect(0.0, 0.0, 1.0, 1.0)], 0.1)
    cp = np.array(
        [
            [[0.5, 1.05], [0.6, 1.05], [0.7, 1.05], [0.8, 1.05]],
            [[0.5, 1.5], [0.6, 1.5], [0.7, 1.5], [0.8, 1.5]],
        ]
    )
    lines = separating_lines(cp, obs, near_m=0.3, max_lines=2)
    assert lines.collided.tolist() == [True, False]


def test_no_obstacles_and_bad_arguments():
    cp = np.zeros((3, 4, 2))
    empty = ObstacleSet.from_polygons([], 0.1)
    lines = separating_lines(cp, empty, near_m=0.3, max_lines=2)
    assert not lines.active.any() and np.all(lines.trust_m == 0.3)
    assert lines.violation(cp) == (-np.inf, 0.0)
    with pytest.raises(ValueError, match="control_points"):
        separating_lines(np.zeros((3, 3, 2)), empty, near_m=0.3, max_lines=2)
    with pytest.raises(ValueError, match="max_lines"):
        separating_lines(cp, empty, near_m=0.3, max_lines=0)
    with pytest.raises(ValueError, match="near_m"):
        separating_lines(cp, empty, near_m=-1.0, max_lines=2)


@settings(**SETTINGS)
@given(seed=st.integers(0, 10_000), margin=st.floats(0.0, 0.3))
def test_axis_table_is_unit_and_its_support_is_the_inflated_polygons(
    seed: int, margin: float
) -> None:
    """``ObstacleSet.axes``: unit axes and ``min_Q a·q`` against the explicit inflated hull."""
    rng = np.random.default_rng(seed)
    polys = [random_convex(rng, rng.uniform(-3, 3, 2), rng.uniform(0.1, 1.0)) for _ in range(5)]
    obs = ObstacleSet.from_polygons(polys, margin)
    tab = obs.axes
    assert tab.shape == (len(polys), obs.num_slots + 4, 3)
    np.testing.assert_allclose(np.hypot(tab[:, :, 0], tab[:, :, 1]), 1.0, rtol=1e-12)
    for m, q in enumerate(obs.inflated_polygons()):
        support = (tab[m, :, None, 0] * q[None, :, 0] + tab[m, :, None, 1] * q[None, :, 1]).min(1)
        np.testing.assert_allclose(tab[m, :, 2], support, atol=1e-9)
