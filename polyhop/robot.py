"""Robot configuration: reduced-order limits, tracking tube, tracker gains, body size.

The planner never reads raw gains; it asks :meth:`RobotConfig.reference_limits` for the bounds
that every planned reference must satisfy so that, tracked by ``k = K_fb e + K_ff u_d`` with any
error ``e`` in the tube ``E``, the robot stays inside its state box and its input bound
(paper Theorem 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from polyhop.config import load_config
from polyhop.hardware import (
    AttitudeConfig,
    ControlConfig,
    HopConfig,
    LegConfig,
    SimConfig,
    WheelsConfig,
)
from polyhop.resources import config_dir

__all__ = [
    "ReducedOrderConfig",
    "TubeConfig",
    "TrackerConfig",
    "BodyConfig",
    "RobotConfig",
    "ReferenceLimits",
    "MpcConfig",
    "load_robot",
    "CONFIG_DIR",
]

#: The shipped ``configs/`` folder (package data ``polyhop.configs``; :mod:`polyhop.resources`).
CONFIG_DIR = config_dir()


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
            raise ValueError(
                f"relative_degree: only 2 (double integrator) is supported by the "
                f"planner, got {self.relative_degree!r}"
            )


@dataclass(frozen=True, kw_only=True)
class TubeConfig:
    position_m: float = 0.05  # tracking-error half-width in position, per axis
    velocity_mps: float = 0.2  # tracking-error half-width in velocity, per axis
    # largest torso tilt from vertical while tracking references within the limits (like the
    # position and velocity half-widths, a measured invariant: `polyhop sim characterize`): it
    # bounds where the leg and foot are, which the margin must cover
    tilt_rad: float = 0.3

    def __post_init__(self) -> None:
        _non_negative("position_m", self.position_m)
        _non_negative("velocity_mps", self.velocity_mps)
        if not 0.0 <= self.tilt_rad < math.pi / 2:
            raise ValueError(f"tilt_rad must be in [0, pi/2), got {self.tilt_rad!r}")


@dataclass(frozen=True, kw_only=True)
class TrackerConfig:
    kp_rad_per_m: float = 0.2  # K_fb on position error
    kv_rad_per_mps: float = 0.4  # K_fb on velocity error
    kff_rad_per_mps2: float = 0.1  # K_ff on reference acceleration
    tilt_max_rad: float = 0.4  # full-order input bound U (commanded tilt)
    # Neutral-point lean-back per m/s of reference velocity: the stance sweep of a rigid leg
    # pushes forward at speed; feed-forward on v_d, so it uses kvff * vmax of the tilt budget.
    kvff_rad_per_mps: float = 0.0
    preview_s: float = 0.0  # u_d is read this far ahead: a lean acts only at the next stance
    ff_window_s: float = 0.0  # and averaged over this window (one hop sees the mean of u_d)

    def __post_init__(self) -> None:
        _non_negative("kp_rad_per_m", self.kp_rad_per_m)
        _non_negative("kv_rad_per_mps", self.kv_rad_per_mps)
        _non_negative("kvff_rad_per_mps", self.kvff_rad_per_mps)
        _non_negative("preview_s", self.preview_s)
        _non_negative("ff_window_s", self.ff_window_s)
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
class MpcConfig:
    """The refinement MPC (paper §III-D, :mod:`polyhop.planning.mpc`): horizon, weights, solver.

    Weights multiply squared SI quantities (metres, m/s, m/s²); the path-length weight dominates
    so the MPC shortens the graph path (paper §V) rather than tracking its timing.
    """

    horizon_steps: int = 50  # N, steps per solve
    dt_s: float = 0.1  # step duration; must divide the graph's segment duration
    tracking_position_weight: float = 1.0  # Q on |p_k - r_k|², 1/m²
    tracking_velocity_weight: float = 0.1  # Q on |v_k - r_k|², s²/m²
    path_length_weight: float = 100.0  # W on |p_{k+1} - p_k|², 1/m² (dominant)
    input_weight: float = 0.01  # R on the step's ∫|u(t)|² dt, s³/m²
    terminal_weight: float = 10.0  # V on |x_N - r_N|² (x_N = r_N is also imposed)
    sqp_iterations: int = 1  # QP solves per MPC step, each re-linearising the separating lines
    max_iter: int = 25  # OSQP iterations per solve, run in chunks of 25 while still needed
    time_limit_s: float = 0.0  # OSQP wall-clock limit per chunk; 0: none
    eps_abs: float = 1e-4  # OSQP absolute tolerance (the QP is posed in deviations)
    eps_rel: float = 1e-3  # OSQP relative tolerance
    # OSQP's initial ADMM step size. Larger: primal feasibility sooner, so fewer iterates the
    # 25-iteration budget leaves outside the constraints (warm-start fallbacks), at some cost
    # in shortening (docs/benchmarks.md: 0.1 -> 0.3 cut fallbacks 4x for +0.25 % length).
    rho: float = 0.3
    max_lines_per_step: int = 6  # K, separating-line slots per step (fixed QP structures)
    near_m: float = 0.3  # trust-box growth per solve; every obstacle within it gets a line
    refine_stride_steps: int = 10  # whole-plan refinement: steps kept per receding solve
    refine_max_iter: int = 500  # whole-plan refinement (offline): OSQP iterations per solve
    refine_sqp_iterations: int = 2  # whole-plan refinement: QP solves per receding solve
    # x_0 of each solve: "nominal" pins it to the warm start's (the tracker keeps the robot in
    # its tube); "measured" frees it in the box Π(x) ⊕ E around the measured state (paper eq.
    # MPC_ic), as far as the step being tracked now stays feasible (polyhop.planning.receding)
    initial_constraint: str = "nominal"

    def __post_init__(self) -> None:
        if self.initial_constraint not in ("nominal", "measured"):
            raise ValueError(
                f"initial_constraint must be 'nominal' or 'measured', got "
                f"{self.initial_constraint!r}"
            )
        for name in (
            "horizon_steps",
            "sqp_iterations",
            "max_iter",
            "max_lines_per_step",
            "refine_stride_steps",
            "refine_max_iter",
            "refine_sqp_iterations",
        ):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        _positive("dt_s", self.dt_s)
        for name in (
            "tracking_position_weight",
            "tracking_velocity_weight",
            "path_length_weight",
            "input_weight",
            "terminal_weight",
            "time_limit_s",
            "near_m",
        ):
            _non_negative(name, getattr(self, name))
        _positive("eps_abs", self.eps_abs)
        _non_negative("eps_rel", self.eps_rel)
        _positive("rho", self.rho)


@dataclass(frozen=True, kw_only=True)
class ReferenceLimits:
    """Bounds on the *reference* curve, the ones the plan contract checks (README, "Scenario file")."""

    vmax_mps: float  # |v_i(t)| <= vmax on each axis
    amax_mps2: float  # |a_i(t)| <= amax on each axis
    margin_m: float  # total inflation of obstacles (body cover + position tube)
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
    mpc: MpcConfig = field(default_factory=MpcConfig)  # refinement MPC (polyhop.planning.mpc)
    # Hardware and 1 kHz controller sections (polyhop.hardware).
    wheels: WheelsConfig = field(default_factory=WheelsConfig)  # reaction wheels and limits
    leg: LegConfig = field(default_factory=LegConfig)  # spring leg geometry and limits
    attitude: AttitudeConfig = field(default_factory=AttitudeConfig)  # wheel attitude PD
    hop: HopConfig = field(default_factory=HopConfig)  # leg (hop height) controller
    control: ControlConfig = field(default_factory=ControlConfig)  # loop rate
    sim: SimConfig = field(default_factory=SimConfig)  # MuJoCo stand-in's physical numbers

    def __post_init__(self) -> None:
        lim = self._derived()
        if lim[0] <= 0:
            raise ValueError(
                f"tube.velocity_mps={self.tube.velocity_mps!r} leaves no velocity "
                f"for the reference (vmax_state_mps={self.reduced_order.vmax_state_mps!r})"
            )
        if lim[1] <= 0:
            raise ValueError(
                "the tracking tube uses the whole tilt budget: tilt_max_rad "
                f"{self.tracker.tilt_max_rad!r} <= kp*e_p + kv*e_v + kvff*vmax; "
                "no acceleration left"
            )

    def _derived(self) -> tuple[float, float, float]:
        t, k = self.tube, self.tracker
        vmax = self.reduced_order.vmax_state_mps - t.velocity_mps
        # max over the tube box of |K_fb e| = kp e_p + kv e_v, and the velocity feed-forward
        # kvff |v_d| <= kvff vmax; what is left bounds K_ff u_d.
        amax = (
            k.tilt_max_rad
            - k.kp_rad_per_m * t.position_m
            - k.kv_rad_per_mps * t.velocity_mps
            - k.kvff_rad_per_mps * vmax
        ) / k.kff_rad_per_mps2
        margin = self.body_cover_m() + t.position_m
        return vmax, amax, margin

    def body_cover_m(self) -> float:
        """Half-width of the axis-aligned square around the centre of mass that holds the whole
        body at any tilt within the tube and any heading (metres).

        The body, in its own frame: the torso cylinder, the three reaction-wheel discs (radius
        ``sim.wheel_radius_m``, each in the plane normal to its centre vector), the leg down to
        the foot sphere ``leg.length_m`` below the torso centre. Tilted by up to
        ``tube.tilt_rad`` about any horizontal axis and turned to any heading, the farthest
        horizontal reach of any of them is the cover (with a free heading the reach along an
        axis is the reach in the plane). Computed on a fine grid of tilts and rim points.
        """
        return _body_cover(self)

    def reference_limits(self) -> ReferenceLimits:
        """Theorem 1's tightened bounds on the reference (see module docstring)."""
        vmax, amax, margin = self._derived()
        return ReferenceLimits(
            vmax_mps=vmax, amax_mps2=amax, margin_m=margin, tube_position_m=self.tube.position_m
        )


def _rim(centre: np.ndarray, normal: np.ndarray, radius: float, n: int = 72) -> np.ndarray:
    """``(n, 3)`` points of the circle of ``radius`` about ``centre`` normal to ``normal``."""
    a = normal / np.linalg.norm(normal)
    u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(a, u)
    phi = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    return centre + radius * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * w)


def _body_cover(robot: "RobotConfig") -> float:
    b, leg = robot.body, robot.leg
    pts = [
        _rim(np.array([0.0, 0.0, z]), np.array([0.0, 0.0, 1.0]), b.radius_m)
        for z in (-b.height_m / 2, b.height_m / 2)
    ]
    pts += [
        _rim(np.asarray(c, float), np.asarray(c, float), robot.sim.wheel_radius_m)
        for c in robot.wheels.centres_m
    ]
    body = np.concatenate(pts)  # (P, 3) body frame; the foot is handled with its radius
    foot = np.array([0.0, 0.0, -leg.length_m])
    best = 0.0
    for th in np.linspace(0.0, robot.tube.tilt_rad, 6):
        for psi in np.linspace(0.0, 2.0 * np.pi, 48, endpoint=False):
            k = np.array([np.cos(psi), np.sin(psi), 0.0])  # tilt axis, horizontal
            kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
            rot = np.eye(3) + np.sin(th) * kx + (1.0 - np.cos(th)) * kx @ kx  # Rodrigues
            reach = np.hypot(*(body @ rot.T)[:, :2].T).max()
            f = rot @ foot
            best = max(best, reach, float(np.hypot(f[0], f[1])) + leg.foot_radius_m)
    return float(best)


def load_robot(path: str | Path | None = None, overrides: tuple[str, ...] = ()) -> RobotConfig:
    """Load a robot config (default ``configs/robots/archer.yaml``) strictly.

    Raises:
        polyhop.config.ConfigError: unknown key, bad type or value (names file and key).
    """
    if path is None:
        path = CONFIG_DIR / "robots" / "archer.yaml"
    return load_config(RobotConfig, path, overrides=overrides)
