"""SIGINT / SIGTERM turned into a callback on a helper thread: a clean stop that cannot deadlock.

A Python signal handler runs in the main thread *between two bytecodes of whatever it was
doing*. A handler that sets a :class:`threading.Event` takes that event's lock; if the main
thread was itself inside ``event.clear()`` / ``wait()`` / ``set()`` of the same event (a service
loop does that every tick), it already holds the lock, and the handler waits for it for ever:
a service then ignored SIGINT and SIGTERM until the launcher killed it (seen in the stack tests,
"sim did not stop", with faulthandler's stack ending in ``Event.set`` inside ``Event.clear``).
Logging from a handler has the same problem with the logging lock.

:class:`SignalStop` does what the signal module is designed for instead: the Python-level
handler does nothing, the interpreter's C-level handler writes the signal number to a
``set_wakeup_fd`` pipe, and a daemon thread reading that pipe calls the callback — an ordinary
thread, free to take any lock, which the main thread releases soon because nothing interrupts
it.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
from collections.abc import Callable, Iterable
from typing import Any, Optional

__all__ = ["SignalStop", "die_with_parent", "process_alive"]

log = logging.getLogger(__name__)


class SignalStop:
    """Context manager: while active, each of ``signals`` calls ``on_signal(signum)`` on a
    helper thread. Outside the main thread it does nothing (signals go to the main thread only).

    Args:
        on_signal: called with the signal number, on the helper thread; exceptions are logged.
        signals: which signals (default SIGINT and SIGTERM).

    The previous handlers and wakeup fd come back on exit.
    """

    def __init__(
        self,
        on_signal: Callable[[int], Any],
        signals: Iterable[int] = (signal.SIGINT, signal.SIGTERM),
    ) -> None:
        self.on_signal = on_signal
        self.signals = tuple(int(s) for s in signals)
        self.active = False
        self._old: dict[int, Any] = {}
        self._old_fd = -1
        self._fds: Optional[tuple[int, int]] = None
        self._thread: Optional[threading.Thread] = None

    @staticmethod
    def _noop(signum: int, frame: object) -> None:
        """The Python-level handler: nothing (the C-level one already wrote to the pipe)."""

    def __enter__(self) -> "SignalStop":
        if threading.current_thread() is not threading.main_thread():
            return self
        r, w = os.pipe()
        os.set_blocking(w, False)  # the C handler must never block
        self._fds = (r, w)
        self._old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self._old = {s: signal.signal(s, self._noop) for s in self.signals}
        self._thread = threading.Thread(target=self._watch, args=(r,), name="signals", daemon=True)
        self._thread.start()
        self.active = True
        return self

    def _watch(self, fd: int) -> None:
        while True:
            try:
                data = os.read(fd, 64)
            except OSError:
                return
            if not data:  # the write end closed: __exit__
                return
            for signum in data:
                if signum in self.signals:
                    try:
                        self.on_signal(signum)
                    except Exception:  # a callback must not end the watcher
                        log.exception("signal %d: stop callback failed", signum)

    def __exit__(self, *exc: object) -> None:
        if not self.active:
            return
        for s, h in self._old.items():
            signal.signal(s, h)
        signal.set_wakeup_fd(self._old_fd)
        assert self._fds is not None  # set when active
        r, w = self._fds
        os.close(w)  # the watcher reads end-of-file and returns
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        os.close(r)
        self.active = False


def die_with_parent(sig: int = signal.SIGTERM) -> bool:
    """Ask the kernel to send ``sig`` to this process when its parent dies (Linux
    ``prctl(PR_SET_PDEATHSIG)``), so that a service outlives a SIGKILLed launcher by no more
    than its own clean stop. Returns whether it is in place; False where the OS has no such
    call (then the heartbeat thread's check of the parent pid is the fallback) or the parent is
    already gone (the caller should stop).
    """
    import ctypes
    import ctypes.util
    import sys

    if not sys.platform.startswith("linux"):
        return False
    parent = os.getppid()
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.prctl(1, int(sig), 0, 0, 0) != 0:  # PR_SET_PDEATHSIG = 1
            log.warning("prctl(PR_SET_PDEATHSIG) failed: errno %d", ctypes.get_errno())
            return False
    except OSError as e:  # no libc to load: not Linux after all
        log.warning("prctl(PR_SET_PDEATHSIG) unavailable: %s", e)
        return False
    # the parent may have died between fork and prctl: then nobody will send the signal
    return os.getppid() == parent and parent != 1


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and has not exited (a zombie counts as gone; Linux
    ``/proc``)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
