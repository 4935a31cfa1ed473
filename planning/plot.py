"""Drawing a plan: obstacles, their inflation, kept edges (faint), the paths, start and goal."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from polyhop.planning.scenario import Scenario

if TYPE_CHECKING:
    from polyhop.planning.planner import Planner, PlanResult

__all__ = ["plot_plan"]


def plot_plan(
    scenario: Scenario,
    planner: Planner,
    result: PlanResult,
    path: Path,
    *,
    max_edges: int = 60_000,
    dpi: int = 130,
) -> None:
    """Write a PNG of one plan.

    Args:
        scenario: the planned scenario.
        planner: the :class:`~polyhop.planning.planner.Planner` used (graph, limits).
        result: its :class:`~polyhop.planning.planner.PlanResult`.
        path: output file.
        max_edges: draw at most this many kept edges (a seeded subset beyond it).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PolyCollection

    from polyhop.planning.obstacles import ObstacleSet

    xmin, ymin, xmax, ymax = scenario.workspace
    w, h = xmax - xmin, ymax - ymin
    fig, ax = plt.subplots(figsize=(8.0, 8.0 * h / w if w > 0 else 8.0))
    g = planner.graph
    keep = result.keep if result.keep is not None else np.ones(g.n_edges, bool)
    idx = np.flatnonzero(keep)
    if len(idx) > max_edges:
        idx = np.sort(np.random.default_rng(0).choice(idx, max_edges, replace=False))
    if len(idx):
        ts = np.linspace(0.0, 1.0, 6)
        from polyhop.planning import bezier

        curves = bezier.bernstein(3, ts) @ g.control_points[idx]
        ax.add_collection(
            LineCollection(curves, colors="0.55", linewidths=0.25, alpha=0.35, zorder=1)
        )
    obs = list(scenario.obstacles)
    if obs:
        inflated = ObstacleSet.from_polygons(obs, planner.limits.margin_m).inflated_polygons()
        ax.add_collection(
            PolyCollection(inflated, facecolors="#f4b183", edgecolors="none", alpha=0.45, zorder=2)
        )
        ax.add_collection(PolyCollection(obs, facecolors="#7f3f00", edgecolors="none", zorder=3))
    for traj, colour, label, lw in (
        (result.graph_trajectory, "#00b7eb", "graph path", 2.2),
        (result.trajectory, "#1f3fff", "refined", 1.4),
    ):
        if traj is None or (label == "refined" and traj is result.graph_trajectory):
            continue
        _, pos, _, _ = traj.sample(20)
        ax.plot(pos[:, 0], pos[:, 1], color=colour, lw=lw, label=label, zorder=5)
    ax.plot(*scenario.start[:2], "o", color="#00a000", ms=8, label="start", zorder=6)
    ax.plot(*scenario.goal[:2], "*", color="#d00000", ms=13, label="goal", zorder=6)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(
        f"{scenario.name}: {result.status.value} — {g.n_nodes} nodes, "
        f"{int(keep.sum())}/{g.n_edges} edges kept",
        fontsize=10,
    )
    ax.legend(loc="upper left", fontsize=8, framealpha=0.85)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
