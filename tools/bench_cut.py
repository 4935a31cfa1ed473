"""Benchmark of the graph cut on a synthetic forest: exact (numpy, torch CPU, torch CUDA) and paper.

The case follows the paper's scale: ``n_edges`` random cubic Bézier edges (start uniform in a
square field, a short random step of about ``step_m``, interior control points from random
boundary velocities ``|v| <= vmax`` over ``T``: ``P1 = P0 + v0 T/3``, ``P2 = P3 - v1 T/3``) against
``n_obstacles`` random convex polygons (3-6 vertices on a circle of radius 0.1-0.35 m, either
orientation), a fresh obstacle set every tick. Each configuration gets a warm-up tick, then
``ticks`` timed ticks; the first configuration (exact/numpy) is the reference every other ``keep``
is compared with. Torch runs last: its OpenMP worker threads keep spinning after a kernel and
would slow the numpy timings that follow them.

Use from code (``bench_cut(...) -> dict``) or ``python -m polyhop.tools.bench_cut`` (JSON on
stdout).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from polyhop.machine import machine_info
from polyhop.planning.cut import Cutter, EdgeGeometry
from polyhop.planning.obstacles import ObstacleSet
from polyhop.progress import progress

__all__ = ["bench_cut", "synthetic_edges", "synthetic_obstacles"]

logger = logging.getLogger(__name__)


def synthetic_edges(
    rng: np.random.Generator,
    n_edges: int,
    field_m: float = 20.0,
    step_m: float = 0.5,
    duration_s: float = 0.5,
    vmax_mps: float = 1.0,
) -> NDArray[np.float64]:
    """Random cubic Bézier edges.

    Returns:
        ``(n_edges, 4, 2)`` float64 control points, metres, in ``[0, field_m]²`` (plus a step).
    """
    p0 = rng.uniform(0.0, field_m, (n_edges, 2))
    ang = rng.uniform(0.0, 2.0 * np.pi, n_edges)
    length = step_m * rng.uniform(0.7, 1.3, n_edges)
    p3 = p0 + length[:, None] * np.c_[np.cos(ang), np.sin(ang)]

    def velocity() -> NDArray[np.float64]:
        a = rng.uniform(0.0, 2.0 * np.pi, n_edges)
        return (
            vmax_mps
            * np.sqrt(rng.uniform(0.0, 1.0, n_edges))[:, None]
            * np.c_[np.cos(a), np.sin(a)]
        )

    t3 = duration_s / 3.0
    return np.stack([p0, p0 + velocity() * t3, p3 - velocity() * t3, p3], axis=1)


def synthetic_obstacles(
    rng: np.random.Generator,
    n_obstacles: int,
    field_m: float = 20.0,
    radius_m: tuple[float, float] = (0.1, 0.35),
    vertices: tuple[int, int] = (3, 6),
) -> list[NDArray[np.float64]]:
    """Random convex polygons (vertices on a circle, sorted by angle), either orientation.

    Returns:
        ``n_obstacles`` arrays ``(k, 2)`` float64, metres.
    """
    out = []
    for _ in range(n_obstacles):  # generator only; the cut itself never loops over obstacles
        k = int(rng.integers(vertices[0], vertices[1] + 1))
        ang = np.sort(rng.uniform(0.0, 2.0 * np.pi, k))
        while np.max(np.diff(np.r_[ang, ang[0] + 2.0 * np.pi])) >= np.pi:  # keep it 2-D
            ang = np.sort(rng.uniform(0.0, 2.0 * np.pi, k))
        poly = (
            rng.uniform(0.0, field_m, 2) + rng.uniform(*radius_m) * np.c_[np.cos(ang), np.sin(ang)]
        )
        out.append(poly[::-1].copy() if rng.random() < 0.5 else poly)
    return out


def _stats(samples_ms: Sequence[float]) -> dict[str, float]:
    a = np.asarray(samples_ms, dtype=float)
    return {
        "median_ms": round(float(np.median(a)), 3),
        "p99_ms": round(float(np.percentile(a, 99)), 3),
        "min_ms": round(float(a.min()), 3),
        "n": int(a.size),
    }


def _variants(include_paper: bool, numpy_threads: Sequence[int]) -> list[tuple[str, dict]]:
    out = [
        (
            "exact/numpy" + ("" if n == 1 else f"-{n}threads"),
            {"method": "exact", "backend": "numpy", "n_threads": n},
        )
        for n in numpy_threads
    ]
    if include_paper:
        out.append(("paper/numpy", {"method": "paper", "backend": "numpy"}))
    try:
        import torch
    except ImportError:
        logger.info("torch not installed: skipping the torch configurations")
        return out
    out.append(("exact/torch-cpu", {"method": "exact", "backend": "torch", "device": "cpu"}))
    if torch.cuda.is_available():
        out.append(("exact/torch-cuda", {"method": "exact", "backend": "torch", "device": "cuda"}))
    return out


def bench_cut(
    n_edges: int = 50_000,
    n_obstacles: int = 500,
    margin_m: float = 0.1,
    ticks: int = 30,
    paper_ticks: int = 20,
    seed: int = 0,
    field_m: float = 20.0,
    include_paper: bool = True,
    numpy_threads: Sequence[int] = (1,),
    torch_cpu_threads: int | None = 1,
) -> dict[str, object]:
    """Time every cut configuration on the synthetic forest.

    Args:
        n_edges: edges in the fixed graph.
        n_obstacles: obstacles per tick (a fresh random set each tick).
        margin_m: inflation half-width, metres.
        ticks: timed ticks per exact configuration (``>= 1``; use ``>= 20`` for a p99).
        paper_ticks: timed ticks for the paper method (about 1-2 s each at 50k edges).
        seed: random seed.
        field_m: side of the square field, metres.
        include_paper: also time ``method="paper"``.
        numpy_threads: thread counts to time the numpy exact cut with.
        torch_cpu_threads: torch intra-op threads for the torch CPU run (restored afterwards;
            None keeps torch's default). On 2 shared cores, 2 OpenMP threads wait at every
            kernel's barrier whenever the other core is busy: measured median 18 ms with p90
            167 ms, against 15 ms and 21 ms with one thread.

    Returns:
        ``{"case", "machine", "setup_ms", "results"}``; each result has ``median_ms``,
        ``p99_ms``, ``min_ms``, ``n``, per-stage medians ``stage_median_ms``, mean pair counts,
        ``edges_kept`` and ``disagreeing_edges`` (against exact/numpy, tick by tick).
    """
    if ticks < 1 or paper_ticks < 1:
        raise ValueError(f"ticks and paper_ticks must be >= 1, got {ticks!r} and {paper_ticks!r}")
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    cp = synthetic_edges(rng, n_edges, field_m)
    geometry = EdgeGeometry.from_control_points(cp)
    setup = {"geometry_ms": round((time.perf_counter() - t0) * 1e3, 1)}
    n_sets = max(ticks, paper_ticks) + 1
    polygons = [synthetic_obstacles(rng, n_obstacles, field_m) for _ in range(n_sets)]
    t1 = time.perf_counter()
    scenes = [ObstacleSet.from_polygons(p, margin_m) for p in polygons]
    setup["obstacle_set_ms"] = round((time.perf_counter() - t1) * 1e3 / n_sets, 3)

    results: dict[str, dict] = {}
    reference: list[NDArray[np.bool_]] = []
    for label, kwargs in progress(
        _variants(include_paper, numpy_threads), "bench cut", unit="variant"
    ):
        n = paper_ticks if kwargs["method"] == "paper" else ticks
        restore = threads = None
        if kwargs.get("device") == "cpu" and torch_cpu_threads is not None:
            import torch

            restore, threads = torch.get_num_threads(), int(torch_cpu_threads)
            torch.set_num_threads(threads)
        try:
            with Cutter(geometry, **kwargs) as cutter:
                cutter.cut(scenes[0])  # warm-up: allocations, caches, torch kernels
                samples, outs = [], []
                for scene in scenes[1 : n + 1]:
                    ts = time.perf_counter()
                    outs.append(cutter.cut(scene))
                    samples.append((time.perf_counter() - ts) * 1e3)
        finally:
            if restore is not None:
                torch.set_num_threads(restore)
        if not reference:
            reference = [o.keep for o in outs]
        entry: dict[str, object] = {**_stats(samples)}
        if threads is not None:
            entry["torch_threads"] = threads
        entry["stage_median_ms"] = {
            k: round(float(np.median([o.stage_ms[k] for o in outs])), 3) for k in outs[0].stage_ms
        }
        for key in ("n_candidates", "n_certain_edges", "n_narrow", "n_qp"):
            entry[key] = int(np.mean([getattr(o, key) for o in outs]))
        entry["edges_kept"] = int(np.mean([o.num_kept for o in outs]))
        entry["disagreeing_edges"] = int(
            sum(int(np.count_nonzero(o.keep != r)) for o, r in zip(outs, reference))
        )
        entry["false_keeps"] = int(
            sum(int(np.count_nonzero(o.keep & ~r)) for o, r in zip(outs, reference))
        )
        results[label] = entry
        logger.info("%s: median %.3f ms, p99 %.3f ms", label, entry["median_ms"], entry["p99_ms"])
    return {
        "case": {
            "n_edges": n_edges,
            "n_obstacles": n_obstacles,
            "margin_m": margin_m,
            "field_m": field_m,
            "seed": seed,
        },
        "machine": machine_info(),
        "setup_ms": setup,
        "results": results,
    }


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--edges", type=int, default=50_000)
    ap.add_argument("--obstacles", type=int, default=500)
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--ticks", type=int, default=30)
    ap.add_argument("--paper-ticks", type=int, default=20)
    ap.add_argument("--no-paper", action="store_true")
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = bench_cut(
        a.edges,
        a.obstacles,
        a.margin,
        a.ticks,
        a.paper_ticks,
        a.seed,
        include_paper=not a.no_paper,
        numpy_threads=a.threads,
    )
    sys.stdout.write(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
