"""``polyhop summary RUN_DIR``: (re)build ``summary.json`` of a run directory and print its verdict.

Everything comes from the run directory (the services' final reports of every instance, the
ground truth, ``launch.json``; ``launcher.json`` when the launcher lived to write it), so this
works after the launcher was killed, too.

A run directory is one ``polyhop up`` wrote: its ``launch.json`` (written before any service
starts) is a JSON object naming the run (its ``mode`` or ``run_id``), or, failing that, the
folder holds what the run's services and launcher left (``launcher.json``, ``metrics/*.json``,
``robot.npz``, ``obstacles.jsonl``). Anything else (no ``launch.json``, one that is not a JSON
object such as ``[]``, a bare ``{}``, a ``launcher.json`` or ``metrics/*.json`` that is not an
object) is refused: there is no run to judge, and an empty verdict would read as a success.

Exit status: 0 the run succeeded; 1 it failed (the verdict says why); 2 not a run directory
(see above), or ``summary.json`` cannot be written into it.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "summary",
        help="rebuild a run directory's summary.json and verdict",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a polyhop up run directory")
    p.set_defaults(func=run)


def _run_files(run_dir: Path) -> list[Path]:
    """What a run's launcher and services leave in its directory (any instance)."""
    return (
        [p for p in (run_dir / "launcher.json",) if p.is_file()]
        + sorted((run_dir / "metrics").glob("*.json"))
        + sorted(run_dir.glob("robot*.npz"))
        + sorted(run_dir.glob("obstacles*.jsonl"))
    )


def run(args: argparse.Namespace) -> int:
    from polyhop.deploy.summary import plot_run, summarize, verdict_line
    from polyhop.planning.scenario import ScenarioError, load_scenario
    from polyhop.robot import load_robot

    launch = args.run_dir / "launch.json"
    try:
        doc = json.loads(launch.read_text())
    except (OSError, ValueError) as e:
        print(f"error: {args.run_dir} is not a run directory: cannot read {launch} ({e})")
        return 2
    if not isinstance(doc, dict):
        print(
            f"error: {args.run_dir} is not a run directory: {launch} holds a JSON "
            f"{type(doc).__name__}, not an object (polyhop up writes the run's mode, run id, "
            f"scenario and profile there)"
        )
        return 2
    if not {"mode", "run_id"} & doc.keys() and not _run_files(args.run_dir):
        print(
            f"error: {args.run_dir} is not a run directory: {launch} names no run (no mode, "
            f"no run_id) and nothing a run leaves is there (launcher.json, metrics/*.json, "
            f"robot.npz, obstacles.jsonl)"
        )
        return 2
    for f in [args.run_dir / "launcher.json", *sorted((args.run_dir / "metrics").glob("*.json"))]:
        try:
            other = json.loads(f.read_text())
        except (OSError, ValueError):
            continue  # missing or cut short (a killed writer): the summary reads it as empty
        if not isinstance(other, dict):
            print(
                f"error: {args.run_dir} is not a run directory: {f} holds a JSON "
                f"{type(other).__name__}, not the object a run writes"
            )
            return 2
    scenario = None
    name = doc.get("scenario")
    if isinstance(name, str) and name != "None":
        try:
            scenario = load_scenario(Path(name))
        except (ScenarioError, OSError) as e:
            print(f"warning: scenario {name}: {e}; summarising without it")
    elif name is not None:
        print(f"warning: {launch}: scenario {name!r} is not a path; summarising without it")
    try:
        s = summarize(
            args.run_dir, scenario=scenario, robot=load_robot(), extra={"mode": doc.get("mode")}
        )
    except OSError as e:  # summary.json is written into the run directory
        print(f"error: {args.run_dir}: cannot write summary.json: {e.strerror or e}")
        return 2
    print(f"wrote {args.run_dir / 'summary.json'}")
    try:
        png = plot_run(args.run_dir, scenario)
    except OSError as e:
        print(f"warning: run.png: {e.strerror or e}")
    else:
        if png is not None:
            print(f"wrote {png}")
    print(verdict_line(s).replace("polyhop up:", "polyhop summary:"))
    return 0 if s["verdict"]["ok"] else 1
