"""ObstacleSet built from the bus message's flat layout, whole and with a few obstacles replaced."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.planning.obstacles import ObstacleSet

FIELDS = (
    "vertices",
    "counts",
    "normals",
    "offsets",
    "aabb",
    "vx",
    "vy",
    "nx",
    "ny",
    "h",
    "xmin",
    "ymin",
    "xmax",
    "ymax",
)


def _ngon(rng, n: int, centre) -> np.ndarray:
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, n))
    ang += np.arange(n) * 1e-3  # distinct angles: a convex polygon
    poly = np.asarray(centre) + rng.uniform(0.05, 0.3) * np.c_[np.cos(ang), np.sin(ang)]
    return poly[::-1] if rng.random() < 0.5 else poly  # either orientation


def _flat(polys):
    return np.concatenate(polys), np.array([len(p) for p in polys])


def _equal(a: ObstacleSet, b: ObstacleSet) -> None:
    for f in FIELDS:
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f), err_msg=f)
    assert a.margin_m == b.margin_m


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from([0.0, 0.1, 0.179]))
def test_with_replaced_equals_a_whole_build(seed, margin) -> None:
    rng = np.random.default_rng(seed)
    polys = [
        _ngon(rng, int(rng.integers(3, 9)), rng.uniform(0, 5, 2))
        for _ in range(int(rng.integers(1, 30)))
    ]
    base = ObstacleSet.from_flat(*_flat(polys), margin)
    _equal(base, ObstacleSet.from_polygons(polys, margin))
    moved = rng.choice(len(polys), int(rng.integers(0, min(4, len(polys)) + 1)), replace=False)
    for i in moved:
        polys[i] = polys[i] + rng.normal(0.0, 0.05, 2)
    verts, counts = _flat(polys)
    _equal(base.with_replaced(moved, verts, counts), ObstacleSet.from_flat(verts, counts, margin))


def test_with_replaced_needs_the_same_counts() -> None:
    rng = np.random.default_rng(1)
    polys = [_ngon(rng, 4, (1, 1)), _ngon(rng, 5, (2, 2))]
    base = ObstacleSet.from_polygons(polys, 0.1)
    polys[0] = _ngon(rng, 6, (1, 1))
    with pytest.raises(ValueError, match="same vertex counts"):
        base.with_replaced([0], *_flat(polys))
    assert base.with_replaced([], np.zeros((9, 2)), [4, 5]) is base  # nothing changed
