"""Fixed-rate loop with deadline accounting, on the wall clock or on a simulated one.

Tick ``k`` is due at ``t0 + k / rate``. The loop waits for that time, runs the tick, and records
its *jitter* (start minus due time) and its compute time. A tick that is still running when the
next one is due is a *miss*; the loop then skips the ticks whose due time has passed instead of
running a burst to catch up (skips are counted too); that deadline policy is
:class:`polyhop.rate.Schedule`, the one every fixed-rate loop of the project keeps. On
:class:`WallClock` this is the real-time loop; on :class:`LockstepClock` waiting is free
(virtual time jumps to the due time), so a loop driving an in-process simulator runs faster than
real time and its jitter is zero by construction; compute time is always measured on the wall
clock, which also gives the real-time factor.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from polyhop.priority import set_timer_slack
from polyhop.rate import Schedule

__all__ = ["WallClock", "LockstepClock", "FixedRateLoop", "LoopStats"]

log = logging.getLogger(__name__)

_F64 = NDArray[np.float64]


class WallClock:
    """Monotonic wall clock; waits by sleeping, then spinning for the last ``spin_s``.

    Args:
        spin_s: Busy-wait this long before each due time (trades CPU for jitter).
    """

    realtime = True

    def __init__(self, spin_s: float = 150e-6) -> None:
        self.spin_s = float(spin_s)
        set_timer_slack()

    def now(self) -> float:
        return time.perf_counter()

    def wait_until(self, t: float) -> None:
        dt = t - time.perf_counter() - self.spin_s
        if dt > 0:
            time.sleep(dt)
        while time.perf_counter() < t:
            pass


class LockstepClock:
    """Virtual clock: ``wait_until`` jumps there at once. ``now`` is the virtual time."""

    realtime = False

    def __init__(self, t0: float = 0.0) -> None:
        self.t = float(t0)

    def now(self) -> float:
        return self.t

    def wait_until(self, t: float) -> None:
        if t > self.t:
            self.t = t


@dataclass(frozen=True)
class LoopStats:
    """What one run of the loop achieved.

    Attributes:
        rate_hz: Requested rate.
        ticks: Ticks run.
        misses: Ticks that overran their period.
        skipped: Due times dropped after misses (no tick ran for them).
        duration_s: Loop time from the first due time to the end of the run.
        wall_s: Wall-clock time of the run.
        achieved_rate_hz: ``ticks / duration_s``.
        miss_fraction: ``misses / ticks``.
        jitter_p50_us, jitter_p99_us, jitter_max_us: Start lateness, µs.
        compute_p50_us, compute_p99_us, compute_max_us: Tick compute time (wall clock), µs.
        realtime_factor: ``duration_s / wall_s`` (1 for a real-time loop; ≫ 1 in lockstep).
        realtime: Whether the loop ran on the wall clock.
    """

    rate_hz: float
    ticks: int
    misses: int
    skipped: int
    duration_s: float
    wall_s: float
    achieved_rate_hz: float
    miss_fraction: float
    jitter_p50_us: float
    jitter_p99_us: float
    jitter_max_us: float
    compute_p50_us: float
    compute_p99_us: float
    compute_max_us: float
    realtime_factor: float
    realtime: bool

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class FixedRateLoop:
    """Run ``tick(k, t)`` at ``rate_hz`` on ``clock``.

    Args:
        rate_hz: Tick rate.
        clock: :class:`WallClock` (real time) or :class:`LockstepClock`.
        max_samples: Per-tick samples kept for the percentiles (the most recent ones).
    """

    def __init__(
        self, rate_hz: float, clock: WallClock | LockstepClock, *, max_samples: int = 1_200_000
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.clock = clock
        self._jitter: _F64 = np.zeros(max_samples)
        self._compute: _F64 = np.zeros(max_samples)

    def run(
        self,
        tick: Callable[[int, float], bool | None],
        *,
        duration_s: float | None = None,
        max_ticks: int | None = None,
        stop: threading.Event | None = None,
    ) -> LoopStats:
        """Run until ``duration_s`` of loop time, ``max_ticks`` ticks, ``stop`` is set, or
        ``tick`` returns ``False``. ``tick`` gets the tick index and its due time (s, clock)."""
        if duration_s is None and max_ticks is None and stop is None:
            raise ValueError("give duration_s, max_ticks or stop, or the loop never ends")
        # In real time, the cyclic garbage collector's pauses (up to milliseconds) would be
        # deadline misses; the loop's own objects are freed by reference counting.
        pause_gc = self.clock.realtime and gc.isenabled()
        if pause_gc:
            gc.collect()
            gc.disable()
        try:
            return self._run(tick, duration_s, max_ticks, stop)
        finally:
            if pause_gc:
                gc.enable()

    def _run(
        self,
        tick: Callable[[int, float], bool | None],
        duration_s: float | None,
        max_ticks: int | None,
        stop: threading.Event | None,
    ) -> LoopStats:
        clock = self.clock
        perf = time.perf_counter
        cap = self._jitter.size
        wall0 = perf()
        sched = Schedule(self.period_s, clock.now(), realtime=clock.realtime)
        t0, period, realtime = sched.t0_s, sched.period_s, sched.realtime
        end_t = math.inf if duration_s is None else t0 + duration_s
        k = ticks = 0
        due = t0
        while True:
            if due >= end_t - 1e-12 or (max_ticks is not None and ticks >= max_ticks):
                break
            if stop is not None and stop.is_set():
                break
            clock.wait_until(due)
            start = clock.now()
            c0 = perf()
            go_on = tick(k, due)
            c1 = perf()
            i = ticks % cap
            self._jitter[i] = start - due
            self._compute[i] = c1 - c0
            ticks += 1
            # Schedule.advance with its on-time half inline (a call per tick costs ~0.1 µs): a
            # tick still running when the next is due is a miss; the schedule skips and counts
            # the due times that passed, and says which tick is next.
            end = clock.now()
            if realtime and end > due + period:
                k = sched.miss(end, k)
            else:
                k += 1
            due = t0 + k * period
            if go_on is False:
                break
        wall = perf() - wall0
        misses, skipped = sched.misses, sched.skipped
        # loop time covered: up to the next due time after the last tick
        duration = (clock.now() - t0) if realtime else (k * period)
        n = min(ticks, cap)
        jit = self._jitter[:n] * 1e6
        cmp_ = self._compute[:n] * 1e6
        return LoopStats(
            rate_hz=self.rate_hz,
            ticks=ticks,
            misses=misses,
            skipped=skipped,
            duration_s=duration,
            wall_s=wall,
            achieved_rate_hz=ticks / duration if duration > 0 else 0.0,
            miss_fraction=misses / ticks if ticks else 0.0,
            jitter_p50_us=_percentile(jit, 50),
            jitter_p99_us=_percentile(jit, 99),
            jitter_max_us=float(jit.max()) if n else 0.0,
            compute_p50_us=_percentile(cmp_, 50),
            compute_p99_us=_percentile(cmp_, 99),
            compute_max_us=float(cmp_.max()) if n else 0.0,
            realtime_factor=duration / wall if wall > 0 else 0.0,
            realtime=clock.realtime,
        )


def _percentile(a: _F64, q: float) -> float:
    """The ``q``-th percentile of the samples ``a`` (0 for none)."""
    return float(np.percentile(a, q)) if a.size else 0.0
