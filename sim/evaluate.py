"""Numbers about a recorded run: tracking errors, hop statistics, clearance to obstacles.

All inputs are :class:`polyhop.control.session.RunLog` arrays (world frame, metres, seconds).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["tracking_errors", "hop_stats", "polygon_distance", "min_clearance", "tilt_series"]


def tracking_errors(log: dict[str, np.ndarray], t_from_s: float = -math.inf) -> dict:
    """Position/velocity error of the torso against the reference (planar).

    Args:
        log: Run arrays (``t``, ``torso_pos``, ``torso_vel``, ``ref_pos``, ``ref_vel``).
        t_from_s: Ignore ticks before this session time.

    Returns:
        ``max_abs_pos_m`` / ``max_abs_vel_mps``: per-axis max ``[x, y]`` (the tube is a box);
        ``max_pos_m`` / ``max_vel_mps``: max Euclidean norm; ``rms_pos_m`` / ``rms_vel_mps``.
    """
    sel = (log["t"] >= t_from_s) & np.all(np.isfinite(log["torso_pos"]), axis=1)
    ep = log["torso_pos"][sel, :2] - log["ref_pos"][sel]
    ev = log["torso_vel"][sel, :2] - log["ref_vel"][sel]
    if ep.shape[0] == 0:
        nan2 = [math.nan, math.nan]
        return {
            "max_abs_pos_m": nan2,
            "max_abs_vel_mps": nan2,
            "max_pos_m": math.nan,
            "max_vel_mps": math.nan,
            "rms_pos_m": math.nan,
            "rms_vel_mps": math.nan,
        }
    np_, nv = np.hypot(ep[:, 0], ep[:, 1]), np.hypot(ev[:, 0], ev[:, 1])
    return {
        "max_abs_pos_m": np.abs(ep).max(axis=0).tolist(),
        "max_abs_vel_mps": np.abs(ev).max(axis=0).tolist(),
        "max_pos_m": float(np_.max()),
        "max_vel_mps": float(nv.max()),
        "rms_pos_m": float(np.sqrt(np.mean(np_**2))),
        "rms_vel_mps": float(np.sqrt(np.mean(nv**2))),
    }


def tilt_series(quat: np.ndarray) -> np.ndarray:
    """``(N,)`` tilt from vertical (rad) of ``(N, 4)`` wxyz quaternions (NaN rows stay NaN)."""
    q = np.asarray(quat, dtype=float)
    cz = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
    return np.arccos(np.clip(cz, -1.0, 1.0))


def hop_stats(log: dict[str, np.ndarray], t_from_s: float = 0.0) -> dict:
    """Hop period, stance time and apex height from the detected phase.

    Returns:
        ``hops``, ``period_s`` (median touchdown-to-touchdown), ``stance_s`` (median),
        ``apex_m`` (median max torso z per flight), ``apex_min_m``/``apex_max_m``,
        ``min_height_m`` (lowest torso z), ``max_tilt_rad``, ``max_wheel_speed_radps``.
    """
    t, ph, z = log["t"], log["phase"].astype(int), log["torso_pos"][:, 2]
    sel = t >= t_from_s
    td = np.flatnonzero((ph[1:] == 1) & (ph[:-1] == 0)) + 1
    lo = np.flatnonzero((ph[1:] == 0) & (ph[:-1] == 1)) + 1
    td, lo = td[t[td] >= t_from_s], lo[t[lo] >= t_from_s]
    periods = np.diff(t[td])
    stance = [t[lo[lo > a][0]] - t[a] for a in td if np.any(lo > a)]
    apex = []
    for a in lo:  # flights: liftoff to the next touchdown
        nxt = td[td > a]
        if nxt.size:
            apex.append(float(np.nanmax(z[a : nxt[0]])))
    tilt = tilt_series(log["quat"][sel])
    med = lambda v: float(np.median(v)) if len(v) else math.nan
    return {
        "hops": int(td.size),
        "period_s": med(periods),
        "stance_s": med(stance),
        "apex_m": med(apex),
        "apex_min_m": float(min(apex)) if apex else math.nan,
        "apex_max_m": float(max(apex)) if apex else math.nan,
        "min_height_m": float(np.nanmin(z[sel])) if sel.any() else math.nan,
        "max_tilt_rad": float(np.nanmax(tilt)) if tilt.size else math.nan,
        "max_wheel_speed_radps": float(np.nanmax(np.abs(log["wheel_speed"][sel])))
        if sel.any()
        else math.nan,
    }


def polygon_distance(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Signed distance (m) from points to a convex polygon: > 0 outside, < 0 inside.

    Args:
        points: ``(N, 2)`` float64, m, world frame.
        polygon: ``(k, 2)`` float64 convex polygon, either orientation.

    Returns:
        ``(N,)`` float64.
    """
    p = np.asarray(points, dtype=float)
    v = np.asarray(polygon, dtype=float)
    a, b = v, np.roll(v, -1, axis=0)
    ab = b - a  # (k, 2)
    ap = p[:, None, :] - a[None, :, :]  # (N, k, 2)
    s = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
    closest = a[None] + s[..., None] * ab[None]
    d = np.hypot(*(p[:, None, :] - closest).transpose(2, 0, 1)).min(axis=1)
    cross = ab[None, :, 0] * ap[..., 1] - ab[None, :, 1] * ap[..., 0]
    inside = np.all(cross >= 0, axis=1) | np.all(cross <= 0, axis=1)
    return np.where(inside, -d, d)


def min_clearance(
    points: np.ndarray, polygons: Sequence[np.ndarray], body_radius_m: float
) -> tuple[float, float]:
    """Smallest centre-to-obstacle distance over all points and polygons, and that minus the
    body radius (the clearance of the robot's disc). ``(inf, inf)`` with no obstacles."""
    pts = np.asarray(points, dtype=float)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if not len(polygons) or not len(pts):
        return math.inf, math.inf
    d = min(float(polygon_distance(pts, poly).min()) for poly in polygons)
    return d, d - body_radius_m
