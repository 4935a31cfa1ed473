"""``polyhop goal X Y [--vx VX --vy VY]``: send the planner a new goal (metres, world frame).

Waits (up to ``--timeout``) until a subscriber of ``polyhop/<robot>/goal`` is known, then
publishes the goal a few times (goals are idempotent, repeats cover a late joiner). Exit status
1 when nobody listened.
"""

from __future__ import annotations

import argparse
import time

from polyhop.commands.service import add_stack_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("goal", help="send a new goal X Y to the running stack",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("x", type=float, help="goal x, m (world frame)")
    p.add_argument("y", type=float, help="goal y, m (world frame)")
    p.add_argument("--vx", type=float, default=0.0, help="goal velocity x, m/s (default 0)")
    p.add_argument("--vy", type=float, default=0.0, help="goal velocity y, m/s (default 0)")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S",
                   help="wait this long for a subscriber")
    add_stack_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.deploy.bus import Bus, BusError, load_profile
    from polyhop.deploy.messages import Goal, MessageError

    try:
        goal = dict(pos_m=[args.x, args.y], vel_mps=[args.vx, args.vy])
        Goal(**goal)  # validate before touching the network
        bus = Bus(load_profile(args.zenoh), None, args.ns).open()
    except (BusError, MessageError) as e:
        print(f"error: {e}")
        return 1
    try:
        pub = bus.publisher(Goal)
        deadline = time.monotonic() + args.timeout
        while not pub.matched and time.monotonic() < deadline:
            time.sleep(0.05)
        if not pub.matched:
            print(f"error: nobody subscribes to {pub.key} (is the stack up, profile "
                  f"{args.zenoh}?)")
            return 1
        for _ in range(3):
            pub.put(Goal(header=pub.header(), **goal))
            time.sleep(0.1)
    finally:
        bus.close()
    print(f"goal ({args.x:g}, {args.y:g}) sent on {pub.key}")
    return 0
