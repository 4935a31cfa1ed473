"""``polyhop bench safety --runs N --out safety.json``: seeded runs with one fault each.

Each run is the sim stack (``polyhop up --isolated --stop-at-goal``) on a seeded small forest
or the small maze, with obstacles moved onto the path and one random fault (a service killed,
frozen or crash-looping, the launcher killed, or none). The report gives per run and in total:
contacts, falls, input-bound violations, braking reaction times and restart-to-running times,
against the targets (:mod:`polyhop.tools.bench_safety`). About 30-60 s per run on 2 cores.

Exit status: 0 the report was written, targets met or not (its ``met``); 2 ``--runs`` below 1,
``--duration`` not above 0, an ``--out`` or ``--run-dir`` that cannot be written (each checked
before any run starts, the message printed), or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def register(which: argparse._SubParsersAction) -> None:
    p = which.add_parser(
        "safety",
        help="seeded stack runs, one fault each: contacts, falls, braking and restart times",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("safety.json"))
    p.add_argument("--runs", type=int, default=10, help="number of runs (default 10)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first run (default 0)")
    p.add_argument(
        "--duration", type=float, default=60.0, metavar="S", help="longest run, s (default 60)"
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

    if args.runs < 1:
        return error("safety", f"--runs must be >= 1, got {args.runs}")
    if not 0 < args.duration < math.inf:
        return error("safety", f"--duration must be > 0 s (and finite), got {args.duration}")
    out_dir = args.run_dir or args.out.parent / f"{args.out.stem}-runs"
    why = output_problem(args.out, "--out") or output_problem(
        out_dir, "--run-dir" if args.run_dir else "--out", folder=True
    )
    if why:
        return error("safety", why)
    from polyhop.deploy.service import plain_json
    from polyhop.tools.bench_safety import bench_safety

    report = plain_json(
        bench_safety(out_dir, runs=args.runs, seed=args.seed, duration_s=args.duration)
    )
    if write_report("safety", args.out, json.dumps(report, indent=1) + "\n"):
        return 2
    for r in report["runs"]:
        print(
            f"run {r['run']:3d} {r['scene']:<6} {r['fault']:<14} exit {r['exit_code']}  "
            f"contacts {r['contacts']}  fallen {bool(r['fallen'])}  goal "
            f"{r['goal_reached']}  brakes {r['brakes']}  restarts "
            f"{sum(r['restarts'].values())}  "
            f"{'OK' if r['verdict']['ok'] else 'FAILED: ' + '; '.join(r['verdict']['failures'])}"
        )
    a = report["aggregate"]
    print(
        f"total: {a['runs']} runs, {a['contacts']} contacts, {a['falls']} falls "
        f"({a['falls_not_from_control']} not from a control fault), "
        f"{a['input_bound_violations']} input-bound violations, restart-to-running max "
        f"{a['restart_to_running_s']['max']} s, braking reaction max "
        f"{a['brake_reaction_ms']['max']} ms"
    )
    print(f"targets met: {report['met']}")
    print(f"wrote {args.out}")
    return 0
