"""``polyhop bench perception --out perception.json``: segmenter fps and frame → obstacles latency.

See :mod:`polyhop.tools.bench_perception`; the figures are quoted in ``docs/benchmarks.md``.

``polyhop bench perception --real [--out real.json]``: accuracy instead of speed, on the real
photographs labelled by hand in ``tests/data/real/`` of the checkout (``--images DIR`` for
another set of the same format): per image and segmenter the detections, the matches at mask
IoU >= 0.5, false positives (and those on the frame's border), misses and the median IoU, and
whether the default segmenter meets its targets. See
:mod:`polyhop.tools.bench_perception_real` and ``docs/perception.md`` ("Real photographs").

Exit status: 0 the report was written (a segmenter that cannot run here is reported skipped;
``--real``: targets met or not, the printed table says); 2 ``--frames`` below 20, an unknown
name in ``--segmenters``, an ``--out`` that cannot be written, ``--real`` with a missing or
malformed ``labels.json`` (each checked before any frame is segmented, the message printed),
or bad arguments.
"""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["register", "run", "SEGMENTERS"]

#: what ``--segmenters`` may name (:func:`polyhop.tools.bench_perception.bench_perception`)
SEGMENTERS = ("opencv", "promptable", "sam2")


def register(which: argparse._SubParsersAction) -> None:
    """Adds ``polyhop bench perception`` to the ``bench`` command's sub-parsers."""
    b = which.add_parser(
        "perception",
        help="segmenter fps at 640x480 and frame → obstacles "
        "latency, on CPU (and CUDA when present)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    b.add_argument(
        "--out",
        type=Path,
        default=None,
        help="the JSON report (default bench-perception.json; with --real "
        "bench-perception-real.json)",
    )
    b.add_argument("--frames", type=int, default=60, help="timed frames per segmenter (>= 20)")
    b.add_argument(
        "--real",
        action="store_true",
        help="accuracy on real photographs labelled by hand (tests/data/real) "
        "instead of speed on rendered frames",
    )
    b.add_argument(
        "--images",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --real: the folder of photographs and labels.json (default: the "
        "checkout's tests/data/real)",
    )
    b.add_argument(
        "--weights",
        type=Path,
        default=None,
        metavar="FILE",
        help="with --real: the promptable model's weights (default: the shipped ones), "
        "e.g. a `polyhop perception train` result",
    )
    b.add_argument(
        "--segmenters",
        default=None,
        help=f"comma-separated subset of {', '.join(SEGMENTERS)} (default: all usable)",
    )
    b.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from polyhop.commands.bench import error, write_report
    from polyhop.commands.common import output_problem

    if args.frames < 20:
        return error(
            "perception", f"--frames must be >= 20 (median and p99 need samples), got {args.frames}"
        )
    which = None
    if args.segmenters:
        which = [n.strip() for n in args.segmenters.split(",") if n.strip()]
        unknown = [n for n in which if n not in SEGMENTERS]
        if unknown or not which:
            what = (
                f"unknown segmenter(s) {', '.join(map(repr, unknown))}"
                if unknown
                else f"{args.segmenters!r} names no segmenter"
            )
            return error("perception", f"--segmenters: {what}; choose from {', '.join(SEGMENTERS)}")
    if args.images is not None and not args.real:
        return error("perception", "--images needs --real")
    if args.weights is not None and not args.real:
        return error("perception", "--weights needs --real")
    if args.out is None:
        args.out = Path("bench-perception-real.json" if args.real else "bench-perception.json")
    why = output_problem(args.out, "--out")
    if why:
        return error("perception", why)
    if args.real:
        return _run_real(args, which)
    from polyhop.tools.bench_perception import bench_perception

    report = bench_perception(which, frames=args.frames)
    if write_report("perception", args.out, json.dumps(report, indent=1) + "\n"):
        return 2
    for row in report["segmenters"]:
        if row.get("skipped"):
            print(f"{row['segmenter']}: skipped ({row['skipped']})")
            continue
        print(
            f"{row['segmenter']} on {row['device']}: {row['fps']:.1f} fps "
            f"(segment median {row['segment_ms']['p50']:.1f} ms, frame → obstacles "
            f"p50 {row['latency_ms']['p50']:.1f} ms p99 {row['latency_ms']['p99']:.1f} ms)"
        )
    if report.get("service"):
        s = report["service"]
        print(
            f"service (opencv, over zenoh): camera frame → obstacles published p50 "
            f"{s['latency_ms']['p50']:.1f} ms, p99 {s['latency_ms']['p99']:.1f} ms"
        )
    print(f"wrote {args.out}")
    return 0


def _run_real(args: argparse.Namespace, which: list[str] | None) -> int:
    import json

    from polyhop.commands.bench import error, write_report
    from polyhop.tools.bench_perception_real import (
        DEFAULT_SET,
        LabelError,
        bench_perception_real,
        format_table,
        load_labels,
    )

    folder = args.images if args.images is not None else DEFAULT_SET
    try:
        load_labels(folder)  # refused before any segmenter is opened
    except LabelError as e:
        return error("perception", f"--real: {e}")
    if args.weights is not None:
        if not args.weights.is_file():
            return error("perception", f"--weights {args.weights}: no such file")
        if which is not None and "promptable" not in which:
            return error(
                "perception", "--weights is for the promptable segmenter: add it to --segmenters"
            )
    report = bench_perception_real(which, folder, promptable_weights=args.weights)
    if write_report("perception", args.out, json.dumps(report, indent=1) + "\n"):
        return 2
    print(format_table(report))
    print(f"wrote {args.out}")
    if args.weights is not None:  # asked for: a skip is a failure, not a row
        row = next(r for r in report["segmenters"] if r["segmenter"] == "promptable")
        if "skipped" in row:
            return error("perception", f"--weights {args.weights}: {row['skipped']}")
    return 0
