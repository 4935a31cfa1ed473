"""The fixed-rate loop: tick scheduling, deadline accounting, stop conditions."""

from __future__ import annotations

import logging
import os
import threading

import pytest

from polyhop.control.loop import FixedRateLoop, LockstepClock, WallClock
from polyhop.priority import try_pin_cpu


class SteppedClock:
    """A 'real-time' clock whose time only moves when a tick spends it (deterministic)."""

    realtime = True

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wait_until(self, t: float) -> None:
        self.t = max(self.t, t)


def test_lockstep_runs_exactly_and_reports():
    clock = LockstepClock(5.0)
    seen = []
    stats = FixedRateLoop(1000.0, clock).run(lambda k, t: seen.append((k, t)), duration_s=0.5)
    assert stats.ticks == 500 and stats.misses == 0 and stats.skipped == 0
    assert seen[0] == (0, 5.0) and seen[-1][0] == 499
    assert seen[-1][1] == pytest.approx(5.499)
    assert stats.duration_s == pytest.approx(0.5)
    assert stats.achieved_rate_hz == pytest.approx(1000.0)
    assert stats.jitter_max_us == 0.0 and not stats.realtime
    assert stats.realtime_factor > 1.0


def test_misses_and_skips_are_counted():
    clock = SteppedClock()

    def tick(k: int, t: float) -> None:
        if k in (10, 20):
            clock.t += 0.0035  # this tick overruns by 2.5 periods

    stats = FixedRateLoop(1000.0, clock).run(tick, duration_s=0.1)
    assert stats.misses == 2
    assert stats.skipped == 6  # 3 due times dropped after each overrun
    assert stats.ticks == 100 - 6
    assert stats.miss_fraction == pytest.approx(2 / 94)


def test_stop_event_tick_false_and_max_ticks():
    stop = threading.Event()

    def tick(k: int, t: float):
        if k == 7:
            stop.set()

    assert FixedRateLoop(100.0, LockstepClock()).run(tick, stop=stop).ticks == 8
    assert FixedRateLoop(100.0, LockstepClock()).run(lambda k, t: k < 4, duration_s=10).ticks == 5
    assert FixedRateLoop(100.0, LockstepClock()).run(lambda k, t: None, max_ticks=3).ticks == 3
    with pytest.raises(ValueError):
        FixedRateLoop(100.0, LockstepClock()).run(lambda k, t: None)
    with pytest.raises(ValueError):
        FixedRateLoop(0.0, LockstepClock())


def test_wall_clock_loop_runs():
    # no timing assertions (shared CI machines): just that it paces and reports
    stats = FixedRateLoop(1000.0, WallClock()).run(lambda k, t: None, duration_s=0.05)
    # paced: never more ticks than the period allows (a loaded machine may run fewer)
    assert stats.realtime and 1 <= stats.ticks <= 51
    # the statistics are consistent with one another (each is a percentile of the same samples)
    assert 0.0 <= stats.jitter_p50_us <= stats.jitter_p99_us <= stats.jitter_max_us
    assert 0.0 <= stats.compute_p50_us <= stats.compute_p99_us <= stats.compute_max_us
    assert stats.achieved_rate_hz == pytest.approx(stats.ticks / stats.duration_s)


def test_cpu_pinning_applies_and_refuses_cleanly(caplog):
    if not hasattr(os, "sched_getaffinity"):
        pytest.skip("no CPU affinity on this platform")
    before = os.sched_getaffinity(0)
    try:
        cpu = max(before)
        assert try_pin_cpu(cpu) is True
        assert os.sched_getaffinity(0) == {cpu}
        with caplog.at_level(logging.WARNING):
            assert try_pin_cpu(100_000) is False  # no such CPU: a warning, not an exception
        assert "CPU 100000" in caplog.text
        assert os.sched_getaffinity(0) == {cpu}
    finally:
        os.sched_setaffinity(0, before)


def test_default_bench_cpus_are_two_distinct_allowed_cpus():
    from polyhop.tools.bench_control import default_cpus

    cpus = default_cpus()
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        assert cpus is None
    else:
        assert cpus is not None and cpus[0] != cpus[1] and set(cpus) <= allowed
