"""Shortest path over the kept edges with the true start and goal as temporary nodes (§III-C).

The paper snaps start and goal to their nearest nodes; polyhop instead connects the actual start
state to every node it can reach with a feasible, collision-free edge (the same ``F, G`` test and
cut), and every node that can reach the goal state to the goal, so the path starts and ends
exactly where asked. Dijkstra runs on ``scipy.sparse.csgraph`` over a CSR matrix assembled from
arrays that are fixed after the build; per tick only a boolean mask and one extra row change.

The mathematics and what differs from the paper: docs/design.md §3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.sparse.csgraph import dijkstra

__all__ = ["EdgeCSR", "SearchResult", "shortest_path"]


@dataclass(frozen=True)
class EdgeCSR:
    """Edges sorted by source, as CSR pieces (built once per graph).

    Attributes:
        n_nodes: N.
        src: ``(E,)`` int32; edges sorted by (src, dst), each pair once.
        dst: ``(E,)`` int32.
        weights: ``(E,)`` float64, > 0.
    """

    n_nodes: int
    src: np.ndarray
    dst: np.ndarray
    weights: np.ndarray
    keys: np.ndarray  # (E,) int64 src * N + dst, strictly increasing

    @classmethod
    def from_edges(
        cls, n_nodes: int, src: np.ndarray, dst: np.ndarray, weights: np.ndarray
    ) -> "EdgeCSR":
        keys = np.asarray(src, np.int64) * int(n_nodes) + np.asarray(dst, np.int64)
        if np.any(np.diff(keys) <= 0):
            raise ValueError(
                "edges must be unique and sorted by (source, target) (BezierGraph builds them so)"
            )
        # csgraph treats a stored 0 as an edge; keep weights strictly positive anyway so that
        # ties never depend on storage details.
        w = np.maximum(np.asarray(weights, dtype=float), 1e-12)
        return cls(int(n_nodes), np.asarray(src, np.int32), np.asarray(dst, np.int32), w, keys)


@dataclass(frozen=True)
class SearchResult:
    """Outcome of one search.

    Attributes:
        found: whether the goal is reachable.
        cost: path cost (sum of edge weights), metres; inf if not found.
        nodes: graph node ids on the path, start/goal excluded, in order.
        edges: ids of graph edges used, in order (``len(nodes) - 1`` of them).
        start_link: index into the start's out-edge list used (-1 for the direct edge).
        goal_link: index into the goal's in-edge list used (-1 for the direct edge).
    """

    found: bool
    cost: float
    nodes: np.ndarray
    edges: np.ndarray
    start_link: int
    goal_link: int


def shortest_path(
    csr: EdgeCSR,
    keep: np.ndarray,
    start_targets: np.ndarray,
    start_weights: np.ndarray,
    goal_sources: np.ndarray,
    goal_weights: np.ndarray,
    direct_weight: float = np.inf,
) -> SearchResult:
    """Dijkstra from a temporary start node to a temporary goal node.

    Args:
        csr: fixed edge arrays of the graph.
        keep: ``(E,)`` bool, edges that survived the cut.
        start_targets: ``(A,)`` node ids the start connects to; ``start_weights`` ``(A,)``.
        goal_sources: ``(B,)`` node ids connecting to the goal; ``goal_weights`` ``(B,)``.
        direct_weight: weight of a feasible, collision-free start→goal edge (inf if none).

    Returns:
        The :class:`SearchResult`.
    """
    n = csr.n_nodes
    k = np.flatnonzero(keep)
    counts = np.bincount(csr.src[k], minlength=n)
    # int32 throughout, as csgraph wants it (int64 index arrays are scanned and copied)
    indptr = np.empty(n + 2, dtype=np.int32)
    indptr[0] = 0
    np.cumsum(counts, out=indptr[1 : n + 1], dtype=np.int32)
    indptr[n + 1] = indptr[n] + len(start_targets)
    indices = np.concatenate([csr.dst[k], np.asarray(start_targets, np.int32)])
    data = np.concatenate([csr.weights[k], np.maximum(start_weights, 1e-12)])
    graph = sp.csr_matrix((data, indices, indptr), shape=(n + 1, n + 1))
    dist, pred = dijkstra(graph, directed=True, indices=n, return_predecessors=True)

    best, goal_link = direct_weight, -1
    if len(goal_sources):
        total = dist[goal_sources] + goal_weights
        b = int(np.argmin(total))
        if total[b] < best:
            best, goal_link = float(total[b]), b
    if not np.isfinite(best):
        return SearchResult(False, np.inf, np.empty(0, np.int64), np.empty(0, np.int64), -1, -1)
    if goal_link < 0:
        return SearchResult(True, best, np.empty(0, np.int64), np.empty(0, np.int64), -1, -1)

    path = [int(goal_sources[goal_link])]
    while pred[path[-1]] != n:
        path.append(int(pred[path[-1]]))
        if len(path) > n:  # cannot happen with positive weights; guard against a corrupt graph
            raise RuntimeError("predecessor chain does not end at the start node")
    path.reverse()
    nodes = np.asarray(path, dtype=np.int64)
    start_link = int(
        np.flatnonzero(np.asarray(start_targets) == nodes[0])[
            np.argmin(np.asarray(start_weights)[np.asarray(start_targets) == nodes[0]])
        ]
    )
    edges = _edge_ids(csr, keep, nodes)
    return SearchResult(True, best, nodes, edges, start_link, goal_link)


def _edge_ids(csr: EdgeCSR, keep: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """Id of the kept edge ``nodes[i] -> nodes[i+1]`` for each step (edges are unique pairs)."""
    if len(nodes) < 2:
        return np.empty(0, np.int64)
    want = nodes[:-1].astype(np.int64) * csr.n_nodes + nodes[1:]
    ids: NDArray[np.intp] = np.searchsorted(
        csr.keys, want
    )  # keys sorted: edges are sorted by (src, dst)
    ok = ids < len(csr.keys)
    ok[ok] = (csr.keys[ids[ok]] == want[ok]) & keep[ids[ok]]
    if not ok.all():
        bad = int(np.flatnonzero(~ok)[0])
        raise RuntimeError(f"no kept edge {nodes[bad]} -> {nodes[bad + 1]} on the found path")
    return ids
