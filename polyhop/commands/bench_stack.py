"""``polyhop bench stack --out stack.json``: rates, latency and CPU of the running stack.

Runs the sim stack twice (a small forest and a 500-obstacle forest), every service a real
process over zenoh on loopback, and writes achieved rates, obstacle-change → new-reference-at-
control latency p50/p99 (with its planner / mpc / transport stages), the planner's cut + search
rate with 500 obstacles and CPU use per service. See :mod:`polyhop.tools.bench_stack`.

Exit status: 0 the report was written, targets met or not (its ``met``); 2 an unknown name in
``--runs``, ``--duration`` not above 0, an ``--out`` or ``--run-dir`` that cannot be written
(each checked before any run starts, the message printed), or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

#: what ``--runs`` may name (:func:`polyhop.tools.bench_stack.bench_stack`)
RUNS = ("forest-small", "forest-500")


def register(which: argparse._SubParsersAction) -> None:
    p = which.add_parser(
        "stack",
        help="the running stack: service rates, obstacle-change -> "
        "reference latency, replan Hz with 500 obstacles, CPU",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("stack.json"))
    p.add_argument(
        "--duration",
        type=float,
        default=30.0,
        metavar="S",
        help="length of each run, s (default 30)",
    )
    p.add_argument(
        "--runs", default=None, help=f"comma-separated subset of: {', '.join(RUNS)} (default: both)"
    )
    p.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="where the run directories go (default: next to --out)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.bench import error, write_report
    from polyhop.commands.common import output_problem

    if not 0 < args.duration < math.inf:
        return error("stack", f"--duration must be > 0 s (and finite), got {args.duration}")
    runs = None
    if args.runs:
        runs = [r.strip() for r in args.runs.split(",") if r.strip()]
        unknown = [r for r in runs if r not in RUNS]
        if unknown or not runs:
            what = (
                f"unknown run(s) {', '.join(map(repr, unknown))}"
                if unknown
                else f"{args.runs!r} names no run"
            )
            return error("stack", f"--runs: {what}; choose from {', '.join(RUNS)}")
    out_dir = args.run_dir or args.out.parent / f"{args.out.stem}-runs"
    why = output_problem(args.out, "--out") or output_problem(
        out_dir, "--run-dir" if args.run_dir else "--out", folder=True
    )
    if why:
        return error("stack", why)
    from polyhop.deploy.service import plain_json
    from polyhop.tools.bench_stack import bench_stack

    report = plain_json(bench_stack(out_dir, duration_s=args.duration, runs=runs))
    if write_report("stack", args.out, json.dumps(report, indent=1) + "\n"):
        return 2
    for name, r in report["runs"].items():
        lat = r["latency_obstacle_to_reference_ms"]
        rates = ", ".join(f"{k} {v:.0f}" for k, v in sorted(r["rates_hz"].items()) if v)
        cpu = ", ".join(f"{k} {v:.0f}%" for k, v in sorted(r["cpu_percent"].items()) if v)
        print(f"{name}: rates Hz [{rates}] | cpu [{cpu}]")
        print(
            f"   obstacle change -> reference at control: p50 {lat['p50']} ms, p99 "
            f"{lat['p99']} ms (n {lat['n']}); planner replan Hz (cut+search) "
            f"{r['planner']['replan_hz_cut_search']}"
        )
    print(f"targets met: {report['met']}")
    print(f"wrote {args.out}")
    return 0
