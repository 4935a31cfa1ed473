"""``polyhop status [--wait S]``: the live services' heartbeats, one line each.

Listens on ``polyhop/<robot>/status/*`` for ``--wait`` seconds and prints each service's
health, achieved and target rate, CPU use, uptime, dropped messages and last error. Exit status
1 when no service answered.
"""

from __future__ import annotations

import argparse
import time

from polyhop.commands.service import add_stack_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="print the live services' rates and health",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--wait", type=float, default=1.5, metavar="S",
                   help="listen this long for heartbeats (they come at 2 Hz)")
    add_stack_args(p)
    p.set_defaults(func=run)


def format_status(st) -> str:
    """One table row for a :class:`~polyhop.deploy.messages.Status`."""
    from polyhop.priority import describe

    drops = sum(v for k, v in st.counters.items() if k.startswith("dropped."))
    err = f"  last error: {st.last_error}" if st.last_error else ""
    sched = describe(st.metrics) or "normal"
    return (f"{st.service:<11} {st.health:<9} {st.rate_hz:8.1f} / {st.target_hz:<7.1f} Hz  "
            f"cpu {st.cpu_percent:5.1f}%  {sched:<8} up {st.uptime_s:7.1f} s  "
            f"dropped {drops}{err}")


def run(args: argparse.Namespace) -> int:
    from polyhop.deploy.bus import Bus, BusError, Inbox, load_profile

    try:
        bus = Bus(load_profile(args.zenoh), None, args.ns).open()
    except BusError as e:
        print(f"error: {e}")
        return 1
    try:
        inbox = Inbox("status")
        bus.subscribe(inbox, "status", "status", sub="*", timeout_s=5.0)
        time.sleep(max(0.1, args.wait))
        seen = inbox.all("status")
    finally:
        bus.close()
    if not seen:
        print(f"no service answered on polyhop/{args.ns}/status/* within {args.wait:g} s "
              f"(profile {args.zenoh})")
        return 1
    print(f"{'service':<11} {'health':<9} {'rate / target':>19}")
    for name in sorted(seen):
        latest = seen[name]
        line = format_status(latest.msg)
        if not latest.fresh:
            line += f"  (last heartbeat {latest.age_s:.1f} s ago)"
        print(line)
    return 0
