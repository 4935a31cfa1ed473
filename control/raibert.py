"""Raibert-style tracker (paper §IV): desired attitude from the reduced-order reference.

``k(x, t) = K_fb (Π(x) - x_d(t)) + K_ff u_d(t + τ) - kvff v_d(t)`` gives a desired *lean* per
world axis, clipped to ``±tilt_max_rad`` per axis (the input box U of Theorem 1, which is how
``polyhop.robot`` derives the planner's acceleration limit). With ``Π(x) = (p_x, p_y, v_x, v_y)``
of the torso, ``K_fb = -[kp I, kv I]`` and ``K_ff = kff I`` (``kff ≈ 1/g``: a lean ``θ`` gives a
mean horizontal acceleration ``g tan θ`` over a hop cycle).

Two additions to the paper's form, both feed-forward on the reference and so inside the tilt
budget the planner accounts for: ``τ = preview_s`` reads the acceleration a little ahead,
because a lean commanded in flight only acts at the next stance; ``kvff`` is Raibert's
neutral-point correction: at speed ``v`` a rigid leg sweeping through stance pushes forward,
so the torso must lean back by about ``v T_stance / (2 L)`` to cruise.

A lean ``(l_x, l_y)`` means the torso z axis tips towards world ``+x`` by ``l_x`` and towards
``+y`` by ``l_y``; the leg then points the other way, so the stance thrust accelerates the
robot along the lean. As a rotation: ``l_x`` about world ``+y``, ``l_y`` about world ``-x``;
``q_d = exp((-l_y, l_x, 0)) ⊗ yaw(yaw_d)`` (world-frame tilt applied after the heading).
"""

from __future__ import annotations

import numpy as np

from polyhop.control.attitude import qexp, qmul, quat_from_yaw
from polyhop.control.reference import RefSample
from polyhop.robot import TrackerConfig

__all__ = ["RaibertTracker"]


class RaibertTracker:
    """Desired lean and orientation from the torso state and the reference.

    Args:
        config: ``tracker:`` gains and the tilt clip.
        yaw_d_rad: Desired heading about world z.
    """

    def __init__(self, config: TrackerConfig, yaw_d_rad: float = 0.0) -> None:
        self.config = config
        self._kp = config.kp_rad_per_m
        self._kv = config.kv_rad_per_mps
        self._kff = config.kff_rad_per_mps2
        self._kvff = config.kvff_rad_per_mps
        self._clip = config.tilt_max_rad
        self._q_yaw = quat_from_yaw(yaw_d_rad)
        self._q_yaw_t = tuple(self._q_yaw.tolist())

    @property
    def preview_s(self) -> float:
        return self.config.preview_s

    def lean(
        self, pos_xy: np.ndarray, vel_xy: np.ndarray, ref: RefSample, acc_ff_mps2: np.ndarray
    ) -> tuple[np.ndarray, bool]:
        """Desired lean ``(2,)`` (rad, world x/y) and whether it was clipped.

        Args:
            pos_xy: ``(2,)`` torso position, m, world frame (``Π(x)`` position part).
            vel_xy: ``(2,)`` torso velocity, m/s, world frame.
            ref: ``x_d(t)`` (its position and velocity are used).
            acc_ff_mps2: ``(2,)`` ``u_d(t + preview_s)``, m/s², world frame.
        """
        raw = (
            -self._kp * (pos_xy - ref.pos_m)
            - self._kv * (vel_xy - ref.vel_mps)
            + self._kff * acc_ff_mps2
            - self._kvff * ref.vel_mps
        )
        c = self._clip
        x, y = raw.tolist()
        if -c <= x <= c and -c <= y <= c:
            return raw, False
        return np.array([min(max(x, -c), c), min(max(y, -c), c)]), True

    def desired_quat(self, lean: np.ndarray) -> np.ndarray:
        """``(4,)`` wxyz desired orientation for a lean ``(2,)`` rad (see module docstring)."""
        lx, ly = lean.tolist()
        return np.array(qmul(qexp(-ly, lx, 0.0), self._q_yaw_t))
