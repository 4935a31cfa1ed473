"""Building the fixed Bézier graph (paper Algorithm 1 line 2, §III-A).

Nodes are reduced-order states ``[x, y, vx, vy]``: a rest-state grid (connectivity everywhere)
plus seeded uniform samples of position × velocity (faster motion). An edge ``i -> j`` exists iff
``F [v_i; v_j] <= G``; candidates come from two KD-trees whose keys make every feasible pair lie
within a Chebyshev radius (:meth:`ReachablePolytope.search_radii`), so no dense N² test is made.

The graph depends only on the polytope, the workspace and :class:`GraphConfig`; it is cached on
disk under a hash of all of them.

The mathematics and what differs from the paper: docs/design.md §3.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from polyhop.config import config_hash
from polyhop.planning import bezier
from polyhop.planning.polytope import ReachablePolytope
from polyhop.planning.trajectory import states_to_control_points
from polyhop.progress import counter

__all__ = [
    "GraphConfig",
    "BezierGraph",
    "build_graph",
    "edges_from_nodes",
    "candidate_pairs",
    "sample_nodes",
    "rest_grid_spacing",
    "default_cache_dir",
    "NodeIndex",
]

log = logging.getLogger(__name__)

#: Bump when the on-disk format or the build algorithm changes (invalidates caches).
GRAPH_FORMAT_VERSION = 1


@dataclass(frozen=True, kw_only=True)
class GraphConfig:
    """What determines the graph besides the polytope and the workspace."""

    segment_duration_s: float = 0.5  # T of every edge (paper: 0.5 s; longer T = longer reach)
    seed: int = 0  # RNG seed of the sampled nodes
    n_nodes: Optional[int] = None  # total node count (grid + samples); None: use density
    density_per_m2: float = 4.0  # sampled moving nodes per m² when n_nodes is None
    rest_grid: bool = True  # add a grid of rest states
    rest_grid_spacing_m: Optional[float] = None  # None: 0.98 x the largest rest-to-rest step
    rest_grid_period_m: Optional[float] = None  # auto spacing shrunk to divide this (mazes)
    rest_grid_origin_m: Optional[tuple[float, float]] = None  # a grid point; None: centred
    velocity_fraction: float = 1.0  # sampled |v_i| up to this fraction of vmax
    cache: bool = True  # keep built graphs on disk
    cache_dir: Optional[str] = None  # None: $XDG_CACHE_HOME/polyhop/graphs or ~/.cache/...
    # most nodes a graph may have (checked before anything is allocated): a 1e5 x 1e5 m
    # workspace at the default density asked for 2.96 TiB
    max_nodes: int = 150_000

    def __post_init__(self) -> None:
        if not self.segment_duration_s > 0:
            raise ValueError(f"segment_duration_s must be > 0, got {self.segment_duration_s!r}")
        if self.n_nodes is not None and self.n_nodes < 2:
            raise ValueError(f"n_nodes must be >= 2 or null, got {self.n_nodes!r}")
        if not self.density_per_m2 >= 0:
            raise ValueError(f"density_per_m2 must be >= 0, got {self.density_per_m2!r}")
        if self.rest_grid_spacing_m is not None and not self.rest_grid_spacing_m > 0:
            raise ValueError(f"rest_grid_spacing_m must be > 0, got {self.rest_grid_spacing_m!r}")
        if self.rest_grid_period_m is not None and not self.rest_grid_period_m > 0:
            raise ValueError(f"rest_grid_period_m must be > 0, got {self.rest_grid_period_m!r}")
        if not self.max_nodes >= 2:
            raise ValueError(f"max_nodes must be >= 2, got {self.max_nodes!r}")
        if self.rest_grid_spacing_m is not None and self.rest_grid_period_m is not None:
            raise ValueError("set rest_grid_spacing_m or rest_grid_period_m, not both")
        if not 0.0 <= self.velocity_fraction <= 1.0:
            raise ValueError(f"velocity_fraction must be in [0, 1], got {self.velocity_fraction!r}")


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/polyhop/graphs`` (XDG's standard location), else ``~/.cache/...``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "polyhop" / "graphs"


@dataclass(frozen=True)
class BezierGraph:
    """The fixed graph: nodes and directed edges with their cubic position curves.

    Attributes:
        nodes: ``(N, 4)`` float64 states ``[x m, y m, vx m/s, vy m/s]``, world frame.
        src: ``(E,)`` int32 source node of each edge.
        dst: ``(E,)`` int32 target node of each edge.
        control_points: ``(E, 4, 2)`` float64 position control points, metres.
        weights: ``(E,)`` float64 path-length bound of each edge (Property 2), metres.
        duration_s: duration ``T`` of every edge.
        key: hash of everything the graph was built from.
        build_s: wall time of the build (0 when loaded from the cache).
        from_cache: whether it was loaded from disk.
    """

    nodes: np.ndarray
    src: np.ndarray
    dst: np.ndarray
    control_points: np.ndarray
    weights: np.ndarray
    duration_s: float
    key: str = ""
    build_s: float = 0.0
    from_cache: bool = False
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_edges(self) -> int:
        return int(self.src.shape[0])

    def save(self, path: Path) -> None:
        """Write an uncompressed ``.npz`` atomically (fast to load)."""
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + f".{os.getpid()}.tmp.npz")
        np.savez(
            tmp,
            nodes=self.nodes,
            src=self.src,
            dst=self.dst,
            control_points=self.control_points,
            weights=self.weights,
            duration_s=np.float64(self.duration_s),
            key=np.str_(self.key),
            version=np.int64(GRAPH_FORMAT_VERSION),
        )
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: Path) -> "BezierGraph":
        """Load a graph written by :meth:`save`.

        Raises:
            ValueError: the file is from another format version or is malformed.
        """
        with np.load(path, allow_pickle=False) as z:
            if int(z["version"]) != GRAPH_FORMAT_VERSION:
                raise ValueError(
                    f"{path}: graph format {int(z['version'])}, expected {GRAPH_FORMAT_VERSION}"
                )
            return cls(
                z["nodes"],
                z["src"],
                z["dst"],
                z["control_points"],
                z["weights"],
                float(z["duration_s"]),
                str(z["key"]),
                0.0,
                True,
            )


def _rest_grid(
    box: np.ndarray, spacing: float, origin: Optional[tuple[float, float]]
) -> np.ndarray:
    """Rest states on a square grid inside ``box = (xmin, ymin, xmax, ymax)``."""
    axes = []
    for i in range(2):
        lo, hi = box[i], box[i + 2]
        if origin is None:
            n = int(np.floor((hi - lo) / spacing + 1e-9)) + 1
            start = lo + 0.5 * ((hi - lo) - (n - 1) * spacing)
        else:
            start = origin[i] + np.ceil((lo - origin[i]) / spacing - 1e-9) * spacing
            n = int(np.floor((hi - start) / spacing + 1e-9)) + 1
        axes.append(start + spacing * np.arange(max(n, 0)))
    gx, gy = np.meshgrid(axes[0], axes[1], indexing="ij")
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    pts = pts[(pts >= box[:2]).all(axis=1) & (pts <= box[2:]).all(axis=1)]
    return np.hstack([pts, np.zeros_like(pts)])


def rest_grid_spacing(config: GraphConfig, rest_step_m: float) -> float:
    """The rest grid's spacing: explicit, or 0.98 x the largest rest step (optionally shrunk to
    the largest ``period / k`` below it, so a maze's cell centres are grid points).

    Raises:
        ValueError: an explicit spacing above the largest rest-to-rest step, which would leave
            the grid without a single edge.
    """
    auto = 0.98 * rest_step_m
    if config.rest_grid_spacing_m is not None:
        if config.rest_grid_spacing_m > rest_step_m:
            raise ValueError(
                f"graph.rest_grid_spacing_m={config.rest_grid_spacing_m!r} exceeds the largest "
                f"rest-to-rest step {rest_step_m:.4f} m (amax T^2 / 6): the rest grid would have "
                f"no edges; use null (auto) or a longer graph.segment_duration_s"
            )
        return config.rest_grid_spacing_m
    if config.rest_grid_period_m is not None:
        return config.rest_grid_period_m / math.ceil(config.rest_grid_period_m / auto - 1e-9)
    return auto


def sample_nodes(
    config: GraphConfig, box: np.ndarray, *, vmax_mps: float, rest_step_m: float
) -> np.ndarray:
    """All nodes of the graph: the rest grid, then the seeded samples.

    Args:
        box: ``(4,)`` region nodes' positions must lie in (workspace shrunk by the tube).
        vmax_mps: per-axis velocity bound of the samples.
        rest_step_m: largest rest-to-rest step the polytope allows (sets the default spacing).

    Returns:
        ``(N, 4)`` float64 states.

    Raises:
        ValueError: ``n_nodes`` is smaller than the rest grid alone.
    """
    parts = []
    area = float((box[2] - box[0]) * (box[3] - box[1]))
    spacing = rest_grid_spacing(config, rest_step_m) if config.rest_grid else math.inf
    w, h = float(box[2] - box[0]), float(box[3] - box[1])
    n_grid_max = (int(w / spacing) + 1) * (int(h / spacing) + 1) if config.rest_grid else 0
    n_total = (
        config.n_nodes
        if config.n_nodes is not None
        else n_grid_max + int(round(config.density_per_m2 * area))
    )
    if max(n_total, n_grid_max) > config.max_nodes:
        raise ValueError(
            f"graph: a {w:g} x {h:g} m workspace gives {max(n_total, n_grid_max)} "
            f"nodes (rest grid every {spacing:.3g} m, {config.density_per_m2:g} "
            f"samples per m²), more than graph.max_nodes = {config.max_nodes}: "
            f"plan a smaller workspace, or raise graph.max_nodes if the machine "
            f"has the memory"
        )
    if config.rest_grid:
        parts.append(_rest_grid(box, spacing, config.rest_grid_origin_m))
    n_grid = sum(len(p) for p in parts)
    if config.n_nodes is not None:
        n_sampled = config.n_nodes - n_grid
        if n_sampled < 0:
            raise ValueError(
                f"graph.n_nodes={config.n_nodes} is smaller than the rest grid "
                f"({n_grid} nodes); raise n_nodes or the grid spacing"
            )
    else:
        n_sampled = int(round(config.density_per_m2 * area))
    rng = np.random.default_rng(config.seed)
    vs = config.velocity_fraction * vmax_mps
    samples = np.hstack(
        [
            rng.uniform(box[:2], box[2:], size=(n_sampled, 2)),
            rng.uniform(-vs, vs, size=(n_sampled, 2)),
        ]
    )
    parts.append(samples)
    return np.ascontiguousarray(np.vstack(parts))


def _keys(nodes: np.ndarray, polytope: ReachablePolytope, side: str) -> np.ndarray:
    """KD-tree keys: ``q ± v T/2`` and ``v``, scaled so feasible pairs are within radius 1."""
    r_key, r_vel = polytope.search_radii()
    half_t = 0.5 * polytope.duration_s
    sign = 1.0 if side == "from" else -1.0
    scale = np.concatenate([1.0 / r_key, 1.0 / r_vel])
    keys: NDArray[np.float64] = (
        np.hstack([nodes[:, :2] + sign * half_t * nodes[:, 2:], nodes[:, 2:]]) * scale
    )
    return keys


def candidate_pairs(
    nodes_from: np.ndarray, nodes_to: np.ndarray, polytope: ReachablePolytope
) -> tuple[np.ndarray, np.ndarray]:
    """All ``(i, j)`` that could satisfy ``F [from_i; to_j] <= G`` (a superset, never missing one).

    Returns:
        ``(i (P,), j (P,))`` int64 indices into ``nodes_from`` / ``nodes_to``.
    """
    a = cKDTree(_keys(nodes_from, polytope, "from"))
    b = cKDTree(_keys(nodes_to, polytope, "to"))
    pairs = a.sparse_distance_matrix(b, 1.0, p=np.inf, output_type="ndarray")
    return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


class NodeIndex:
    """KD-trees over a graph's nodes, built once, for linking one extra state per tick.

    ``successors(x)`` are the nodes ``j`` that may satisfy ``F [x; v_j] <= G`` and
    ``predecessors(x)`` the nodes ``i`` that may satisfy ``F [v_i; x] <= G`` (supersets; the
    caller applies the exact row test).
    """

    def __init__(self, nodes: np.ndarray, polytope: ReachablePolytope) -> None:
        self.polytope = polytope
        self._as_target = cKDTree(_keys(nodes, polytope, "to"))
        self._as_source = cKDTree(_keys(nodes, polytope, "from"))

    def successors(self, state: np.ndarray) -> np.ndarray:
        key = _keys(np.asarray(state, float)[None], self.polytope, "from")[0]
        return np.asarray(self._as_target.query_ball_point(key, 1.0, p=np.inf), dtype=np.int64)

    def predecessors(self, state: np.ndarray) -> np.ndarray:
        key = _keys(np.asarray(state, float)[None], self.polytope, "to")[0]
        return np.asarray(self._as_source.query_ball_point(key, 1.0, p=np.inf), dtype=np.int64)


def edges_from_nodes(
    nodes: np.ndarray, polytope: ReachablePolytope
) -> tuple[np.ndarray, np.ndarray, int]:
    """Every directed edge ``i -> j`` (``i != j``) with ``F [v_i; v_j] <= G``.

    Returns:
        ``(src (E,) int32, dst (E,) int32, candidate pair count)``, unsorted.
    """
    i, j = candidate_pairs(nodes, nodes, polytope)
    keep = i != j
    i, j = i[keep], j[keep]
    ok = np.empty(len(i), dtype=bool)
    chunk = 250_000
    with counter("building graph", len(i), unit="pair") as bar:
        for a in range(0, len(i), chunk):
            b = min(a + chunk, len(i))
            ok[a:b] = polytope.contains(nodes[i[a:b]], nodes[j[a:b]])
            bar.update(b - a)
    return i[ok].astype(np.int32), j[ok].astype(np.int32), int(len(i))


def _graph_key(
    config: GraphConfig,
    polytope: ReachablePolytope,
    box: np.ndarray,
    vmax_mps: float,
    rest_step_m: float,
) -> str:
    h = hashlib.sha256()
    h.update(
        f"v{GRAPH_FORMAT_VERSION}|{polytope.kind}|{polytope.duration_s!r}|"
        f"{float(vmax_mps)!r}|{float(rest_step_m)!r}|".encode()
    )
    h.update(np.ascontiguousarray(polytope.F).tobytes())
    h.update(np.ascontiguousarray(polytope.G).tobytes())
    h.update(np.ascontiguousarray(box, dtype=float).tobytes())
    # cache location/switch do not change the graph
    h.update(config_hash(_replace_cache(config)).encode())
    return h.hexdigest()[:32]


def _replace_cache(config: GraphConfig) -> GraphConfig:
    from dataclasses import replace

    return replace(config, cache=True, cache_dir=None)


def build_graph(
    config: GraphConfig,
    polytope: ReachablePolytope,
    node_box: tuple[float, float, float, float],
    *,
    vmax_mps: float,
    rest_step_m: float,
) -> BezierGraph:
    """Build (or load from the cache) the fixed graph.

    Args:
        config: node sampling and cache settings.
        polytope: the edge test ``F, G``.
        node_box: ``(xmin, ymin, xmax, ymax)`` region for node positions, metres.
        vmax_mps: velocity bound for sampled nodes.
        rest_step_m: largest rest-to-rest displacement (default grid spacing).

    Returns:
        The graph; ``from_cache`` tells whether it was loaded.
    """
    box = np.asarray(node_box, dtype=float)
    key = _graph_key(config, polytope, box, vmax_mps, rest_step_m)
    path = Path(config.cache_dir) if config.cache_dir else default_cache_dir()
    path = path / f"graph-{key}.npz"
    if config.cache and path.exists():
        try:
            t0 = time.perf_counter()
            g = BezierGraph.load(path)
            log.debug(
                "graph %s loaded from %s in %.1f ms", key, path, 1e3 * (time.perf_counter() - t0)
            )
            return g
        except (OSError, ValueError, KeyError) as exc:  # corrupt cache: rebuild
            log.warning("ignoring unreadable graph cache %s: %s", path, exc)

    t0 = time.perf_counter()
    nodes = sample_nodes(config, box, vmax_mps=vmax_mps, rest_step_m=rest_step_m)
    src, dst, n_candidates = edges_from_nodes(nodes, polytope)
    order = np.lexsort((dst, src))  # CSR order: by source, then target
    src, dst = src[order], dst[order]
    cp = np.ascontiguousarray(states_to_control_points(nodes[src], nodes[dst], polytope.duration_s))
    weights = bezier.path_length_bound(cp)
    build_s = time.perf_counter() - t0
    g = BezierGraph(
        nodes,
        src,
        dst,
        cp,
        weights,
        polytope.duration_s,
        key,
        build_s,
        False,
        {"candidate_pairs": n_candidates},
    )
    log.info(
        "graph built: %d nodes, %d edges (%d candidate pairs) in %.2f s",
        g.n_nodes,
        g.n_edges,
        n_candidates,
        build_s,
    )
    if config.cache:
        try:
            g.save(path)
        except OSError as exc:
            log.warning("could not write graph cache %s: %s", path, exc)
    return g
