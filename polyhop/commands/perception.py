"""``polyhop perception detect|train``: run segmentation once, or train the promptable model.

Examples:

    polyhop perception detect frame.png --out obstacles.json --overlay overlay.png
    polyhop perception detect run/video.mkv --calib run/calib.yaml --frame 10 --out obs.json
    polyhop perception detect frame.png --segmenter promptable --prompt 320,240 --out obs.json
    polyhop perception train --scenes 200            # writes ./promptable-<time>.pt
    polyhop perception train --out my.pt --overwrite

``detect`` prints one line per obstacle and writes the obstacles as JSON: world coordinates in
metres with ``--calib``, pixel coordinates ``(u, v)`` without (for tuning the segmenter).

Exit status:

* ``detect``: 0 the obstacles were written; 2 a bad config, ``--set``, ``--segmenter`` or
  ``--prompt``, a missing or unreadable source or calibration, no frame ``--frame``, an
  ``--out`` or ``--overlay`` that cannot be written (checked before segmenting), or bad
  arguments.
* ``train``: 0 the weights were written; 2 bad arguments, checked before anything is rendered:
  a ``--device`` that is not cpu, cuda, cuda:N or mps or is not available here, a
  ``--scenes``, ``--steps``, ``--batch`` or ``--threads`` below 1, a negative ``--seed``, an
  ``--out`` or ``--cache`` that cannot be written, an ``--out`` that exists (without
  ``--overwrite``).

``train`` writes to a new file unless told otherwise (``./promptable-<time>.pt``; the shipped
weights are never replaced by default) and shows its progress on a terminal.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path

from polyhop.tools.train import TrainOptions

log = logging.getLogger(__name__)

__all__ = ["register", "run_detect", "run_train"]

DETECT_DOC = """Segment one image or video frame and write the obstacles as JSON (world coordinates
with --calib, pixels without).

Exit status: 0 the obstacles were written; 2 a bad config, --set, --segmenter or --prompt, a
missing or unreadable source or calibration, no frame --frame, an --out or --overlay that
cannot be written (checked before segmenting), or bad arguments.
"""

TRAIN_DOC = """Train the promptable segmentation model on rendered sim scenes and on composites
of shapes over real-texture floors, with the camera's effects (exposure, white balance, blur,
noise, vignetting, lens distortion, JPEG, greyscale) drawn on every sample. Reports the IoU on
held-out renders and, in a checkout, the recall on the real photographs of tests/data/real.

Exit status: 0 the weights were written; 2 bad arguments, checked before anything is rendered:
a --device that is not cpu, cuda, cuda:N or mps or is not available here, a --scenes, --steps,
--batch or --threads below 1, a negative --seed or --composites, an --out or --cache that
cannot be written.
"""

_TRAIN = TrainOptions()  # the defaults of `perception train`

_DEVICE = re.compile(r"cpu|cuda(:\d+)?|mps")


def _device(text: str) -> str:
    """``--device``: cpu, cuda, cuda:N or mps (whether it is there: :func:`_device_problem`)."""
    if not _DEVICE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"expected cpu, cuda, cuda:N or mps, got {text!r}")
    return text


def _at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    return parse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "perception",
        help="perception tools: detect obstacles once, train",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="perception_command", metavar="TOOL")
    which.required = True

    d = which.add_parser(
        "detect",
        help="segment one image or video frame → obstacles.json",
        description=DETECT_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    d.add_argument("source", help="image, video or folder of images")
    d.add_argument("--calib", type=Path, default=None, help="calibration (world coordinates)")
    d.add_argument("--out", type=Path, required=True, metavar="obstacles.json")
    d.add_argument(
        "--overlay",
        type=Path,
        default=None,
        metavar="out.png",
        help="also write the frame with masks and polygons drawn",
    )
    d.add_argument("--frame", type=int, default=0, metavar="N", help="frame of a video (default 0)")
    d.add_argument("--segmenter", default=None, help="opencv | promptable | sam2 (default: config)")
    d.add_argument(
        "--prompt",
        action="append",
        default=[],
        metavar="U,V[,LABEL]",
        help="click prompt in pixels (repeatable; label 1 obstacle, 0 not)",
    )
    d.add_argument("--config", type=Path, default=None, help="perception config YAML")
    d.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. segmenter.min_chroma=12",
    )
    d.set_defaults(func=run_detect)

    t = which.add_parser(
        "train",
        help="train the promptable model on rendered sim scenes",
        description=TRAIN_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    t.add_argument(
        "--out",
        type=Path,
        default=None,
        help="weights file to write (default: a new ./promptable-<time>.pt)",
    )
    t.add_argument(
        "--overwrite", action="store_true", help="replace --out if it exists (else an error)"
    )
    t.add_argument(
        "--scenes", type=_at_least(1), default=_TRAIN.scenes, help="rendered training scenes"
    )
    t.add_argument(
        "--composites",
        type=_at_least(0),
        default=_TRAIN.composites,
        help="composite scenes on real-texture floors, drawn from as often as the renders "
        "(0: renders only)",
    )
    t.add_argument(
        "--no-augment",
        action="store_true",
        help="no camera effects (exposure, white balance, blur, noise, vignetting, lens "
        "distortion, JPEG, greyscale): a light jitter only",
    )
    t.add_argument("--steps", type=_at_least(1), default=_TRAIN.steps, help="optimiser steps")
    t.add_argument("--batch", type=_at_least(1), default=_TRAIN.batch)
    t.add_argument("--threads", type=_at_least(1), default=_TRAIN.threads, help="torch CPU threads")
    t.add_argument(
        "--device",
        type=_device,
        default=None,
        help="cpu | cuda | cuda:N | mps (default: cuda when present)",
    )
    t.add_argument("--seed", type=_at_least(0), default=0)
    t.add_argument("--cache", type=Path, default=None, help="keep the rendered dataset here")
    t.set_defaults(func=run_train)


def run_detect(args: argparse.Namespace) -> int:
    import cv2

    from polyhop.commands.common import output_problem
    from polyhop.config import ConfigError
    from polyhop.perception.cameras import camera_for_source
    from polyhop.perception.config import load_perception_config
    from polyhop.perception.errors import PerceptionError
    from polyhop.perception.pipeline import Perception, draw_overlay
    from polyhop.perception.segmenter import parse_prompt

    why = output_problem(args.out, "--out")
    if why is None and args.overlay is not None:
        why = output_problem(args.overlay, "--overlay")
        if why is None and not cv2.haveImageWriter(str(args.overlay)):
            kind = repr(args.overlay.suffix) if args.overlay.suffix else "a name without suffix"
            why = f"--overlay {args.overlay}: cv2 cannot write {kind} (use .png or .jpg)"
    if why:
        print(f"polyhop perception detect: error: {why}", file=sys.stderr)
        return 2
    overrides = list(args.overrides)
    if args.segmenter:
        overrides.insert(0, f"segmenter={{type: {args.segmenter}}}")
    if args.calib is not None:
        overrides.append(f"calibration={args.calib}")
    try:
        cfg = load_perception_config(args.config, overrides=overrides)
        prompts = [parse_prompt(p) for p in args.prompt]
        cam = camera_for_source(args.source)
        with cam:
            frame = None
            for _ in range(args.frame + 1):
                frame = cam.read()
                if frame is None:
                    break
        if frame is None:
            raise PerceptionError(f"{args.source!r} has no frame {args.frame}")
        with Perception(cfg) as per:
            result = per.process(frame, prompts)
    except (ConfigError, PerceptionError) as e:
        print(f"polyhop perception detect: error: {e}", file=sys.stderr)
        return 2
    try:
        result.save_json(
            args.out,
            source=str(args.source),
            calibration=str(args.calib) if args.calib else None,
            segmenter=cfg.segmenter.type,
        )
    except OSError as e:
        print(
            f"polyhop perception detect: error: --out {args.out}: cannot write: {e.strerror or e}",
            file=sys.stderr,
        )
        return 2
    unit = "m" if result.frame == "world" else "px"
    for i, p in zip(result.ids, result.polygons):
        c = p.mean(axis=0)
        print(f"obstacle {i}: {len(p)} vertices, centre ({c[0]:.3f}, {c[1]:.3f}) {unit}")
    print(
        f"{len(result.polygons)} obstacles ({result.frame} frame) in "
        f"{result.timings_ms['total']:.1f} ms; wrote {args.out}"
    )
    if args.overlay is not None:
        try:
            args.overlay.parent.mkdir(parents=True, exist_ok=True)
            written = cv2.imwrite(
                str(args.overlay), draw_overlay(frame.image, result, per.calibration)
            )
        except OSError as e:
            log.debug("overlay: %s", e)
            written = False
        if not written:
            print(
                f"polyhop perception detect: error: --overlay {args.overlay}: cannot write",
                file=sys.stderr,
            )
            return 2
        print(f"wrote {args.overlay}")
    return 0


def _device_problem(device: str | None) -> str | None:
    """Why ``--device`` cannot be used here (torch is imported only for cuda and mps)."""
    if device is None or device == "cpu":
        return None
    try:
        import torch
    except ImportError:
        return f"--device {device}: torch is not installed here (the perception extra)"

    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            return (
                f"--device {device}: CUDA is not available here (torch {torch.__version__}"
                f"{' built without CUDA' if torch.version.cuda is None else ', no GPU'}); "
                f"use --device cpu"
            )
        n = torch.cuda.device_count()
        if ":" in device and int(device.split(":")[1]) >= n:
            return f"--device {device}: there are {n} CUDA device(s) here (cuda:0..cuda:{n - 1})"
    elif device == "mps" and not torch.backends.mps.is_available():
        return f"--device {device}: MPS (Apple GPU) is not available here; use --device cpu"
    return None


def run_train(args: argparse.Namespace) -> int:
    from polyhop.commands.common import output_problem

    why = (
        (args.out is not None and output_problem(args.out, "--out"))
        or (
            args.out is not None
            and args.out.exists()
            and not args.overwrite
            and f"--out {args.out}: exists (pass --overwrite to replace it)"
        )
        or (args.cache is not None and output_problem(args.cache, "--cache", folder=True))
        or _device_problem(args.device)
    )
    if why:
        print(f"polyhop perception train: error: {why}", file=sys.stderr)
        return 2
    from polyhop.tools.train import train

    opts = TrainOptions(
        out=args.out,
        scenes=args.scenes,
        steps=args.steps,
        batch=args.batch,
        threads=args.threads,
        device=args.device,
        seed=args.seed,
        cache=args.cache,
        composites=args.composites,
        augment=not args.no_augment,
    )
    report = train(opts)
    print(
        f"trained {report['steps']} steps in {report['train_s']:.0f} s on {report['device']}; "
        f"held-out IoU mean {report['heldout_iou_mean']:.3f} (min {report['heldout_iou_min']:.3f})"
        + (
            f"; real photographs: recall {report['real_recall']:.1%} of {report['real_objects']}"
            f", {report['real_false_positives']} false positives"
            if "real_recall" in report
            else ""
        )
        + f"; wrote {report['weights']} ({report['weights_bytes'] / 1e6:.2f} MB)"
    )
    return 0
