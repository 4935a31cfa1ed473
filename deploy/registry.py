"""Service name → implementation (the one registry of ``polyhop service NAME``).

Entries are ``module:Class`` strings imported on demand (:mod:`polyhop.plugins`), so starting
the planner never imports MuJoCo and starting the sim never imports rerun.
"""

from __future__ import annotations

from pathlib import Path

from polyhop.plugins import resolve

__all__ = ["SERVICES", "service_class", "default_config_path", "REPO_ROOT", "resolve_path"]

SERVICES: dict[str, str] = {
    "planner": "polyhop.deploy.planner_service:PlannerService",
    "mpc": "polyhop.deploy.mpc_service:MpcService",
    "control": "polyhop.deploy.control_service:ControlService",
    "sim": "polyhop.deploy.sim_service:SimService",
    "viz": "polyhop.deploy.viz_service:VizService",
    "perception": "polyhop.deploy.perception_service:PerceptionService",
}

#: Repository root (configs/ and deploy/graph.yaml are used from the checkout).
REPO_ROOT = Path(__file__).resolve().parents[1]


def service_class(name: str) -> type:
    """The service class registered as ``name``.

    Raises:
        KeyError: unknown name (the message lists the known ones and the closest).
        ImportError: the implementation cannot be imported (the message names the target and
            the cause).
    """
    return resolve(SERVICES, name, what="service")


def default_config_path(name: str) -> Path:
    return REPO_ROOT / "configs" / "services" / f"{name}.yaml"


def resolve_path(p: str | Path) -> Path:
    """A config-file path: absolute as given, relative to the repository root otherwise."""
    p = Path(p)
    return p if p.is_absolute() else REPO_ROOT / p
