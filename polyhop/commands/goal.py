"""``polyhop goal X Y [--vx VX --vy VY] [--run DIR]``: give the planner a new goal, get its verdict.

Finds the stack (its run id from the heartbeats, or ``--run DIR``), publishes the goal (a few
times: repeats of one goal share its id, a late joiner still gets it) and waits for the
planner's answer to *that* goal (its paths carry the goal's id). The planner keeps a goal it
cannot use (inside an obstacle, outside the workspace) out: it says so and goes on to the
previous one.

Exit status: 0 the planner took the goal and has a path to it; 3 it rejected the goal, or has
no path to it now (it keeps the goal and replans as obstacles change); 1 no stack answered or
no verdict within ``--timeout``, or the zenoh session cannot be opened; 2 bad arguments (a goal
that is not finite, an unknown or malformed ``--zenoh`` profile or the one a ``--run`` names, a
malformed ``--run-id``, a ``--run`` that is not a run directory).
"""

from __future__ import annotations

import argparse
import secrets
import time
from typing import Any

from polyhop.commands.service import add_stack_args
from polyhop.commands.stack_client import add_target_args


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "goal",
        help="send a new goal X Y to the running stack",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("x", type=float, help="goal x, m (world frame)")
    p.add_argument("y", type=float, help="goal y, m (world frame)")
    p.add_argument("--vx", type=float, default=0.0, help="goal velocity x, m/s (default 0)")
    p.add_argument("--vy", type=float, default=0.0, help="goal velocity y, m/s (default 0)")
    p.add_argument(
        "--timeout",
        type=float,
        default=10.0,
        metavar="S",
        help="wait this long for the stack and for the planner's verdict",
    )
    add_target_args(p)
    add_stack_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.stack_client import StackError, listen_heartbeats, one_run, target_of
    from polyhop.deploy.bus import Bus, BusError, load_profile
    from polyhop.deploy.messages import Goal, GraphPath, Message, MessageError

    goal_id = secrets.randbits(62) + 1
    try:
        goal: dict[str, Any] = dict(
            pos_m=[args.x, args.y], vel_mps=[args.vx, args.vy], goal_id=goal_id
        )
        Goal(**goal)  # validate before touching the network
        target = target_of(args)
        profile = load_profile(target.profile)  # a bad profile is a bad argument
        profile.check_identity(None)  # ... and so are missing bus certificates
    except (MessageError, StackError, BusError) as e:
        print(f"error: {e}")
        return 2
    try:
        deadline = time.monotonic() + args.timeout
        heard: list[float] = []

        def planners(runs) -> bool:
            # once a planner answered, one heartbeat period more: a second run would show
            if any("planner" in s for s in runs.values()) and not heard:
                heard.append(time.monotonic())
            return bool(heard) and (target.run_id is not None or time.monotonic() - heard[0] > 0.6)

        runs = listen_heartbeats(target, args.timeout, until=planners)
        runs = {r: s for r, s in runs.items() if "planner" in s}
        run_id = one_run(target, runs)
        bus = Bus(profile, None, target.robot, run_id=run_id).open()
    except (StackError, BusError) as e:
        print(f"error: {e}")
        return 1
    answers: list[GraphPath] = []

    def on_path(m: Message, _ns: int) -> None:
        if isinstance(m, GraphPath) and m.goal_id == goal_id:  # (a GraphPath: subscribed so)
            answers.append(m)

    try:
        inbox = bus.inbox("goal")
        bus.subscribe(
            inbox,
            "graph_path",
            GraphPath,
            timeout_s=5.0,
            on_message=on_path,
        )
        pub = bus.publisher(Goal)
        while not pub.matched and time.monotonic() < deadline:
            time.sleep(0.05)
        sent = 0
        while not answers and time.monotonic() < deadline:
            if sent < 3:
                pub.put(Goal(header=pub.header(), **goal))
                sent += 1
            time.sleep(0.1)
    finally:
        bus.close()
    where = f"({args.x:g}, {args.y:g})"
    if not answers:
        print(
            f"error: the planner of run {run_id:016x} gave no verdict on goal {where} within "
            f"{args.timeout:g} s"
        )
        return 1
    a = answers[0]
    if not a.goal_accepted:
        print(f"{a.message} ({a.status})")
        return 3
    if a.status != "ok":
        print(f"goal {where} taken, but no path to it now ({a.status}): {a.message}")
        return 3
    print(f"goal {where} taken by run {run_id:016x}: {a.message}")
    return 0
