"""``polyhop plan SCENARIO --out plan.json [--plot plan.png]``: one plan per the plan file contract.

Exit status: 0 ``ok`` (with ``--check``: and both trajectories meet the contract); 1
``--check`` found a written trajectory that breaks the contract; 2 ``invalid_input``, the plan
file still written (a missing or malformed scenario or config file, a bad ``--set``, scenario
limits that loosen the robot's without ``--point-mass``), or bad arguments, among them an
``--out`` or ``--plot`` that cannot be written or a ``--plot`` format matplotlib cannot write
(checked before planning; nothing is written); 3 a well-formed problem without a plan
(``no_path``, ``start_in_collision``, ``goal_in_collision``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from polyhop.commands.common import add_config_args, load_configs, output_problem
from polyhop.config import ConfigError

log = logging.getLogger(__name__)

EXIT_OK, EXIT_INVALID, EXIT_NO_PLAN = 0, 2, 3


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="plan one scenario file and write plan.json",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scenario", type=Path, help="scenario YAML/JSON (README, 'Scenario file')")
    p.add_argument("--out", type=Path, default=Path("plan.json"), help="plan file to write")
    p.add_argument("--plot", type=Path, default=None, help="also draw the plan to this PNG")
    p.add_argument(
        "--check",
        action="store_true",
        help="verify the written trajectories against the contract (dense sampling)",
    )
    p.add_argument(
        "--no-refine",
        action="store_true",
        help="skip the MPC refinement: `trajectory` is the graph trajectory",
    )
    p.add_argument(
        "--point-mass",
        action="store_true",
        help="a point-mass study: take the scenario's limits as given, also where "
        "they exceed the robot's (otherwise an error); said in the plan's "
        "message",
    )
    add_config_args(p)
    p.set_defaults(func=run)


def _plot_format_problem(path: Path) -> str | None:
    """``--plot x.foo``: matplotlib refuses the format only when it saves (after planning)."""
    if not path.suffix:
        return None  # matplotlib's default format (png)
    from matplotlib.backend_bases import FigureCanvasBase

    kinds = FigureCanvasBase.get_supported_filetypes()
    if path.suffix[1:].lower() not in kinds:
        return (
            f"--plot {path}: matplotlib cannot write {path.suffix!r} (use one of "
            f"{', '.join('.' + k for k in sorted(kinds))})"
        )
    return None


def _write(path: Path, doc: dict) -> bool:
    """Write the plan file; False (the reason printed) when it cannot be written."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, indent=1) + "\n")
    except OSError as e:
        print(f"error: --out {path}: cannot write: {e.strerror or e}", file=sys.stderr)
        return False
    return True


def run(args: argparse.Namespace) -> int:
    # the outputs first: a path that cannot be written should not cost a plan
    why = output_problem(args.out, "--out")
    if why is None and args.plot is not None:
        why = output_problem(args.plot, "--plot") or _plot_format_problem(args.plot)
    if why:
        print(f"error: {why}", file=sys.stderr)
        return EXIT_INVALID
    from polyhop.planning.planfile import check_plan, invalid_document, plan_document, plan_scenario
    from polyhop.planning.scenario import ScenarioError, load_scenario

    try:
        scenario = load_scenario(args.scenario)
        robot, planner_cfg = load_configs(args)
    except (ScenarioError, ConfigError) as exc:
        _write(args.out, invalid_document(str(exc)))
        print(f"invalid_input: {exc}")
        return EXIT_INVALID
    try:
        result, planner = plan_scenario(
            scenario, robot, planner_cfg, refine=not args.no_refine, point_mass=args.point_mass
        )
    except ValueError as exc:  # limits that loosen the robot's, or leave an empty polytope
        _write(args.out, invalid_document(str(exc)))
        print(f"invalid_input: {exc}")
        return EXIT_INVALID
    doc = plan_document(result, planner)
    if not _write(args.out, doc):
        return EXIT_INVALID
    print(f"{result.status.value}: {result.message}")
    print(
        f"graph {planner.graph.n_nodes} nodes / {planner.graph.n_edges} edges"
        f"{' (cached)' if planner.graph.from_cache else ''}; timings ms "
        + ", ".join(f"{k} {v:.1f}" for k, v in doc["timings_ms"].items())
    )
    print(f"wrote {args.out}")
    if args.plot is not None:
        from polyhop.planning.plot import plot_plan

        try:
            plot_plan(scenario, planner, result, args.plot)
        except OSError as e:
            print(f"error: --plot {args.plot}: cannot write: {e.strerror or e}", file=sys.stderr)
            return EXIT_INVALID
        print(f"wrote {args.plot}")
    if args.check and result.ok:
        bad = []
        for name in ("graph_trajectory", "trajectory"):
            traj = getattr(result, name)
            problems = check_plan(traj, scenario, planner.limits.margin_m).problems(doc["limits"])
            bad += [f"{name} {p}" for p in problems]
        if bad:
            for b in bad:
                print(f"check FAILED: {b}")
            return 1
        print("check passed: both trajectories meet the plan contract")
    if result.status.value == "invalid_input":
        return EXIT_INVALID
    return EXIT_OK if result.ok else EXIT_NO_PLAN
