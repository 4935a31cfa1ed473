"""``polyhop graph --check | --mermaid [--mode M]``: validate or draw ``deploy/graph.yaml``.

``--check`` reports every input without a producer in some mode, type mismatches, output names
that are not message kinds, and timeouts that disagree with the service configs (exit 1 if any).
``--mermaid`` prints the process graph of a mode as a Mermaid flowchart (docs/deploy.md shows it).

Exit status: 0 the graph is valid (``--check``) or was drawn (``--mermaid``); 1 ``--check``
found problems in a graph file that loads; 2 the graph file cannot be read, parsed or loaded
(with either option: bad input), or bad arguments.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "graph",
        help="check or draw the process graph (deploy/graph.yaml)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--check", action="store_true", help="validate the graph (exit 1 if bad)")
    what.add_argument("--mermaid", action="store_true", help="print a Mermaid flowchart")
    p.add_argument(
        "--mode",
        choices=("sim", "hardware", "replay"),
        default="sim",
        help="mode to draw (--mermaid)",
    )
    p.add_argument(
        "--graph", type=Path, default=None, help="graph file (default deploy/graph.yaml)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.deploy.graph import (
        GRAPH_PATH,
        MODES,
        GraphError,
        check_graph,
        graph_warnings,
        load_graph,
        mermaid,
    )

    path = args.graph or GRAPH_PATH
    try:
        graph = load_graph(path)
    except GraphError as e:  # unreadable, not YAML, or not the graph schema: bad input
        print(f"error: {e}")
        return 2
    if args.mermaid:
        print(mermaid(graph, args.mode), end="")
        return 0
    problems = check_graph(graph)
    for w in graph_warnings(graph):
        print(f"warning: {w}")
    for p in problems:
        print(f"error: {p}")
    n = len(graph.services)
    if problems:
        print(f"{path}: {len(problems)} problem(s)")
        return 1
    print(f"{path}: ok ({n} services, modes {', '.join(MODES)})")
    return 0
