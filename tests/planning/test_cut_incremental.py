"""Incremental cut: after any sequence of obstacle changes, bit-identical to a full cut."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polyhop.planning.cut import Cutter, EdgeGeometry, hit_matrix
from polyhop.planning.cut_incremental import IncrementalCutter, obstacle_diff
from polyhop.planning.obstacles import ObstacleSet

SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _polygon(rng: np.random.Generator, field: float, integer: bool) -> np.ndarray:
    """A convex polygon (3-7 vertices, either orientation); dyadic vertices when ``integer``."""
    while True:
        if integer:
            c = rng.integers(0, int(field * 4), 2) * 0.25
            pts = c + rng.integers(-4, 5, (int(rng.integers(3, 8)), 2)) * 0.25
        else:
            ang = np.sort(rng.uniform(0.0, 2 * np.pi, int(rng.integers(3, 8))))
            pts = (
                rng.uniform(0.0, field, 2) + rng.uniform(0.1, 0.8) * np.c_[np.cos(ang), np.sin(ang)]
            )
        hull = shapely.MultiPoint(pts).convex_hull
        if hull.geom_type == "Polygon" and hull.area > 1e-3:
            out = np.asarray(hull.exterior.coords)[:-1]
            return out[::-1].copy() if rng.random() < 0.5 else out


def _edges(rng: np.random.Generator, n: int, field: float, integer: bool) -> np.ndarray:
    if integer:
        cp = rng.integers(0, int(field * 4), (n, 4, 2)).astype(float) * 0.25
        cp[:, 1:] = cp[:, :1] + np.clip(cp[:, 1:] - cp[:, :1], -1.0, 1.0)
        return cp
    p0 = rng.uniform(0.0, field, (n, 2))
    p3 = p0 + rng.normal(0.0, 0.6, (n, 2))
    v0, v1 = rng.uniform(-1, 1, (n, 2)), rng.uniform(-1, 1, (n, 2))
    return np.stack([p0, p0 + 0.2 * v0, p3 - 0.2 * v1, p3], axis=1)


OPS = [
    "move",
    "move",
    "move",
    "add",
    "remove",
    "replace",
    "same",
    "same_object",
    "shuffle",
    "duplicate",
    "rebuild",
    "margin",
    "clear",
    "move_many",
]


@settings(max_examples=100, **SETTINGS)
@given(
    st.integers(0, 2**32 - 1),
    st.booleans(),
    st.lists(st.sampled_from(OPS), min_size=1, max_size=12),
    st.sampled_from([0.05, 0.3, 1.0]),
)
def test_incremental_equals_full_cut_after_any_sequence(seed, integer, ops, fraction):
    """Random add / remove / move / reorder sequences against a full recompute every step."""
    rng = np.random.default_rng(seed)
    field = 6.0
    cp = _edges(rng, 400, field, integer)
    geom = EdgeGeometry.from_control_points(cp, cell_m=float(rng.choice([0.25, 0.5, 1.0])))
    full = Cutter(geom)
    inc = IncrementalCutter(
        Cutter(geom, block_candidates=int(rng.choice([64, 65536]))), max_changed_fraction=fraction
    )
    margin = float(rng.choice([0.0, 0.25])) if integer else 0.1
    polys = [_polygon(rng, field, integer) for _ in range(int(rng.integers(0, 20)))]
    obs = ObstacleSet.from_polygons(polys, margin)
    updates = set()
    for op in ["rebuild"] + ops:
        if op == "move" and polys:
            i = int(rng.integers(len(polys)))
            step = rng.integers(-2, 3, 2) * 0.25 if integer else rng.normal(0.0, 0.05, 2)
            polys[i] = polys[i] + step
        elif op == "move_many" and polys:
            for i in rng.choice(len(polys), min(len(polys), 3), replace=False):
                polys[i] = polys[i] + (
                    rng.integers(-2, 3, 2) * 0.25 if integer else rng.normal(0.0, 0.05, 2)
                )
        elif op == "add":
            polys.insert(int(rng.integers(len(polys) + 1)), _polygon(rng, field, integer))
        elif op == "remove" and polys:
            polys.pop(int(rng.integers(len(polys))))
        elif op == "replace" and polys:
            polys[int(rng.integers(len(polys)))] = _polygon(rng, field, integer)
        elif op == "shuffle":
            polys = [polys[i] for i in rng.permutation(len(polys))]
        elif op == "duplicate" and polys:
            polys.append(polys[int(rng.integers(len(polys)))].copy())
        elif op == "margin":
            margin = margin + 0.25
        elif op == "clear":
            polys = []
        if op != "same_object":
            obs = ObstacleSet.from_polygons(polys, margin)
        res = inc.cut(obs)
        updates.add(res.update)
        ref = full.cut(obs).keep
        np.testing.assert_array_equal(res.keep, ref, err_msg=f"after {op} ({res.update})")
        if len(polys):
            np.testing.assert_array_equal(res.keep, ~hit_matrix(cp, obs).any(axis=1))
    assert updates <= {"full", "incremental", "unchanged"}


def test_incremental_on_a_large_scene_uses_each_path():
    rng = np.random.default_rng(3)
    field = 20.0
    cp = _edges(rng, 6000, field, False)
    geom = EdgeGeometry.from_control_points(cp)
    full = Cutter(geom)
    inc = IncrementalCutter(Cutter(geom), max_changed_fraction=0.05)
    polys = [
        _polygon(rng, field, False) * np.array([0.5, 0.5]) + rng.uniform(0, 10, 2)
        for _ in range(200)
    ]
    seen = []
    for step in range(8):
        if step == 5:  # every obstacle moves: a full cut
            polys = [p + rng.normal(0.0, 0.01, 2) for p in polys]
        elif step == 6:  # same content, new object: no cut at all
            pass
        elif step > 0:
            i = int(rng.integers(len(polys)))
            polys[i] = polys[i] + rng.normal(0.0, 0.1, 2)
        obs = ObstacleSet.from_polygons(polys, 0.1)
        res = inc.cut(obs)
        seen.append(res.update)
        np.testing.assert_array_equal(res.keep, full.cut(obs).keep)
        assert res.keep is not inc.cut(obs).keep  # a fresh array every call
    assert seen[0] == "full" and seen[5] == "full" and seen[6] == "unchanged"
    assert "incremental" in seen[1:5]
    res = inc.cut(ObstacleSet.from_polygons(polys[:-1], 0.1))
    assert res.update == "incremental" and res.n_changed == 1


@settings(max_examples=100, **SETTINGS)
@given(st.integers(0, 2**32 - 1), st.integers(0, 12), st.integers(0, 12), st.integers(0, 6))
def test_obstacle_diff_is_a_multiset_difference(seed, n_keep, n_old, n_new):
    rng = np.random.default_rng(seed)
    pool = [_polygon(rng, 5.0, bool(rng.integers(2))) for _ in range(8)]
    pick = lambda n: [pool[int(i)] for i in rng.integers(len(pool), size=n)]  # noqa: E731
    common = pick(n_keep)
    old_l, new_l = common + pick(n_old), common + pick(n_new)
    old_l = [old_l[i] for i in rng.permutation(len(old_l))]
    new_l = [new_l[i] for i in rng.permutation(len(new_l))]
    old, new = ObstacleSet.from_polygons(old_l, 0.1), ObstacleSet.from_polygons(new_l, 0.1)
    positional = int(rng.integers(0, 4))
    removed, added = obstacle_diff(old, new, positional_up_to=positional)
    key = lambda o, i: (int(o.counts[i]), o.vertices[i, : o.counts[i]].tobytes())  # noqa: E731
    kept_old = sorted(key(old, i) for i in range(len(old)) if i not in set(removed.tolist()))
    kept_new = sorted(key(new, i) for i in range(len(new)) if i not in set(added.tolist()))
    assert kept_old == kept_new
    assert len(np.unique(removed)) == removed.size and len(np.unique(added)) == added.size
    if n_old == n_new == 0 and positional == 0:  # the same multiset: matched, nothing changed
        assert removed.size == added.size == 0


def test_obstacle_diff_survives_hash_collisions(monkeypatch):
    """Every row hashing alike: pairs are confirmed row by row, so the answer stays right."""
    from polyhop.planning import cut_incremental

    monkeypatch.setattr(cut_incremental, "_HASH", np.zeros(3, dtype=np.uint64))
    rng = np.random.default_rng(5)
    pool = [_polygon(rng, 5.0, False) for _ in range(6)]
    old_l, new_l = pool[:5], [pool[4], pool[1], pool[5], pool[0]]
    old, new = ObstacleSet.from_polygons(old_l, 0.1), ObstacleSet.from_polygons(new_l, 0.1)
    removed, added = obstacle_diff(old, new)
    left = [old_l[i] for i in range(5) if i not in removed]
    right = [new_l[j] for j in range(4) if j not in added]
    assert sorted(p.tobytes() for p in left) == sorted(p.tobytes() for p in right)


def test_obstacle_diff_common_cases():
    sq = lambda x: np.array([[x, 0.0], [x + 1, 0.0], [x + 1, 1.0], [x, 1.0]])  # noqa: E731
    tri = lambda x: np.array([[x, 0.0], [x + 1, 0.0], [x, 1.0]])  # noqa: E731
    base = [sq(0), tri(2), sq(4), tri(6)]
    o = lambda ps: ObstacleSet.from_polygons(ps, 0.1)  # noqa: E731
    r, a = obstacle_diff(o(base), o(base))
    assert r.size == a.size == 0
    r, a = obstacle_diff(o(base), o([sq(0), tri(2.5), sq(4), tri(6)]))  # moved in place
    assert r.tolist() == [1] and a.tolist() == [1]
    r, a = obstacle_diff(o(base), o([sq(0), tri(2), sq(9), sq(4), tri(6)]))  # inserted
    assert r.tolist() == [] and a.tolist() == [2]
    r, a = obstacle_diff(o(base), o([tri(2), sq(4), tri(6)]))  # first removed
    assert r.tolist() == [0] and a.tolist() == []
    r, a = obstacle_diff(o(base), o([tri(6), sq(4), tri(2), sq(0)]))  # reordered
    assert r.size == a.size == 0
    r, a = obstacle_diff(o([tri(0), tri(2)]), o([tri(0), tri(2), sq(4)]))  # K grows
    assert r.tolist() == [] and a.tolist() == [2]
    r, a = obstacle_diff(o([]), o(base))
    assert r.tolist() == [] and a.tolist() == [0, 1, 2, 3]


def test_incremental_argument_errors():
    geom = EdgeGeometry.from_control_points(np.zeros((1, 4, 2)))
    with pytest.raises(ValueError, match="method='exact'"):
        IncrementalCutter(Cutter(geom, method="paper"))
    with pytest.raises(ValueError, match="max_changed_fraction"):
        IncrementalCutter(Cutter(geom), max_changed_fraction=1.5)
    empty = IncrementalCutter(Cutter(EdgeGeometry.from_control_points(np.zeros((0, 4, 2)))))
    obs = ObstacleSet.from_polygons([np.eye(3, 2)], 0.1)
    assert empty.cut(obs).keep.shape == (0,) and empty.cut(obs).keep.shape == (0,)
