"""``polyhop replay VIDEO --calib C [--realtime | --fast]``: a recording through perception.

Runs the perception service in this process with the video as its camera and publishes the
``obstacles`` on the bus (zenoh profile ``--zenoh``, namespace ``--ns``), exactly as the live
service would — the planner and the rest of the stack cannot tell the difference. ``--realtime``
(default) paces frames to the video's clock; ``--fast`` processes them back to back. The
perception config defaults to ``perception.yaml`` next to the video (``polyhop record`` writes
one), else ``configs/perception/default.yaml``. ``--out FILE.jsonl`` also writes every frame's
obstacles; ``--no-bus`` only does that (no zenoh).

Exit status: 0 the video was replayed; 1 the bus cannot be opened, or the perception service
failed while replaying; 2 a missing or corrupt video, a bad calibration, config or zenoh
profile, ``--no-bus`` without ``--out``, or bad arguments.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="feed a recorded video through perception, publish obstacles",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("video", type=Path)
    p.add_argument("--calib", type=Path, required=True, metavar="C", help="calibration YAML")
    pace = p.add_mutually_exclusive_group()
    pace.add_argument(
        "--realtime",
        dest="realtime",
        action="store_true",
        default=True,
        help="pace frames to the video's clock (default)",
    )
    pace.add_argument(
        "--fast", dest="realtime", action="store_false", help="process frames as fast as possible"
    )
    p.add_argument("--config", type=Path, default=None, help="perception config YAML")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a perception config value (repeatable)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="FILE.jsonl",
        help="write every frame's obstacles (world frame) here",
    )
    p.add_argument("--no-bus", action="store_true", help="do not publish (with --out)")
    p.add_argument("--run-dir", type=Path, default=None, help="write metrics/perception.json")
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=0.0,
        metavar="S",
        help="wait up to S seconds for a subscriber of obstacles before starting",
    )
    p.add_argument("--zenoh", default="local", metavar="PROFILE")
    p.add_argument("--ns", default="archer", metavar="ROBOT")
    p.set_defaults(func=run)


def _config_path(args: argparse.Namespace) -> Path:
    if args.config is not None:
        return args.config
    side = args.video.parent / "perception.yaml"
    if side.is_file():
        log.info("replay: using %s", side)
        return side
    from polyhop.perception.config import DEFAULT_CONFIG

    return DEFAULT_CONFIG


def run(args: argparse.Namespace) -> int:
    from polyhop.config import ConfigError
    from polyhop.perception.calibration import load_calibration
    from polyhop.perception.errors import PerceptionError

    if args.no_bus and args.out is None:
        print("polyhop replay: error: --no-bus needs --out", file=sys.stderr)
        return 2
    cfg_path = _config_path(args)
    overrides = [
        f"camera={{type: video, path: '{args.video}', realtime: "
        f"{'true' if args.realtime else 'false'}}}",
        f"calibration='{args.calib}'",
    ] + list(args.overrides)
    try:
        from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
        from polyhop.perception.config import load_perception_config

        cfg = load_perception_config(cfg_path, overrides=overrides)
        load_calibration(args.calib)
        if not isinstance(cfg.camera, VideoCameraConfig):  # an override replaced the video
            print(
                f"polyhop replay: error: the camera is the replayed video; an override made it "
                f"{cfg.camera.type!r}",
                file=sys.stderr,
            )
            return 2
        VideoCamera(cfg.camera).open().close()  # a missing or corrupt video fails here, clearly
    except (ConfigError, PerceptionError) as e:
        print(f"polyhop replay: error: {e}", file=sys.stderr)
        return 2
    if args.no_bus:
        return _replay_offline(cfg, args.out)
    return _replay_bus(args, cfg_path, overrides)


def _replay_offline(cfg, out: Path) -> int:
    from polyhop.perception.pipeline import Perception
    from polyhop.perception.registry import create

    n = 0
    out.parent.mkdir(parents=True, exist_ok=True)
    with create("camera", cfg.camera) as cam, Perception(cfg) as per, out.open("w") as f:
        for frame in cam:
            res = per.process(frame)
            f.write(json.dumps(res.to_json()) + "\n")
            n += 1
    print(f"replayed {n} frames; wrote {out}")
    return 0


def _replay_bus(args: argparse.Namespace, cfg_path: Path, overrides: list[str]) -> int:
    from polyhop.deploy.bus import Bus, BusError, load_profile
    from polyhop.deploy.perception_service import PerceptionService, PerceptionServiceConfig
    from polyhop.deploy.service import Runner, RunnerConfig, ServiceContext

    config = PerceptionServiceConfig(
        rate_hz=60.0 if args.realtime else 1000.0,
        perception_config=str(cfg_path.resolve()),
        perception_overrides=tuple(overrides),
        wait_for_subscriber_s=max(args.wait_subscriber, 0.0),
    )
    try:
        profile = load_profile(args.zenoh)
        profile.check_identity("perception")  # replay publishes as perception
    except BusError as e:
        print(f"polyhop replay: error: {e}", file=sys.stderr)
        return 2
    if args.run_dir is not None:
        args.run_dir.mkdir(parents=True, exist_ok=True)
    bus = Bus(profile, "perception", args.ns, mode="replay")
    try:
        bus.open()
    except BusError as e:
        print(f"polyhop replay: error: {e}", file=sys.stderr)
        return 1
    out = None
    try:
        ctx = ServiceContext(name="perception", bus=bus, run_dir=args.run_dir, mode="hardware")
        service = PerceptionService(config, ctx)
        runner = Runner(service, RunnerConfig(rate_hz=config.rate_hz))
        service.on_finished = runner.stop
        if args.out is not None:
            out = args.out.open("w")
            _tee(service, out)
        code = runner.run()
    finally:
        bus.close()
        if out is not None:
            out.close()
    print(
        f"replayed {service.counters['frames']} frames, published "
        f"{service.counters['published']} obstacle sets"
    )
    return code


def _tee(service, out) -> None:
    """Also write each processed frame's obstacles to ``out`` (wraps the pipeline)."""
    original = None

    def configure_and_wrap() -> None:
        nonlocal original
        configure()
        per = service.perception
        original = per.process

        def process(frame, prompts=None):
            res = original(frame, prompts)
            out.write(json.dumps(res.to_json()) + "\n")
            return res

        per.process = process

    configure = service.configure
    service.configure = configure_and_wrap
