"""``polyhop record --source sim --scenario S --duration D --out DIR``: a perception test set.

Renders the scenario's sim scene (its floor, camera and obstacle prisms, plus ArUco floor
markers and a shadow-casting light) and writes ``DIR/video.mkv`` (FFV1, lossless), the
calibration computed from the first frame (``calib.yaml``), the marker file, the ground-truth
obstacle polygons of every frame (``frames.jsonl``) and ``perception.yaml`` for replay.

Examples:

    polyhop record --source sim --scenario configs/scenarios/demo-forest.yaml --duration 5 --out rec
    polyhop record --source sim --scenario S --duration 8 --moving 3 --lighting varying --out rec2

Exit status: 0 recorded; 2 a bad scenario or robot config, an option value out of range
(``--duration`` not above 0, ``--fps`` outside (0, 120], ``--moving`` below 0), an ``--out``
folder that cannot be created or written (checked before rendering), the video cannot be
written or its first frame cannot be calibrated, or bad arguments.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "record",
        help="record a sim scene: video, calibration, ground truth",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--source",
        choices=("sim",),
        default="sim",
        help="what to record (sim: render the scenario's sim scene)",
    )
    p.add_argument("--scenario", type=Path, required=True)
    p.add_argument("--duration", type=float, required=True, metavar="S", help="seconds")
    p.add_argument("--out", type=Path, required=True, metavar="DIR")
    p.add_argument("--fps", type=float, default=10.0, help="frames per second (default 10)")
    p.add_argument(
        "--moving",
        type=int,
        default=0,
        metavar="N",
        help="the first N obstacles move (default 0: static)",
    )
    p.add_argument("--lighting", choices=("fixed", "varying"), default="fixed")
    p.add_argument("--codec", choices=("ffv1", "mjpg", "mp4v"), default="ffv1")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--robot", type=Path, default=None, help="robot config (camera, prism height)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:

    from polyhop.commands.common import output_problem

    why = output_problem(args.out, "--out", folder=True)
    if why:
        print(f"polyhop record: error: {why}", file=sys.stderr)
        return 2
    from polyhop.headless import HeadlessGLError, ensure_headless_gl

    try:
        ensure_headless_gl()
    except HeadlessGLError as e:
        print(f"polyhop record: error: {e}", file=sys.stderr)
        return 1
    from polyhop.perception.errors import PerceptionError
    from polyhop.planning.scenario import ScenarioError
    from polyhop.tools.record import RecordOptions, record_sim

    try:
        opts = RecordOptions(
            scenario=args.scenario,
            out=args.out,
            duration_s=args.duration,
            fps=args.fps,
            moving=args.moving,
            lighting=args.lighting,
            codec=args.codec,
            seed=args.seed,
            robot=args.robot,
        )
        info = record_sim(opts)
    except (ValueError, ScenarioError, PerceptionError) as e:
        print(f"polyhop record: error: {e}", file=sys.stderr)
        return 2
    print(
        f"recorded {info['frames']} frames ({info['size'][0]}x{info['size'][1]}, "
        f"{info['fps']:g} fps, {info['codec']}) in {info['render_s']:.1f} s; calibration "
        f"{info['calibration_rms_px']:.3f} px RMS; wrote {args.out}/"
    )
    return 0
