"""Process scheduling and real-time settings (Linux): CFS ``nice`` or a ``SCHED_FIFO``
priority for a stack service, and the real-time loop's preparation (CPU pinning, ``mlockall``,
a FIFO priority for the loop's thread, timer slack). The one home of these system calls.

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

import ctypes
import logging
import os
from dataclasses import dataclass
from typing import Optional

__all__ = [
    "Priority",
    "apply_process_priority",
    "current_priority",
    "describe",
    "set_timer_slack",
    "try_realtime_priority",
    "try_lock_memory",
    "try_pin_cpu",
    "prepare_realtime",
]

log = logging.getLogger(__name__)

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
        if (
            isinstance(self.nice, bool)
            or not isinstance(self.nice, int)
            or not NICE_RANGE[0] <= self.nice <= NICE_RANGE[1]
        ):
            raise ValueError(
                f"nice must be an integer in {NICE_RANGE[0]}..{NICE_RANGE[1]}, got {self.nice!r}"
            )
        if self.rt_priority is not None and (
            isinstance(self.rt_priority, bool)
            or not isinstance(self.rt_priority, int)
            or not RT_RANGE[0] <= self.rt_priority <= RT_RANGE[1]
        ):
            raise ValueError(
                f"rt_priority must be an integer in {RT_RANGE[0]}..{RT_RANGE[1]} "
                f"or null, got {self.rt_priority!r}"
            )

    @property
    def default(self) -> bool:
        return self.nice == 0 and self.rt_priority is None

    def argv(self) -> list[str]:
        """The ``polyhop service`` options that ask for this priority."""
        out = [] if self.nice == 0 else ["--nice", str(self.nice)]
        if self.rt_priority is not None:
            out += ["--rt-priority", str(self.rt_priority)]
        return out


def _fifo_or_raise(tid: int, prio: Priority) -> None:
    """The one ``SCHED_FIFO`` call (``tid`` 0: the calling thread)."""
    assert prio.rt_priority is not None  # callers ask only for a set priority
    os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio.rt_priority))


def _set_fifo(tid: int, prio: Priority) -> Optional[str]:
    """:func:`_fifo_or_raise`; ``None`` when it took effect, else why not."""
    try:
        _fifo_or_raise(tid, prio)
        return None
    except (AttributeError, OSError) as e:
        return f"{e}; needs CAP_SYS_NICE or an rtprio limit"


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
        calls.append((lambda t: os.setpriority(os.PRIO_PROCESS, t, prio.nice), f"nice {prio.nice}"))
    if prio.rt_priority is not None:
        calls.append((lambda t: _fifo_or_raise(t, prio), f"SCHED_FIFO priority {prio.rt_priority}"))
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
    for what, (n, err) in refused.items():
        hint = "; needs CAP_SYS_NICE or an rtprio limit" if "FIFO" in what else ""
        parts.append(f"{what} refused for {n} of {len(done)} threads ({err}{hint})")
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
            _fifo_or_raise(pid, prio)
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


# ------------------------------------------------------------- the real-time loop's setup
_PR_SET_TIMERSLACK = 29
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def set_timer_slack(ns: int = 1000) -> bool:
    """Ask Linux for a small timer slack (default 50 µs) so sleeps end closer to their time."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def try_realtime_priority(priority: int) -> bool:
    """``SCHED_FIFO`` at ``priority`` for the calling thread (the loop's: a higher priority than
    the rest of its process, :func:`apply_process_priority`); logs and returns False where
    refused."""
    why = _set_fifo(0, Priority(rt_priority=priority))
    if why is not None:
        log.warning(
            "SCHED_FIFO priority %d refused (%s); running at normal priority", priority, why
        )
    return why is None


def try_lock_memory() -> bool:
    """``mlockall(MCL_CURRENT | MCL_FUTURE)``: no page fault of this process waits on the disk
    (a real-time loop's standard preparation). Logs and returns False where refused."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            return True
        err = ctypes.get_errno()
        log.warning("mlockall refused (%s); memory stays pageable", os.strerror(err))
    except (OSError, AttributeError) as e:
        log.warning("mlockall unavailable (%s)", e)
    return False


def try_pin_cpu(cpu: int) -> bool:
    """Pin this process to one CPU (fewer migrations and cache refills for the loop).

    Returns False, with a warning, where the CPU does not exist or the call is refused.
    """
    try:
        os.sched_setaffinity(0, {int(cpu)})
        return True
    except (AttributeError, OSError, ValueError) as e:
        log.warning("pinning to CPU %s refused (%s); the scheduler places the loop", cpu, e)
        return False


def prepare_realtime(
    *, cpu: int | None = None, lock_memory: bool = False, priority: int | None = None
) -> dict:
    """This process's real-time preparation, in order: pin to ``cpu``, ``mlockall``,
    ``SCHED_FIFO`` at ``priority`` (each only when asked; each refusal is a warning).

    Returns:
        What took effect: ``{"cpu": int | None, "memory_locked": bool,
        "rt_priority": int | None}`` (None / False: not asked or refused).
    """
    pinned = cpu is not None and try_pin_cpu(cpu)
    locked = bool(lock_memory) and try_lock_memory()
    prio = priority is not None and try_realtime_priority(priority)
    return {
        "cpu": cpu if pinned else None,
        "memory_locked": locked,
        "rt_priority": priority if prio else None,
    }
