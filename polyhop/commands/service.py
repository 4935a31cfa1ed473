"""``polyhop service NAME --config FILE``: run one stack service as this process.

Every service of the process graph (docs/deploy.md) is started this way (the launcher, ``polyhop up``, does it for all of
them). The process opens its zenoh session from ``--zenoh`` (default profile ``local``), runs
the service's loop until SIGINT/SIGTERM or ``--duration``, publishes its heartbeat on
``polyhop/<robot>/status/<NAME>`` and, with ``--run-dir``, writes ``metrics/<NAME>.json``.

Exit status: 0 clean stop, 1 the service failed (the launcher restarts it) or its zenoh session
cannot be opened, 2 bad arguments or config (among them a malformed ``--run-id``, a negative
``--instance``, an unknown ``--zenoh`` profile), checked before the bus opens.
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)


def add_stack_args(p: argparse.ArgumentParser) -> None:
    """Options shared by ``polyhop service``, ``up``, ``status`` and ``goal``."""
    p.add_argument(
        "--zenoh",
        default="local",
        metavar="PROFILE",
        help="zenoh profile: a name in configs/zenoh/ or a .json5 path (default local)",
    )
    p.add_argument(
        "--ns",
        default="archer",
        metavar="ROBOT",
        help="robot namespace of the keys polyhop/<ROBOT>/... (default archer)",
    )


def register(sub: argparse._SubParsersAction) -> None:
    from polyhop.deploy.registry import SERVICES

    p = sub.add_parser(
        "service",
        help=f"run one stack service ({', '.join(SERVICES)})",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("name", choices=sorted(SERVICES), help="which service")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="service config YAML (default configs/services/NAME.yaml)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a service config value, e.g. --set rate_hz=50 (repeatable)",
    )
    p.add_argument(
        "--robot-config",
        type=Path,
        default=None,
        help="robot config YAML (default configs/robots/archer.yaml)",
    )
    p.add_argument("--scenario", type=Path, default=None, help="scenario file (planner, sim)")
    p.add_argument(
        "--site",
        type=Path,
        default=None,
        help="site config (hardware mode: workspace, goal, camera calibration; planner, mpc, "
        "perception; docs/hardware.md)",
    )
    p.add_argument(
        "--run-dir",
        type=Path,
        default=None,
        help="write the final report (metrics/NAME.json) and artefacts here",
    )
    p.add_argument("--mode", choices=("sim", "hardware", "replay"), default="sim")
    p.add_argument(
        "--graph",
        type=Path,
        default=None,
        help="process graph whose outputs say who may publish which key on an "
        "authenticated bus (default deploy/graph.yaml; the launcher passes its own)",
    )
    p.add_argument(
        "--duration", type=float, default=None, metavar="S", help="stop by itself after S seconds"
    )
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        metavar="N",
        help="CFS nice value of every thread, -20..19 (negative ones need "
        "CAP_SYS_NICE); the graph's sched.nice",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="P",
        help="run every thread SCHED_FIFO at priority P, 1..99 (needs "
        "CAP_SYS_NICE); the graph's sched.rt_priority",
    )
    p.add_argument(
        "--exit-with-parent",
        action="store_true",
        help="stop when the parent process exits (the launcher passes this)",
    )
    p.add_argument(
        "--run-id",
        default="0",
        metavar="HEX",
        help="the run this process belongs to (64-bit hex, chosen by polyhop up): "
        "stamped on every message, messages of other runs are dropped; 0 (the "
        "default) accepts every run",
    )
    p.add_argument(
        "--instance",
        type=int,
        default=0,
        metavar="N",
        help="restart number given by the launcher: files are written numbered "
        "(control.N.npz, metrics/NAME.N.json) instead of over the earlier ones",
    )
    add_stack_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.config import ConfigError, load_config
    from polyhop.deploy.bus import Bus, BusError, load_profile
    from polyhop.deploy.registry import default_config_path, service_class
    from polyhop.deploy.service import Runner, RunnerConfig, Service, ServiceContext
    from polyhop.priority import Priority, apply_process_priority
    from polyhop.signals import die_with_parent

    if args.exit_with_parent and not die_with_parent() and os.getppid() == 1:
        log.error("%s: the launcher is already gone; not starting", args.name)
        return 1
    try:
        priority = Priority(args.nice, args.rt_priority)
        try:
            run_id = int(args.run_id, 16)
        except ValueError:
            run_id = -1
        if not 0 <= run_id < 1 << 64:
            raise ValueError(f"--run-id {args.run_id!r}: not a 64-bit hexadecimal run id")
        if args.instance < 0:
            raise ValueError(f"--instance {args.instance!r} must be >= 0")
    except ValueError as e:
        log.error("%s: %s", args.name, e)
        return 2
    refused = apply_process_priority(priority)  # before the bus opens: zenoh's threads inherit
    if refused:
        log.warning("%s: %s", args.name, refused)
    cls = service_class(args.name)
    assert issubclass(cls, Service)  # what the registry holds (its CONFIG typed there)
    path = args.config or default_config_path(args.name)
    try:
        config: object = load_config(
            cls.CONFIG, path if Path(path).exists() else None, overrides=args.overrides
        )
        profile = load_profile(args.zenoh)
        profile.check_identity(args.name)  # the bus's certificates, where it has them
    except (ConfigError, BusError) as e:
        log.error("%s", e)
        return 2
    if args.run_dir is not None:
        args.run_dir.mkdir(parents=True, exist_ok=True)
    bus = Bus(profile, args.name, args.ns, run_id=run_id, mode=args.mode, graph=args.graph)
    try:
        bus.open()
    except BusError as e:
        log.error("%s", e)
        return 1
    try:
        ctx = ServiceContext(
            name=args.name,
            bus=bus,
            robot_config=args.robot_config,
            scenario=args.scenario,
            site=args.site,
            run_dir=args.run_dir,
            mode=args.mode,
            instance=args.instance,
        )
        service = cls(config, ctx)
        runner = Runner(
            service,
            RunnerConfig(
                rate_hz=service.rate_hz,
                duration_s=args.duration,
                exit_with_parent=args.exit_with_parent,
            ),
        )
        return runner.run()
    finally:
        bus.close()
