"""PNG of a simulated run: top view (obstacles, inflation, reference, robot path, contacts) and
the tracking errors, tilt and wheel speeds over time, with the configured tube drawn in."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from polyhop.planning.scenario import Scenario
from polyhop.robot import RobotConfig
from polyhop.sim.evaluate import tilt_series

__all__ = ["plot_run"]


def plot_run(
    log: dict[str, np.ndarray],
    robot: RobotConfig,
    path: str | Path,
    *,
    scenario: Scenario | None = None,
    plan_xy: np.ndarray | None = None,
    contacts_xy: np.ndarray | None = None,
    title: str = "",
    dpi: int = 110,
) -> None:
    """Write the run figure.

    Args:
        log: Run arrays (see :class:`polyhop.control.session.RunLog`).
        robot: Robot config (tube, margin for the drawing).
        path: PNG to write.
        scenario: Obstacles and workspace to draw (optional).
        plan_xy: ``(M, 2)`` dense samples of the plan's trajectory, m, world (optional).
        contacts_xy: ``(K, 2)`` torso positions at robot–obstacle contacts (optional).
        title: Figure title.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    t = log["t"]
    pos, ref = log["torso_pos"], log["ref_pos"]
    fig = plt.figure(figsize=(13, 7.5))
    gs = fig.add_gridspec(3, 2, width_ratios=(1.1, 1.0))
    ax = fig.add_subplot(gs[:, 0])
    if scenario is not None:
        from polyhop.planning.obstacles import ObstacleSet

        xmin, ymin, xmax, ymax = scenario.workspace
        ax.set_xlim(xmin, xmax)
        ax.set_ylim(ymin, ymax)
        obs = list(scenario.obstacles)
        if obs:
            margin = robot.reference_limits().margin_m
            infl = ObstacleSet.from_polygons(obs, margin).inflated_polygons()
            ax.add_collection(
                PolyCollection(
                    infl,
                    facecolors="#f4b183",
                    edgecolors="none",
                    alpha=0.45,
                    label=f"margin {margin:.2f} m",
                )
            )
            ax.add_collection(PolyCollection(obs, facecolors="#7f3f00", edgecolors="none"))
        ax.plot(*scenario.goal[:2], "*", color="#d00000", ms=13, label="goal")
    if plan_xy is not None:
        ax.plot(plan_xy[:, 0], plan_xy[:, 1], color="#00b7eb", lw=2.4, label="plan")
    ax.plot(ref[:, 0], ref[:, 1], color="#1f3fff", lw=1.0, ls="--", label="reference")
    ax.plot(pos[:, 0], pos[:, 1], color="#202020", lw=1.0, label="torso")
    if contacts_xy is not None and len(contacts_xy):
        ax.plot(contacts_xy[:, 0], contacts_xy[:, 1], "x", color="red", ms=7, label="contact")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or "run")

    tube = robot.tube
    ep = pos[:, :2] - ref
    ev = log["torso_vel"][:, :2] - log["ref_vel"]
    a1 = fig.add_subplot(gs[0, 1])
    a1.plot(t, ep[:, 0], lw=0.8, label="e_x")
    a1.plot(t, ep[:, 1], lw=0.8, label="e_y")
    for s in (-1, 1):
        a1.axhline(s * tube.position_m, color="r", ls=":", lw=0.8)
    a1.set_ylabel("position error [m]")
    a1.legend(fontsize=8, loc="upper right")
    a2 = fig.add_subplot(gs[1, 1], sharex=a1)
    a2.plot(t, ev[:, 0], lw=0.8, label="e_vx")
    a2.plot(t, ev[:, 1], lw=0.8, label="e_vy")
    for s in (-1, 1):
        a2.axhline(s * tube.velocity_mps, color="r", ls=":", lw=0.8)
    a2.set_ylabel("velocity error [m/s]")
    a2.legend(fontsize=8, loc="upper right")
    a3 = fig.add_subplot(gs[2, 1], sharex=a1)
    a3.plot(t, tilt_series(log["quat"]), lw=0.8, color="k", label="tilt [rad]")
    a3.plot(t, pos[:, 2], lw=0.8, color="g", label="torso z [m]")
    a3.plot(
        t,
        np.abs(log["wheel_speed"]).max(axis=1) / robot.wheels.speed_max_radps,
        lw=0.8,
        color="m",
        label="max |wheel| / limit",
    )
    a3.set_xlabel("t [s]")
    a3.legend(fontsize=8, loc="upper right")
    for a in (a1, a2, a3):
        a.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
