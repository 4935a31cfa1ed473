"""``polyhop bench perception --out perception.json``: segmenter fps and frame → obstacles latency.

See :mod:`polyhop.perception.bench`; the figures are quoted in ``docs/benchmarks.md``.

Exit status: 0 the report was written (a segmenter that cannot run here is reported skipped);
1 ``--frames`` below 20 (the message is printed); 2 bad arguments.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run"]


def register(which: argparse._SubParsersAction) -> None:
    """Adds ``polyhop bench perception`` to the ``bench`` command's sub-parsers."""
    b = which.add_parser("perception", help="segmenter fps at 640x480 and frame → obstacles "
                                            "latency, on CPU (and CUDA when present)",
                         description=__doc__,
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("--out", type=Path, default=Path("bench-perception.json"))
    b.add_argument("--frames", type=int, default=60, help="timed frames per segmenter (>= 20)")
    b.add_argument("--segmenters", default=None,
                   help="comma-separated subset of opencv, promptable, sam2 (default: all usable)")
    b.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from polyhop.perception.bench import bench_perception

    if args.frames < 20:
        raise SystemExit("--frames must be >= 20 (median and p99 need samples)")
    which = args.segmenters.split(",") if args.segmenters else None
    report = bench_perception(which, frames=args.frames)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    for row in report["segmenters"]:
        if row.get("skipped"):
            print(f"{row['segmenter']}: skipped ({row['skipped']})")
            continue
        print(f"{row['segmenter']} on {row['device']}: {row['fps']:.1f} fps "
              f"(segment median {row['segment_ms']['p50']:.1f} ms, frame → obstacles "
              f"p50 {row['latency_ms']['p50']:.1f} ms p99 {row['latency_ms']['p99']:.1f} ms)")
    if report.get("service"):
        s = report["service"]
        print(f"service (opencv, over zenoh): camera frame → obstacles published p50 "
              f"{s['latency_ms']['p50']:.1f} ms, p99 {s['latency_ms']['p99']:.1f} ms")
    print(f"wrote {args.out}")
    return 0
