"""``polyhop bench control``: the 1 kHz loop against the HIL process, and lockstep speed.

1. Starts ``polyhop sim hil`` as a subprocess on two free loopback UDP ports.
2. Runs the controller's real-time loop (:class:`~polyhop.control.loop.WallClock`) over the
   UDP link for ``duration_s``, hopping in place: achieved rate, deadline misses, start jitter
   percentiles, tick compute time, link counters, round-trip time.
3. Stops the HIL process with SIGTERM (it writes its own loop statistics).
4. Runs the same controller in lockstep with the in-process simulator for ``duration_s`` of
   simulated time: the real-time factor.

Between 2 and 3 it also runs the same real-time loop with an empty tick for half as long: the
misses and jitter the platform alone causes (scheduler, hypervisor), the floor under step 2.

Timing is never asserted in tests; this is where speed is shown (``docs/benchmarks.md``).
"""

from __future__ import annotations

import ctypes
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from polyhop.machine import machine_info
from polyhop.robot import RobotConfig

__all__ = ["free_udp_port", "start_hil", "stop_process", "bench_control", "TARGETS"]

log = logging.getLogger(__name__)

#: The issue's target for the real-time loop (2 cores).
TARGETS = {
    "rate_hz": 1000.0,
    "rate_min_hz": 995.0,
    "miss_fraction_max": 0.001,
    "jitter_p99_us_max": 200.0,
}


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (bind to 0, read it, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def start_hil(
    robot_port: int,
    controller_port: int,
    key_file: Path,
    *,
    duration_s: float | None = None,
    stats_path: Path | None = None,
    rt_priority: int | None = None,
    extra: tuple[str, ...] = (),
) -> subprocess.Popen:
    """Start ``python -m polyhop.cli sim hil`` on loopback with the link key ``key_file``; the
    caller must stop it."""
    cmd = [
        sys.executable,
        "-m",
        "polyhop.cli",
        "sim",
        "hil",
        "--port",
        str(robot_port),
        "--controller-port",
        str(controller_port),
        "--key-file",
        str(key_file),
    ]
    if duration_s is not None:
        cmd += ["--duration", str(duration_s)]
    if stats_path is not None:
        cmd += ["--stats", str(stats_path)]
    if rt_priority is not None:
        cmd += ["--rt-priority", str(rt_priority)]
    cmd += list(extra)
    log.info("starting %s", " ".join(cmd))
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> str:
    """SIGTERM, wait, SIGKILL if needed; returns what the process printed."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return out or ""


def default_cpus() -> tuple[int, int] | None:
    """``(controller, HIL)`` CPUs: the last two this process may use (None with fewer)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    return (cpus[-1], cpus[-2]) if len(cpus) >= 2 else None


def bench_control(
    robot: RobotConfig,
    *,
    duration_s: float = 10.0,
    rt_priority: int | None = 50,
    lockstep_s: float | None = None,
    cpus: tuple[int, int] | None = None,
) -> dict:
    """Run the benchmark (see module docstring) and return its report.

    Args:
        cpus: ``(controller, HIL)`` CPU to pin each process to, with its memory locked
            (None: neither pinned nor locked).
    """
    from polyhop.control.link import UdpLinkConfig, make_link
    from polyhop.control.loop import FixedRateLoop, WallClock
    from polyhop.control.protocol import write_key
    from polyhop.control.reference import HoldReference
    from polyhop.control.session import ControlSession
    from polyhop.control.udp import UdpLink
    from polyhop.priority import prepare_realtime
    from polyhop.sim.evaluate import hop_stats
    from polyhop.sim.runs import run_hop

    robot_port, ctl_port = free_udp_port(), free_udp_port()
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "hil.json"
        key_file = Path(tmp) / "link.key"
        write_key(key_file)
        proc = start_hil(
            robot_port,
            ctl_port,
            key_file,
            duration_s=duration_s + 30.0,
            stats_path=stats_path,
            rt_priority=rt_priority,
            extra=() if cpus is None else ("--cpu", str(cpus[1])),
        )
        affinity = os.sched_getaffinity(0) if cpus is not None else None
        pinned = locked = False
        hil_out = ""
        try:
            link = make_link(
                UdpLinkConfig(robot_port=robot_port, bind_port=ctl_port, key_file=key_file), robot
            )
            assert isinstance(link, UdpLink)  # what a UdpLinkConfig makes
            with link:
                t0 = time.monotonic()
                while link.read_state() is None:
                    if time.monotonic() - t0 > 20.0 or proc.poll() is not None:
                        raise RuntimeError("HIL process sent no state within 20 s")
                    time.sleep(0.005)
                rt = prepare_realtime(
                    cpu=cpus[0] if cpus is not None else None,
                    lock_memory=cpus is not None,
                    priority=rt_priority,
                )
                pinned, locked = rt["cpu"] is not None, rt["memory_locked"]
                prio = rt["rt_priority"] is not None
                try:
                    session = ControlSession(robot, link)
                    session.controller.reset(0.0, hold_xy=np.zeros(2))
                    res = session.run(HoldReference(np.zeros(2)), duration_s)
                    # the platform's floor: the same loop with nothing to do (same priority,
                    # same spin), while the HIL keeps running
                    floor = FixedRateLoop(
                        robot.control.rate_hz, WallClock(spin_s=robot.control.spin_s)
                    ).run(lambda k, t: None, duration_s=duration_s / 2)
                finally:
                    if prio:  # back to normal for the lockstep part and the rest
                        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
                    if pinned and affinity is not None:  # (pinned: there were cpus)
                        os.sched_setaffinity(0, affinity)
                    if locked:
                        ctypes.CDLL(None).munlockall()
                rtt = link.last_rtt_s
        finally:
            hil_out = stop_process(proc)
        hil = json.loads(stats_path.read_text()) if stats_path.exists() else None
    lp = res.loop
    rt = {
        "loop": lp.as_dict(),
        "empty_loop_floor": floor.as_dict(),
        "link": res.link,
        "controller": res.controller,
        "hop": hop_stats(res.log.arrays(), 1.0),
        "last_rtt_us": None if rtt is None else rtt * 1e6,
        "rt_priority": rt_priority if prio else None,
        "cpus": {"controller": cpus[0], "hil": cpus[1]} if cpus else None,
        "memory_locked": locked,
    }
    lock = run_hop(robot, lockstep_s or duration_s)
    meets = (
        lp.achieved_rate_hz >= TARGETS["rate_min_hz"]
        and lp.miss_fraction <= TARGETS["miss_fraction_max"]
        and lp.jitter_p99_us <= TARGETS["jitter_p99_us_max"]
    )
    return {
        "machine": machine_info(),
        "duration_s": duration_s,
        "targets": TARGETS,
        "meets_targets": bool(meets),
        "realtime_udp": rt,
        "hil": hil,
        "hil_output_tail": hil_out.strip().splitlines()[-3:],
        "lockstep": {
            "sim_s": lock.summary["duration_s"],
            "realtime_factor": lock.summary["loop"]["realtime_factor"],
            "compute_p50_us": lock.summary["loop"]["compute_p50_us"],
            "compute_p99_us": lock.summary["loop"]["compute_p99_us"],
        },
    }
