"""Integration fixtures: the whole stack as real processes over zenoh on loopback.

Every run is ``polyhop up --isolated``: its own free TCP ports (the profile it writes to
``<run_dir>/zenoh.json5``) and UDP robot-link ports, so runs never meet each other or a stack
someone started by hand.
The launcher is always stopped (SIGINT, then SIGKILL of its process group) and every service
is started with ``--exit-with-parent``, so nothing outlives a test.
"""

from __future__ import annotations

import fcntl
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import pytest

from polyhop.deploy.bus import load_profile
from polyhop.deploy.registry import REPO_ROOT

SCENARIOS = REPO_ROOT / "configs" / "scenarios"


@dataclass
class Stack:
    """One ``polyhop up`` run in the background."""

    run_dir: Path
    profile: Path
    argv: list[str]
    proc: Optional[subprocess.Popen] = None
    output: str = ""
    extra_env: dict = field(default_factory=dict)
    _beats: Optional["Heartbeats"] = None

    def start(self) -> "Stack":
        self.log = open(self.run_dir.parent / f"{self.run_dir.name}-up.log", "w")
        self.proc = subprocess.Popen(
            self.argv,
            stdout=self.log,
            stderr=subprocess.STDOUT,
            cwd=REPO_ROOT,
            start_new_session=True,
        )
        return self

    def wait(self, timeout_s: float) -> int:
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.stop()
            pytest.fail(f"polyhop up did not finish within {timeout_s:.0f} s; see {self.log.name}")

    def stop(self) -> None:
        if self._beats is not None:
            self._beats.close()
            self._beats = None
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=25)
        except subprocess.TimeoutExpired:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=5)

    def summary(self) -> dict:
        path = self.run_dir / "summary.json"
        assert path.is_file(), f"no summary.json; launcher output in {self.log.name}"
        return json.loads(path.read_text())

    def wait_for_profile(self, timeout_s: float = 30.0) -> None:
        """The launcher writes the isolated profile when it starts."""
        deadline = time.monotonic() + timeout_s
        while not self.profile.is_file():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                pytest.fail(f"no {self.profile}; see {self.log.name}")
            time.sleep(0.1)

    def cli(self, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
        """Run another ``polyhop`` command against this stack (its run directory: profile and
        run id)."""
        self.wait_for_launch()
        return subprocess.run(
            [sys.executable, "-m", "polyhop.cli", *args, "--run", str(self.run_dir)],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            cwd=REPO_ROOT,
        )

    def wait_for_launch(self, timeout_s: float = 30.0) -> dict:
        """``launch.json`` (run id, profile, argv), once the launcher wrote it."""
        path = self.run_dir / "launch.json"
        deadline = time.monotonic() + timeout_s
        while not path.is_file():
            if time.monotonic() > deadline or self.proc.poll() is not None:
                pytest.fail(f"no {path}; see {self.log.name}")
            time.sleep(0.1)
        return json.loads(path.read_text())

    def heartbeats(self) -> "Heartbeats":
        """A live view of this run's heartbeats (opened once, closed with the stack)."""
        if self._beats is None:
            doc = self.wait_for_launch()
            self._beats = Heartbeats(doc["zenoh"], int(doc["run_id"], 16))
        return self._beats

    def signal(self, service: str, sig: int, timeout_s: float = 60.0) -> int:
        """Send ``sig`` to the service's current process (pid from its heartbeat)."""
        pid = self.heartbeats().wait(service, timeout_s).pid
        os.kill(pid, sig)
        return pid

    def wait_for_sim_time(self, t_s: float, timeout_s: float = 90.0) -> None:
        self.heartbeats().wait(
            service="sim",
            timeout_s=timeout_s,
            until=lambda st: st.metrics.get("sim_time_s", 0.0) >= t_s,
            proc=self.proc,
        )

    def wait_for_status(self, service: str, key: str, value: float, timeout_s: float) -> dict:
        """Watch the heartbeats until ``service`` reports ``metrics[key] >= value``."""
        from polyhop.deploy.bus import Bus, Inbox

        self.wait_for_profile()
        bus = Bus(load_profile(self.profile), None).open()
        try:
            inbox = Inbox("test")
            bus.subscribe(inbox, "status", "status", sub=service, timeout_s=5.0)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                st = inbox.get("status", mark=False).msg
                if st is not None and st.metrics.get(key, float("-inf")) >= value:
                    return dict(st.metrics)
                if self.proc.poll() is not None:
                    pytest.fail(
                        f"polyhop up exited early ({self.proc.returncode}); see {self.log.name}"
                    )
                time.sleep(0.2)
        finally:
            bus.close()
        pytest.fail(f"{service} never reported {key} >= {value} within {timeout_s:.0f} s")


class Heartbeats:
    """The newest heartbeat of each service of one run."""

    def __init__(self, profile: str, run_id: int) -> None:
        import threading

        from polyhop.deploy.bus import Bus

        self.bus = Bus(load_profile(profile), None, run_id=run_id).open()
        self.latest: dict = {}
        self._pub = None
        self._answers: list = []
        self._cv = threading.Condition()
        inbox = self.bus.inbox("test")
        self.bus.subscribe(inbox, "status", "status", sub="*", timeout_s=5.0, on_message=self._note)

    def goal(self, x: float, y: float, timeout_s: float = 60.0):
        """Publish a goal from this (already connected) process and return the planner's
        first answer to it (a GraphPath with its goal_id): what ``polyhop goal`` does, without
        starting a process on a busy machine."""
        import secrets

        from polyhop.deploy.messages import Goal, GraphPath

        gid = secrets.randbits(62) + 1
        answers: list = []
        if self._pub is None:
            self._pub = self.bus.publisher(Goal)
            inbox = self.bus.inbox("test-goal")
            self.bus.subscribe(
                inbox,
                "graph_path",
                GraphPath,
                timeout_s=5.0,
                on_message=lambda m, _ns: self._answers.append(m),
            )
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self._pub.put(Goal(header=self._pub.header(), pos_m=[x, y], goal_id=gid))
            t_end = time.monotonic() + 0.5
            while time.monotonic() < t_end:
                answers = [m for m in list(self._answers) if m.goal_id == gid]
                if answers:
                    return answers[0]
                time.sleep(0.02)
        pytest.fail(f"no answer of the planner to goal ({x}, {y}) within {timeout_s:.0f} s")

    def _note(self, st, _ns) -> None:
        with self._cv:
            self.latest[st.service] = st
            self._cv.notify_all()

    def wait(self, service: str, timeout_s: float = 60.0, until=None, proc=None):
        """The newest heartbeat of ``service`` (that satisfies ``until``), within the time."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                st = self.latest.get(service)
                if st is not None and st.metrics.get("running") and (until is None or until(st)):
                    return st
                left = deadline - time.monotonic()
                if left <= 0 or (proc is not None and proc.poll() is not None):
                    pytest.fail(
                        f"no heartbeat of {service} as awaited within {timeout_s:.0f} s"
                        f" (polyhop up {'exited' if proc and proc.poll() is not None else 'runs'})"
                    )
                self._cv.wait(min(left, 0.2))

    def close(self) -> None:
        self.bus.close()


@pytest.fixture
def stack(tmp_path, tmp_path_factory):
    """``stack(scenario, *up_args)`` → a started :class:`Stack` (stopped at teardown).

    One stack at a time per machine, also under pytest-xdist (a file lock next to the workers'
    temp dirs): two of them would halve each other's CPU.
    """
    started: list[Stack] = []
    lock = open(tmp_path_factory.getbasetemp().parent / "polyhop-stack.lock", "w")
    fcntl.flock(lock, fcntl.LOCK_EX)

    def make(
        scenario: str, *up_args: str, duration_s: float = 90.0, isolated: bool = True
    ) -> Stack:
        run = tmp_path / f"run{len(started)}"
        argv = [
            sys.executable,
            "-m",
            "polyhop.cli",
            "up",
            "--mode",
            "sim",
            *(["--isolated"] if isolated else []),
            "--scenario",
            str(SCENARIOS / scenario),
            "--run-dir",
            str(run),
            "--duration",
            str(duration_s),
            "--quiet",
            *up_args,
        ]
        s = Stack(run, run / "zenoh.json5", argv).start()
        started.append(s)
        return s

    try:
        yield make
    finally:
        for s in started:
            s.stop()
            s.log.close()
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()
