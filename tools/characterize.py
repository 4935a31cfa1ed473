"""Measure the tracking tube of our controller on our MuJoCo robot (Definition 1 / Theorem 1).

Theorem 1 assumes a tracking invariant: tracked by the controller, the error ``Π(x) - x_d``
stays in the set ``E`` for every reference within the reduced-order limits. ``polyhop.robot``
takes ``E`` as a box (``tube.position_m``, ``tube.velocity_mps`` per axis) and derives the
limits from it. This module runs a suite of references *at* those limits (full speed, full
acceleration, each axis and both at once, reversals, slaloms, stop-and-go, hovering) in
lockstep simulation and reports the largest per-axis errors seen: the empirical tube. The
configured tube should contain it (``tests/sim/test_hop_and_track.py`` checks that).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from polyhop.control.link import MujocoLinkConfig, make_link
from polyhop.control.reference import HoldReference, ReferenceSignal, TrajectoryReference
from polyhop.control.session import ControlSession
from polyhop.planning.trajectory import BezierTrajectory, states_to_control_points
from polyhop.progress import progress
from polyhop.robot import ReferenceLimits, RobotConfig
from polyhop.sim.evaluate import hop_stats, tracking_errors

__all__ = [
    "chain_from_accelerations",
    "reference_suite",
    "random_pieces",
    "retimed_plans",
    "characterize",
    "CaseResult",
]

log = logging.getLogger(__name__)


def chain_from_accelerations(
    x0: Sequence[float], pieces: Sequence[tuple[float, tuple[float, float]]]
) -> BezierTrajectory:
    """A C¹ Bézier chain of constant-acceleration pieces (each exactly a cubic segment).

    Args:
        x0: Start state ``(x, y, vx, vy)``, m and m/s, world frame.
        pieces: ``(duration_s, (ax, ay))`` per segment, m/s².

    Returns:
        The chain, one segment per piece.
    """
    x = np.asarray(x0, dtype=float)
    cps, durs = [], []
    for dur, acc in pieces:
        a = np.asarray(acc, dtype=float)
        p, v = x[:2], x[2:]
        x1 = np.r_[p + v * dur + 0.5 * a * dur * dur, v + a * dur]
        cps.append(states_to_control_points(x, x1, dur))
        durs.append(dur)
        x = x1
    return BezierTrajectory(np.array(cps), np.array(durs))


def reference_suite(
    limits: ReferenceLimits, cruise_s: float = 3.0, n_random: int = 2, random_s: float = 8.0
) -> list[tuple[str, BezierTrajectory | None]]:
    """References at the limits ``vmax``, ``amax`` (per axis, as the planner allows them):
    hold, full-speed lines along x, y and both diagonals (``cruise_s`` at full speed), a
    velocity reversal, a slalom (bang-bang ``amax`` across), stop-and-go rest-to-rest steps,
    ``n_random`` seeded random ones, and two re-timed plans (:func:`retimed_plans`). ``None``
    stands for hopping in place.
    """
    v, a = limits.vmax_mps, limits.amax_mps2
    ta = v / a
    z = (0.0, 0.0)
    origin = (0.0, 0.0, 0.0, 0.0)
    cases: list[tuple[str, BezierTrajectory | None]] = [("hold", None)]
    for name, d in (
        ("line_x", (1, 0)),
        ("line_y", (0, 1)),
        ("diagonal", (1, 1)),
        ("diagonal_back", (-1, -1)),
    ):
        acc = (a * d[0], a * d[1])
        dec = (-acc[0], -acc[1])
        cases.append(
            (name, chain_from_accelerations(origin, [(ta, acc), (cruise_s, z), (ta, dec)]))
        )
    cases.append(
        (
            "reversal_x",
            chain_from_accelerations(
                origin, [(ta, (a, 0)), (1.0, z), (2 * ta, (-a, 0)), (1.0, z), (ta, (a, 0))]
            ),
        )
    )
    weave = [(ta, (0, a)), (ta, (0, -a)), (ta, (0, -a)), (ta, (0, a))] * 2
    cases.append(
        ("slalom", chain_from_accelerations(origin, [(ta, (a, 0)), *weave, (ta, (-a, 0))]))
    )
    stop_go = [(ta, (a, 0)), (ta, (-a, 0)), (0.4, z), (ta, (0, a)), (ta, (0, -a)), (0.4, z)] * 2
    cases.append(("stop_and_go", chain_from_accelerations(origin, stop_go)))
    for seed in range(n_random):
        cases.append(
            (
                f"random_{seed}",
                chain_from_accelerations(origin, random_pieces(limits, seed, random_s)),
            )
        )
    cases.extend(retimed_plans(limits))
    return cases


def retimed_plans(limits: ReferenceLimits, seed: int = 0) -> list[tuple[str, BezierTrajectory]]:
    """What the stack drives (the planner's re-timed plans, objective ``weighted``) through a
    seeded 4 m forest at ``limits``: corner to corner (``retimed_forest``), and the same plan
    left at full speed halfway for a new goal behind the robot (``retimed_reversal``, the
    stack's worst case: a replan from the moving reference). Shifted to start at the origin
    (the suite's hold point); the obstacles only shape the plans, the sim has none."""
    from polyhop.config import load_config
    from polyhop.planning.generators import forest
    from polyhop.planning.obstacles import ObstacleSet
    from polyhop.planning.planner import Planner, PlannerConfig
    from polyhop.robot import CONFIG_DIR

    sc = forest(12, seed=seed, size_m=4.0, clearance_m=0.5)
    cfg = load_config(
        PlannerConfig, CONFIG_DIR / "planner" / "default.yaml", overrides=["objective=weighted"]
    )
    planner = Planner(sc.workspace, limits, cfg)
    obs = ObstacleSet.from_polygons(list(sc.obstacles), limits.margin_m)
    first = planner.plan(sc.start, sc.goal, obs)
    if not (first.ok and first.retime is not None and first.retime.retimed):
        raise RuntimeError(f"characterisation forest: no re-timed plan ({first.message})")
    t = first.trajectory
    assert t is not None  # an ok plan has one
    half = 0.5 * t.duration_s
    cut = int(np.searchsorted(np.cumsum(t.durations_s), half - 1e-9)) + 1  # whole pieces
    head = BezierTrajectory(t.control_points[:cut], t.durations_s[:cut])
    x = np.concatenate([head.evaluate(head.duration_s), head.evaluate(head.duration_s, 1)])
    back = planner.plan(x, sc.start, obs)  # back to where it came from
    if not back.ok or back.trajectory is None:
        raise RuntimeError(f"characterisation forest: no plan back ({back.message})")
    rev = BezierTrajectory(
        np.concatenate([head.control_points, back.trajectory.control_points]),
        np.concatenate([head.durations_s, back.trajectory.durations_s]),
    )
    p0 = np.asarray(sc.start[:2], dtype=float)
    return [
        (name, BezierTrajectory(tr.control_points - p0, tr.durations_s))
        for name, tr in (("retimed_forest", t), ("retimed_reversal", rev))
    ]


def random_pieces(
    limits: ReferenceLimits, seed: int, duration_s: float = 8.0
) -> list[tuple[float, tuple[float, float]]]:
    """Seeded random constant-acceleration pieces (0.2–0.8 s, ``|a_i| <= amax``) that keep
    ``|v_i| <= vmax``, ending at rest."""
    rng = np.random.default_rng(seed)
    v = np.zeros(2)
    t = 0.0
    out = []
    while t < duration_s:
        d = float(rng.uniform(0.2, 0.8))
        acc = rng.uniform(-1.0, 1.0, 2) * limits.amax_mps2
        end = v + acc * d
        over = np.abs(end) > limits.vmax_mps  # the end of a piece is its extreme velocity
        acc[over] = (np.sign(end[over]) * limits.vmax_mps - v[over]) / d
        out.append((d, (float(acc[0]), float(acc[1]))))
        v = v + acc * d
        t += d
    ta = max(float(np.abs(v).max()) / limits.amax_mps2, 0.05)
    out.append((ta, (float(-v[0] / ta), float(-v[1] / ta))))
    return out


@dataclass(frozen=True)
class CaseResult:
    name: str
    duration_s: float
    max_abs_pos_m: tuple[float, float]
    max_abs_vel_mps: tuple[float, float]
    rms_pos_m: float
    rms_vel_mps: float
    max_speed_mps: float  # largest |v_i| of the robot (state box check)
    max_tilt_rad: float
    max_wheel_speed_radps: float
    min_height_m: float


def _run_case(
    robot: RobotConfig, traj: BezierTrajectory | None, lead_s: float, tail_s: float, hold_s: float
) -> tuple[dict, float]:
    link = make_link(MujocoLinkConfig(), robot)
    with link:
        session = ControlSession(robot, link)
        session.controller.reset(0.0, hold_xy=np.zeros(2))
        ref: ReferenceSignal
        if traj is None:
            ref, dur = HoldReference(np.zeros(2)), hold_s
        else:
            ref, dur = (
                TrajectoryReference(traj.starting_at(lead_s)),
                lead_s + traj.duration_s + tail_s,
            )
        res = session.run(ref, dur)
    return res.log.arrays(), dur


def characterize(
    robot: RobotConfig,
    *,
    lead_s: float = 1.0,
    tail_s: float = 1.5,
    hold_s: float = 4.0,
    cases: Sequence[str] | None = None,
) -> dict:
    """Run the suite on ``robot`` at its own reference limits.

    Args:
        robot: Robot config (its tube gives the limits the references use).
        lead_s: Hopping in place before each reference starts.
        tail_s: Time after the reference ends (settling counts too).
        hold_s: Length of the hop-in-place case.
        cases: Subset of case names (default: all).

    Returns:
        ``{"tube": {"position_m", "velocity_mps", "tilt_rad"}, "configured_tube": {...},
        "body_cover_m", "limits": {...}, "cases": [CaseResult as dict, ...],
        "contained": bool}``; the measured tube is the per-axis maximum over all cases and
        times, ``tilt_rad`` the largest torso tilt (the margin's body cover assumes the
        configured one for the leg and foot). ``contained``: the configured tube holds all
        three.
    """
    limits = robot.reference_limits()
    suite = reference_suite(limits)
    if cases is not None:
        unknown = set(cases) - {n for n, _ in suite}
        if unknown:
            raise ValueError(
                f"unknown characterisation cases {sorted(unknown)}; known: {[n for n, _ in suite]}"
            )
        suite = [(n, t) for n, t in suite if n in cases]
    results = []
    for name, traj in progress(suite, "characterising", unit="case"):
        arr, dur = _run_case(robot, traj, lead_s, tail_s, hold_s)
        err = tracking_errors(arr)
        hs = hop_stats(arr)
        r = CaseResult(
            name=name,
            duration_s=dur,
            max_abs_pos_m=tuple(err["max_abs_pos_m"]),
            max_abs_vel_mps=tuple(err["max_abs_vel_mps"]),
            rms_pos_m=err["rms_pos_m"],
            rms_vel_mps=err["rms_vel_mps"],
            max_speed_mps=float(np.nanmax(np.abs(arr["torso_vel"][:, :2]))),
            max_tilt_rad=hs["max_tilt_rad"],
            max_wheel_speed_radps=hs["max_wheel_speed_radps"],
            min_height_m=hs["min_height_m"],
        )
        log.info(
            "%s: |e_p| %s m, |e_v| %s m/s",
            name,
            np.round(r.max_abs_pos_m, 3),
            np.round(r.max_abs_vel_mps, 3),
        )
        results.append(r)
    pos = max(max(r.max_abs_pos_m) for r in results)
    vel = max(max(r.max_abs_vel_mps) for r in results)
    tilt = max(r.max_tilt_rad for r in results)
    t = robot.tube
    return {
        "tube": {"position_m": pos, "velocity_mps": vel, "tilt_rad": tilt},
        "configured_tube": {
            "position_m": t.position_m,
            "velocity_mps": t.velocity_mps,
            "tilt_rad": t.tilt_rad,
        },
        "body_cover_m": robot.body_cover_m(),
        "contained": bool(pos <= t.position_m and vel <= t.velocity_mps and tilt <= t.tilt_rad),
        "limits": limits.as_plan_dict(),
        "max_speed_mps": max(r.max_speed_mps for r in results),
        "vmax_state_mps": robot.reduced_order.vmax_state_mps,
        "cases": [r.__dict__ for r in results],
    }
