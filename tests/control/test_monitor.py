"""Control's collision monitor (control/monitor.py): refusals, expiry, obstacles onto the path.

The stops it returns are checked independently: against shapely's Minkowski hull of each
inflated obstacle by dense samples, and for C¹ continuity with the tracked reference at now.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from polyhop.control.monitor import CollisionMonitor, MonitorConfig
from polyhop.control.reference import HoldReference, TrajectoryReference
from polyhop.planning.safety import Envelope, state_at
from polyhop.planning.trajectory import BezierTrajectory

MARGIN = 0.12
CORNERS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
# 0.3 m/s along x from (0, 0) for 5 s, on the robot clock from t = 10 s
LINE = BezierTrajectory.from_states(np.array([[0.03 * k, 0.0, 0.3, 0.0] for k in range(51)]), 0.1)


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _box(cx: float, cy: float, h: float) -> np.ndarray:
    return np.array([[cx - h, cy - h], [cx + h, cy - h], [cx + h, cy + h], [cx - h, cy + h]])


def _flat(polys):
    return np.concatenate(polys), np.array([len(p) for p in polys], dtype=np.int32)


def _monitor(polys=(_box(3.0, 2.0, 0.1),), **cfg):  # noqa: B008 (an immutable tuple)
    clock = Clock()
    m = CollisionMonitor(MonitorConfig(**cfg), Envelope(0.4, 1.64), MARGIN, (0.07, 0.4), clock)
    m.set_obstacles(*_flat(list(polys)))
    return m, clock


def _ref(expires_s: float = math.inf) -> TrajectoryReference:
    return TrajectoryReference(LINE.starting_at(10.0), expires_s=expires_s)


def _on_line(t: float) -> np.ndarray:
    return state_at(LINE.starting_at(10.0), t)


def _assert_stop_along(decision, ref: TrajectoryReference, now: float, polys) -> None:
    stop = decision.reference
    assert stop.is_stop and math.isinf(stop.expires_s)
    tr = stop.trajectory
    np.testing.assert_allclose(state_at(tr, now), state_at(ref.trajectory, now), atol=1e-9)
    np.testing.assert_allclose(tr.evaluate(tr.end_s, 1), 0.0, atol=1e-12)
    if decision.certified:
        _, pos, vel, acc = tr.sample(40)
        pts = shapely.points(pos)
        for p in polys:
            q = shapely.MultiPoint(
                (p[:, None, :] + MARGIN * CORNERS[None]).reshape(-1, 2)
            ).convex_hull
            assert not shapely.intersects(q, pts).any()
        assert np.abs(vel).max() <= 0.4 + 1e-9 and np.abs(acc).max() <= 1.64 + 1e-9


def test_refusals() -> None:
    clock = Clock()
    m = CollisionMonitor(MonitorConfig(), Envelope(0.4, 1.64), MARGIN, (0.07, 0.4), clock)
    assert m.refuse(_ref(), 10.0, _on_line(10.0)) == "no_obstacles"
    m.set_obstacles(*_flat([_box(3.0, 2.0, 0.1)]))
    assert m.refuse(_ref(), 10.0, _on_line(10.0)) is None
    # the robot 0.15 m off the reference (2 tubes are 0.14 m)
    assert m.refuse(_ref(), 10.0, _on_line(10.0) + [0.0, 0.15, 0, 0]) == "off_tube"
    assert m.refuse(_ref(), 10.0, _on_line(10.0) + [0.0, 0.0, 0.81, 0]) == "off_tube"
    m.set_obstacles(*_flat([_box(0.3, 0.0, 0.05)]))  # on the line at t = 11 s: within 1 s
    assert m.refuse(_ref(), 10.2, _on_line(10.2)) == "collision"
    m.set_obstacles(*_flat([_box(1.2, 0.0, 0.05)]))  # at t = 14 s: beyond the horizon
    assert m.refuse(_ref(), 10.2, _on_line(10.2)) is None
    clock.t += 2.5
    assert m.refuse(_ref(), 10.2, _on_line(10.2)) == "stale_obstacles"


def test_an_expired_reference_is_braked_along_at_once() -> None:
    m, _ = _monitor()
    ref = _ref(expires_s=11.0)
    assert m.watch(ref, 10.999) is None
    d = m.watch(ref, 11.001)
    assert d is not None and d.reason == "expired"
    assert 0.0 <= d.late_ms <= 1.5  # the tick after the expiry
    assert d.certified
    _assert_stop_along(d, ref, 11.001, [_box(3.0, 2.0, 0.1)])
    assert m.watch(d.reference, 20.0) is None  # a stop never expires


def test_an_obstacle_moved_onto_the_path_brakes_on_the_next_tick() -> None:
    m, clock = _monitor(period_s=10.0)  # periodic checks off: only the new set triggers it
    ref = _ref()
    assert m.watch(ref, 10.0) is None  # checked once
    assert m.watch(ref, 10.001) is None  # not due, nothing new
    box = _box(0.36, 0.0, 0.05)  # x = 0.36 is reached at t = 11.2 s
    assert m.set_obstacles(*_flat([box]))
    clock.t += 0.003  # three ticks later
    d = m.watch(ref, 10.004)
    assert d is not None and d.reason == "collision" and d.certified
    assert d.late_ms == pytest.approx(3.0)
    _assert_stop_along(d, ref, 10.004, [box])
    assert not m.set_obstacles(*_flat([box]))  # the same content again: nothing new


def test_collision_beyond_the_horizon_is_left_to_the_planner() -> None:
    m, _ = _monitor(polys=[_box(0.9, 0.0, 0.05)])  # reached at t ~ 12.6 s
    assert m.watch(_ref(), 10.0) is None
    d = m.watch(_ref(), 11.8)
    assert d is not None and d.reason == "collision"


def test_stale_obstacles_brake() -> None:
    m, clock = _monitor(obstacles_timeout_s=0.5)
    assert m.watch(_ref(), 10.0) is None
    clock.t += 0.6
    d = m.watch(_ref(), 10.01)
    assert d is not None and d.reason == "stale_obstacles"
    assert math.isnan(d.late_ms)


def test_a_stop_is_watched_too() -> None:
    m, _ = _monitor(period_s=10.0)
    d = m.watch(_ref(expires_s=10.5), 10.6)
    stop = d.reference
    end = stop.trajectory.evaluate(stop.trajectory.end_s)
    m.set_obstacles(*_flat([_box(end[0], 0.0, 0.01)]))  # onto where the stop comes to rest
    d2 = m.watch(stop, 10.61)
    assert d2 is not None and d2.reason == "collision"
    assert d2.reference.trajectory.evaluate(d2.reference.trajectory.end_s)[0] < end[0]


def test_a_hold_is_left_alone() -> None:
    m, _ = _monitor(polys=[_box(0.0, 0.0, 0.05)])
    assert m.watch(HoldReference(np.zeros(2)), 10.0) is None
