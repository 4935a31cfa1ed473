"""Graph cut: exact separating-axis method, torch twin and the paper's heuristic, against shapely.

Reference: the inflated obstacle is the convex hull of its vertices shifted to the four corners of
the square (exactly ``O ⊕ square``; ``Polygon.buffer(..., join_style='mitre')`` is *not*, see
``test_reference_is_minkowski_hull_not_mitre_buffer``), and an edge hits it iff shapely's
``MultiPoint(cp).convex_hull.intersects(Q)``. Integer and dyadic cases are exact in float64 and in
GEOS, so touching is tested exactly.
"""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polyhop.planning.cut import Cutter, EdgeGeometry, hit_matrix, segments_hit
from polyhop.planning.obstacles import ObstacleSet

CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow])

try:
    import torch  # noqa: F401

    HAVE_TORCH = True
except ImportError:  # pragma: no cover - depends on the environment
    HAVE_TORCH = False


# ---------------------------------------------------------------------- reference and scenes
def inflated_reference(poly: np.ndarray, margin: float) -> shapely.Geometry:
    shifted = (poly[:, None, :] + margin * CORNERS[None]).reshape(-1, 2)
    return shapely.MultiPoint(shifted).convex_hull


def reference_hits(cp: np.ndarray, polys: list[np.ndarray], margin: float) -> np.ndarray:
    """``(S, M)`` bool by shapely."""
    hulls = [shapely.MultiPoint(c).convex_hull for c in cp]
    q = [inflated_reference(p, margin) for p in polys]
    return np.array([[h.intersects(o) for o in q] for h in hulls], dtype=bool).reshape(
        len(cp), len(polys)
    )


def random_convex(rng: np.random.Generator, n: int, center, radius: float) -> np.ndarray:
    ang = np.sort(rng.uniform(0.0, 2 * np.pi, n))
    poly = np.asarray(center) + radius * np.c_[np.cos(ang), np.sin(ang)]
    hull = shapely.MultiPoint(poly).convex_hull
    if hull.geom_type != "Polygon" or hull.area < 1e-6 * radius**2:
        return random_convex(rng, n, center, radius)
    out = np.asarray(hull.exterior.coords)[:-1]
    return out[::-1] if rng.random() < 0.5 else out  # either orientation


def random_edges(rng: np.random.Generator, e: int, field: float, step: float) -> np.ndarray:
    p0 = rng.uniform(0.0, field, (e, 2))
    p3 = p0 + rng.normal(0.0, step, (e, 2))
    v0, v1 = rng.uniform(-1.0, 1.0, (e, 2)), rng.uniform(-1.0, 1.0, (e, 2))
    return np.stack([p0, p0 + v0 * step / 3, p3 - v1 * step / 3, p3], axis=1)


int_point = st.tuples(st.integers(-6, 6), st.integers(-6, 6))


@st.composite
def int_polygon(draw) -> np.ndarray:
    """A non-degenerate convex polygon with integer vertices, either orientation."""
    pts = draw(st.lists(int_point, min_size=3, max_size=7, unique=True))
    hull = shapely.MultiPoint(pts).convex_hull
    if hull.geom_type != "Polygon" or hull.area <= 0:
        pts = [(0, 0), (draw(st.integers(1, 4)), 0), (0, draw(st.integers(1, 4)))]
        hull = shapely.Polygon(pts)
    out = np.asarray(shapely.orient_polygons(hull).exterior.coords, dtype=float)[:-1]
    return out[::-1].copy() if draw(st.booleans()) else out


@st.composite
def int_edge(draw) -> np.ndarray:
    """Four integer control points near a base point; often coincident or collinear."""
    base = np.array(draw(st.tuples(st.integers(-10, 10), st.integers(-10, 10))), dtype=float)
    kind = draw(st.sampled_from(["free", "free", "collinear", "coincident", "point"]))
    off = st.tuples(st.integers(-3, 3), st.integers(-3, 3))
    if kind == "free":
        d = np.array(draw(st.lists(off, min_size=3, max_size=3)), dtype=float)
    elif kind == "collinear":
        step = np.array(draw(off), dtype=float)
        d = np.array(draw(st.lists(st.integers(-3, 3), min_size=3, max_size=3)))[:, None] * step
    elif kind == "coincident":
        d = np.array([draw(off), draw(off), draw(off)], dtype=float)
        d[draw(st.integers(0, 2))] = 0.0
    else:
        d = np.zeros((3, 2))
    cp = np.vstack([base, base + d])
    return cp[np.array(draw(st.permutations(range(4))))]


margins = st.sampled_from([0.0, 0.25, 0.5, 1.0, 1.5])


# ---------------------------------------------------------------------- the reference itself
def test_reference_is_minkowski_hull_not_mitre_buffer():
    tri = np.array([[0.0, 0.0], [4.0, 1.0], [1.0, 3.0]])
    obs = ObstacleSet.from_polygons([tri], 0.5)
    ours = shapely.Polygon(obs.inflated_polygons()[0])
    ref = inflated_reference(tri, 0.5)
    assert ours.equals(ref)
    mitre = shapely.Polygon(tri).buffer(0.5, cap_style="square", join_style="mitre")
    assert abs(mitre.area - ref.area) > 1e-3  # slanted edges: an L2 offset, not the square's L1
    box = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 1.0], [0.0, 1.0]])
    box_mitre = shapely.Polygon(box).buffer(0.5, cap_style="square", join_style="mitre")
    assert box_mitre.equals(inflated_reference(box, 0.5))  # equal only for axis-aligned edges


# ---------------------------------------------------------------------- ObstacleSet
@settings(max_examples=150, **SETTINGS)
@given(st.lists(int_polygon(), min_size=1, max_size=5), margins)
def test_obstacle_set_orientation_halfplanes_and_boxes(polys, margin):
    obs = ObstacleSet.from_polygons(polys, margin)
    assert obs.vertices.shape == (len(polys), max(len(p) for p in polys), 2)
    a, b = obs.halfplanes()
    for i, p in enumerate(polys):
        n = obs.counts[i]
        v = obs.vertices[i, :n]
        area2 = np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        assert area2 > 0  # counter-clockwise
        assert np.all(obs.vertices[i, n:] == v[-1])  # padding repeats the last vertex
        ref = inflated_reference(p, margin)
        xmin, ymin, xmax, ymax = ref.bounds
        np.testing.assert_array_equal(obs.aabb[i], [xmin, ymin, xmax, ymax])
        # H-rep is exact: every vertex of Q satisfies it, with equality on every row.
        q = np.asarray(ref.exterior.coords)[:-1]
        slack = q @ a[i].T - b[i]
        assert slack.max() <= 0.0
        assert np.all(slack.max(axis=0) == 0.0)
        assert shapely.Polygon(obs.inflated_polygons()[i]).equals(ref)


def test_obstacle_set_empty_and_errors():
    empty = ObstacleSet.from_polygons([], 0.1)
    assert len(empty) == 0 and empty.halfplanes()[0].shape[0] == 0
    assert empty.inflated_polygons() == []
    with pytest.raises(ValueError, match=r"polygons\[1\].*\(2, 2\)"):
        ObstacleSet.from_polygons([np.eye(3, 2), np.zeros((2, 2))], 0.1)
    with pytest.raises(ValueError, match="margin_m.*-1"):
        ObstacleSet.from_polygons([np.eye(3, 2)], -1.0)
    with pytest.raises(ValueError, match=r"control_points.*\(3, 2\)"):
        EdgeGeometry.from_control_points(np.zeros((3, 2)))


# ---------------------------------------------------------------------- exact: brute force
@settings(max_examples=800, **SETTINGS)
@given(
    st.lists(int_edge(), min_size=1, max_size=8),
    st.lists(int_polygon(), min_size=1, max_size=4),
    margins,
    st.sampled_from([1.0, 0.25, 0.125]),
)
def test_exact_integer_and_dyadic_touching(edges, polys, margin, scale):
    """Integer grids (scaled by a power of two) make touching, coincident and collinear control
    points, and hulls inside obstacles or around them, frequent and exactly decidable."""
    cp = np.stack(edges) * scale
    polys = [p * scale for p in polys]
    obs = ObstacleSet.from_polygons(polys, margin * scale)
    expect = reference_hits(cp, polys, margin * scale)
    np.testing.assert_array_equal(hit_matrix(cp, obs), expect)


@settings(max_examples=400, **SETTINGS)
@given(
    int_polygon(),
    margins,
    st.integers(0, 30),
    st.booleans(),
    st.lists(st.tuples(st.integers(-3, 3), st.integers(-3, 3)), min_size=3, max_size=3),
    st.permutations(range(4)),
)
def test_exact_touching_by_construction(poly, margin, edge_i, at_vertex, dirs, order):
    """A hull touching Q at a boundary point w (a vertex or an edge midpoint of Q, all other
    control points on the outer side of that edge's line) is a hit; shifted 1/16 along the
    edge normal it is clear. Both are exact in float64."""
    q = np.asarray(shapely.orient_polygons(inflated_reference(poly, margin)).exterior.coords)[:-1]
    i = edge_i % len(q)
    a, b = q[i], q[(i + 1) % len(q)]
    n = np.array([b[1] - a[1], a[0] - b[0]])  # outward normal of a CCW edge
    w = a if at_vertex else 0.5 * (a + b)
    d = np.array(dirs, dtype=float)
    d[d @ n < 0] *= -1.0  # onto the outer closed half-plane (zero and along-edge allowed)
    cp = np.vstack([w, w + 0.25 * d])[np.array(order)][None]
    obs = ObstacleSet.from_polygons([poly], margin)
    assert reference_hits(cp, [poly], margin)[0, 0]
    assert hit_matrix(cp, obs)[0, 0]
    clear = cp + n / 16.0
    assert not reference_hits(clear, [poly], margin)[0, 0]
    assert not hit_matrix(clear, obs)[0, 0]
    both = np.concatenate([cp, clear])
    keep = Cutter(EdgeGeometry.from_control_points(both)).cut(obs).keep
    assert keep.tolist() == [False, True]


@settings(max_examples=600, **SETTINGS)
@given(st.integers(0, 2**32 - 1))
def test_exact_random_float_scenes(seed):
    rng = np.random.default_rng(seed)
    cp = random_edges(rng, 12, 4.0, rng.choice([0.2, 0.6, 2.0]))
    if rng.random() < 0.3:  # degenerate hulls: coincident / collinear control points
        cp[:4, 1] = cp[:4, 0]
        t = rng.uniform(0, 1, (4, 1))
        cp[4:8, 1:3] = cp[4:8, :1] + t[:, None] * (cp[4:8, 3:] - cp[4:8, :1])
    polys = [
        random_convex(rng, int(rng.integers(3, 7)), rng.uniform(0, 4, 2), rng.uniform(0.05, 1.0))
        for _ in range(5)
    ]
    if rng.random() < 0.3:  # slivers
        polys.append(np.array([[0.0, 0.0], [3.0, 1.0], [3.0, 1.0 + 1e-3]]) + rng.uniform(0, 2, 2))
    margin = float(rng.choice([0.0, 0.05, 0.1, 0.3]))
    obs = ObstacleSet.from_polygons(polys, margin)
    np.testing.assert_array_equal(hit_matrix(cp, obs), reference_hits(cp, polys, margin))


def test_exact_named_cases():
    sq = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    obs = ObstacleSet.from_polygons([sq, sq[::-1] + 10.0], 0.25)
    cp = np.array(
        [
            [[1.25, 2.0], [1.25, 3.0], [1.25, 4.0], [1.25, 5.0]],  # collinear, 0.75 m clear
            [[1.25, 0.5]] * 4,  # one point on the inflated edge
            [[1.26, 0.5]] * 4,  # one point just outside
            [[0.4, 0.4], [0.6, 0.4], [0.6, 0.6], [0.4, 0.6]],  # fully inside
            [[-5.0, -5.0], [20.0, -5.0], [20.0, 20.0], [-5.0, 20.0]],  # obstacles inside the hull
            [[1.5, 0.0], [0.0, 1.5], [0.0, 1.5], [1.5, 0.0]],  # segment crossing a corner
            [[2.5, 0.0], [0.0, 2.5], [2.5, 0.0], [0.0, 2.5]],  # touches corner (1.25, 1.25)
            [[2.625, 0.0], [0.0, 2.625], [0.0, 2.625], [2.625, 0.0]],  # 1/8 beyond that corner
            [[1.5, 1.5], [3.0, 3.0], [2.0, 2.0], [1.5, 1.5]],  # diagonal, clear of the corner
        ]
    )
    expect = reference_hits(cp, [sq, sq[::-1] + 10.0], 0.25)
    got = hit_matrix(cp, obs)
    np.testing.assert_array_equal(got, expect)
    np.testing.assert_array_equal(segments_hit(cp, obs), expect.any(axis=1))
    assert got[:, 0].tolist() == [False, True, False, True, True, True, True, False, False]
    assert got[4, 1]  # the big hull also contains the second obstacle


def test_no_obstacles_and_no_edges():
    cp = random_edges(np.random.default_rng(0), 10, 5.0, 0.5)
    empty = ObstacleSet.from_polygons([], 0.1)
    assert not segments_hit(cp, empty).any()
    assert hit_matrix(cp, empty).shape == (10, 0)
    res = Cutter(EdgeGeometry.from_control_points(cp)).cut(empty)
    assert res.keep.all() and res.keep.shape == (10,)
    obs = ObstacleSet.from_polygons([np.eye(3, 2)], 0.1)
    none = EdgeGeometry.from_control_points(np.zeros((0, 4, 2)))
    assert Cutter(none).cut(obs).keep.shape == (0,)
    assert segments_hit(np.zeros((0, 4, 2)), obs).shape == (0,)


# ---------------------------------------------------------------------- exact: indexed Cutter
@settings(max_examples=200, **SETTINGS)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_cutter_matches_brute_force_and_shapely(seed, integer):
    """Grid, raster and blocks against the brute force and shapely, many edges per scene."""
    rng = np.random.default_rng(seed)
    if integer:  # touching on exact coordinates, through the whole indexed pipeline
        cp = rng.integers(0, 25, (150, 4, 2)).astype(float) * 0.25
        cp[:, 1:] = cp[:, :1] + np.clip(cp[:, 1:] - cp[:, :1], -1.0, 1.0)
        polys = []
        for _ in range(12):
            c = rng.integers(0, 25, 2) * 0.25
            pts = c + rng.integers(-4, 5, (5, 2)) * 0.25
            hull = shapely.MultiPoint(pts).convex_hull
            if hull.geom_type == "Polygon":
                polys.append(np.asarray(hull.exterior.coords)[:-1])
        margin = float(rng.choice([0.0, 0.25, 0.5]))
    else:
        cp = random_edges(rng, 300, 8.0, 0.5)
        polys = [
            random_convex(rng, int(rng.integers(3, 7)), rng.uniform(0, 8, 2), rng.uniform(0.1, 0.6))
            for _ in range(25)
        ]
        margin = 0.1
    obs = ObstacleSet.from_polygons(polys, margin)
    geom = EdgeGeometry.from_control_points(cp, cell_m=float(rng.choice([0.2, 0.5, 1.0])))
    res = Cutter(geom, block_candidates=int(rng.choice([64, 100_000]))).cut(obs)
    brute = ~hit_matrix(cp, obs).any(axis=1)
    np.testing.assert_array_equal(res.keep, brute)
    ref = ~reference_hits(cp, polys, margin).any(axis=1) if polys else np.ones(len(cp), bool)
    np.testing.assert_array_equal(res.keep, ref)
    assert res.n_narrow <= res.n_candidates


def test_cutter_large_scene_and_stats():
    rng = np.random.default_rng(7)
    cp = random_edges(rng, 4000, 20.0, 0.5)
    polys = [
        random_convex(rng, int(rng.integers(3, 7)), rng.uniform(0, 20, 2), rng.uniform(0.1, 0.35))
        for _ in range(300)
    ]
    obs = ObstacleSet.from_polygons(polys, 0.1)
    cutter = Cutter(EdgeGeometry.from_control_points(cp))
    res = cutter.cut(obs)
    np.testing.assert_array_equal(res.keep, ~reference_hits(cp, polys, 0.1).any(axis=1))
    assert res.n_certain_edges > 0 and res.n_narrow > 0
    assert set(res.stage_ms) >= {"certain", "broad", "narrow", "total"}
    with Cutter(cutter.geometry, n_threads=2) as threaded:
        np.testing.assert_array_equal(threaded.cut(obs).keep, res.keep)


def test_cutter_argument_errors():
    geom = EdgeGeometry.from_control_points(np.zeros((1, 4, 2)))
    with pytest.raises(ValueError, match="method.*'fast'"):
        Cutter(geom, method="fast")
    with pytest.raises(ValueError, match="backend.*'jax'"):
        Cutter(geom, backend="jax")
    with pytest.raises(ValueError, match="n_threads.*0"):
        Cutter(geom, n_threads=0)
    with pytest.raises(ValueError, match="'cuda'.*backend='torch'"):
        Cutter(geom, device="cuda")
    with pytest.raises(ValueError, match="build_index"):
        Cutter(EdgeGeometry.from_control_points(np.zeros((1, 4, 2)), build_index=False))


# ---------------------------------------------------------------------- torch
@pytest.mark.skipif(not HAVE_TORCH, reason="torch is not installed (optional 'gpu' extra)")
@settings(max_examples=25, **SETTINGS)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_torch_equals_numpy(seed, integer):
    rng = np.random.default_rng(seed)
    if integer:
        cp = rng.integers(0, 40, (400, 4, 2)).astype(float) * 0.25
        cp[:, 1:] = cp[:, :1] + np.clip(cp[:, 1:] - cp[:, :1], -1.0, 1.0)
        polys = [
            np.array([[0, 0], [4, 0], [4, 2], [1, 3]]) * 0.25 + rng.integers(0, 40, 2) * 0.25
            for _ in range(30)
        ]
        margin = 0.25
    else:
        cp = random_edges(rng, 2000, 10.0, 0.5)
        polys = [
            random_convex(
                rng, int(rng.integers(3, 7)), rng.uniform(0, 10, 2), rng.uniform(0.1, 0.35)
            )
            for _ in range(80)
        ]
        margin = 0.1
    geom = EdgeGeometry.from_control_points(cp)
    obs = ObstacleSet.from_polygons(polys, margin)
    a = Cutter(geom).cut(obs)
    b = Cutter(geom, backend="torch", device="cpu").cut(obs)
    np.testing.assert_array_equal(a.keep, b.keep)
    assert (a.n_candidates, a.n_certain_edges, a.n_narrow) == (
        b.n_candidates,
        b.n_certain_edges,
        b.n_narrow,
    )


@pytest.mark.skipif(not HAVE_TORCH, reason="torch is not installed (optional 'gpu' extra)")
def test_torch_no_obstacles():
    geom = EdgeGeometry.from_control_points(random_edges(np.random.default_rng(1), 5, 3.0, 0.5))
    assert Cutter(geom, backend="torch").cut(ObstacleSet.from_polygons([], 0.1)).keep.all()


def test_cut_imports_without_torch_and_torch_backend_says_why(monkeypatch):
    for name in [m for m in sys.modules if m == "torch" or m.startswith("torch.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "torch", None)  # makes `import torch` fail
    for name in ("polyhop.planning.cut", "polyhop.planning.cut_torch"):
        monkeypatch.delitem(sys.modules, name, raising=False)
    cut = importlib.import_module("polyhop.planning.cut")
    geom = cut.EdgeGeometry.from_control_points(np.zeros((1, 4, 2)))
    with pytest.raises(ImportError, match="needs PyTorch"):
        cut.Cutter(geom, backend="torch")


# ---------------------------------------------------------------------- paper method
@settings(max_examples=60, **SETTINGS)
@given(st.integers(0, 2**32 - 1))
def test_paper_never_keeps_a_colliding_edge(seed):
    rng = np.random.default_rng(seed)
    cp = random_edges(rng, 40, 4.0, 0.6)
    polys = [
        random_convex(rng, int(rng.integers(3, 7)), rng.uniform(0, 4, 2), rng.uniform(0.1, 0.5))
        for _ in range(8)
    ]
    obs = ObstacleSet.from_polygons(polys, 0.1)
    geom = EdgeGeometry.from_control_points(cp)
    paper = Cutter(geom, method="paper").cut(obs)
    ref_keep = ~reference_hits(cp, polys, 0.1).any(axis=1)
    assert not np.any(paper.keep & ~ref_keep)  # sound
    exact = Cutter(geom).cut(obs)
    # Agreement wherever the edge is clear by more than the QP's measured tolerance (15 mm).
    hulls = [shapely.MultiPoint(c).convex_hull for c in cp]
    q = [inflated_reference(p, 0.1) for p in polys]
    for e in np.flatnonzero(paper.keep != exact.keep):
        assert min(hulls[e].distance(o) for o in q) < 0.015


@settings(max_examples=150, **SETTINGS)
@given(
    st.lists(int_edge(), min_size=1, max_size=6),
    st.lists(int_polygon(), min_size=1, max_size=3),
    margins,
)
def test_paper_integer_touching_is_a_hit(edges, polys, margin):
    cp = np.stack(edges)
    obs = ObstacleSet.from_polygons(polys, margin)
    paper = Cutter(EdgeGeometry.from_control_points(cp), method="paper").cut(obs)
    ref_keep = ~reference_hits(cp, polys, margin).any(axis=1)
    assert not np.any(paper.keep & ~ref_keep)
    assert paper.n_qp <= paper.n_narrow


def test_paper_stats_and_no_obstacles():
    rng = np.random.default_rng(3)
    cp = random_edges(rng, 1500, 10.0, 0.5)
    polys = [
        random_convex(rng, int(rng.integers(3, 7)), rng.uniform(0, 10, 2), rng.uniform(0.1, 0.35))
        for _ in range(100)
    ]
    geom = EdgeGeometry.from_control_points(cp)
    obs = ObstacleSet.from_polygons(polys, 0.1)
    res = Cutter(geom, method="paper").cut(obs)
    assert res.method == "paper" and res.n_qp > 0
    assert set(res.stage_ms) >= {"inside", "hyperplane", "qp", "total"}
    exact = Cutter(geom).cut(obs)
    assert np.mean(res.keep == exact.keep) > 0.99
    assert Cutter(geom, method="paper").cut(ObstacleSet.from_polygons([], 0.1)).keep.all()
    with pytest.raises(ValueError, match="paper.*'torch'"):
        Cutter(geom, method="paper", backend="torch")


@settings(max_examples=80, deadline=None)
@given(
    st.lists(int_polygon(), min_size=0, max_size=4),
    margins,
    st.lists(st.tuples(st.floats(-8, 8), st.floats(-8, 8)), min_size=1, max_size=12),
)
def test_points_hit_matches_the_reference(polys, margin, pts):
    """A start, goal or robot position is in collision iff shapely says it meets an inflated
    obstacle (the same test as every edge: a segment that stays at the point)."""
    from polyhop.planning.cut import points_hit

    p = np.asarray(pts, dtype=float)
    got = points_hit(p, ObstacleSet.from_polygons(polys, margin))
    want = [
        any(inflated_reference(q, margin).intersects(shapely.Point(*x)) for q in polys) for x in p
    ]
    assert list(got) == want
