"""``polyhop bench quality --out quality.json``: length, duration and online planning time on
shared scenarios, every trajectory judged by an independent checker.

Registered from :mod:`polyhop.commands.bench`. See :mod:`polyhop.planning.bench_quality`.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["register"]


def register(which: argparse._SubParsersAction) -> None:
    """Add ``quality`` to the ``bench`` subcommands."""
    p = which.add_parser("quality", help="plan length / duration / online time on the maze, "
                                         "Moving AI maps, 50-box fields and forests, judged "
                                         "independently (shapely)")
    p.add_argument("--out", type=Path, default=Path("bench-quality.json"))
    p.add_argument("--scenarios", default=None,
                   help="comma-separated subset (default: all; see the report's names)")
    p.add_argument("--repeats", type=int, default=5, help="timed plans per scenario (>= 1)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.planning.bench_quality import bench_quality, unknown_scenarios

    if args.repeats < 1:
        raise SystemExit("--repeats must be >= 1")
    names = [n.strip() for n in args.scenarios.split(",") if n.strip()] if args.scenarios \
        else None
    if names and unknown_scenarios(names):
        raise SystemExit(unknown_scenarios(names))
    rep = bench_quality(names, repeats=args.repeats)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rep, indent=1) + "\n")
    for c in rep["cases"]:
        if "judge" not in c:
            print(f"{c['scenario']}: {c['status']}: {c['message']}")
            continue
        j = c["judge"]
        print(f"{c['scenario']}: {c['obstacles']} obstacles | {c['length_m']:.2f} m, "
              f"{c['duration_s']:.1f} s (graph path {c['graph_path_duration_s']:.1f} s) | online "
              f"{c['online_ms']['median']:.1f} ms median, preprocessing "
              f"{c['preprocessing_ms']['planner_ready']:.0f} ms | judge "
              f"{'ok' if j['ok'] else 'FAILED: ' + '; '.join(j['failures'])} (clearance "
              f"{j['min_clearance_m']:.3f} m, |v| {j['max_speed_mps']:.3f}, |a| "
              f"{j['max_accel_mps2']:.3f})")
    for name, note in rep["peers"].items():
        print(f"peer {name}: {note}")
    for name, t in rep["targets"].items():
        print(f"target {name}: {t['median']:.1f} ms (<= {t['target']:.0f}: "
              f"{'met' if t['met'] else 'missed by ' + str(t['over_by']) + ' ms'})")
    print(f"wrote {args.out}")
    return 0 if rep["all_judged_ok"] else 1
