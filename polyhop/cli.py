"""``polyhop`` command line: one entry point, one module per subcommand.

Each module in :mod:`polyhop.commands` exposes ``register(subparsers)``; this file only lists
them (no import-for-side-effect registries) and sets up logging.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from typing import Sequence


def _quiet_interrupt(signum, frame) -> None:
    """Ctrl-C while the command line is still starting (imports, the parser): exit 130 with
    one line, not a traceback from wherever the interpreter happened to be."""
    print("polyhop: interrupted", file=sys.stderr)
    sys.exit(130)


if __name__ == "__main__":  # run as `python -m polyhop.cli`: quiet until main() takes over
    signal.signal(signal.SIGINT, _quiet_interrupt)

from polyhop import __version__  # after the start-up handler above
from polyhop.commands import (
    bench,
    bus,
    calibrate,
    config,
    goal,
    graph,
    link,
    perception,
    plan,
    record,
    replay,
    scenario,
    service,
    sim,
    status,
    summary,
    up,
)

COMMANDS = (
    plan,
    scenario,
    bench,
    service,
    up,
    graph,
    status,
    goal,
    summary,
    sim,
    calibrate,
    perception,
    record,
    replay,
    link,
    bus,
    config,
)


EPILOG = """\
Exit status (every command; `polyhop COMMAND --help` says what each code means for it):
  0    success
  1    what was asked for failed or was refused: a run failed, a check found problems,
       the judge failed, a key file is unusable, a folder is not empty
  2    bad arguments, config or input file: also an option value out of range, an unknown
       name in a list option, an output path that cannot be written (its folder does not
       exist, where the command does not create it, or cannot be written)
  3    a well-formed question without an answer (no_path and the like)
  130  interrupted (Ctrl-C)
No input ends in a Python traceback; the message names the option or file at fault.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="polyhop",
        description="Dynamically feasible planning in clutter via reachable Bezier polytopes.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"polyhop {__version__}")
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output (-v info, -vv debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module in COMMANDS:
        module.register(sub)
    _verbose_everywhere(parser)
    return parser


def _subparsers(
    parser: argparse.ArgumentParser, depth: int = 1
) -> list[tuple[int, argparse.ArgumentParser]]:
    """Every (sub)command parser below ``parser`` with its depth, depth first."""
    found = []
    for action in parser._actions:  # argparse has no public walk of its subcommands
        if isinstance(action, argparse._SubParsersAction):
            for child in dict.fromkeys(action.choices.values()):  # aliases share a parser
                found.append((depth, child))
                found.extend(_subparsers(child, depth + 1))
    return found


def _verbose_everywhere(parser: argparse.ArgumentParser) -> None:
    """``-v`` / ``-vv`` after any (sub)command too: ``polyhop plan S --out p.json -v``.

    Each level counts into its own attribute (argparse copies a subcommand's namespace over
    its parent's, so one shared counter would lose the parent's count); :func:`verbosity`
    adds them up.
    """
    for depth, child in _subparsers(parser):
        if any("-v" in a.option_strings for a in child._actions):
            continue
        child.add_argument(
            "-v",
            "--verbose",
            action="count",
            default=argparse.SUPPRESS,
            dest=f"verbose_{depth}",
            help="more log output (-v info, -vv debug); also before the command",
        )


def verbosity(args: argparse.Namespace) -> int:
    """The total count of ``-v`` given anywhere on the command line."""
    return sum(v for k, v in vars(args).items() if k == "verbose" or k.startswith("verbose_"))


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
    except KeyboardInterrupt:
        print("polyhop: interrupted", file=sys.stderr)
        return 130
    if signal.getsignal(signal.SIGINT) is _quiet_interrupt:  # from here on: KeyboardInterrupt
        signal.signal(signal.SIGINT, signal.default_int_handler)
    args = parser.parse_args(argv)
    level = (logging.WARNING, logging.INFO, logging.DEBUG)[min(verbosity(args), 2)]
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:  # Ctrl-C in a command that does not handle it: no traceback
        print(f"polyhop {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
