"""Fixtures shared by every test folder (sim, control, perception, deploy, ...)."""

from __future__ import annotations

import os

# MuJoCo picks its OpenGL backend when it is first imported; headless machines need EGL
# (or OSMesa). The Makefile exports it too; this covers a bare `pytest`.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# No hypothesis test asserts a duration: a deadline is a timing assertion, and on the 2-core CI
# machine beside a running stack an example can take seconds (issue: DeadlineExceeded in CI).
settings.register_profile("polyhop", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("polyhop")

from polyhop.robot import RobotConfig, load_robot  # noqa: E402


@pytest.fixture(scope="session")
def robot() -> RobotConfig:
    return load_robot()


class FakeClock:
    """A settable monotonic clock for watchdog tests."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt


@pytest.fixture
def clock() -> FakeClock:
    return FakeClock()
