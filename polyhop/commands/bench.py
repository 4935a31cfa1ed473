"""``polyhop bench BENCH --out FILE.json``: measured speed, written as JSON.

``bench planning`` is here; every other BENCH has its module (``polyhop.commands.bench_*``).
Timed tests are not used anywhere in polyhop; speed is shown by these benchmarks and quoted in
``docs/benchmarks.md`` with the machine they ran on.

Exit status (2 is also every bad argument; ``polyhop bench BENCH --help`` for one bench). Every
option is checked, and ``--out`` is checked to be writable, before the bench starts: a refused
value exits 2 with ``error: ...`` naming the option, and nothing runs.

* ``planning``, ``mpc``, ``perception``: 0 the report was written; 2 a bad ``--ticks``,
  ``--paper-ticks`` or ``--frames`` (too few samples), an unknown name in ``--cases`` or
  ``--segmenters``, a malformed ``--quality-seeds``, a bad ``--robot``, an ``--out`` that
  cannot be written.
* ``control``: 0 the report was written, targets met or not (its ``meets_targets``); 2
  ``--duration`` below 1 s, a malformed ``--cpus``, a bad ``--robot``, an unwritable ``--out``.
* ``quality``: 0 every trajectory passed the independent judge; 1 some did not (the report is
  still written); 2 a bad ``--repeats``, ``--bitstar-budget``, ``--scenarios``, ``--peers`` or
  ``--peer-time-limit``, an unwritable ``--out``.
* ``safety``: 0 the report was written, targets met or not (its ``met``); 2 ``--runs`` below 1,
  ``--duration`` not above 0, an unwritable ``--out``.
* ``stack``: 0 the report was written, targets met or not (its ``met``); 2 an unknown name in
  ``--runs``, ``--duration`` not above 0, an unwritable ``--out``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from polyhop.commands import (
    bench_control,
    bench_mpc,
    bench_perception,
    bench_quality,
    bench_safety,
    bench_stack,
)

PLANNING_DOC = """``polyhop bench planning --out bench.json``: graph build, cut (exact/paper,
numpy/torch), search and replan on forest-500 and maze-600, written as JSON.

Exit status: 0 the report was written; 2 --ticks below 20, --paper-ticks below 1, an unknown
name in --cases, an --out that cannot be written (each checked before the bench starts, the
message printed), or bad arguments.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bench",
        help="run a benchmark and write its JSON report",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="bench", metavar="BENCH")
    which.required = True
    pl = which.add_parser(
        "planning",
        help="graph build, cut (exact/paper, numpy/torch), "
        "search and replan on forest-500 and maze-600",
        description=PLANNING_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    pl.add_argument("--out", type=Path, default=Path("bench-planning.json"))
    pl.add_argument(
        "--cases",
        default=None,
        help="comma-separated subset of: forest-500, maze-600 (default: all)",
    )
    pl.add_argument("--ticks", type=int, default=30, help="timed ticks per measurement (>= 20)")
    pl.add_argument(
        "--paper-ticks", type=int, default=20, help="ticks for the (slow) paper cut method"
    )
    pl.set_defaults(func=run_planning)
    bench_control.register(which)  # `bench control` (polyhop.commands.bench_control)
    bench_mpc.register(which)  # `bench mpc` (polyhop.commands.bench_mpc)
    bench_stack.register(which)  # `bench stack` (polyhop.commands.bench_stack)
    bench_perception.register(which)  # `bench perception` (polyhop.commands.bench_perception)
    bench_safety.register(which)  # `bench safety` (polyhop.commands.bench_safety)
    bench_quality.register(which)  # `bench quality` (polyhop.commands.bench_quality)


def error(bench: str, message: str) -> int:
    """Print ``polyhop bench BENCH: error: MESSAGE`` (stderr); the exit status of a bad option
    value (2)."""
    print(f"polyhop bench {bench}: error: {message}", file=sys.stderr)
    return 2


def write_report(bench: str, path: Path, text: str) -> int:
    """Write a bench's report to ``--out``: 0, or 2 with the reason printed."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    except OSError as e:
        return error(bench, f"--out {path}: cannot write: {e.strerror or e}")
    return 0


def run_planning(args: argparse.Namespace) -> int:
    from polyhop.commands.common import output_problem

    if args.ticks < 20:
        return error(
            "planning", f"--ticks must be >= 20 (median and p99 need samples), got {args.ticks}"
        )
    if args.paper_ticks < 1:
        return error("planning", f"--paper-ticks must be >= 1, got {args.paper_ticks}")
    why = output_problem(args.out, "--out")
    if why:
        return error("planning", why)
    from polyhop.tools.bench_planning import CASES, bench_planning

    cases = None
    if args.cases:
        cases = [c.strip() for c in args.cases.split(",") if c.strip()]
        unknown = [c for c in cases if c not in CASES]
        if unknown or not cases:
            what = (
                f"unknown case(s) {', '.join(map(repr, unknown))}"
                if unknown
                else f"{args.cases!r} names no case"
            )
            return error("planning", f"--cases: {what}; choose from {', '.join(CASES)}")
    report = bench_planning(cases, ticks=args.ticks, paper_ticks=args.paper_ticks)
    if write_report("planning", args.out, json.dumps(report, indent=1) + "\n"):
        return 2
    for c in report["cases"]:
        cut = c["cut"]["exact/numpy"]
        print(
            f"{c['case']}: {c['graph']['nodes']} nodes, {c['graph']['edges']} edges, "
            f"{c['obstacles']} obstacles | build {c['build']['graph_build_ms']:.0f} ms, "
            f"graph file load {c['build']['graph_file_load']['median_ms']:.1f} ms, planner ready "
            f"{c['build']['planner_ready_from_cache']['median_ms']:.0f} ms | "
            f"cut exact/numpy median {cut['median_ms']:.2f} ms p99 {cut['p99_ms']:.2f} ms | "
            f"search {c['search']['median_ms']:.2f} ms | replan {c['replan']['median_ms']:.2f} ms "
            f"({c['replan_hz']} Hz) {c['statuses']}"
        )
        inc = c.get("one_obstacle_moved") or {}
        if inc:
            f, i, same = inc["full"], inc["incremental"], inc["same_obstacles"]
            print(
                f"   one obstacle moved per tick: cut {f['cut']['median_ms']:.2f} -> "
                f"{i['cut']['median_ms']:.2f} ms (incremental, "
                f"{i['edges_differing_from_full_cut']} edges differ from the full cut), "
                f"replan {f['replan']['median_ms']:.2f} -> {i['replan']['median_ms']:.2f} ms "
                f"({i['replan_hz']} Hz); same obstacles: replan "
                f"{same['replan']['median_ms']:.2f} ms"
            )
        for label, e in c["cut"].items():
            if label != "exact/numpy":
                print(
                    f"   cut {label}: median {e['median_ms']:.2f} ms p99 {e['p99_ms']:.2f} ms, "
                    f"agrees with exact/numpy: {e['agrees_with_exact_numpy']}"
                    f" ({e['disagreeing_edges']} edges differ)"
                )
    print(f"wrote {args.out}")
    return 0
