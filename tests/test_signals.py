"""SignalStop: SIGINT / SIGTERM handled on a helper thread, so a stop can never deadlock."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

from polyhop.signals import SignalStop


def test_signal_calls_back_on_another_thread_and_handlers_come_back() -> None:
    before = signal.getsignal(signal.SIGINT)
    got: list[tuple[int, str]] = []
    done = threading.Event()

    def on_signal(signum: int) -> None:
        got.append((signum, threading.current_thread().name))
        done.set()

    with SignalStop(on_signal) as ss:
        assert ss.active
        os.kill(os.getpid(), signal.SIGINT)  # no KeyboardInterrupt: the handler is ours
        assert done.wait(5.0)
    assert got == [(signal.SIGINT, "signals")]
    assert signal.getsignal(signal.SIGINT) is before


def test_outside_the_main_thread_it_installs_nothing() -> None:
    out = {}

    def body() -> None:
        with SignalStop(lambda s: None) as ss:
            out["active"] = ss.active

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert out == {"active": False}


# The service loop's shape: the main thread clears and sets an event all the time, the stop
# sets it too. A handler calling Event.set() directly deadlocks when the signal lands inside
# clear() (it waits for the lock its own thread holds); through SignalStop it cannot.
_CHILD = r"""
import sys, threading, signal
sys.path.insert(0, {root!r})
from polyhop.signals import SignalStop
stop, wake = threading.Event(), threading.Event()
def on_signal(signum):
    stop.set()
    wake.set()
with SignalStop(on_signal):
    print("ready", flush=True)
    while not stop.is_set():
        wake.clear()
        wake.set()
print("stopped", flush=True)
"""


def test_a_stop_signal_during_event_calls_never_deadlocks(tmp_path) -> None:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = tmp_path / "child.py"
    script.write_text(_CHILD.format(root=root))
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready"
            time.sleep(0.2)
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            pytest.fail("the child ignored SIGINT (deadlocked in its own signal handler)")
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0 and "stopped" in out


@pytest.mark.parametrize("delay_s", [0.3, 0.6, 2.5])
def test_sigint_at_any_moment_of_up_stops_cleanly(tmp_path, delay_s) -> None:
    """Ctrl-C while `polyhop up` sets up (before the stack starts) or while it starts its
    services: a clean end, no traceback, nothing left running. (Started with Popen, not from a
    shell's background job: a non-interactive shell starts those with SIGINT ignored.)"""
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    run = tmp_path / "run"
    p = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "up",
            "--mode",
            "sim",
            "--isolated",
            "--quiet",
            "--duration",
            "60",
            "--run-dir",
            str(run),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        cwd=repo,
        start_new_session=True,
    )
    try:
        time.sleep(delay_s)
        p.send_signal(signal.SIGINT)
        out, _ = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode in (0, 130), out
    assert "Traceback" not in out, out
    assert "interrupted" in out or "polyhop up: OK" in out, out
    left = subprocess.run(["pgrep", "-f", str(run)], capture_output=True, text=True).stdout
    assert left.strip() == "", f"still running: {left}"
