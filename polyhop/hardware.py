"""The robot's hardware and loop sections of :class:`polyhop.robot.RobotConfig`: value types only.

``wheels:``, ``leg:``, ``attitude:``, ``hop:`` and ``control:`` are what the 1 kHz controller
reads (the wheel and leg limits are shared with the robot side, which enforces them again);
``sim:`` holds the MuJoCo stand-in's physical numbers (ARCHER's public masses and inertias; the
geometry shared with the controller is in ``wheels:`` and ``leg:``, the torso cylinder in
``body:``). The Raibert-style tracker gains stay in ``tracker:`` (:mod:`polyhop.robot`) because
the planner derives its reference limits from them.

They live in the core layer, beside :mod:`polyhop.robot`, because the robot file is one document
and every layer reads it; this module imports nothing of polyhop.

Frames: the torso (body) frame has z along the leg, pointing from the foot to the torso; world z
is up. Quaternions are scalar-first ``quat_wxyz`` like MuJoCo.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["WheelsConfig", "LegConfig", "AttitudeConfig", "HopConfig", "ControlConfig", "SimConfig"]

Vec3 = tuple[float, float, float]


def _check(name: str, ok: bool, value: object) -> None:
    if not ok:
        raise ValueError(f"{name}: invalid value {value!r}")


def _finite_vec(name: str, v: tuple[float, ...], n: int, positive: bool = False) -> None:
    _check(name, len(v) == n and all(math.isfinite(x) and (x > 0 or not positive) for x in v), v)


@dataclass(frozen=True, kw_only=True)
class WheelsConfig:
    # Wheel centres in the torso frame (m); each spin axis points from the torso centre along it.
    centres_m: tuple[Vec3, Vec3, Vec3] = (
        (0.0776, 0.0, 0.0547),
        (-0.0388, 0.0672, 0.0548),
        (-0.0388, -0.0672, 0.0548),
    )
    torque_max_nm: float = 2.1  # |motor torque| per wheel (sim value; ARCHER hardware 1.5)
    speed_max_radps: float = 600.0  # no torque that would spin a wheel faster than this

    def __post_init__(self) -> None:
        _check("centres_m", len(self.centres_m) == 3, self.centres_m)
        for i, c in enumerate(self.centres_m):
            _finite_vec(f"centres_m[{i}]", c, 3)
            _check(f"centres_m[{i}]", math.hypot(*c) > 1e-6, c)
        _check("torque_max_nm", self.torque_max_nm > 0, self.torque_max_nm)
        _check("speed_max_radps", self.speed_max_radps > 0, self.speed_max_radps)


@dataclass(frozen=True, kw_only=True)
class LegConfig:
    length_m: float = 0.36  # torso centre to foot centre with the leg fully extended
    foot_radius_m: float = 0.02  # foot sphere radius
    stroke_m: float = 0.10  # prismatic "knee" travel; compression 0 (extended) .. stroke
    spring_n_per_m: float = 11732.0  # leg spring stiffness, rest at full extension
    force_max_n: float = 400.0  # |foot motor force| (positive compresses the spring)

    def __post_init__(self) -> None:
        for name in ("length_m", "foot_radius_m", "stroke_m", "spring_n_per_m", "force_max_n"):
            _check(name, getattr(self, name) > 0, getattr(self, name))


@dataclass(frozen=True, kw_only=True)
class AttitudeConfig:
    # Body-frame PD on log(q_d^-1 q): torque = -kp * err - kd * (omega - 0), roll/pitch/yaw.
    kp_nm_per_rad: Vec3 = (60.0, 60.0, 20.0)  # proportional gain per body axis
    kd_nms_per_rad: Vec3 = (4.0, 4.0, 2.0)  # rate gain per body axis
    yaw_d_rad: float = 0.0  # desired heading (world z rotation)
    active_in_stance: bool = False  # paper: attitude PD off in stance
    # In stance the foot pins the torso to the ground, so wheel torque there mostly goes into
    # the ground: the wheels bleed the momentum they absorbed in flight (0 disables).
    stance_wheel_damping_nms_per_rad: float = 0.1  # stance torque = -this * wheel speed

    def __post_init__(self) -> None:
        _finite_vec("kp_nm_per_rad", self.kp_nm_per_rad, 3)
        _finite_vec("kd_nms_per_rad", self.kd_nms_per_rad, 3)
        _check("kp_nm_per_rad", min(self.kp_nm_per_rad) >= 0, self.kp_nm_per_rad)
        _check("kd_nms_per_rad", min(self.kd_nms_per_rad) >= 0, self.kd_nms_per_rad)
        _check("yaw_d_rad", math.isfinite(self.yaw_d_rad), self.yaw_d_rad)
        _check(
            "stance_wheel_damping_nms_per_rad",
            self.stance_wheel_damping_nms_per_rad >= 0,
            self.stance_wheel_damping_nms_per_rad,
        )


@dataclass(frozen=True, kw_only=True)
class HopConfig:
    apex_target_m: float = 0.45  # desired torso height at the top of each hop
    preload_m: float = 0.012  # initial spring compression held in flight, released at touchdown
    preload_min_m: float = 0.0  # lower clip of the adapted preload
    preload_max_m: float = 0.04  # upper clip of the adapted preload
    apex_gain: float = 0.05  # preload change per metre of apex error, once per hop
    retract_s: float = 0.05  # time to ramp the compression set point after liftoff
    foot_kp_n_per_m: float = 4000.0  # flight PD on compression (plus spring feed-forward)
    foot_kd_ns_per_m: float = 60.0  # flight PD damping
    touchdown_excess_m: float = 0.002  # compression above the set point that means ground
    touchdown_rate_mps: float = 0.2  # and compression rate above this
    liftoff_compression_m: float = 0.0015  # compression below this (in stance) means airborne
    min_flight_s: float = 0.05  # debounce: earliest touchdown after liftoff
    min_stance_s: float = 0.02  # debounce: earliest liftoff after touchdown

    def __post_init__(self) -> None:
        for name in (
            "apex_target_m",
            "retract_s",
            "foot_kp_n_per_m",
            "touchdown_rate_mps",
            "liftoff_compression_m",
            "touchdown_excess_m",
        ):
            _check(name, getattr(self, name) > 0, getattr(self, name))
        for name in (
            "preload_min_m",
            "apex_gain",
            "foot_kd_ns_per_m",
            "min_flight_s",
            "min_stance_s",
        ):
            _check(name, getattr(self, name) >= 0, getattr(self, name))
        _check("preload_max_m", self.preload_max_m >= self.preload_min_m, self.preload_max_m)
        _check(
            "preload_m", self.preload_min_m <= self.preload_m <= self.preload_max_m, self.preload_m
        )


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    rate_hz: float = 1000.0  # control loop rate (state in, command out)
    # Real time: sleep until this long before each tick, then busy-wait (costs CPU, buys
    # jitter: waking from a sleep on a shared VM can take a few hundred microseconds).
    spin_s: float = 0.0004
    # A fall: torso tilt beyond fall_tilt_rad (far past the tracker's tilt clip: the attitude
    # loop cannot bring it back) or the torso centre below fall_height_m (lower than any stance
    # reaches: leg length - stroke + foot radius). The controller then commands the safe mode,
    # says "fallen", and never again "ok" (latched until the process restarts).
    fall_tilt_rad: float = 0.8
    fall_height_m: float = 0.15

    def __post_init__(self) -> None:
        _check("rate_hz", math.isfinite(self.rate_hz) and self.rate_hz > 0, self.rate_hz)
        _check("spin_s", 0.0 <= self.spin_s < 1.0 / self.rate_hz, self.spin_s)
        _check("fall_tilt_rad", 0.0 < self.fall_tilt_rad < math.pi, self.fall_tilt_rad)
        _check("fall_height_m", math.isfinite(self.fall_height_m), self.fall_height_m)


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    timestep_s: float = 0.001  # MuJoCo integration step
    torso_mass_kg: float = 4.55  # torso (frame, electronics, motors)
    # principal inertia about the torso centre, torso frame
    torso_inertia_kgm2: tuple[float, float, float] = (0.04131, 0.04093, 0.02210)
    wheel_mass_kg: float = 0.32  # each flywheel
    wheel_spin_inertia_kgm2: float = 0.00111  # about the spin axis
    wheel_transverse_inertia_kgm2: float = 0.00056  # about the two other axes
    wheel_radius_m: float = (
        0.045  # wheel discs (they collide with obstacles; the margin covers them)
    )
    foot_mass_kg: float = 0.4  # foot and lower leg
    leg_damping_ns_per_m: float = 2.0  # passive damping of the prismatic knee
    friction: float = 1.0  # sliding friction coefficient, foot/floor and robot/obstacle
    foot_touch_threshold_n: float = 1.0  # the foot switch reports contact above this force
    initial_height_m: float = 0.45  # torso height at reset (the robot is dropped from rest)
    obstacle_height_m: float = 0.3  # height of the prisms built from the scenario polygons
    camera_width_px: int = 640  # overhead camera image
    camera_height_px: int = 480
    camera_fovy_deg: float = 45.0  # vertical field of view; height chosen to see the workspace

    def __post_init__(self) -> None:
        for name in (
            "timestep_s",
            "torso_mass_kg",
            "wheel_mass_kg",
            "wheel_spin_inertia_kgm2",
            "wheel_transverse_inertia_kgm2",
            "wheel_radius_m",
            "foot_mass_kg",
            "initial_height_m",
            "obstacle_height_m",
            "camera_fovy_deg",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("leg_damping_ns_per_m", "friction", "foot_touch_threshold_n"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if len(self.torso_inertia_kgm2) != 3 or min(self.torso_inertia_kgm2) <= 0:
            raise ValueError(
                f"torso_inertia_kgm2 must be 3 positive numbers, got {self.torso_inertia_kgm2!r}"
            )
        if self.camera_width_px < 16 or self.camera_height_px < 16:
            raise ValueError(
                f"camera size too small: {self.camera_width_px}x{self.camera_height_px}"
            )
        if not self.camera_fovy_deg < 170:
            raise ValueError(f"camera_fovy_deg must be < 170, got {self.camera_fovy_deg!r}")
