"""Options shared by several subcommands: robot and planner configs with ``--set`` overrides."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import TYPE_CHECKING

from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot

if TYPE_CHECKING:  # the planner (scipy's KD-tree, ~0.6 s of imports) only when a command runs
    from polyhop.planning.planner import PlannerConfig

__all__ = ["add_config_args", "load_configs", "output_problem", "DEFAULT_PLANNER"]

DEFAULT_PLANNER = CONFIG_DIR / "planner" / "default.yaml"


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        type=Path,
        default=None,
        help="robot config YAML (default configs/robots/archer.yaml)",
    )
    p.add_argument(
        "--planner",
        type=Path,
        default=None,
        help="planner config YAML (default configs/planner/default.yaml)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value: robot.<key>=... or planner.<key>=... "
        "(e.g. --set planner.graph.n_nodes=8000); repeatable",
    )


def load_configs(args: argparse.Namespace) -> tuple[RobotConfig, "PlannerConfig"]:
    """Load both configs strictly; overrides are routed by their first key.

    Raises:
        polyhop.config.ConfigError: unknown key, bad value, or an override that names neither
            ``robot.`` nor ``planner.``.
    """
    from polyhop.config import ConfigError, load_config
    from polyhop.planning.planner import PlannerConfig

    robot_o, planner_o = [], []
    for text in args.overrides:
        head, _, rest = text.partition(".")
        if head == "robot" and rest:
            robot_o.append(rest)
        elif head == "planner" and rest:
            planner_o.append(rest)
        else:
            raise ConfigError(
                f"override must start with 'robot.' or 'planner.', got {text!r}",
                source="--set",
                path="",
            )
    robot = load_robot(args.robot, overrides=tuple(robot_o))
    planner = load_config(PlannerConfig, args.planner or DEFAULT_PLANNER, overrides=planner_o)
    return robot, planner


def output_problem(path: Path, flag: str, *, folder: bool = False) -> str | None:
    """Why the output ``path`` given as ``flag`` cannot be written, or None.

    The commands create missing folders of an output path (``mkdir -p``), so the check is on
    the nearest folder that exists: it must be a folder and writable. ``folder``: ``path`` is a
    folder to create (``record --out DIR``), not a file. Meant to run before the work (a typo
    then costs nothing); the write itself may still fail (a full disk) and is caught there.
    """
    path = Path(path)
    if folder:
        if path.exists() and not path.is_dir():
            return f"{flag} {path}: is a file, not a folder"
        base = path
    else:
        if path.is_dir():
            return f"{flag} {path}: is a folder, not a file"
        if path.exists() and not os.access(path, os.W_OK):
            return f"{flag} {path}: the file cannot be written"
        base = path.parent
    while not base.exists() and base != base.parent:  # exists() is False under a file, too
        base = base.parent
    if not base.is_dir():
        return f"{flag} {path}: {base} is not a folder"
    if not os.access(base, os.W_OK | os.X_OK):
        return f"{flag} {path}: the folder {base} cannot be written"
    return None
