"""Process scheduling of a stack service: CFS ``nice`` or a ``SCHED_FIFO`` priority (Linux).

``polyhop service NAME --nice N`` / ``--rt-priority P`` call :func:`apply_process_priority`
first thing, before numpy's or zenoh's threads exist where possible, so that every thread of the
process runs at the same priority (Linux schedules threads, and a new thread inherits its
creator's policy and nice value; threads already running are changed one by one from
``/proc/self/task``). The launcher passes the options from each service's ``sched`` entry in
``deploy/graph.yaml``: on a machine with fewer cores than services, the event chain obstacles →
planner → mpc → control must not queue behind the visualiser or the simulator.

Refusals (no ``CAP_SYS_NICE`` for a negative nice or a real-time policy, no Linux) are returned
as a message and logged as a warning by the caller: the service then runs at normal priority.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Optional

__all__ = ["Priority", "apply_process_priority", "current_priority", "describe"]

NICE_RANGE = (-20, 19)
RT_RANGE = (1, 99)


@dataclass(frozen=True)
class Priority:
    """What a process asks of the scheduler.

    Attributes:
        nice: CFS nice value, -20 (most CPU) … 19 (least); 0 is the default. Each step is about
            1.25× less CPU share against a busy neighbour.
        rt_priority: ``SCHED_FIFO`` priority 1 … 99 (``None``: the normal policy). A FIFO thread
            runs as soon as it is runnable, before every normal thread, until it blocks: normal
            processes (a shell, the launcher, the visualiser) get only what FIFO ones leave. The
            kernel's real-time throttling (``sched_rt_runtime_us``, 95 % by default) reserves
            a little for them, unless it is disabled (-1, common on RT-tuned machines): then a
            FIFO thread that spins freezes its CPU for everything below it.
    """

    nice: int = 0
    rt_priority: Optional[int] = None

    def __post_init__(self) -> None:
        if isinstance(self.nice, bool) or not isinstance(self.nice, int) or \
                not NICE_RANGE[0] <= self.nice <= NICE_RANGE[1]:
            raise ValueError(f"nice must be an integer in {NICE_RANGE[0]}..{NICE_RANGE[1]}, "
                             f"got {self.nice!r}")
        if self.rt_priority is not None and (
                isinstance(self.rt_priority, bool) or not isinstance(self.rt_priority, int)
                or not RT_RANGE[0] <= self.rt_priority <= RT_RANGE[1]):
            raise ValueError(f"rt_priority must be an integer in {RT_RANGE[0]}..{RT_RANGE[1]} "
                             f"or null, got {self.rt_priority!r}")

    @property
    def default(self) -> bool:
        return self.nice == 0 and self.rt_priority is None

    def argv(self) -> list[str]:
        """The ``polyhop service`` options that ask for this priority."""
        out = [] if self.nice == 0 else ["--nice", str(self.nice)]
        if self.rt_priority is not None:
            out += ["--rt-priority", str(self.rt_priority)]
        return out


def _threads() -> list[int]:
    try:
        return sorted(int(t) for t in os.listdir("/proc/self/task"))
    except OSError:
        return [0]


def apply_process_priority(prio: Priority) -> Optional[str]:
    """Give every thread of this process ``prio``.

    Threads are listed from ``/proc/self/task`` until a pass finds no new one (a thread started
    meanwhile inherits from its creator, which may not have been changed yet); one that exits
    meanwhile is skipped.

    Returns:
        ``None`` when everything took effect, else one line saying what was refused and why
        (the threads keep the priority they had for that part).
    """
    if prio.default:
        return None
    done: set[int] = set()
    calls = []
    if prio.nice != 0:
        calls.append((lambda t: os.setpriority(os.PRIO_PROCESS, t, prio.nice),
                      f"nice {prio.nice}"))
    if prio.rt_priority is not None:
        param = os.sched_param(prio.rt_priority)
        calls.append((lambda t: os.sched_setscheduler(t, os.SCHED_FIFO, param),
                      f"SCHED_FIFO priority {prio.rt_priority}"))
    refused: dict[str, list] = {}  # what -> [threads refused, first error]
    for _ in range(10):
        new = [t for t in _threads() if t not in done]
        if not new:
            break
        for tid in new:
            done.add(tid)
            for call, what in calls:
                try:
                    call(tid)
                except ProcessLookupError:  # the thread ended meanwhile
                    break
                except (AttributeError, OSError) as e:
                    refused.setdefault(what, [0, e])[0] += 1
    if not refused:
        return None
    parts = []
    for what, (n, e) in refused.items():
        hint = "; needs CAP_SYS_NICE or an rtprio limit" if "FIFO" in what else ""
        parts.append(f"{what} refused for {n} of {len(done)} threads ({e}{hint})")
    return "; ".join(parts) + "; those threads keep the priority they had"


def apply_to_pid(pid: int, prio: Priority) -> bool:
    """Give a just-started process (its main thread) ``prio`` from outside, so that its own
    start-up (interpreter, imports) already runs at it; the process applies it to all its
    threads itself later (:func:`apply_process_priority`). Returns whether it took effect (no
    privilege: False, and nothing else happens)."""
    try:
        if prio.nice != 0:
            os.setpriority(os.PRIO_PROCESS, pid, prio.nice)
        if prio.rt_priority is not None:
            os.sched_setscheduler(pid, os.SCHED_FIFO, os.sched_param(prio.rt_priority))
        return True
    except (AttributeError, OSError):
        return False


def current_priority(tid: int = 0) -> dict[str, float]:
    """Thread ``tid``'s scheduling (0: the calling thread) as heartbeat gauges: ``sched_fifo``
    (its SCHED_FIFO/RR priority, 0 for the normal policy) and ``sched_nice``."""
    out = {"sched_fifo": 0.0, "sched_nice": 0.0}
    try:
        if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
            out["sched_fifo"] = float(os.sched_getparam(tid).sched_priority)
        out["sched_nice"] = float(os.getpriority(os.PRIO_PROCESS, tid))
    except (AttributeError, OSError):
        pass
    return out


def describe(metrics: dict) -> str:
    """``"fifo 30"``, ``"nice 10"`` or ``""`` (normal) from :func:`current_priority` gauges."""
    fifo, nice = int(metrics.get("sched_fifo", 0)), int(metrics.get("sched_nice", 0))
    return f"fifo {fifo}" if fifo else (f"nice {nice}" if nice else "")
