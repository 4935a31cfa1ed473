"""``polyhop summary RUN_DIR``: (re)build ``summary.json`` of a run directory and print its verdict.

Everything comes from the run directory (the services' final reports of every instance, the
ground truth, ``launch.json``; ``launcher.json`` when the launcher lived to write it), so this
works after the launcher was killed, too.

Exit status: 0 the run succeeded; 1 it failed (the verdict says why); 2 not a run directory.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("summary", help="rebuild a run directory's summary.json and verdict",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a polyhop up run directory")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.deploy.summary import summarize, verdict_line
    from polyhop.planning.scenario import ScenarioError, load_scenario
    from polyhop.robot import load_robot

    launch = args.run_dir / "launch.json"
    try:
        doc = json.loads(launch.read_text())
    except (OSError, ValueError) as e:
        print(f"error: {args.run_dir} is not a run directory: cannot read {launch} ({e})")
        return 2
    scenario = None
    if doc.get("scenario") not in (None, "None"):
        try:
            scenario = load_scenario(Path(doc["scenario"]))
        except (ScenarioError, OSError) as e:
            print(f"warning: scenario {doc['scenario']}: {e}; summarising without it")
    s = summarize(args.run_dir, scenario=scenario, robot=load_robot(),
                  extra={"mode": doc.get("mode")})
    print(f"wrote {args.run_dir / 'summary.json'}")
    print(verdict_line(s).replace("polyhop up:", "polyhop summary:"))
    return 0 if s["verdict"]["ok"] else 1
