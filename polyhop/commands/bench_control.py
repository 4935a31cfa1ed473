"""``polyhop bench control --out control.json``: the 1 kHz loop against the HIL process.

Registered from :mod:`polyhop.commands.bench`. See :mod:`polyhop.tools.bench_control`.

Exit status: 0 the report was written, targets met or not (its ``meets_targets``); 2
``--duration`` below 1 s, a malformed ``--cpus``, a bad ``--robot`` config, an ``--out`` that
cannot be written (each checked before the bench starts, the message printed), or bad
arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from pathlib import Path

__all__ = ["register"]

log = logging.getLogger(__name__)


def register(which: argparse._SubParsersAction) -> None:
    """Add ``control`` to the ``bench`` subcommands."""
    p = which.add_parser(
        "control",
        help="real-time loop over UDP against `polyhop sim hil` "
        "(rate, misses, jitter) and the lockstep speed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("bench-control.json"))
    p.add_argument("--duration", type=float, default=10.0, help="seconds of real-time loop")
    p.add_argument(
        "--rt-priority",
        type=int,
        default=50,
        help="SCHED_FIFO priority for both loops (falls back to normal, with a "
        "warning, where refused); -1: normal priority",
    )
    p.add_argument(
        "--cpus",
        default="auto",
        help="CONTROLLER,HIL CPUs to pin the two loops to (memory locked too); "
        "'auto': the last two CPUs; 'none': no pinning",
    )
    p.add_argument("--robot", type=Path, default=None, help="robot config YAML")
    p.set_defaults(func=run)


def _cpus(text: str) -> tuple[int, int] | None:
    """``--cpus``: ``auto`` (the last two CPUs), ``none`` or ``A,B``.

    Raises:
        ValueError: anything else (the message names the option).
    """
    from polyhop.tools.bench_control import default_cpus

    if text == "auto":
        return default_cpus()
    if text == "none":
        return None
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(
            f"--cpus must be 'auto', 'none' or two integers A,B; got {text!r}"
        ) from None
    if a < 0 or b < 0:
        raise ValueError(f"--cpus must name CPUs (integers >= 0); got {text!r}")
    return a, b


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.bench import error, write_report
    from polyhop.commands.common import output_problem
    from polyhop.config import ConfigError
    from polyhop.robot import load_robot

    if not 1.0 <= args.duration < math.inf:
        return error("control", f"--duration must be >= 1 s (and finite), got {args.duration}")
    try:
        cpus = _cpus(args.cpus)
        robot = load_robot(args.robot)
    except ConfigError as e:
        return error("control", f"--robot: {e}")
    except ValueError as e:
        return error("control", str(e))
    why = output_problem(args.out, "--out")
    if why:
        return error("control", why)
    from polyhop.tools.bench_control import bench_control

    prio = None if args.rt_priority < 0 else args.rt_priority
    rep = bench_control(robot, duration_s=args.duration, rt_priority=prio, cpus=cpus)
    if write_report("control", args.out, json.dumps(rep, indent=1, default=float) + "\n"):
        return 2
    lp = rep["realtime_udp"]["loop"]
    hil = (rep["hil"] or {}).get("loop", {})
    print(
        f"control loop over UDP ({rep['duration_s']:.0f} s, SCHED_FIFO "
        f"{rep['realtime_udp']['rt_priority']}): {lp['achieved_rate_hz']:.1f} Hz, "
        f"misses {lp['misses']} ({100 * lp['miss_fraction']:.3f} %), jitter p50 "
        f"{lp['jitter_p50_us']:.0f} us p99 {lp['jitter_p99_us']:.0f} us max "
        f"{lp['jitter_max_us']:.0f} us, compute p50 {lp['compute_p50_us']:.0f} us p99 "
        f"{lp['compute_p99_us']:.0f} us"
    )
    fl = rep["realtime_udp"]["empty_loop_floor"]
    print(
        f"empty loop (platform floor): misses {fl['misses']} "
        f"({100 * fl['miss_fraction']:.3f} %), jitter p99 {fl['jitter_p99_us']:.0f} us max "
        f"{fl['jitter_max_us']:.0f} us"
    )
    if hil:
        print(
            f"hil loop: {hil['achieved_rate_hz']:.1f} Hz, misses {hil['misses']}, jitter p99 "
            f"{hil['jitter_p99_us']:.0f} us"
        )
    print(
        f"lockstep: real-time factor {rep['lockstep']['realtime_factor']:.1f}; "
        f"meets targets: {rep['meets_targets']}"
    )
    print(f"wrote {args.out}")
    return 0
