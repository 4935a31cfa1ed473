"""``polyhop replay VIDEO --calib C [--realtime | --fast]``: a recording through perception;
``polyhop replay --bus FILE.mcap [--speed X | --speed max] [--kinds K,...]``: a bus recording
back onto the bus.

**A video** (``polyhop record``): runs the perception service in this process with the video as
its camera and publishes the ``obstacles`` on the bus (zenoh profile ``--zenoh``, namespace
``--ns``), exactly as the live service would — the planner and the rest of the stack cannot tell
the difference. ``--realtime`` (default) paces frames to the video's clock; ``--fast`` processes
them back to back. The perception config defaults to ``perception.yaml`` next to the video
(``polyhop record`` writes one), else ``configs/perception/default.yaml``. ``--out FILE.jsonl``
also writes every frame's obstacles; ``--no-bus`` only does that (no zenoh).

**A bus recording** (``--bus``, from ``polyhop up --record-bus``: ``RUN_DIR/bus.mcap``): puts its
messages back on the bus as the very bytes recorded (header, run id, ``seq``, stamps), in
receive-time order, at the recorded pace times ``--speed`` (``max``: back to back), so a
planner or an MPC started on its own (``polyhop service planner --scenario S``) runs against a
recorded session without the sim. ``--kinds obstacles,state,goal`` replays only those (default:
every kind but ``status``, the recorded services' heartbeats). The services accept the
recording's run id when started without ``--run-id``; ``--run-id HEX`` stamps another on every
message. It first waits up to ``--wait-subscriber`` seconds (default 2) until every key it
replays has a subscriber. Note that ``--speed max`` can exceed a service's input rate limit
(1000 messages/s per input; the excess is dropped, counted ``dropped.rate.<input>``).

Exit status (a video): 0 the video was replayed; 1 the bus cannot be opened, or the perception
service failed while replaying; 2 a missing or corrupt video, no or a bad calibration, config or
zenoh profile, ``--no-bus`` without ``--out``, or bad arguments.
Exit status (``--bus``): 0 every selected message was put back; 1 the bus cannot be opened;
2 a missing file, a file that is not MCAP or not a polyhop bus recording, an unknown kind in
``--kinds``, a bad ``--speed`` or ``--run-id``, an unknown or authenticated zenoh profile (its
access rules let no one identity publish every key), an option of the video replay, or bad
arguments; 130 interrupted (Ctrl-C, SIGTERM) before the end.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "replay",
        help="feed a recorded video through perception, publish obstacles; or play a bus "
        "recording (--bus) back onto the bus",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = p.add_mutually_exclusive_group()
    source.add_argument(
        "video", type=Path, nargs="?", default=None, help="a recorded video (`polyhop record`)"
    )
    source.add_argument(
        "--bus",
        type=Path,
        default=None,
        metavar="FILE.mcap",
        help="a bus recording (`polyhop up --record-bus`: RUN_DIR/bus.mcap) to play back",
    )
    p.add_argument(
        "--calib", type=Path, default=None, metavar="C", help="a video's calibration YAML"
    )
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
        "--speed",
        default=None,
        metavar="X|max",
        help="--bus: play at X times the recorded pace (default 1), or max: back to back",
    )
    p.add_argument(
        "--kinds",
        default=None,
        metavar="K,...",
        help="--bus: replay only these message kinds, e.g. obstacles,state,goal (default: "
        "every kind but status)",
    )
    p.add_argument(
        "--run-id",
        default=None,
        metavar="HEX",
        help="--bus: stamp this run id (64-bit hex) on every message instead of the recorded one",
    )
    p.add_argument(
        "--wait-subscriber",
        type=float,
        default=None,
        metavar="S",
        help="wait up to S seconds for subscribers before starting: of obstacles (a video; "
        "default 0), of every replayed key (--bus; default 2)",
    )
    p.add_argument("--zenoh", default="local", metavar="PROFILE")
    p.add_argument(
        "--ns",
        default=None,
        metavar="ROBOT",
        help="robot namespace (default: archer; --bus: the recorded one)",
    )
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


def _refuse(what: str) -> int:
    print(f"polyhop replay: error: {what}", file=sys.stderr)
    return 2


def run(args: argparse.Namespace) -> int:
    if args.bus is not None:
        return _replay_recording(args)
    if args.video is None:
        return _refuse("give a VIDEO (through perception) or --bus FILE.mcap (a bus recording)")
    given = [
        flag
        for flag, value in (
            ("--speed", args.speed),
            ("--kinds", args.kinds),
            ("--run-id", args.run_id),
        )
        if value is not None
    ]
    if given:
        return _refuse(f"{given[0]} is for --bus (a bus recording), not a video")
    if args.calib is None:
        return _refuse("a VIDEO needs --calib C (its calibration YAML)")
    if args.ns is None:
        args.ns = "archer"
    if args.wait_subscriber is None:
        args.wait_subscriber = 0.0
    return _replay_video(args)


def _replay_video(args: argparse.Namespace) -> int:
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


# ----------------------------------------------------------------------------- a bus recording
def _speed(text) -> float:
    """``--speed``: a number > 0 (finite) or ``max`` (``inf``).

    Raises:
        ValueError: anything else.
    """
    if text is None:
        return 1.0
    if str(text).strip().lower() == "max":
        return math.inf
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"--speed {text!r}: must be a number > 0 or max")
    return v


def _replay_recording(args: argparse.Namespace) -> int:
    """``--bus FILE``: check everything, open the bus, play (see the module docstring)."""
    from polyhop.deploy.bus import Bus, BusError, key_for, load_profile
    from polyhop.deploy.bus_mcap import RecordingError, open_recording, parse_kinds, play
    from polyhop.signals import SignalStop

    video_only = [
        flag
        for flag, given in (
            ("--calib", args.calib is not None),
            ("--fast", not args.realtime),
            ("--config", args.config is not None),
            ("--set", bool(args.overrides)),
            ("--out", args.out is not None),
            ("--no-bus", args.no_bus),
            ("--run-dir", args.run_dir is not None),
        )
        if given
    ]
    if video_only:
        return _refuse(f"{video_only[0]} is for a video replay, not --bus")
    try:
        speed = _speed(args.speed)
        kinds = parse_kinds(args.kinds)
        run_id = None
        if args.run_id is not None:
            try:
                run_id = int(args.run_id, 16)
            except ValueError:
                run_id = -1
            if not 0 <= run_id < 1 << 64:
                raise ValueError(f"--run-id {args.run_id!r}: not a 64-bit hexadecimal run id")
        wait = 2.0 if args.wait_subscriber is None else args.wait_subscriber
        if not (math.isfinite(wait) and wait >= 0):
            raise ValueError(f"--wait-subscriber {wait!r}: must be >= 0 seconds")
        info = open_recording(args.bus)
        robot = args.ns or info.metadata.get("robot") or "archer"
        key_for(robot, "x")  # a valid namespace
    except (ValueError, RecordingError) as e:
        return _refuse(str(e))
    missing = [k for k in kinds if k not in info.kinds]
    if args.kinds is not None and missing:
        log.warning("replay: %s has no %s messages", args.bus, ", ".join(missing))
    try:
        profile = load_profile(args.zenoh)
    except BusError as e:
        return _refuse(str(e))
    if profile.tls_dir is not None:
        return _refuse(
            f"zenoh profile {args.zenoh!r} authenticates the bus: its access rules let each "
            f"process publish only its own keys, so no one identity may replay them all; "
            f"replay on a profile without TLS (e.g. local, or a copy of the run's zenoh.json5)"
        )
    bus = Bus(profile, None, robot)
    try:
        bus.open()
    except BusError as e:
        print(f"polyhop replay: error: {e}", file=sys.stderr)
        return 1
    import threading

    stop = threading.Event()
    n = sum(c for t, c in (info.counts or {}).items() if info.channels.get(t) in kinds)
    print(
        f"polyhop replay: {args.bus}: {n if info.counts is not None else 'unindexed, ?'} "
        f"messages of {', '.join(k for k in kinds if k in info.kinds) or 'no selected kind'}, "
        f"{info.duration_s:.1f} s recorded, at "
        f"{'max speed' if math.isinf(speed) else f'{speed:g}x'} onto polyhop/{robot}/...",
        flush=True,
    )
    try:
        with SignalStop(lambda _s: stop.set()):
            result = play(
                args.bus,
                bus,
                kinds=kinds,
                speed=speed,
                robot=robot if args.ns else None,
                run_id=run_id,
                wait_subscriber_s=wait,
                stop=stop,
            )
    finally:
        bus.close()
    per_kind = ", ".join(f"{k} {c}" for k, c in result.counts.items() if c)
    print(
        f"replayed {result.total} messages ({per_kind or 'none'}) in {result.wall_s:.1f} s "
        f"({result.recorded_s:.1f} s recorded)" + ("; interrupted" if result.interrupted else ""),
        flush=True,
    )
    return 130 if result.interrupted else 0
