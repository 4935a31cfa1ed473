"""``polyhop config schema`` / ``polyhop config docs``: the config files' keys, for editors and
for people.

Both come from one walk over the config dataclasses (:mod:`polyhop.tools.config_reference`):
``schema`` writes a JSON Schema (draft 2020-12) of one kind of config file, so that an editor
(VS Code with the YAML extension: ``yaml.schemas``) completes and checks it; ``docs`` writes
the reference page ``docs/configuration.md`` (every key's type, default, unit and meaning).

Exit status: 0 written (``docs --check``: the file is current); 1 ``docs --check`` found the
file out of date; 2 an unknown ``--kind``, an output path that cannot be written, or bad
arguments.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

SCHEMA_DOC = """Write the JSON Schema (draft 2020-12) of one kind of config file to --out (or
stdout), generated from its dataclass: every key with its type, default and meaning; unknown
keys are refused, as the loader refuses them. Kinds: robot, planner, perception, site,
service NAME (a `polyhop service` name), link TYPE (a robot link type: udp, ...); an unknown
kind's message lists them all.

  polyhop config schema --kind robot --out .vscode/robot.schema.json
  polyhop config schema --kind service planner

Exit status: 0 written; 2 an unknown kind or service or link name, an --out that cannot be
written, or bad arguments.
"""

DOCS_DOC = """Write the configuration reference (docs/configuration.md: every key of every config
file, from the dataclasses and their comments) to --out (or stdout); with --check, compare it
with that file instead.

Exit status: 0 written, or (--check) the file is current; 1 (--check) the file differs or is
missing; 2 an --out that cannot be written, or bad arguments.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "config",
        help="JSON Schema and reference of the config files",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    which = p.add_subparsers(dest="config_command", metavar="ACTION")
    which.required = True
    s = which.add_parser(
        "schema",
        help="write the JSON Schema of a kind of config file",
        description=SCHEMA_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    s.add_argument(
        "--kind",
        nargs="+",
        required=True,
        metavar=("KIND", "NAME"),
        help="robot | planner | perception | site | service NAME | link TYPE",
    )
    s.add_argument("--out", type=Path, default=None, help="schema file to write (default stdout)")
    s.set_defaults(func=run_schema)
    d = which.add_parser(
        "docs",
        help="write the configuration reference (docs/configuration.md)",
        description=DOCS_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    where = d.add_mutually_exclusive_group()
    where.add_argument("--out", type=Path, default=None, help="file to write (default stdout)")
    where.add_argument(
        "--check",
        type=Path,
        nargs="?",
        const=True,
        default=None,
        metavar="FILE",
        help="exit 1 unless FILE (default docs/configuration.md) is current",
    )
    d.set_defaults(func=run_docs)


def _refuse(action: str, message: str) -> int:
    print(f"polyhop config {action}: error: {message}", file=sys.stderr)
    return 2


def _write(text: str, out: Path | None) -> None:
    if out is None:
        sys.stdout.write(text)
        return
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"wrote {out}", file=sys.stderr)


def run_schema(args: argparse.Namespace) -> int:
    from polyhop.commands.common import output_problem
    from polyhop.tools.config_reference import json_schema

    kind = " ".join(args.kind)
    if args.out is not None and (why := output_problem(args.out, "--out")):
        return _refuse("schema", why)
    try:
        schema = json_schema(kind)
    except KeyError as e:
        return _refuse("schema", f"--kind {kind}: {e.args[0]}")
    try:
        _write(json.dumps(schema, indent=2, ensure_ascii=False) + "\n", args.out)
    except OSError as e:
        return _refuse("schema", f"--out {args.out}: {e.strerror or e}")
    return 0


def run_docs(args: argparse.Namespace) -> int:
    from polyhop.commands.common import output_problem
    from polyhop.tools.config_reference import DOCS_PATH, REGENERATE, render_markdown

    if args.out is not None and (why := output_problem(args.out, "--out")):
        return _refuse("docs", why)
    text = render_markdown()
    if args.check is not None:
        path = DOCS_PATH if args.check is True else args.check
        again = REGENERATE if args.check is True else f"polyhop config docs --out {path}"
        try:
            current = path.read_text(encoding="utf-8")
        except OSError as e:
            print(f"{path}: cannot be read ({e.strerror or e}); run `{again}`")
            return 1
        if current != text:
            print(f"{path} is out of date; run `{again}`")
            return 1
        print(f"{path}: current")
        return 0
    try:
        _write(text, args.out)
    except OSError as e:
        return _refuse("docs", f"--out {args.out}: {e.strerror or e}")
    return 0
