"""The site config: where the robot hops in hardware mode (docs/hardware.md).

Sim and replay runs take their world from a scenario file (workspace, start, goal, obstacles).
A run on the real robot has none of those in a file: the obstacles come from the overhead camera,
the start is where the robot stands (the link's measured state), the goal comes later
(``polyhop goal``). What is left is the site, one small YAML file::

    name: lab-arena                       # optional; defaults to the file's stem
    workspace: [0.0, 0.0, 3.5, 2.5]       # [xmin, ymin, xmax, ymax], m, world frame
    goal: [3.0, 1.25]                     # optional: [x, y] or [x, y, vx, vy] (m, m/s);
                                          # null: none until `polyhop goal X Y`
    calibration: calib.yaml               # the overhead camera's calibration (`polyhop calibrate`)
    camera: {type: device, index: 0}      # optional: the camera source (default: the perception
                                          # config's), typed like its `camera:` section

The world frame is the floor frame the calibration defines (its markers or points): the
workspace and the goal are in that frame, which is why the calibration lives here and not in the
perception config. Relative paths (``calibration``, ``camera.path``) are relative to the site
file.

Loading is strict (:func:`polyhop.config.load_config`): an unknown key (with the closest valid
one), a missing ``workspace`` or ``calibration``, a value of the wrong type, NaN or infinity, an
empty workspace, a goal of another length or outside the workspace, or a ``camera`` section its
camera type does not accept is a :class:`~polyhop.config.ConfigError` naming the file and the
dotted key. Nothing is clamped. Whether the robot can use the site (its tracking tube leaves a
plannable box, the goal lies in it, the camera sees the workspace) is checked where the robot
config and the calibration are at hand: :func:`check_site_for_robot`, and the perception
service's preflight.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Optional

from polyhop.config import ConfigError, load_config

__all__ = ["SiteConfig", "load_site", "check_site_for_robot", "workspace_outside_view"]


@dataclass(frozen=True, kw_only=True)
class SiteConfig:
    """One site (module docstring). ``goal_state`` is the goal as the planner takes it."""

    name: str = ""  # for the run directory and messages; "" : the file's stem
    workspace: tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax), m, world frame
    goal: Optional[tuple[float, ...]] = None  # (x, y) or (x, y, vx, vy); None: `polyhop goal`
    calibration: Path  # the overhead camera's calibration (`polyhop calibrate`)
    camera: Optional[dict[str, Any]] = None  # a perception `camera:` section; None: its own

    def __post_init__(self) -> None:
        xmin, ymin, xmax, ymax = self.workspace
        if not (xmin < xmax and ymin < ymax):
            raise ValueError(
                f"workspace must be [xmin, ymin, xmax, ymax] with xmin < xmax and ymin < ymax, "
                f"got {list(self.workspace)}"
            )
        if self.goal is not None:
            if len(self.goal) not in (2, 4):
                raise ValueError(
                    f"goal must be [x, y] or [x, y, vx, vy], got {len(self.goal)} values: "
                    f"{list(self.goal)}"
                )
            x, y = self.goal[:2]
            if not (xmin <= x <= xmax and ymin <= y <= ymax):
                raise ValueError(
                    f"goal ({x:g}, {y:g}) is outside the workspace {list(self.workspace)}"
                )

    @property
    def goal_state(self) -> Optional[tuple[float, float, float, float]]:
        """``(x, y, vx, vy)`` of the goal (velocity 0 when the file gives ``[x, y]``)."""
        if self.goal is None:
            return None
        g = tuple(float(v) for v in self.goal) + (0.0, 0.0)
        return (g[0], g[1], g[2], g[3])

    def summary(self) -> str:
        """One line for a person."""
        x0, y0, x1, y1 = self.workspace
        goal = (
            f"goal ({self.goal[0]:g}, {self.goal[1]:g})"
            if self.goal is not None
            else "no goal (polyhop goal X Y)"
        )
        return (
            f"site {self.name}: workspace [{x0:g}, {y0:g}] to [{x1:g}, {y1:g}] m, {goal}, "
            f"calibration {self.calibration}"
        )


def load_site(path: str | Path) -> SiteConfig:
    """Reads a site file strictly (module docstring).

    Raises:
        ConfigError: naming the file and the dotted key (``workspace``, ``goal``,
            ``camera.path``, ...).
    """
    path = Path(path)
    if not path.is_file():
        raise ConfigError("no such site file", source=str(path))
    site = load_config(SiteConfig, path)
    base = path.resolve().parent
    changes: dict[str, Any] = {}
    if not site.name:
        changes["name"] = path.stem
    if not site.calibration.is_absolute():
        changes["calibration"] = base / site.calibration
    if site.camera is not None:
        from polyhop.perception.registry import config_from_dict

        camera = dict(site.camera)
        p = camera.get("path")
        # a video file or an image folder is relative to the site file (a device's `path` is
        # a device file or a stream URL: taken as given)
        if camera.get("type") in ("video", "folder") and isinstance(p, str):
            if not Path(p).is_absolute():
                camera["path"] = str(base / p)
        config_from_dict("camera", camera, source=str(path), path="camera")  # strict, typed
        changes["camera"] = camera
    return replace(site, **changes) if changes else site


def check_site_for_robot(site: SiteConfig, robot: Any, *, source: str = "site") -> None:
    """What the robot cannot do at this site, found before anything starts: a workspace its
    tracking tube leaves no plannable box in (the planner's nodes keep ``tube.position_m`` from
    every edge), a goal outside that box, a goal velocity beyond the robot's reference ``vmax``.

    Raises:
        ConfigError: naming ``workspace`` or ``goal``.
    """
    limits = robot.reference_limits()
    e = float(limits.tube_position_m)
    xmin, ymin, xmax, ymax = site.workspace
    box = (xmin + e, ymin + e, xmax - e, ymax - e)
    if not (box[0] < box[2] and box[1] < box[3]):
        raise ConfigError(
            f"workspace {list(site.workspace)} is {xmax - xmin:g} x {ymax - ymin:g} m: the "
            f"robot {robot.name} needs more than twice its tracking tube "
            f"({e:g} m, robot config tube.position_m) on each side to plan in it",
            source=source,
            path="workspace",
        )
    g = site.goal_state
    if g is None:
        return
    if not (box[0] <= g[0] <= box[2] and box[1] <= g[1] <= box[3]):
        raise ConfigError(
            f"goal ({g[0]:g}, {g[1]:g}) is outside the plannable box "
            f"{[round(v, 3) for v in box]} (the workspace shrunk by the robot's tracking tube "
            f"{e:g} m): the planner would refuse it",
            source=source,
            path="goal",
        )
    vmax = float(limits.vmax_mps)
    if abs(g[2]) > vmax or abs(g[3]) > vmax:
        raise ConfigError(
            f"goal velocity ({g[2]:g}, {g[3]:g}) m/s exceeds the robot's vmax {vmax:.3g} m/s "
            f"on an axis",
            source=source,
            path="goal",
        )


def workspace_outside_view(
    workspace: tuple[float, float, float, float], calibration: Any, samples: int = 16
) -> Optional[tuple[float, float]]:
    """The first point of the workspace's boundary that the calibrated camera does not see
    (outside its image, or behind it), or ``None`` when it sees the whole workspace.

    The boundary is enough: a homography maps the floor's lines to the image's lines, so a
    rectangle whose boundary is in view (and in front of the camera) is in view.
    """
    import numpy as np

    xmin, ymin, xmax, ymax = workspace
    t = np.linspace(0.0, 1.0, samples + 1)
    pts = np.concatenate(
        [
            np.c_[xmin + (xmax - xmin) * t, np.full_like(t, ymin)],
            np.c_[np.full_like(t, xmax), ymin + (ymax - ymin) * t],
            np.c_[xmax - (xmax - xmin) * t, np.full_like(t, ymax)],
            np.c_[np.full_like(t, xmin), ymax - (ymax - ymin) * t],
        ]
    )
    h = np.c_[pts, np.ones(len(pts))] @ np.asarray(calibration.pixel_from_world).T
    w_px, h_px = calibration.image_size
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = h[:, :2] / h[:, 2:3]
    # the sign of the third coordinate tells the side of the camera; it must be one for all
    side = np.sign(h[:, 2])
    ok = (
        (side == np.sign(np.median(side)))
        & np.isfinite(uv).all(axis=1)
        & (uv[:, 0] >= -0.5)
        & (uv[:, 0] <= w_px - 0.5)
        & (uv[:, 1] >= -0.5)
        & (uv[:, 1] <= h_px - 0.5)
    )
    if ok.all():
        return None
    i = int(np.argmin(ok))
    return float(pts[i, 0]), float(pts[i, 1])
