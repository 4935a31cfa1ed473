"""polyhop scenario: write benchmark scenarios and check scenario files.

Examples:

    polyhop scenario forest --obstacles 500 --seed 0 --out forest.yaml
    polyhop scenario boxes --obstacles 50 --seed 3 --out boxes.yaml
    polyhop scenario maze --cells 20x30 --seed 0 --out maze.yaml
    polyhop scenario movingai arena.map arena.map.scen --row 12 --cell 0.2 --out arena.yaml
    polyhop scenario check forest.yaml maze.yaml

Exit status:

* ``check``: 0 every file is a valid scenario; 1 some file is missing, unreadable or invalid
  (each one named on stderr, with the field); 2 bad arguments.
* ``forest``, ``boxes``, ``maze``, ``movingai``: 0 the scenario was written; 2 the generator
  refused its parameters (more obstacles than fit, a ``--size`` too small), a Moving AI file is
  missing or malformed or has no such ``--row``, the ``--out`` folder does not exist or cannot
  be written, or bad arguments (a malformed or out-of-range number, an ``--out`` not ending in
  .yaml, .yml or .json). Nothing is written then.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
from collections.abc import Callable
from pathlib import Path

from polyhop.planning import generators
from polyhop.planning.scenario import Limits, Scenario, ScenarioError, load_scenario, save_scenario

__all__ = ["register", "run"]

_SUFFIXES = (".yaml", ".yml", ".json")

_GENERATOR_EXIT = """Exit status: 0 the scenario was written; 2 the generator refused its parameters
(more obstacles than fit, a --size too small), a Moving AI file is missing or malformed or has
no such --row, the --out folder does not exist or cannot be written, or bad arguments (a
malformed or out-of-range number, an --out not ending in .yaml, .yml or .json).
"""

_CHECK_EXIT = """Exit status: 0 every file is a valid scenario; 1 some file is missing, unreadable
or invalid (each one named on stderr, with the field); 2 bad arguments.
"""


def _described(
    sub: argparse._SubParsersAction, name: str, help: str, exit_status: str
) -> argparse.ArgumentParser:
    """A sub-command whose ``--help`` says what it does and its exit status."""
    return sub.add_parser(
        name,
        help=help,
        description=f"{help[0].upper()}{help[1:]}.\n\n{exit_status}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


def _number(text: str, *, allow_zero: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (math.isfinite(value) and (value > 0 or (allow_zero and value == 0))):
        kind = "non-negative" if allow_zero else "positive"
        raise argparse.ArgumentTypeError(f"expected a {kind} number, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    return _number(text, allow_zero=False)


def _nonneg_float(text: str) -> float:
    return _number(text, allow_zero=True)


def _count(text: str) -> int:
    if not re.fullmatch(r"\d+", text.strip()):
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return int(text)


def _cells(text: str) -> tuple[int, int]:
    m = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise argparse.ArgumentTypeError(
            f"expected ROWSxCOLS with positive integers such as 20x30, got {text!r}"
        )
    return int(m.group(1)), int(m.group(2))


def _out_path(text: str) -> Path:
    path = Path(text)
    if path.suffix.lower() not in _SUFFIXES:
        raise argparse.ArgumentTypeError(
            f"output file must end in {', '.join(_SUFFIXES)}, got {text!r}"
        )
    return path


def _add_out(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--out",
        type=_out_path,
        required=True,
        metavar="FILE",
        help="scenario file to write (.yaml, .yml or .json)",
    )


def _add_limits(
    p: argparse.ArgumentParser, vmax: float | None = None, amax: float | None = None
) -> None:
    g = p.add_argument_group("limit overrides stored in the scenario (default: the robot's)")
    g.add_argument(
        "--vmax",
        type=_positive_float,
        default=vmax,
        metavar="MPS",
        help=f"per-axis speed bound, m/s (default: {vmax or 'robot'})",
    )
    g.add_argument(
        "--amax",
        type=_positive_float,
        default=amax,
        metavar="MPS2",
        help=f"per-axis acceleration bound, m/s² (default: {amax or 'robot'})",
    )
    g.add_argument(
        "--margin",
        type=_nonneg_float,
        default=None,
        metavar="M",
        help="total obstacle inflation, m (default: robot)",
    )


#: The generators' messages name their Python parameters; the command line says the flags the
#: user typed (a parameter without a flag: what to change instead).
_FLAG_WORDS = (
    ("reduce side_m or clearance_m", "use fewer --obstacles or a larger --size"),
    ("pass a larger size_m", "pass a larger --size"),
    ("size_m", "--size"),
    ("cell_m", "--cell"),
    ("wall_m", "--wall"),
)


def _in_flags(message: str) -> str:
    for python, flag in _FLAG_WORDS:
        message = message.replace(python, flag)
    return message


def _limits(args: argparse.Namespace) -> Limits:
    return Limits(vmax_mps=args.vmax, amax_mps2=args.amax, margin_m=args.margin)


def _forest(args: argparse.Namespace) -> Scenario:
    return generators.forest(args.obstacles, seed=args.seed, size_m=args.size, limits=_limits(args))


def _boxes(args: argparse.Namespace) -> Scenario:
    return generators.boxes(
        args.obstacles,
        seed=args.seed,
        size_m=args.size,
        vmax_mps=args.vmax,
        amax_mps2=args.amax,
        margin_m=args.margin,
    )


def _maze(args: argparse.Namespace) -> Scenario:
    rows, cols = args.cells
    return generators.maze(
        rows,
        cols,
        seed=args.seed,
        cell_m=args.cell,
        wall_m=args.wall,
        origin=tuple(args.origin),
        limits=_limits(args),
    )


def _movingai(args: argparse.Namespace) -> Scenario:
    return generators.from_movingai(
        args.map, args.scen, row=args.row, cell_m=args.cell, limits=_limits(args)
    )


_GENERATORS: dict[str, Callable[[argparse.Namespace], Scenario]] = {
    "forest": _forest,
    "boxes": _boxes,
    "maze": _maze,
    "movingai": _movingai,
}


def register(subparsers: argparse._SubParsersAction) -> None:
    """Adds the ``scenario`` command and its sub-commands to the top-level parser."""
    parser = subparsers.add_parser(
        "scenario",
        help="write benchmark scenarios or check scenario files",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(func=run)
    sub = parser.add_subparsers(dest="scenario_command", required=True, metavar="KIND")

    p = _described(
        sub, "forest", "random non-overlapping convex polygons (paper Fig. 4)", _GENERATOR_EXIT
    )
    p.add_argument(
        "--obstacles",
        type=_count,
        default=500,
        metavar="N",
        help="number of obstacles (default: 500)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument(
        "--size",
        type=_positive_float,
        default=None,
        metavar="M",
        help="side of the square workspace, m (default: sqrt(0.8 N))",
    )
    _add_out(p)
    _add_limits(p)

    p = _described(sub, "boxes", "random axis-aligned boxes in a 10 m field", _GENERATOR_EXIT)
    p.add_argument(
        "--obstacles", type=_count, default=50, metavar="N", help="number of boxes (default: 50)"
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument(
        "--size",
        type=_positive_float,
        default=10.0,
        metavar="M",
        help="side of the square field, m (default: 10)",
    )
    _add_out(p)
    _add_limits(p)

    p = _described(sub, "maze", "perfect maze of merged thin walls (paper Fig. 5)", _GENERATOR_EXIT)
    p.add_argument(
        "--cells",
        type=_cells,
        default=(20, 30),
        metavar="ROWSxCOLS",
        help="maze size in cells, rows along y (default: 20x30)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    p.add_argument(
        "--cell", type=_positive_float, default=0.4, metavar="M", help="cell side, m (default: 0.4)"
    )
    p.add_argument(
        "--wall",
        type=_positive_float,
        default=0.05,
        metavar="M",
        help="wall thickness, m (default: 0.05)",
    )
    p.add_argument(
        "--origin",
        type=float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("X", "Y"),
        help="lower-left corner, m (default: 0 0; -6 -4 matches the paper's graph)",
    )
    _add_out(p)
    _add_limits(p)

    p = _described(
        sub, "movingai", "a Moving AI benchmark map and scenario row, in metres", _GENERATOR_EXIT
    )
    p.add_argument("map", type=Path, help="the .map file")
    p.add_argument("scen", type=Path, help="the .scen file")
    p.add_argument(
        "--row",
        type=_count,
        required=True,
        metavar="K",
        help="problem index in the .scen file, 0 = first",
    )
    p.add_argument(
        "--cell", type=_positive_float, required=True, metavar="METRES", help="grid cell side, m"
    )
    _add_out(p)
    _add_limits(p)

    p = _described(sub, "check", "validate scenario files and print a summary of each", _CHECK_EXIT)
    p.add_argument("files", type=Path, nargs="+", metavar="FILE")


def _check(files: list[Path]) -> int:
    rc = 0
    from polyhop.planning.limits import resolve_limits
    from polyhop.robot import load_robot

    robot = load_robot()
    for path in files:
        try:
            scenario = load_scenario(path)
            resolve_limits(robot, scenario)  # limits beyond the robot's: named here too
        except ScenarioError as e:
            n = len(e.problems)
            head = f" ({n} problems)" if n > 1 else ""
            print(f"invalid{head}: {e.problems[0]}", file=sys.stderr)
            for p in e.problems[1:]:
                print(f"invalid: {p}", file=sys.stderr)
            rc = 1
        else:
            print(f"ok: {path}: {scenario.summary()}")
    return rc


def _out_problem(out: Path) -> str | None:
    """Why ``--out`` cannot be written (its folder is not created: a typo in a path should not
    become a tree of new folders), or None."""
    parent = out.parent
    if not parent.is_dir():
        return f"--out {out}: the folder {parent} does not exist"
    if out.is_dir():
        return f"--out {out}: is a folder, not a file"
    if not os.access(parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        return f"--out {out}: cannot be written (permissions)"
    return None


def run(args: argparse.Namespace) -> int:
    """Runs ``polyhop scenario KIND ...``; returns the exit code (check: 0 ok, 1 a file is
    invalid; generators: 0 written, 2 refused or bad input)."""
    if args.scenario_command == "check":
        return _check(args.files)
    why = _out_problem(Path(args.out))
    if why:
        print(f"polyhop scenario {args.scenario_command}: error: {why}", file=sys.stderr)
        return 2
    try:
        scenario = _GENERATORS[args.scenario_command](args)
    except (OSError, ValueError) as e:  # refused parameters; a missing or malformed Moving AI file
        print(
            f"polyhop scenario {args.scenario_command}: error: {_in_flags(str(e))}", file=sys.stderr
        )
        return 2
    try:
        save_scenario(scenario, args.out)
    except OSError as e:
        print(
            f"polyhop scenario {args.scenario_command}: error: --out {args.out}: cannot "
            f"write: {e.strerror or e}",
            file=sys.stderr,
        )
        return 2
    print(f"wrote {args.out}: {scenario.summary()}")
    return 0
