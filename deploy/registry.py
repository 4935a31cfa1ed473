"""Service name → implementation (the one registry of ``polyhop service NAME``).

Entries are ``module:Class`` strings imported on demand (:mod:`polyhop.plugins`), so starting
the planner never imports MuJoCo and starting the sim never imports rerun.
"""

from __future__ import annotations

from pathlib import Path

from polyhop.plugins import resolve
from polyhop.resources import resolve_path, shipped_config

__all__ = ["SERVICES", "service_class", "default_config_path", "REPO_ROOT", "resolve_path"]

SERVICES: dict[str, str] = {
    "planner": "polyhop.deploy.planner_service:PlannerService",
    "mpc": "polyhop.deploy.mpc_service:MpcService",
    "control": "polyhop.deploy.control_service:ControlService",
    "sim": "polyhop.deploy.sim_service:SimService",
    "viz": "polyhop.deploy.viz_service:VizService",
    "perception": "polyhop.deploy.perception_service:PerceptionService",
    "record": "polyhop.deploy.record_service:RecordService",
    "ros2": "polyhop.deploy.ros2_service:Ros2Service",
}

#: The source checkout this module runs from, for the tests and dev tools that use the
#: checkout's own files (tests/, tests/data/): meaningful in an editable install only. Nothing
#: that ships reads through it: shipped files come from :mod:`polyhop.resources`.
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
    """The shipped config of service ``name`` (``configs/services/<name>.yaml``)."""
    return shipped_config("services", f"{name}.yaml")
