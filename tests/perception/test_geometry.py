"""Masks → polygons geometry: conservative simplification, height-aware footprints, metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.perception.footprint import (
    GeometryConfig,
    height_aware,
    instance_polygon,
    pixel_hull,
    simplify_conservative,
)
from polyhop.perception.geometry import (
    area,
    centroid,
    clip_convex,
    convex_hull,
    convex_iou,
    hausdorff_convex,
    point_polygon_distance,
)
from polyhop.perception.segmenter import Instance
from polyhop.planning.polygon import validate_convex_polygon


def _random_convex(seed: int, n: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 2)) * rng.uniform(0.1, 2.0, 2)
    return convex_hull(pts)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(5, 200),
    max_v=st.integers(3, 16),
    tol=st.sampled_from([0.0, 1e-3, 0.05]),
)
def test_simplification_never_shrinks_and_bounds_vertices(seed, n, max_v, tol) -> None:
    p = _random_convex(seed, n)
    if len(p) < 3:
        return
    q = simplify_conservative(p, max_v, tol)
    # n >= 5 always has a removable edge (two consecutive turns summing to < 180°); a
    # parallelogram has none, so 3 can mean 4.
    assert len(q) <= max(max_v, 4) or len(q) == len(p) <= 4
    # every original vertex is inside the simplified polygon (so the polygon is too: convexity)
    scale = float(np.ptp(p, axis=0).max())
    assert point_polygon_distance(p, q).max() <= 1e-9 * scale + 1e-12
    assert area(q) >= area(p) - 1e-12
    validate_convex_polygon(q, where="simplified")


def test_simplification_restores_a_cut_corner() -> None:
    chamfered = np.array(
        [[0.1, 0], [0.9, 0], [1, 0.1], [1, 0.9], [0.9, 1], [0.1, 1], [0, 0.9], [0, 0.1]]
    )
    q = simplify_conservative(chamfered, 4, 0.0)
    assert len(q) == 4 and area(q) == pytest.approx(1.0)
    circle = np.c_[
        np.cos(np.linspace(0, 2 * np.pi, 300, endpoint=False)),
        np.sin(np.linspace(0, 2 * np.pi, 300, endpoint=False)),
    ]
    q = simplify_conservative(circle, 16, 0.0)
    assert len(q) <= 16 and point_polygon_distance(circle, q).max() < 1e-12
    assert hausdorff_convex(q, circle) < 0.04  # a 16-gon around the unit circle (optimum 0.02)


def test_height_aware_footprint_is_exact_for_the_true_height_and_conservative_below() -> None:
    rng = np.random.default_rng(3)
    cam = np.array([1.5, 1.5, 3.8])
    for _ in range(20):
        P = _random_convex(int(rng.integers(1e6)), 7) * 0.15 + rng.uniform(0.3, 2.7, 2)
        H = rng.uniform(0.1, 0.5)
        K = cam[2] / (cam[2] - H)
        top = cam[:2] + K * (P - cam[:2])
        S = convex_hull(np.concatenate([P, top]))  # the prism's silhouette on the floor
        exact = height_aware(S, cam, H)
        assert convex_iou(exact, P) > 1 - 1e-9 and hausdorff_convex(exact, P) < 1e-9
        lower = height_aware(S, cam, 0.5 * H)
        assert point_polygon_distance(P, lower).max() < 1e-9  # a lower bound still covers P
        assert area(lower) <= area(S) + 1e-12


def test_clip_iou_hausdorff_centroid() -> None:
    a = np.array([[0.0, 0], [2, 0], [2, 2], [0, 2]])
    b = a + 1.0
    inter = clip_convex(a, b)
    assert area(inter) == pytest.approx(1.0)
    assert convex_iou(a, b) == pytest.approx(1.0 / 7.0)
    assert convex_iou(a, a[::-1]) == pytest.approx(1.0)
    assert hausdorff_convex(a, b) == pytest.approx(math.sqrt(2))
    np.testing.assert_allclose(centroid(a), [1, 1])
    assert len(clip_convex(a, a + 5)) == 0


def test_pixel_hull_covers_every_mask_pixel_and_instance_polygon_filters_specks() -> None:
    rng = np.random.default_rng(0)
    mask = np.zeros((40, 50), bool)
    mask[5:30, 8:40] = rng.random((25, 32)) > 0.3
    inst = Instance.from_full_mask(0, mask)
    hull = pixel_hull(inst)
    v, u = np.nonzero(mask)
    corners = np.concatenate([np.c_[u + du, v + dv] for du in (-0.5, 0.5) for dv in (-0.5, 0.5)])
    assert point_polygon_distance(corners, hull).max() < 1e-4
    tiny = Instance.from_full_mask(1, np.pad(np.ones((3, 3), bool), 5))
    assert instance_polygon(tiny, None, GeometryConfig(min_area_px=30)) is None
    poly = instance_polygon(inst, None, GeometryConfig(max_vertices=8))
    assert poly is not None and 3 <= len(poly) <= 8


def test_geometry_config_rejects_bad_values() -> None:
    with pytest.raises(ValueError, match="max_vertices"):
        GeometryConfig(max_vertices=2)
    with pytest.raises(ValueError, match="obstacle_min_height_m"):
        GeometryConfig(obstacle_min_height_m=-0.1)
