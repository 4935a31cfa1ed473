"""``polyhop status [--wait S] [--watch] [--run DIR]``: the live services' heartbeats.

Listens on ``polyhop/<robot>/status/*`` for ``--wait`` seconds and prints each service's
health, achieved and target rate, CPU use, scheduling, uptime, dropped messages and last error,
grouped by run (every message carries its run's id; ``polyhop up`` prints it and writes it to
``RUN_DIR/launch.json``). ``--run DIR`` talks to that run only (and to an ``--isolated`` run's
profile); ``--watch`` repeats until Ctrl-C.

Exit status: 0 some service answered (``--watch``: stopped with Ctrl-C); 1 none did (the
message says what to pass), or the zenoh session cannot be opened; 2 bad arguments (an unknown
or malformed ``--zenoh`` profile, or the one a ``--run`` names; a malformed ``--run-id``; a
``--run`` that is not a run directory).
"""

from __future__ import annotations

import argparse
import time

from polyhop.commands.service import add_stack_args
from polyhop.commands.stack_client import add_target_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "status",
        help="print the live services' rates and health",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--wait",
        type=float,
        default=1.5,
        metavar="S",
        help="listen this long for heartbeats (they come at 4 Hz)",
    )
    p.add_argument("--watch", action="store_true", help="print again every --wait seconds")
    add_target_args(p)
    add_stack_args(p)
    p.set_defaults(func=run)


def format_status(st) -> str:
    """One table row for a :class:`~polyhop.deploy.messages.Status`."""
    from polyhop.priority import describe

    drops = sum(v for k, v in st.counters.items() if k.startswith("dropped."))
    err = f"  last error: {st.last_error}" if st.last_error else ""
    if st.metrics.get("driver_is_mpc") == 0.0:  # the mpc service asked to follow the graph
        err = "  driver: graph follower (not refined by the MPC)" + err
    sched = describe(st.metrics) or "normal"
    return (
        f"{st.service:<11} {st.health:<9} {st.rate_hz:8.1f} / {st.target_hz:<7.1f} Hz  "
        f"cpu {st.cpu_percent:5.1f}%  {sched:<8} up {st.uptime_s:7.1f} s  "
        f"dropped {drops}{err}"
    )


def _print_once(target, wait_s: float) -> int:
    from polyhop.commands.stack_client import StackError, listen_heartbeats, no_answer_hint

    try:
        runs = listen_heartbeats(target, wait_s)
    except StackError as e:
        print(f"error: {e}")
        return 1
    if not runs:
        print(no_answer_hint(target))
        return 1
    if len(runs) > 1:
        print(
            f"warning: {len(runs)} runs answer on this profile (pass --run-id or --run to pick one)"
        )
    for run_id, services in sorted(runs.items()):
        print(f"run {run_id:016x}")
        print(f"{'service':<11} {'health':<9} {'rate / target':>19}")
        for name in sorted(services):
            msg, age = services[name]
            line = format_status(msg)
            if age > 2.0:
                line += f"  (last heartbeat {age:.1f} s ago)"
            print(line)
    return 0


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.stack_client import StackError, target_of
    from polyhop.deploy.bus import BusError, load_profile

    try:
        target = target_of(args)
        # a bad profile or a missing bus certificate is a bad argument; opening it is later
        load_profile(target.profile).check_identity(None)
    except (StackError, BusError) as e:
        print(f"error: {e}")
        return 2
    if not args.watch:
        return _print_once(target, args.wait)
    try:
        while True:
            _print_once(target, args.wait)
            print()
            time.sleep(0.1)
    except KeyboardInterrupt:
        return 0
