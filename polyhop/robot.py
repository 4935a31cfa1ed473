"""Robot configuration: reduced-order limits, tracking tube, tracker gains, body size.

The planner never reads raw gains; it asks :meth:`RobotConfig.reference_limits` for the bounds
that every planned reference must satisfy so that, tracked by ``k = K_fb e + K_ff u_d`` with any
error ``e`` in the tube ``E``, the robot stays inside its state box and its input bound
(paper Theorem 1, DESIGN §2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from polyhop.config import load_config

__all__ = ["ReducedOrderConfig", "TubeConfig", "TrackerConfig", "BodyConfig", "RobotConfig",
           "ReferenceLimits", "load_robot", "CONFIG_DIR"]

#: Repository ``configs/`` folder (the package is used from its checkout; see README).
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def _positive(name: str, value: float) -> None:
    if not value > 0:
        raise ValueError(f"{name} must be > 0, got {value!r}")


def _non_negative(name: str, value: float) -> None:
    if not value >= 0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class ReducedOrderConfig:
    relative_degree: int = 2  # γ; curves have degree 2γ - 1
    vmax_state_mps: float = 1.2  # per-axis bound on the CoM velocity (state set X_d)

    def __post_init__(self) -> None:
        _positive("vmax_state_mps", self.vmax_state_mps)
        if self.relative_degree != 2:
            raise ValueError(f"relative_degree: only 2 (double integrator) is supported by the "
                             f"planner, got {self.relative_degree!r}")


@dataclass(frozen=True, kw_only=True)
class TubeConfig:
    position_m: float = 0.05  # tracking-error half-width in position, per axis
    velocity_mps: float = 0.2  # tracking-error half-width in velocity, per axis

    def __post_init__(self) -> None:
        _non_negative("position_m", self.position_m)
        _non_negative("velocity_mps", self.velocity_mps)


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    kp_rad_per_m: float = 0.2  # K_fb on position error
    kv_rad_per_mps: float = 0.4  # K_fb on velocity error
    kff_rad_per_mps2: float = 0.1  # K_ff on reference acceleration
    tilt_max_rad: float = 0.4  # full-order input bound U (commanded tilt)

    def __post_init__(self) -> None:
        _non_negative("kp_rad_per_m", self.kp_rad_per_m)
        _non_negative("kv_rad_per_mps", self.kv_rad_per_mps)
        _positive("kff_rad_per_mps2", self.kff_rad_per_mps2)
        _positive("tilt_max_rad", self.tilt_max_rad)


@dataclass(frozen=True, kw_only=True)
class BodyConfig:
    radius_m: float = 0.05  # collision radius in the floor plane
    height_m: float = 0.10  # torso collision cylinder height

    def __post_init__(self) -> None:
        _non_negative("radius_m", self.radius_m)
        _positive("height_m", self.height_m)


@dataclass(frozen=True, kw_only=True)
class ReferenceLimits:
    """Bounds on the *reference* curve, the ones the plan contract checks (DESIGN §4)."""

    vmax_mps: float  # |v_i(t)| <= vmax on each axis
    amax_mps2: float  # |a_i(t)| <= amax on each axis
    margin_m: float  # total inflation of obstacles (body radius + position tube)
    tube_position_m: float = 0.0  # workspace shrink applied to position control points

    def __post_init__(self) -> None:
        _positive("vmax_mps", self.vmax_mps)
        _positive("amax_mps2", self.amax_mps2)
        _non_negative("margin_m", self.margin_m)
        _non_negative("tube_position_m", self.tube_position_m)

    def as_plan_dict(self) -> dict[str, float]:
        return {"vmax": self.vmax_mps, "amax": self.amax_mps2, "margin": self.margin_m}


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    name: str = "archer"
    reduced_order: ReducedOrderConfig = field(default_factory=ReducedOrderConfig)
    tube: TubeConfig = field(default_factory=TubeConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    body: BodyConfig = field(default_factory=BodyConfig)

    def __post_init__(self) -> None:
        lim = self._derived()
        if lim[0] <= 0:
            raise ValueError(f"tube.velocity_mps={self.tube.velocity_mps!r} leaves no velocity "
                             f"for the reference (vmax_state_mps={self.reduced_order.vmax_state_mps!r})")
        if lim[1] <= 0:
            raise ValueError("the tracking tube uses the whole tilt budget: tilt_max_rad "
                             f"{self.tracker.tilt_max_rad!r} <= kp*e_p + kv*e_v; no acceleration left")

    def _derived(self) -> tuple[float, float, float]:
        t, k = self.tube, self.tracker
        vmax = self.reduced_order.vmax_state_mps - t.velocity_mps
        # max over the tube box of |K_fb e| = kp e_p + kv e_v; what is left bounds K_ff u_d.
        amax = (k.tilt_max_rad - k.kp_rad_per_m * t.position_m
                - k.kv_rad_per_mps * t.velocity_mps) / k.kff_rad_per_mps2
        margin = self.body.radius_m + t.position_m
        return vmax, amax, margin

    def reference_limits(self) -> ReferenceLimits:
        """Theorem 1's tightened bounds on the reference (see module docstring)."""
        vmax, amax, margin = self._derived()
        return ReferenceLimits(vmax_mps=vmax, amax_mps2=amax, margin_m=margin,
                               tube_position_m=self.tube.position_m)


def load_robot(path: str | Path | None = None, overrides: tuple[str, ...] = ()) -> RobotConfig:
    """Load a robot config (default ``configs/robots/archer.yaml``) strictly.

    Raises:
        polyhop.config.ConfigError: unknown key, bad type or value (names file and key).
    """
    if path is None:
        path = CONFIG_DIR / "robots" / "archer.yaml"
    return load_config(RobotConfig, path, overrides=overrides)
