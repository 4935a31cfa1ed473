"""The one fixed-rate schedule (polyhop.rate), on fake clocks: no real-clock timing here."""

from __future__ import annotations

import random

import pytest

from polyhop.control.loop import FixedRateLoop
from polyhop.rate import Schedule

MS = 1e-3


def test_on_time_ticks_follow_the_grid_and_never_miss() -> None:
    s = Schedule(MS, 5.0)
    assert (s.index, s.due_s) == (0, 5.0)
    for k in range(1, 1001):
        # accounted anywhere up to the next due time, inclusive: on time
        assert s.advance(s.due_s + (MS if k % 2 else 0.3 * MS)) is False
        assert s.index == k and s.due_s == 5.0 + k * MS  # the grid itself: no drift
    assert s.misses == 0 and s.skipped == 0 and s.elapsed_s == pytest.approx(1.0)


def test_a_late_tick_counts_one_miss_and_skips_the_due_times_that_passed() -> None:
    s = Schedule(MS, 5.0)
    s.advance(5.0)  # tick 0 on time: tick 1 due at 5.001
    # tick 1 ends 2.5 periods late (at 5.0035): due times 2 and 3 have passed
    assert s.advance(5.001 + 2.5 * MS) is True
    assert s.misses == 1 and s.skipped == 2
    assert s.index == 4 and s.due_s == pytest.approx(5.004)  # the first due after 5.0035
    # just over one period late: a miss that skips exactly the one due time it overran
    assert s.advance(s.due_s + 1.2 * MS) is True
    assert (s.misses, s.skipped, s.index) == (2, 3, 6)
    assert s.advance(s.due_s) is False and s.index == 7  # back on time
    assert (s.misses, s.skipped) == (2, 3)


def test_no_burst_after_a_long_stall() -> None:
    s = Schedule(0.01, 0.0)
    assert s.advance(10.005) is True  # a 10 s stall at 100 Hz
    assert s.misses == 1 and s.skipped == 1000 and s.index == 1001  # due times 0.01 .. 10.0
    assert s.due_s > 10.005  # the next tick is due after the stall, not 1000 ticks at once
    assert s.advance(s.due_s) is False


def test_miss_with_the_callers_own_index() -> None:
    s = Schedule(MS, 0.0)
    assert s.miss(7.5 * MS, index=3) == 8  # tick 3 overran to 7.5 ms: 4..7 skipped
    assert (s.misses, s.skipped, s.index) == (1, 4, 8) and s.due_s == pytest.approx(8 * MS)


def test_lockstep_never_misses() -> None:
    s = Schedule(MS, 0.0, realtime=False)
    for k in range(1, 101):
        assert s.advance(1e9) is False  # however late the clock says it is
        assert s.index == k
    assert s.misses == 0 and s.skipped == 0 and s.elapsed_s == pytest.approx(0.1)


@pytest.mark.parametrize("period", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_period_is_refused(period: float) -> None:
    with pytest.raises(ValueError, match="period_s"):
        Schedule(period)


class _FakeClock:
    """A 'real-time' clock whose time moves only when a tick spends it."""

    realtime = True

    def __init__(self, t: float = 0.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def wait_until(self, t: float) -> None:
        self.t = max(self.t, t)


def test_the_control_loop_keeps_the_schedules_deadlines() -> None:
    """FixedRateLoop inlines the on-time half of Schedule.advance: it must agree with it."""
    rng = random.Random(7)
    clock = _FakeClock(3.0)
    seen, ends = [], []

    def tick(k: int, t: float) -> None:
        seen.append((k, t))
        r = rng.random()
        clock.t += MS * (0.2 if r < 0.8 else 1.0 if r < 0.9 else rng.uniform(1.01, 4.0))
        ends.append(clock.t)

    stats = FixedRateLoop(1000.0, clock).run(tick, duration_s=0.5)
    s = Schedule(MS, 3.0)
    expected = []
    for end in ends:
        expected.append((s.index, s.due_s))
        s.advance(end)
    assert [k for k, _ in seen] == [k for k, _ in expected]
    assert [t for _, t in seen] == pytest.approx([t for _, t in expected], abs=1e-12)
    assert (stats.misses, stats.skipped) == (s.misses, s.skipped) and s.misses > 10
    assert stats.ticks + stats.skipped == 500
