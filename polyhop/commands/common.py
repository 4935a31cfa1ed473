"""Options shared by several subcommands: robot and planner configs with ``--set`` overrides."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from polyhop.robot import CONFIG_DIR, RobotConfig, load_robot

if TYPE_CHECKING:  # the planner (scipy's KD-tree, ~0.6 s of imports) only when a command runs
    from polyhop.planning.planner import PlannerConfig

__all__ = ["add_config_args", "load_configs", "DEFAULT_PLANNER"]

DEFAULT_PLANNER = CONFIG_DIR / "planner" / "default.yaml"


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", type=Path, default=None,
                   help="robot config YAML (default configs/robots/archer.yaml)")
    p.add_argument("--planner", type=Path, default=None,
                   help="planner config YAML (default configs/planner/default.yaml)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value: robot.<key>=... or planner.<key>=... "
                        "(e.g. --set planner.graph.n_nodes=8000); repeatable")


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
            raise ConfigError(f"override must start with 'robot.' or 'planner.', got {text!r}",
                              source="--set", path="")
    robot = load_robot(args.robot, overrides=tuple(robot_o))
    planner = load_config(PlannerConfig, args.planner or DEFAULT_PLANNER, overrides=planner_o)
    return robot, planner
