"""How the one-shot tools (``polyhop status``, ``polyhop goal``) find the stack they talk to.

A stack is a run: its services stamp every message with the run's id, and drop messages of
other runs. A tool therefore needs the zenoh profile the run uses *and* its run id:

* ``--run DIR``: the run directory of a ``polyhop up`` (its ``launch.json`` names both; an
  ``--isolated`` run's profile is ``DIR/zenoh.json5``);
* else ``--zenoh PROFILE`` (default ``local``) and the run id learnt from the heartbeats that
  answer there; ``--run-id HEX`` picks one when several runs answer.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

__all__ = [
    "add_target_args",
    "Target",
    "target_of",
    "listen_heartbeats",
    "one_run",
    "StackError",
    "no_answer_hint",
]


class StackError(RuntimeError):
    """No stack to talk to, or no way to tell which (the message says what to pass)."""


def add_target_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--run",
        type=Path,
        default=None,
        metavar="DIR",
        help="the run directory of the stack (polyhop up --run-dir): its profile "
        "and run id (needed for an --isolated run)",
    )
    p.add_argument(
        "--run-id",
        default=None,
        metavar="HEX",
        help="which run to talk to when several answer on the profile",
    )


@dataclass(frozen=True)
class Target:
    profile: str  # zenoh profile name or path
    robot: str
    run_id: Optional[int]  # None: not known yet (learn it from the heartbeats)


def target_of(args: argparse.Namespace) -> Target:
    """The profile, namespace and (if given) run id the arguments name.

    Raises:
        StackError: ``--run DIR`` without a readable ``launch.json``, or a bad ``--run-id``.
    """
    run_id = None
    if args.run_id is not None:
        try:
            run_id = int(args.run_id, 16)
        except ValueError:
            raise StackError(f"--run-id {args.run_id!r}: not a hexadecimal run id") from None
    if args.run is not None:
        path = Path(args.run) / "launch.json"
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            raise StackError(
                f"--run {args.run}: cannot read {path} ({e}); is it the run "
                f"directory of a polyhop up?"
            ) from None
        try:
            if not isinstance(doc, dict):
                raise ValueError("not a JSON object")
            rid = int(doc["run_id"], 16) if "run_id" in doc else run_id
        except (TypeError, ValueError) as e:
            raise StackError(
                f"--run {args.run}: {path} is not a polyhop up launch file ({e})"
            ) from None
        return Target(str(doc.get("zenoh", args.zenoh)), str(doc.get("robot", args.ns)), rid)
    return Target(args.zenoh, args.ns, run_id)


def listen_heartbeats(target: Target, wait_s: float, until=None) -> dict[int, dict[str, tuple]]:
    """Heartbeats heard within ``wait_s`` (one session): run id -> {service: (Status, age_s)}
    (every run, unless the target names one). With ``until(runs)``, return as soon as it holds.

    Raises:
        StackError: the profile cannot be used.
    """
    from polyhop.deploy.bus import Bus, BusError, Inbox, load_profile

    try:
        bus = Bus(load_profile(target.profile), None, target.robot).open()
    except BusError as e:
        raise StackError(str(e)) from None
    seen: dict[tuple[int, str], tuple] = {}
    try:
        inbox = Inbox("tool", run_id=target.run_id)

        def note(msg, _ns) -> None:
            seen[(msg.header.run_id, msg.service)] = (msg, time.monotonic())

        bus.subscribe(inbox, "status", "status", sub="*", timeout_s=5.0, on_message=note)
        deadline = time.monotonic() + max(0.1, wait_s)
        while time.monotonic() < deadline:
            time.sleep(0.05)
            if until is not None and until(_runs(seen)):
                break
    finally:
        bus.close()
    return _runs(seen)


def _runs(seen: dict[tuple[int, str], tuple]) -> dict[int, dict[str, tuple]]:
    now = time.monotonic()
    runs: dict[int, dict[str, tuple]] = {}
    for (run, service), (msg, t) in list(seen.items()):
        runs.setdefault(run, {})[service] = (msg, now - t)
    return runs


def one_run(target: Target, runs: dict[int, dict]) -> int:
    """The run id to talk to: the target's, or the only one that answered.

    Raises:
        StackError: none answered, or several did and the target names none.
    """
    if target.run_id is not None:
        if target.run_id not in runs:
            raise StackError(no_answer_hint(target))
        return target.run_id
    if not runs:
        raise StackError(no_answer_hint(target))
    if len(runs) > 1:
        raise StackError(
            "several runs answer on this profile: "
            + ", ".join(f"{r:016x}" for r in runs)
            + "; pass --run-id HEX or --run RUN_DIR"
        )
    return next(iter(runs))


def no_answer_hint(target: Target) -> str:
    return (
        f"no service answered on profile {target.profile} (namespace {target.robot}). Is "
        f"the stack up? For a run started with --isolated pass --run RUN_DIR (its profile "
        f"is RUN_DIR/zenoh.json5)."
    )
