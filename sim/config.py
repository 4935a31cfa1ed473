"""``sim:`` section of the robot config: the physical numbers of the MuJoCo stand-in.

Masses and inertias are ARCHER's public numbers. Geometry shared with the
controller (wheel centres, leg length, spring) is in ``wheels:`` and ``leg:``; the torso collision
cylinder is ``body:``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["SimConfig"]


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    timestep_s: float = 0.001  # MuJoCo integration step
    torso_mass_kg: float = 4.55  # torso (frame, electronics, motors)
    # principal inertia about the torso centre, torso frame
    torso_inertia_kgm2: tuple[float, float, float] = (0.04131, 0.04093, 0.02210)
    wheel_mass_kg: float = 0.32  # each flywheel
    wheel_spin_inertia_kgm2: float = 0.00111  # about the spin axis
    wheel_transverse_inertia_kgm2: float = 0.00056  # about the two other axes
    wheel_radius_m: float = 0.045  # wheel discs (they collide with obstacles; the margin covers them)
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
        for name in ("timestep_s", "torso_mass_kg", "wheel_mass_kg", "wheel_spin_inertia_kgm2",
                     "wheel_transverse_inertia_kgm2", "wheel_radius_m", "foot_mass_kg",
                     "initial_height_m", "obstacle_height_m", "camera_fovy_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        for name in ("leg_damping_ns_per_m", "friction", "foot_touch_threshold_n"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v!r}")
        if len(self.torso_inertia_kgm2) != 3 or min(self.torso_inertia_kgm2) <= 0:
            raise ValueError(f"torso_inertia_kgm2 must be 3 positive numbers, "
                             f"got {self.torso_inertia_kgm2!r}")
        if self.camera_width_px < 16 or self.camera_height_px < 16:
            raise ValueError(f"camera size too small: {self.camera_width_px}x"
                             f"{self.camera_height_px}")
        if not self.camera_fovy_deg < 170:
            raise ValueError(f"camera_fovy_deg must be < 170, got {self.camera_fovy_deg!r}")
