"""``polyhop sim ...``: the MuJoCo hopper.

* ``sim hop --duration 20 --log run.npz``: hop in place (lockstep, or ``--realtime``).
* ``sim track PLAN.json --scenario S --log run.npz --summary run.json [--plot run.png]``:
  track the plan's ``trajectory`` among the scenario's obstacles (lockstep).
* ``sim hil [--scenario S]``: MuJoCo in real time behind the UDP robot-link protocol.
* ``sim characterize --out tube.yaml``: measure the tracking tube at the reference limits.
* ``sim render --scenario S --out frame.png``: one overhead camera frame.

SIGINT/SIGTERM end a run cleanly (logs and summaries are still written).

Exit status (2 is also every bad argument):

* ``hop``: 0 the run ended (its figures are printed, not judged); 2 a bad robot config or
  ``--set``, or ``--duration`` not above 0.
* ``track``: 0 the goal was reached without a contact; 1 a contact, or the goal not reached;
  2 a bad robot config, ``--set`` or scenario, or a plan file that is unreadable, malformed or
  not ``ok``.
* ``hil``: 0 served until ``--duration`` or SIGINT/SIGTERM; 2 a bad robot config, ``--set``,
  scenario, option value or link key file, or a ``--host``/``--port`` it cannot bind (the port
  already in use, an address not of this machine).
* ``characterize``: 0 the measured tube lies inside the configured one; 1 it does not; 2 a bad
  robot config or ``--set``, or an unknown case in ``--cases``.
* ``render``: 0 the frame was written; 2 a bad robot config, ``--set`` or scenario.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import textwrap
import threading
from collections.abc import Iterator
from pathlib import Path

from polyhop.config import ConfigError

log = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_INVALID = 0, 1, 2

_EXIT_STATUS = {  # each sub-command's --help (the module docstring lists them all)
    "hop": "0 the run ended (its figures are printed, not judged); 2 a bad robot config or "
    "--set, or --duration not above 0, or bad arguments.",
    "track": "0 the goal was reached without a contact; 1 a contact, or the goal not reached; "
    "2 a bad robot config, --set or scenario, a plan file that is unreadable, "
    "malformed or not ok, or bad arguments.",
    "hil": "0 served until --duration or SIGINT/SIGTERM; 2 a bad robot config, --set, "
    "scenario, option value or link key file, a --host/--port it cannot bind (the port "
    "already in use, an address not of this machine), or bad arguments.",
    "characterize": "0 the measured tube lies inside the configured one; 1 it does not; 2 a bad "
    "robot config or --set, an unknown case in --cases, or bad arguments.",
    "render": "0 the frame was written; 2 a bad robot config, --set or scenario, or bad arguments.",
}


def _add(which: argparse._SubParsersAction, name: str, help: str) -> argparse.ArgumentParser:
    """A sub-command whose ``--help`` says what it does and its exit status."""
    text = textwrap.fill(f"Exit status: {_EXIT_STATUS[name]}", width=92)
    return which.add_parser(
        name,
        help=help,
        description=f"{help[0].upper()}{help[1:]}.\n\n{text}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sim",
        help="MuJoCo hopper: hop, track a plan, HIL server, tube",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    which.required = True

    hop = _add(which, "hop", "hop in place")
    hop.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    hop.add_argument("--log", type=Path, default=None, help="write the run log (.npz)")
    hop.add_argument("--summary", type=Path, default=None, help="write a JSON summary")
    hop.add_argument("--plot", type=Path, default=None, help="write a PNG of the run")
    hop.add_argument(
        "--realtime",
        action="store_true",
        help="pace the in-process simulator at real time (default: lockstep)",
    )
    _robot_args(hop)
    hop.set_defaults(func=run_hop)

    tr = _add(which, "track", "track a plan's trajectory (lockstep MuJoCo)")
    tr.add_argument("plan", type=Path, help="plan JSON (polyhop plan --out)")
    tr.add_argument("--scenario", type=Path, required=True, help="the plan's scenario")
    tr.add_argument("--log", type=Path, default=None, help="write the run log (.npz)")
    tr.add_argument("--summary", type=Path, default=None, help="write a JSON summary")
    tr.add_argument("--plot", type=Path, default=None, help="write a PNG of run and plan")
    tr.add_argument("--lead", type=float, default=1.0, help="seconds of hopping before")
    tr.add_argument("--tail", type=float, default=2.0, help="seconds after the reference")
    tr.add_argument(
        "--goal-tol",
        type=float,
        default=None,
        help="goal distance that counts as reached, m (default: tube position)",
    )
    _robot_args(tr)
    tr.set_defaults(func=run_track)

    hil = _add(which, "hil", "serve the UDP robot-link protocol from MuJoCo")
    hil.add_argument("--scenario", type=Path, default=None, help="obstacles and start")
    hil.add_argument("--host", default="127.0.0.1", help="address to receive commands on")
    hil.add_argument("--port", type=_udp_port, default=47001, help="command port")
    hil.add_argument("--controller-host", default="127.0.0.1", help="where states go")
    hil.add_argument("--controller-port", type=_udp_port, default=47002, help="state port")
    hil.add_argument("--watchdog", type=float, default=0.02, help="command watchdog, s")
    hil.add_argument(
        "--key-file",
        type=Path,
        required=True,
        help="the link key both ends hold (`polyhop link keygen FILE`)",
    )
    hil.add_argument(
        "--no-wait",
        action="store_true",
        help="start the physics at once (default: on the first command)",
    )
    hil.add_argument(
        "--pace",
        choices=("wall", "commands"),
        default="wall",
        help="wall: physics in real time (the robot); commands: one control period per "
        "command, for a test bench too small for two real-time processes",
    )
    hil.add_argument("--duration", type=float, default=None, help="stop after this many s")
    hil.add_argument("--stats", type=Path, default=None, help="write loop/link stats (JSON)")
    hil.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        help="run the loop at SCHED_FIFO priority N (Linux; needs CAP_SYS_NICE)",
    )
    hil.add_argument(
        "--cpu",
        type=int,
        default=None,
        help="pin the process to this CPU and lock its memory (real time)",
    )
    _robot_args(hil)
    hil.set_defaults(func=run_hil)

    ch = _add(which, "characterize", "measure the tracking tube at the limits")
    ch.add_argument("--out", type=Path, default=Path("tube.yaml"), help="YAML report")
    ch.add_argument("--cases", default=None, help="comma-separated subset of the suite")
    _robot_args(ch)
    ch.set_defaults(func=run_characterize)

    rd = _add(which, "render", "render the overhead camera to a PNG")
    rd.add_argument("--scenario", type=Path, default=None)
    rd.add_argument("--out", type=Path, default=Path("frame.png"))
    _robot_args(rd)
    rd.set_defaults(func=run_render)


def _udp_port(text: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0..65535, got {text!r}") from None
    if not 0 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"expected a UDP port 0..65535, got {port}")
    return port


def _robot_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--robot",
        type=Path,
        default=None,
        help="robot config YAML (default configs/robots/archer.yaml)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a robot config value, e.g. robot.tracker.kp_rad_per_m=0.3",
    )


def _load_robot(args: argparse.Namespace):
    from polyhop.robot import load_robot

    over = []
    for text in args.overrides:
        head, _, rest = text.partition(".")
        if head != "robot" or not rest:
            raise ConfigError(f"override must start with 'robot.', got {text!r}", source="--set")
        over.append(rest)
    return load_robot(args.robot, overrides=tuple(over))


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """SIGINT/SIGTERM set the returned event (the run then ends cleanly and writes its
    outputs); the previous handlers come back afterwards."""
    from polyhop.signals import SignalStop

    stop = threading.Event()

    def on_signal(signum: int) -> None:  # SignalStop's thread: free to log and take locks
        log.info("signal %d: stopping", signum)
        stop.set()

    with SignalStop(on_signal):  # outside the main thread: no signals, nothing installed
        yield stop


def _write_json(path: Path, doc: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1, default=float) + "\n")


def run_hop(args: argparse.Namespace) -> int:
    try:
        robot = _load_robot(args)
    except ConfigError as e:
        print(f"invalid_input: {e}")
        return EXIT_INVALID
    if not args.duration > 0:
        print(f"invalid_input: --duration must be > 0, got {args.duration}")
        return EXIT_INVALID
    with _stop_on_signals() as stop:
        runlog, summary = _hop(robot, args, stop)
    h = summary["hop"]
    print(
        f"hop: {h['hops']} hops, period {h['period_s']:.3f} s, stance {h['stance_s']:.3f} s, "
        f"apex {h['apex_m']:.3f} m, min height {h['min_height_m']:.3f} m, "
        f"max tilt {h['max_tilt_rad']:.3f} rad; loop {summary['loop']['achieved_rate_hz']:.0f}"
        f" Hz, real-time factor {summary['loop']['realtime_factor']:.1f}"
    )
    if args.log:
        runlog.save(args.log)
        print(f"wrote {args.log}")
    if args.summary:
        _write_json(args.summary, summary)
        print(f"wrote {args.summary}")
    if args.plot:
        from polyhop.sim.plot import plot_run

        plot_run(runlog.arrays(), robot, args.plot, title="hop in place")
        print(f"wrote {args.plot}")
    return EXIT_OK


def _hop(robot, args: argparse.Namespace, stop: threading.Event) -> tuple:
    """Hop in place in lockstep, or paced by the wall clock with ``--realtime``."""
    if args.realtime:
        import numpy as np

        from polyhop.control.link import MujocoLinkConfig, make_link
        from polyhop.control.loop import WallClock
        from polyhop.control.reference import HoldReference
        from polyhop.control.session import ControlSession
        from polyhop.sim.evaluate import hop_stats

        with make_link(MujocoLinkConfig(), robot) as link:
            session = ControlSession(robot, link, clock=WallClock(robot.control.spin_s))
            session.controller.reset(0.0, hold_xy=np.zeros(2))
            res = session.run(HoldReference(np.zeros(2)), args.duration, stop=stop)
        runlog = res.log
        summary = {
            "kind": "hop",
            "hop": hop_stats(runlog.arrays(), 1.0),
            "loop": res.loop.as_dict(),
            "link": res.link,
            "controller": res.controller,
        }
    else:
        from polyhop.sim.runs import run_hop as hop

        out = hop(robot, args.duration, stop=stop)
        runlog, summary = out.log, out.summary
    return runlog, summary


def run_track(args: argparse.Namespace) -> int:
    from polyhop.planning.scenario import ScenarioError, load_scenario
    from polyhop.planning.trajectory import BezierTrajectory

    try:
        robot = _load_robot(args)
        scenario = load_scenario(args.scenario)
        doc = json.loads(args.plan.read_text())
        traj = BezierTrajectory.from_dict(doc["trajectory"])
    except (ConfigError, ScenarioError) as e:
        print(f"invalid_input: {e}")
        return EXIT_INVALID
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"invalid_input: plan {args.plan}: {type(e).__name__}: {e}")
        return EXIT_INVALID
    if doc.get("status") != "ok":
        print(f"invalid_input: plan status is {doc.get('status')!r}, nothing to track")
        return EXIT_INVALID
    from polyhop.sim.runs import run_track as track

    with _stop_on_signals() as stop:
        out = track(
            robot,
            scenario,
            traj,
            lead_s=args.lead,
            tail_s=args.tail,
            goal_tolerance_m=args.goal_tol,
            stop=stop,
        )
    s = out.summary
    err = s["tracking"]
    print(
        f"track: {s['reference_duration_s']:.1f} s reference; max |e_p| "
        f"{max(err['max_abs_pos_m']):.3f} m (tube {s['tube']['position_m']}), max |e_v| "
        f"{max(err['max_abs_vel_mps']):.3f} m/s (tube {s['tube']['velocity_mps']}); "
        f"contacts {s['contacts']['count']}; min clearance {s['min_clearance_m']} m; "
        f"goal reached {s['goal_reached']} ({s['final_goal_distance_m']:.3f} m)"
    )
    if args.log:
        out.log.save(args.log)
        print(f"wrote {args.log}")
    if args.summary:
        _write_json(args.summary, s)
        print(f"wrote {args.summary}")
    if args.plot:
        from polyhop.sim.plot import plot_run

        _, plan_xy, _, _ = traj.sample(20)
        plot_run(
            out.log.arrays(),
            robot,
            args.plot,
            scenario=scenario,
            plan_xy=plan_xy,
            contacts_xy=out.contacts_xy,
            title=f"{scenario.name}: plan and run",
        )
        print(f"wrote {args.plot}")
    ok = s["contacts"]["count"] == 0 and s["goal_reached"]
    return EXIT_OK if ok else EXIT_FAILED


def run_hil(args: argparse.Namespace) -> int:
    from polyhop.planning.scenario import ScenarioError, load_scenario
    from polyhop.sim.hil import HilConfig, HilServer

    try:
        robot = _load_robot(args)
        scenario = load_scenario(args.scenario) if args.scenario else None
        cfg = HilConfig(
            bind_host=args.host,
            bind_port=args.port,
            controller_host=args.controller_host,
            controller_port=args.controller_port,
            watchdog_s=args.watchdog,
            wait_for_command=not args.no_wait,
            key_file=args.key_file,
            pace=args.pace,
        )
        from polyhop.control.protocol import load_key
        from polyhop.control.udp import resolve_host

        load_key(args.key_file)  # a clear error now, not from inside the server
        try:
            resolve_host(args.controller_host)
        except ValueError as e:
            raise ValueError(f"--controller-host: {e}") from None
    except (ConfigError, ScenarioError, ValueError) as e:
        print(f"invalid_input: {e}")
        return EXIT_INVALID
    server = HilServer(robot, scenario, cfg)
    try:
        server.open()  # binds the command port first
    except OSError as e:
        server.close()
        print(f"invalid_input: {_bind_problem(args, e)}")
        return EXIT_INVALID
    if args.cpu is not None or args.rt_priority is not None:
        from polyhop.priority import prepare_realtime

        prepare_realtime(cpu=args.cpu, lock_memory=args.cpu is not None, priority=args.rt_priority)
    with _stop_on_signals() as stop, server:
        print(
            f"hil: serving on {cfg.bind_host}:{server.port}, states to "
            f"{cfg.controller_host}:{cfg.controller_port}",
            flush=True,
        )
        stats = server.run(duration_s=args.duration, stop=stop)
    lp = stats["loop"]
    timing = (
        f"misses {lp['misses']}, jitter p99 {lp['jitter_p99_us']:.0f} us"
        if args.pace == "wall"
        else f"{lp['repeated_states']} states repeated while no command came"
    )
    print(
        f"hil: {lp['ticks']} ticks at {lp['achieved_rate_hz']:.1f} Hz ({args.pace} pace), "
        f"{timing}; robot side {stats['robot_side']}",
        flush=True,
    )
    if args.stats:
        _write_json(args.stats, stats)
    return EXIT_OK


def _bind_problem(args: argparse.Namespace, e: OSError) -> str:
    """What a refused bind of ``--host``:``--port`` means, naming the options."""
    import errno
    import socket

    where = f"{args.host}:{args.port}"
    if isinstance(e, socket.gaierror):  # its errno is an EAI_* code, not an errno one
        return f"--host {args.host}: cannot resolve it ({e.strerror or e})"
    if e.errno == errno.EADDRINUSE:
        return (
            f"--port {args.port}: UDP port {where} is already in use (another `polyhop sim "
            f"hil`?); stop it or pass another --port"
        )
    if e.errno == errno.EADDRNOTAVAIL:
        return f"--host {args.host}: not an address of this machine ({e.strerror})"
    if e.errno == errno.EACCES:
        return f"--port {args.port}: binding {where} is not permitted ({e.strerror})"
    return f"--host/--port {where}: cannot bind the command port: {e.strerror or e}"


def run_characterize(args: argparse.Namespace) -> int:
    import yaml

    from polyhop.tools.characterize import characterize

    try:
        robot = _load_robot(args)
        cases = args.cases.split(",") if args.cases else None
        res = characterize(robot, cases=cases)
    except (ConfigError, ValueError) as e:
        print(f"invalid_input: {e}")
        return EXIT_INVALID
    args.out.parent.mkdir(parents=True, exist_ok=True)
    text = (
        "# Empirical tracking tube (per-axis max error) of polyhop's controller on the\n"
        "# MuJoCo hopper over the reference suite at the limits below.\n"
        + yaml.safe_dump(json.loads(json.dumps(res, default=float)), sort_keys=False)
    )
    args.out.write_text(text)
    t, c = res["tube"], res["configured_tube"]
    print(
        f"characterize at vmax {res['limits']['vmax']:.3f} m/s, amax "
        f"{res['limits']['amax']:.3f} m/s^2: measured tube position {t['position_m']:.3f} m, "
        f"velocity {t['velocity_mps']:.3f} m/s, tilt {t['tilt_rad']:.3f} rad; configured "
        f"{c['position_m']} / {c['velocity_mps']} / {c['tilt_rad']}: "
        f"{'contained' if res['contained'] else 'NOT contained'}"
    )
    print(f"wrote {args.out}")
    return EXIT_OK if res["contained"] else EXIT_FAILED


def run_render(args: argparse.Namespace) -> int:
    from polyhop.headless import HeadlessGLError, ensure_headless_gl
    from polyhop.planning.scenario import ScenarioError, load_scenario

    try:
        ensure_headless_gl()  # before the sim imports mujoco
    except HeadlessGLError as e:
        print(f"polyhop sim render: error: {e}", file=sys.stderr)
        return EXIT_FAILED

    try:
        robot = _load_robot(args)
        scenario = load_scenario(args.scenario) if args.scenario else None
    except (ConfigError, ScenarioError) as e:
        print(f"invalid_input: {e}")
        return EXIT_INVALID
    import matplotlib.image

    from polyhop.sim.simulator import HopperSim

    sim = HopperSim(robot, scenario)
    try:
        img = sim.render()
    finally:
        sim.close()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(args.out, img)
    print(f"wrote {args.out} ({img.shape[1]}x{img.shape[0]})")
    return EXIT_OK
