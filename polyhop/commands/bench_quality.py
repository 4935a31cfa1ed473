"""``polyhop bench quality --out quality.json``: length, duration and online planning time on
shared scenarios, every trajectory judged by an independent checker.

Registered from :mod:`polyhop.commands.bench`. See :mod:`polyhop.tools.bench_quality`.

Exit status: 0 every trajectory passed the independent judge; 1 some did not (the report is
still written); 2 ``--repeats`` below 1, ``--bitstar-budget`` not above 0, an unknown name in
``--scenarios`` or ``--peers``, a malformed ``--peer-time-limit``, an ``--out`` that cannot be
written (each checked before the bench starts, the message printed), or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

__all__ = ["register"]


def register(which: argparse._SubParsersAction) -> None:
    """Add ``quality`` to the ``bench`` subcommands."""
    p = which.add_parser(
        "quality",
        help="plan length / duration / online time on the maze, "
        "Moving AI maps, 50-box fields and forests, judged "
        "independently (shapely)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", type=Path, default=Path("bench-quality.json"))
    p.add_argument(
        "--scenarios",
        default=None,
        help="comma-separated subset (default: all; see the report's names)",
    )
    p.add_argument("--repeats", type=int, default=5, help="timed plans per scenario (>= 1)")
    p.add_argument(
        "--peers",
        default="all",
        help="peers to run beside polyhop: all (default; those not installed are "
        "reported skipped), none, or a comma-separated subset of drake_gcs, "
        "fastpathplanning, ompl_bitstar",
    )
    p.add_argument(
        "--peer-time-limit",
        default="120",
        metavar="S[,NAME=S]",
        help="seconds each peer's solve may take per scenario: S for every peer "
        "and/or NAME=S for one, comma-separated (default 120)",
    )
    p.add_argument(
        "--bitstar-budget",
        type=float,
        default=2.0,
        metavar="S",
        help="BIT*'s planning time per scenario, seconds (default 2)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.bench import error, write_report
    from polyhop.commands.common import output_problem

    if args.repeats < 1:
        return error("quality", f"--repeats must be >= 1, got {args.repeats}")
    if not 0 < args.bitstar_budget < math.inf:
        return error(
            "quality", f"--bitstar-budget must be > 0 s (and finite), got {args.bitstar_budget}"
        )
    why = output_problem(args.out, "--out")
    if why:
        return error("quality", why)
    from polyhop.tools.bench_quality import (
        bench_quality,
        peer_time_limits,
        select_peers,
        unknown_scenarios,
    )

    names = None
    if args.scenarios:
        names = [n.strip() for n in args.scenarios.split(",") if n.strip()]
        problem = unknown_scenarios(names) if names else f"unknown scenarios [{args.scenarios!r}]"
        if problem:
            return error("quality", f"--scenarios: {problem}")
    try:
        peers = select_peers(args.peers)
    except ValueError as e:
        return error("quality", f"--peers: {e}")
    try:
        limits_s = peer_time_limits(args.peer_time_limit)
    except ValueError as e:
        return error("quality", f"--peer-time-limit: {e}")
    rep = bench_quality(
        names,
        repeats=args.repeats,
        peers=peers,
        peer_time_limit_s=limits_s,
        bitstar_budget_s=args.bitstar_budget,
    )
    if write_report("quality", args.out, json.dumps(rep, indent=1) + "\n"):
        return 2
    for c in rep["cases"]:
        if "judge" not in c:
            print(f"{c['scenario']}: {c['status']}: {c['message']}")
            continue
        j = c["judge"]
        print(
            f"{c['scenario']}: {c['obstacles']} obstacles | {c['length_m']:.2f} m, "
            f"{c['duration_s']:.1f} s (graph path {c['graph_path_duration_s']:.1f} s) | online "
            f"{c['online_ms']['median']:.1f} ms median, preprocessing "
            f"{c['preprocessing_ms']['planner_ready']:.0f} ms | judge "
            f"{'ok' if j['ok'] else 'FAILED: ' + '; '.join(j['failures'])} (clearance "
            f"{j['min_clearance_m']:.3f} m, |v| {j['max_speed_mps']:.3f}, |a| "
            f"{j['max_accel_mps2']:.3f})"
        )
        for peer, pe in c.get("peers", {}).items():
            if pe["status"] == "skipped":
                continue
            if "judge" not in pe:
                print(f"  {peer}: {pe['status']}: {pe['message']}")
                continue
            pj = pe["judge"]
            print(
                f"  {peer}: {pe['length_m']:.2f} m, {pe['duration_s']:.1f} s | online "
                f"{pe['online_ms']:.0f} ms, preprocessing "
                f"{sum(pe['preprocessing_ms'].values()):.0f} ms | judge "
                f"{'ok' if pj['ok'] else 'FAILED: ' + '; '.join(pj['failures'])}"
            )
    for name, note in rep["peers"].items():
        print(f"peer {name}: {note}")
    for name, t in rep["targets"].items():
        print(f"target {name}: {_target_line(t)}")
    print(f"wrote {args.out}")
    return 0 if rep["all_judged_ok"] else 1


def _target_line(t: dict) -> str:
    if t.get("met") is None:
        return t.get("note", "not measured")
    verdict = "met" if t["met"] else "missed"
    if "median" in t:
        return (
            f"{t['median']:.1f} ms (<= {t['target']:.0f}: "
            f"{'met' if t['met'] else 'missed by ' + str(t['over_by']) + ' ms'})"
        )
    if "gcs_s" in t:
        return (
            f"{t['polyhop_s']:.1f} s vs GCS {t['gcs_s']:.1f} s (ratio {t['ratio']:.3f}): "
            f"{verdict}" + ("" if t["met"] else f" by {t['over_by_s']} s")
        )
    return (
        f"{t['polyhop_m']:.2f} m vs {t['shortest_peer']} {t['shortest_peer_m']:.2f} m (ratio "
        f"{t['ratio']:.3f}, target <= {t['target_ratio']}): {verdict}"
        + ("" if t["met"] else f" by {t['over_by_m']} m")
    )
