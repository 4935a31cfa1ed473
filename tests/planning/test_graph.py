"""Graph build: completeness against brute force, node sampling, the disk cache."""

import numpy as np
import pytest

from polyhop.planning import bezier
from polyhop.planning.graph import GraphConfig, build_graph, sample_nodes
from polyhop.planning.polytope import ReachablePolytope

BOX = (0.05, 0.05, 2.95, 2.95)
POLY = ReachablePolytope.from_bounds(duration_s=0.5, position_box=BOX, vmax_mps=1.0, amax_mps2=3.1)
STEP = 3.1 * 0.25 / 6  # amax T^2 / 6 binds (vmax T / 2 = 0.25 m is larger)


def build(tmp_path, **kw):
    cfg = GraphConfig(cache_dir=str(tmp_path), **kw)
    return build_graph(cfg, POLY, BOX, vmax_mps=1.0, rest_step_m=STEP)


def test_graph_has_exactly_the_feasible_edges(tmp_path):
    g = build(tmp_path, n_nodes=900, seed=3)
    n = g.n_nodes
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    i, j = i.ravel(), j.ravel()
    ok = POLY.contains(g.nodes[i], g.nodes[j]) & (i != j)
    brute = set(zip(i[ok].tolist(), j[ok].tolist()))
    built = set(zip(g.src.tolist(), g.dst.tolist()))
    assert built == brute
    assert g.n_edges > 1000
    # edges sorted for CSR; control points and weights consistent with the nodes
    assert np.all(np.diff(g.src) >= 0)
    np.testing.assert_array_equal(g.control_points[:, 0], g.nodes[g.src, :2])
    np.testing.assert_array_equal(g.control_points[:, 3], g.nodes[g.dst, :2])
    np.testing.assert_allclose(g.weights, bezier.path_length_bound(g.control_points))


def test_rest_grid_is_8_connected_and_inside_box(tmp_path):
    g = build(tmp_path, density_per_m2=0.0)
    assert np.all(g.nodes[:, 2:] == 0)
    assert (g.nodes[:, :2] >= np.array(BOX[:2])).all() and (
        g.nodes[:, :2] <= np.array(BOX[2:])
    ).all()
    spacing = np.diff(np.unique(g.nodes[:, 0]))
    assert spacing.max() <= STEP
    side = len(np.unique(g.nodes[:, 0]))
    assert g.n_edges == 2 * (2 * side * (side - 1)) + 4 * (side - 1) ** 2


def test_node_count_explicit_density_and_errors():
    cfg = GraphConfig(n_nodes=2000, seed=1)
    nodes = sample_nodes(cfg, np.array(BOX), vmax_mps=1.0, rest_step_m=STEP)
    assert len(nodes) == 2000
    dense = sample_nodes(
        GraphConfig(density_per_m2=10.0, rest_grid=False),
        np.array(BOX),
        vmax_mps=1.0,
        rest_step_m=STEP,
    )
    assert len(dense) == round(10.0 * 2.9 * 2.9)
    assert np.abs(dense[:, 2:]).max() <= 1.0
    with pytest.raises(ValueError, match="smaller than the rest grid"):
        sample_nodes(GraphConfig(n_nodes=10), np.array(BOX), vmax_mps=1.0, rest_step_m=STEP)
    with pytest.raises(ValueError, match="n_nodes"):
        GraphConfig(n_nodes=1)
    a = sample_nodes(cfg, np.array(BOX), vmax_mps=1.0, rest_step_m=STEP)
    np.testing.assert_array_equal(a, nodes)  # seeded


def test_cache_roundtrip_and_key(tmp_path):
    g1 = build(tmp_path, n_nodes=1500)
    assert not g1.from_cache
    files = list(tmp_path.glob("graph-*.npz"))
    assert len(files) == 1
    g2 = build(tmp_path, n_nodes=1500)
    assert g2.from_cache and g2.key == g1.key
    for f in ("nodes", "src", "dst", "control_points", "weights"):
        np.testing.assert_array_equal(getattr(g1, f), getattr(g2, f))
    g3 = build(tmp_path, n_nodes=1500, seed=9)  # another config, another key
    assert g3.key != g1.key and not g3.from_cache
    # a corrupt cache file is rebuilt, not fatal
    files[0].write_bytes(b"not a zip")
    g4 = build(tmp_path, n_nodes=1500)
    assert not g4.from_cache and g4.n_edges == g1.n_edges


def test_cache_disabled_writes_nothing(tmp_path):
    g = build_graph(
        GraphConfig(cache=False, cache_dir=str(tmp_path), n_nodes=1200),
        POLY,
        BOX,
        vmax_mps=1.0,
        rest_step_m=STEP,
    )
    assert g.n_nodes == 1200 and not list(tmp_path.iterdir())
