"""The one fixed-rate schedule: when the next tick is due, and what a late tick costs.

Every fixed-rate loop of the project (the 1 kHz control loop, :class:`polyhop.control.loop.
FixedRateLoop`; every stack service's runner, :class:`polyhop.deploy.service.Runner`) keeps its
deadlines with a :class:`Schedule`; the loops differ only in how they wait for a due time (spin
on the wall clock, jump a virtual clock, wait on an event an urgent input may set) and in when
they account a tick (:meth:`Schedule.advance`).

The policy, on the caller's clock (all times in seconds, any origin):

* tick ``k`` is due at ``t0_s + k * period_s`` (a fixed grid: no drift accumulates);
* a tick accounted more than a period after its due time, i.e. once the next tick was already
  due, is *late*: a *miss*. The control loop accounts a tick when it ends (a tick still running
  when the next is due is a miss); the service runner when a step starts (a step starting more
  than a period late, after a long step or a stall, is an overrun);
* after a miss the loop does not catch up with a burst of ticks: the due times that have already
  passed are *skipped* (and counted), and the next tick is the first one due after the late one
  was accounted;
* on a virtual clock (``realtime=False``: waiting is free, a tick takes no loop time) no tick is
  ever late: every due time is served in turn.
"""

from __future__ import annotations

import math

__all__ = ["Schedule"]


class Schedule:
    """Due times and deadline accounting of a loop running at ``1 / period_s`` Hz.

    Args:
        period_s: Tick period, seconds (finite, > 0).
        t0_s: Due time of tick 0, seconds on the caller's clock.
        realtime: ``False`` on a virtual (lockstep) clock: :meth:`advance` never counts a miss.

    Attributes:
        period_s: Tick period, s.
        t0_s: Due time of tick 0, s.
        realtime: Whether late ticks are misses.
        index: Index ``k`` of the next tick to run.
        due_s: Its due time, ``t0_s + index * period_s`` (s).
        misses: Late ticks (accounted after the next tick was due).
        skipped: Due times dropped after misses (no tick ran for them).
    """

    __slots__ = ("period_s", "t0_s", "realtime", "index", "due_s", "misses", "skipped")

    def __init__(self, period_s: float, t0_s: float = 0.0, *, realtime: bool = True) -> None:
        if not (math.isfinite(period_s) and period_s > 0):
            raise ValueError(f"period_s must be finite and > 0, got {period_s!r}")
        self.period_s = float(period_s)
        self.t0_s = float(t0_s)
        self.realtime = bool(realtime)
        self.index = 0
        self.due_s = self.t0_s
        self.misses = 0
        self.skipped = 0

    def advance(self, now_s: float) -> bool:
        """Account the tick due at :attr:`due_s` at ``now_s`` (s) and move on to the next tick.

        On time (``now_s <= due_s + period_s``, or a virtual clock) the next tick is the
        following one. Late, it is a miss (:meth:`miss`): the due times up to ``now_s`` are
        skipped, and the next tick is the first one due after ``now_s``.

        Returns:
            Whether the tick was late (a miss).
        """
        if self.realtime and now_s > self.due_s + self.period_s:
            self.miss(now_s)
            return True
        self.index += 1
        self.due_s = self.t0_s + self.index * self.period_s
        return False

    def miss(self, now_s: float, index: int | None = None) -> int:
        """Tick ``index`` (default :attr:`index`) is late, accounted at ``now_s`` (s) after the
        next tick was due: count the miss and the due times that have passed (:attr:`skipped`),
        and move on to the first tick due after ``now_s``.

        :meth:`advance` calls it for a late tick. A hot loop that keeps the tick index itself
        (the 1 kHz control loop, which spares a call per on-time tick: it steps ``index + 1`` on
        time and asks the schedule only when a tick was late) calls it directly, with that
        index; :attr:`index` and :attr:`due_s` then hold as of the last miss.

        Returns:
            The index of the next tick (also :attr:`index`; its due time is :attr:`due_s`).
        """
        k = self.index if index is None else index
        nxt = max(int((now_s - self.t0_s) // self.period_s) + 1, k + 1)
        self.misses += 1
        self.skipped += nxt - k - 1
        self.index = nxt
        self.due_s = self.t0_s + nxt * self.period_s
        return nxt

    @property
    def elapsed_s(self) -> float:
        """Loop time from tick 0's due time to the next tick's, s (``index * period_s``)."""
        return self.index * self.period_s

    def __repr__(self) -> str:
        return (
            f"Schedule(period_s={self.period_s!r}, index={self.index}, due_s={self.due_s!r}, "
            f"misses={self.misses}, skipped={self.skipped})"
        )
