"""``polyhop up --mode sim --scenario S [--duration D] [--run-dir DIR]``: the whole stack.

Starts every service of the mode (``deploy/graph.yaml``) as its own process, prefixes their
logs, restarts a crashed one with back-off (and gives up after a few tries), stops everything
on Ctrl-C, and writes the run directory: ``summary.json``, ``robot.npz``, ``obstacles.jsonl``,
``recording.rrd`` (view with ``rerun recording.rrd``), ``logs/<service>.log`` and
``metrics/<service>.json``; with ``--record-bus`` also ``bus.mcap``, every message of the bus
(``polyhop replay --bus``).

Every run has an identity (``run_id``, printed and written to ``launch.json``): its services
ignore other runs' messages, and ``polyhop status --run DIR`` / ``polyhop goal --run DIR``
talk to it. A run ends with one verdict line and ``summary.json``; ``polyhop summary DIR``
rebuilds the summary from the run directory (e.g. after the launcher was killed).

Exit status: 0 the run succeeded; 1 it failed: the robot fell or touched an obstacle, a
service kept failing or hung, a critical service (the sim) died, or, with ``--stop-at-goal``,
the goal was not reached; 2 bad arguments, graph or config (also a service that refused its
configuration once started, e.g. a workspace too large for the planner's graph), a scenario the
robot cannot run
(limits beyond its own, a start or goal inside an obstacle), missing bus certificates, or the
ports it needs are taken (another stack is running: ``polyhop status``; or pass
``--isolated``); in hardware mode also no ``--site``, a site config that is malformed or that
the robot cannot use (a workspace its tracking tube leaves no room in, a goal outside it, a
workspace the camera does not see), no calibration, no camera source (no such device or video),
or no usable ``link.key_file`` for the robot link; 130 interrupted before the stack started.
``--check`` runs every one of those checks and exits 0 (ready) or 2 without starting or writing
anything.

Hardware mode (docs/hardware.md): ``polyhop up --mode hardware --site SITE.yaml`` runs the
stack against the real robot with no scenario file: the obstacles come from the overhead
camera, the start is the robot's measured state, the workspace (and an optional first goal)
from the site config; give goals with ``polyhop goal X Y``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path

from polyhop.commands.service import add_stack_args
from polyhop.resources import shipped_config

log = logging.getLogger(__name__)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "up",
        help="start the whole stack (every service a process)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--mode",
        choices=("sim", "hardware", "replay"),
        default="sim",
        help="sim: MuJoCo robot and ground-truth obstacles; hardware: the real robot "
        "link and the camera, in the --site config's workspace; replay: a recorded video "
        "through perception, the MuJoCo robot (with the recording's --scenario)",
    )
    p.add_argument(
        "--video",
        type=Path,
        default=None,
        help="replay mode: the recorded video (from `polyhop record`)",
    )
    p.add_argument(
        "--calib",
        type=Path,
        default=None,
        help="replay mode: its calibration (default: calib.yaml beside the video)",
    )
    p.add_argument(
        "--scenario",
        type=Path,
        default=None,
        help="sim and replay modes: the scenario file (default: the built-in demo, "
        "configs/scenarios/forest-small.yaml, with its planner config)",
    )
    p.add_argument(
        "--site",
        type=Path,
        default=None,
        help="hardware mode (required): the site config, i.e. the workspace, the optional "
        "goal, the overhead camera's calibration and source (configs/sites/example.yaml, "
        "docs/hardware.md)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after S seconds (default: run until Ctrl-C)",
    )
    p.add_argument(
        "--stop-at-goal",
        action="store_true",
        help="stop once the simulated robot has reached the goal",
    )
    p.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="run directory (default: runs/<date>-<time>-<scenario>)",
    )
    p.add_argument(
        "--graph", type=Path, default=None, help="process graph (default deploy/graph.yaml)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="override a service config value, e.g. --set planner.rate_hz=20",
    )
    p.add_argument(
        "--config",
        dest="configs",
        action="append",
        default=[],
        metavar="SERVICE=PATH",
        help="use another config file for a service, e.g. "
        "--config planner=configs/services/planner-small.yaml",
    )
    p.add_argument(
        "--isolated",
        action="store_true",
        help="use free loopback ports for zenoh and the robot link (several stacks "
        "on one machine); the profile is written to RUN_DIR/zenoh.json5",
    )
    p.add_argument(
        "--check",
        action="store_true",
        help="check everything a run needs (graph, every service config with the "
        "overrides, the scenario for the robot, the bus's TLS files, free ports) "
        "and exit without starting or writing anything",
    )
    p.add_argument(
        "--quiet",
        action="store_true",
        help="do not echo the services' output (it is still in logs/)",
    )
    p.add_argument(
        "--record-bus",
        action="store_true",
        help="also run the record service: every message of polyhop/<robot>/** to "
        "RUN_DIR/bus.mcap (MCAP; `polyhop replay --bus RUN_DIR/bus.mcap` plays it back; "
        "docs/deploy.md, Recording the bus)",
    )
    p.add_argument(
        "--ros2",
        action="store_true",
        help="also run the ros2 service: odometry, tf, obstacles and paths as ROS 2 topics over "
        "rmw_zenoh, goals from rviz's goal_pose (docs/ros2.md); any --set ros2.KEY=VALUE or "
        "--config ros2=PATH turns it on too",
    )
    add_stack_args(p)
    p.set_defaults(func=run, zenoh=None)


DEMO_SCENARIO = shipped_config("scenarios", "forest-small.yaml")  # the built-in demo
DEMO_PLANNER = shipped_config("services", "planner-small.yaml")  # and its planner


def _with_configs(graph, pairs: list[str], mode: str):
    """The graph with ``SERVICE=PATH`` config replacements for ``mode``."""
    services = dict(graph.services)
    for text in pairs:
        name, sep, path = text.partition("=")
        if not sep or name not in services or not path:
            raise ValueError(
                f"--config {text!r}: must be SERVICE=PATH with SERVICE one of {', '.join(services)}"
            )
        if not Path(path).is_file():
            raise ValueError(f"--config {text!r}: no such file")
        spec = services[name]
        services[name] = dataclasses.replace(
            spec, configs={**spec.configs, mode: str(Path(path).resolve())}
        )
    return dataclasses.replace(graph, services=services)


def _check_scenario_for_the_robot(scenario, robot) -> None:
    """What a run would find out only once the robot stands there: limits beyond the robot's,
    a start or goal inside an obstacle inflated by the margin (the planner's own exact test).

    Raises:
        ScenarioError: naming the field.
    """
    import numpy as np

    from polyhop.planning.cut import points_hit
    from polyhop.planning.limits import resolve_limits
    from polyhop.planning.obstacles import ObstacleSet
    from polyhop.planning.scenario import ScenarioError

    limits = resolve_limits(robot, scenario)  # a robot drives these plans: its limits at most
    obs = ObstacleSet.from_polygons(list(scenario.obstacles), limits.margin_m)
    pts = np.array([scenario.start[:2], scenario.goal[:2]], dtype=float)
    hits = points_hit(pts, obs)
    for name, hit, xy in (("start", hits[0], pts[0]), ("goal", hits[1], pts[1])):
        if hit:
            raise ScenarioError(
                f"({xy[0]:g}, {xy[1]:g}) is inside an obstacle inflated by the "
                f"robot's margin {limits.margin_m:.3f} m: the robot would touch "
                f"it",
                field=name,
                source=f"scenario {scenario.name}",
            )


def _recorded_scenario(video: Path) -> Path | None:
    """The scenario named by ``recording.json`` beside a `polyhop record` video, if any."""
    info = video.parent / "recording.json"
    try:
        path = Path(json.loads(info.read_text())["scenario"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return path if path.is_file() else None


def _replay_overrides(args: argparse.Namespace) -> list[str]:
    """The run's ``--set`` lines for replay mode: the mode's, pointing the perception service at
    the recorded video, then the user's, which win. A user's ``perception.perception_overrides``
    list is appended to the mode's (its edits apply after the video camera and calibration, so
    ``["segmenter.type=promptable"]`` keeps the video, and ``["camera={...}"]`` replaces it).

    Raises:
        ValueError: no ``--video``, a video / calibration file that does not exist, or a
            ``perception.perception_overrides`` value that is not a list of strings.
    """
    import json

    import yaml

    if args.video is None:
        raise ValueError("--mode replay needs --video VIDEO (a `polyhop record` video)")
    video = args.video.resolve()
    calib = (args.calib or video.parent / "calib.yaml").resolve()
    for what, path in (("--video", video), ("--calib", calib)):
        if not path.is_file():
            raise ValueError(f"{what} {path}: no such file")
    side = video.parent / "perception.yaml"  # `polyhop record` writes it (prism height, ...)
    base = [f"perception.perception_config={side}"] if side.is_file() else []
    # YAML inside YAML: the service's list holds `camera={...}` edits of the perception config
    # paced like the camera it was, and looped so a short recording keeps the stack fed
    edits = [
        f"camera={{type: video, path: '{video}', realtime: true, loop: true}}",
        f"calibration='{calib}'",
    ]
    key = "perception.perception_overrides="
    rest = []
    for o in args.overrides:
        if not o.startswith(key):
            rest.append(o)
            continue
        try:
            more = yaml.safe_load(o[len(key) :])
        except yaml.YAMLError as e:
            raise ValueError(f"--set {o}: not YAML ({e})") from None
        if not (isinstance(more, list) and all(isinstance(x, str) for x in more)):
            raise ValueError(f"--set {o}: expected a list of KEY=VALUE strings")
        edits += more
    return base + [key + json.dumps(edits)] + rest


def run(args: argparse.Namespace) -> int:
    """The command, with SIGINT / SIGTERM honoured from its first line: a signal before the
    launcher runs ends the command without starting anything (exit 130), one after it stops the
    stack cleanly (the launcher's own handling)."""
    import signal as _signal

    from polyhop.signals import SignalStop

    state: dict = {"launcher": None, "signal": None}

    def on_signal(signum: int) -> None:
        state["signal"] = signum
        if state["launcher"] is not None:
            state["launcher"].stop("interrupted" if signum == _signal.SIGINT else "terminated")

    with SignalStop(on_signal):
        return _run(args, state)


def _site_of(args: argparse.Namespace):
    """The run's site config (hardware mode), loaded strictly and checked for the robot; the
    options that do not belong to the mode refused, each with the one reason.

    Raises:
        ValueError: the message for the user.
    """
    from polyhop.config import ConfigError
    from polyhop.deploy.site import check_site_for_robot, load_site
    from polyhop.robot import load_robot

    mode = args.mode
    if mode != "replay":
        for flag, value in (("--video", args.video), ("--calib", args.calib)):
            if value is not None:
                raise ValueError(
                    f"{flag} is for --mode replay"
                    + (
                        " (in hardware mode the camera and its calibration are the --site "
                        "config's camera: and calibration:)"
                        if mode == "hardware"
                        else ""
                    )
                )
    if mode != "hardware":
        if args.site is not None:
            raise ValueError(
                f"--site is for --mode hardware (mode {mode} takes its workspace and goal "
                f"from the scenario)"
            )
        return None
    if args.scenario is not None:
        raise ValueError(
            "--scenario is not used in hardware mode: the obstacles come from the camera, the "
            "start from the robot's measured state, the workspace and goal from --site"
        )
    if args.site is None:
        raise ValueError(
            "--mode hardware needs --site FILE: the site config (workspace, optional goal, the "
            "overhead camera's calibration and source), e.g. configs/sites/example.yaml; see "
            "docs/hardware.md"
        )
    if args.stop_at_goal:
        raise ValueError(
            "--stop-at-goal needs the simulator's goal test (sim and replay modes); in hardware "
            "mode stop with Ctrl-C or --duration"
        )
    try:
        site = load_site(args.site)
        check_site_for_robot(site, load_robot(), source=str(args.site))
    except ConfigError as e:
        raise ValueError(f"--site: {e}") from None
    return site


def _run(args: argparse.Namespace, state: dict) -> int:
    from polyhop.deploy.graph import GRAPH_PATH, GraphError, load_graph
    from polyhop.deploy.launcher import Launcher, LaunchError, LaunchOptions
    from polyhop.deploy.summary import plot_run, summarize, verdict_line
    from polyhop.planning.scenario import ScenarioError, load_scenario
    from polyhop.robot import load_robot

    try:
        site = _site_of(args)
    except ValueError as e:
        log.error("%s", e)
        return 2
    scenario_path = args.scenario
    if scenario_path is None and args.mode == "sim":  # the built-in demo
        scenario_path = DEMO_SCENARIO
        if not any(c.startswith("planner=") for c in args.configs):
            args.configs.append(f"planner={DEMO_PLANNER}")
    if args.mode == "replay":
        try:
            # the mode's settings first: the user's own --set edits win over them
            args.overrides = _replay_overrides(args)
        except ValueError as e:
            log.error("%s", e)
            return 2
        if scenario_path is None:  # the scenario the recording was made of
            scenario_path = _recorded_scenario(args.video)
            if scenario_path is None:
                log.error(
                    "--mode replay needs --scenario S (the recorded scene: workspace, "
                    "start, goal; no recording.json names it)"
                )
                return 2
    try:
        graph = load_graph(args.graph or GRAPH_PATH)
        scenario = load_scenario(scenario_path) if scenario_path is not None else None
        if scenario is not None:
            _check_scenario_for_the_robot(scenario, load_robot())
    except (GraphError, ScenarioError, OSError) as e:
        log.error("%s", e)
        return 2
    try:
        graph = _with_configs(graph, args.configs, args.mode)
        if args.record_bus:
            graph = graph.enabling("record")
        if (
            args.ros2
            or any(o.startswith("ros2.") for o in args.overrides)
            or any(c.startswith("ros2=") for c in args.configs)
        ):
            graph = graph.enabling("ros2")
    except (ValueError, GraphError) as e:
        log.error("%s", e)
        return 2
    if args.ns != "archer":
        graph = dataclasses.replace(graph, robot=args.ns)
    if args.duration is not None and not args.duration > 0:
        log.error("--duration %r: must be > 0 seconds", args.duration)
        return 2
    name = scenario.name if scenario is not None else site.name if site is not None else args.mode
    world = "site" if site is not None else "scenario"
    run_dir = args.run_dir or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-{name}"
    opts = LaunchOptions(
        mode=args.mode,
        scenario=Path(scenario_path) if scenario else None,
        site=Path(args.site) if site is not None else None,
        run_dir=Path(run_dir),
        duration_s=args.duration,
        stop_at_goal=args.stop_at_goal,
        zenoh=args.zenoh,
        overrides=list(args.overrides),
        quiet=args.quiet,
        isolated=args.isolated,
    )
    launcher = Launcher(graph, opts)
    if args.check:
        try:
            names = launcher.preflight()
        except LaunchError as e:
            log.error("%s", e)
            return 2
        print(
            f"polyhop up --check: ready: mode {args.mode}, {world} {name}, services "
            f"{', '.join(names)}",
            flush=True,
        )
        return 0
    state["launcher"] = launcher
    if state["signal"] is not None:  # interrupted while setting up: nothing was started
        print("polyhop up: interrupted before the stack started", flush=True)
        return 130
    print(
        f"polyhop up: mode {args.mode}, {world} {name}, run {launcher.run_id_hex}, run "
        f"directory {run_dir}",
        flush=True,
    )
    try:
        code = launcher.run()
    except LaunchError as e:
        log.error("%s", e)
        return 2
    (Path(run_dir) / "launcher.json").write_text(json.dumps(launcher.report(), indent=1) + "\n")
    summary = summarize(
        Path(run_dir),
        scenario=scenario,
        robot=load_robot(),
        restarts=launcher.restarts,
        wall_s=launcher.wall_s,
        extra={"mode": args.mode},
        stop_at_goal=args.stop_at_goal,
    )
    rrd = Path(run_dir) / "recording.rrd"
    print(f"run directory: {run_dir} (summary.json)")
    try:
        png = plot_run(Path(run_dir), scenario)
    except Exception as e:  # the picture must not cost the verdict
        log.warning("run.png: %s", e)
        png = None
    if png is not None:
        print(f"picture: {png}  (obstacles, plans, reference, the robot's trail)")
    if rrd.is_file():
        print(f"recording: {rrd}  (view it with: rerun {rrd})")
    bus_rec = Path(run_dir) / "bus.mcap"
    if args.record_bus and bus_rec.is_file():
        print(f"bus recording: {bus_rec}  (play it back with: polyhop replay --bus {bus_rec})")
    print(verdict_line(summary), flush=True)
    if code == 2:  # a service refused its configuration (e.g. a workspace too large to plan)
        return 2
    return 0 if code == 0 and summary["verdict"]["ok"] else 1
