"""Free-box decomposition: inside the workspace, clear of every inflated obstacle (by shapely),
touching boxes linked through positive-area overlaps, start and goal connected."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.sparse.csgraph import connected_components

from polyhop.planning.generators import boxes, forest, maze
from polyhop.tools.free_boxes import MIN_OVERLAP_M, box_polygon_distance, free_boxes

MARGIN = 0.1


def _check_safe(fb, scenario, margin=MARGIN):
    xmin, ymin, xmax, ymax = scenario.workspace
    assert len(fb) > 0
    assert np.all(fb.upper > fb.lower)
    assert np.all(fb.lower[:, 0] >= xmin) and np.all(fb.lower[:, 1] >= ymin)
    assert np.all(fb.upper[:, 0] <= xmax) and np.all(fb.upper[:, 1] <= ymax)
    if scenario.obstacles:
        tree = shapely.STRtree([shapely.Polygon(o) for o in scenario.obstacles])
        rects = shapely.box(fb.lower[:, 0], fb.lower[:, 1], fb.upper[:, 0], fb.upper[:, 1])
        _, dist = tree.query_nearest(rects, return_distance=True, all_matches=False)
        assert dist.min() >= margin - 1e-12, dist.min()


def _components(fb):
    ov = fb.overlaps()
    a = sp.coo_matrix((np.ones(len(ov)), (ov[:, 0], ov[:, 1])), shape=(len(fb), len(fb)))
    return connected_components(a, directed=False)[1]


def _check_touching_linked(fb):
    """Boxes that share a boundary segment of positive length are in one overlap component."""
    lab = _components(fb)
    lo = np.maximum(fb.lower[:, None], fb.lower[None])
    hi = np.minimum(fb.upper[:, None], fb.upper[None])
    side = hi - lo
    touch = (side.min(axis=2) >= 0) & (side.max(axis=2) > MIN_OVERLAP_M)
    i, j = np.nonzero(touch)
    assert np.all(lab[i] == lab[j])


def _check_connects(fb, scenario):
    lab = _components(fb)
    s = fb.containing(scenario.start[:2])
    g = fb.containing(scenario.goal[:2])
    assert s.size and g.size
    assert set(lab[s]) & set(lab[g])


def test_distance_is_exact_against_shapely():
    rng = np.random.default_rng(3)
    lo = rng.uniform(-2, 2, (300, 2))
    hi = lo + rng.uniform(0.01, 1.5, (300, 2))
    polys = []
    for _ in range(300):
        k = 5
        ang = np.sort(rng.uniform(0, 2 * np.pi, k))
        polys.append(rng.uniform(-1, 1, 2) + rng.uniform(0.1, 1) * np.c_[np.cos(ang), np.sin(ang)])
    d = box_polygon_distance(lo, hi, np.array(polys))
    ref = shapely.distance(
        shapely.box(lo[:, 0], lo[:, 1], hi[:, 0], hi[:, 1]), shapely.polygons(np.array(polys))
    )
    np.testing.assert_allclose(d, ref, atol=1e-12)


@pytest.mark.slow
def test_maze_boxes_are_safe_and_connect_start_and_goal():
    sc = maze(20, 30, seed=0)
    fb = free_boxes(sc.workspace, sc.obstacles, MARGIN, points=[sc.start[:2], sc.goal[:2]])
    _check_safe(fb, sc)
    _check_connects(fb, sc)
    _check_touching_linked(fb)
    # snapping recovers the corridors' exact free band: 0.4 m cells, 0.05 m walls, 0.1 m margin
    assert np.isclose(np.sort(fb.upper - fb.lower, axis=None)[0], 0.15, atol=1e-6)


def test_forest_boxes_are_safe_and_connect_start_and_goal():
    sc = forest(60, seed=1)
    fb = free_boxes(sc.workspace, sc.obstacles, MARGIN, points=[sc.start[:2], sc.goal[:2]])
    _check_safe(fb, sc)
    _check_connects(fb, sc)
    _check_touching_linked(fb)
    assert fb.uncovered.shape == (0, 2)


def test_no_obstacles_is_one_box_and_a_blocked_point_is_reported():
    fb = free_boxes((0, 0, 3, 2), [], MARGIN)
    assert len(fb) == 1
    np.testing.assert_allclose(np.r_[fb.lower[0], fb.upper[0]], [0, 0, 3, 2])
    wall = np.array([[1.0, 0.0], [2.0, 0.0], [2.0, 2.0], [1.0, 2.0]])
    fb = free_boxes((0, 0, 3, 2), [wall], MARGIN, points=[(1.5, 1.0), (0.5, 1.0)])
    np.testing.assert_allclose(fb.uncovered, [[1.5, 1.0]])
    assert len(_components_set(fb)) == 2  # the wall splits the free space in two


def _components_set(fb):
    return set(_components(fb).tolist())


@settings(max_examples=15, deadline=None)
@given(
    n=st.integers(0, 25),
    seed=st.integers(0, 10_000),
    margin=st.sampled_from([0.0, 0.05, 0.1]),
    res=st.sampled_from([None, 0.07, 0.13]),
)
def test_random_forests_and_boxes(n, seed, margin, res):
    sc = forest(n, seed=seed, size_m=5.0) if seed % 2 else boxes(n, seed=seed, size_m=5.0)
    fb = free_boxes(
        sc.workspace, sc.obstacles, margin, resolution_m=res, points=[sc.start[:2], sc.goal[:2]]
    )
    _check_safe(fb, sc, margin)
    _check_touching_linked(fb)
    for p in (sc.start, sc.goal):  # both have clearance > margin + a cell in these generators
        assert fb.containing(p[:2]).size


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_unsnapped_boxes_are_grid_aligned_and_safe(seed):
    sc = forest(15, seed=seed, size_m=4.0)
    fb = free_boxes(sc.workspace, sc.obstacles, MARGIN, resolution_m=0.1, snap=False)
    _check_safe(fb, sc)
    cells = fb.lower / 0.1
    np.testing.assert_allclose(cells, np.round(cells), atol=1e-9)
