"""Every ``polyhop`` command the README shows still works (issue #15, "docs that cannot drift").

The README is the source. :func:`readme_commands` reads every command line from it: the lines
of its fenced code blocks that start with ``polyhop ``, and the code spans of the first cell of
its tables' rows (``polyhop link keygen FILE`` / ``polyhop link check FILE``; a span that does
not start with ``polyhop`` continues the one before it: ``--mermaid [--mode M]`` is
``polyhop graph --mermaid [--mode M]``, ``bench control`` is ``polyhop bench control``). Each
command must match an entry (the longest command prefix wins) of

* :data:`RUN`: the command is run, in-process through :func:`polyhop.cli.main` (a few in a
  ``python -m polyhop.cli`` process of their own), in a temporary folder, and must exit as the
  entry says. The README's line becomes the argument list: its placeholders (``SCENARIO``,
  ``F``, ``N``, ...) take the entry's ``values``, its optional parts (``[--plot plan.png]``)
  are kept unless the entry says otherwise (a part with ``|`` or ``...`` is left out), ``set``
  replaces an option's value (a 20 s hop becomes 0.3 s), ``extra`` adds options (a zenoh
  profile nobody is on, ``--check``); or
* :data:`HELP_ONLY`: ``--help`` must work and the README's line must parse; each says why it
  is not run (a benchmark or a training run that takes minutes, the real robot).

The README is read with a few regular expressions (fenced blocks, pipe tables, code spans: the
subset it uses) rather than a Markdown parser such as markdown-it-py, which the project does not
otherwise need. A README command with no entry fails, and so does an entry that matches no README command
(renamed in the README: update the entry). The inline ``polyhop ...`` spans of the prose and the
options named in a table row's other cells are checked too: the command exists and has every
option named. The whole-stack runs (``polyhop up`` without ``--check``) are
tests/integration's: here ``up`` runs with ``--check``, which checks everything a run needs and
starts nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from polyhop.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"

# ----------------------------------------------------------------------- what is run, how


@dataclass(frozen=True)
class Run:
    """How a README command runs here.

    Attributes:
        values: placeholder -> value (``{name}``: a file or value of :func:`_inputs`;
            relative paths are in the test's folder, the current directory).
        optional: an optional part as the README writes it (``"[--watch]"``) -> its tokens
            here, or ``None`` to leave it out.
        set: option -> value, replacing the README's (appended where it has none).
        extra: options appended.
        code: the exit status expected; ``says``: a word of its output.
        stage: lower stages run first (producers of files later commands read).
        process: in a ``python -m polyhop.cli`` process of its own (a command that installs
            signal handlers or real-time settings for its process).
        needs: an executable without which it is skipped.
    """

    values: dict[str, str] = field(default_factory=dict)
    optional: dict[str, list[str] | None] = field(default_factory=dict)
    set: dict[str, str] = field(default_factory=dict)
    extra: tuple[str, ...] = ()
    code: int = 0
    says: str = ""
    stage: int = 0
    process: bool = False
    needs: str = ""


# `up` checks instead of running: everything a run needs, starting nothing, on free ports
_UP_CHECK = ("--check", "--isolated")

#: README command prefix -> how it runs. Keep one entry per README row; a new row needs one.
RUN: dict[str, Run] = {
    "polyhop plan": Run(values={"SCENARIO": "{tiny}"}),
    "polyhop scenario forest": Run(values={"N": "5", "S": "0", "F": "forest.yaml", "M": "5"}),
    "polyhop scenario boxes": Run(values={"N": "5", "S": "0", "F": "boxes.yaml", "M": "5"}),
    "polyhop scenario maze": Run(values={"F": "maze.yaml", "S": "1"}, set={"--cells": "4x6"}),
    "polyhop scenario movingai": Run(
        values={
            "MAP": "{movingai_map}",
            "SCEN": "{movingai_scen}",
            "K": "0",
            "METRES": "0.2",
            "F": "movingai.yaml",
        }
    ),
    "polyhop scenario check": Run(values={"F": "{tiny}"}),
    "polyhop up --mode sim": Run(values={"S": "{tiny}", "D": "5", "DIR": "run"}, extra=_UP_CHECK),
    "polyhop up --check": Run(
        values={"S": "{tiny}", "P": "{nobody}"},
        optional={"[--set ...]": ["--set", "mpc.rate_hz=50"]},
    ),
    "polyhop up --mode replay": Run(
        values={"V": "rec/video.mkv", "C": "rec/calib.yaml", "S": "{tiny}"}, extra=_UP_CHECK
    ),
    "polyhop summary": Run(values={"RUN_DIR": "{run_dir}"}, says="OK"),
    "polyhop bus keygen": Run(values={"DIR": "certs"}, needs="openssl", says="operator"),
    "polyhop link keygen": Run(values={"FILE": "link.key"}, says="fingerprint"),
    "polyhop link check": Run(values={"FILE": "link.key"}, says="usable"),
    "polyhop service": Run(
        values={"NAME": "mpc", "C": "{mpc_config}", "KEY=V": "rate_hz=50"},
        extra=("--duration", "1", "--zenoh", "{nobody}"),
        process=True,
    ),
    # status and goal against a zenoh profile nobody listens on ({nobody}): exit 1, at once
    "polyhop status": Run(
        optional={"[--watch]": None, "[--run DIR]": None},  # --watch: until Ctrl-C
        extra=("--zenoh", "{nobody}", "--wait", "0.2"),
        code=1,
        says="no service answered",
    ),
    "polyhop goal": Run(
        values={"X": "0.5", "Y": "0.6"},
        optional={"[--run DIR]": None},
        extra=("--zenoh", "{nobody}", "--timeout", "0.2"),
        code=1,
        says="no service answered",
    ),
    "polyhop graph --check": Run(says="ok"),
    "polyhop graph --mermaid": Run(values={"M": "replay"}, says="flowchart"),
    "polyhop config schema": Run(
        values={"KIND": "service", "NAME": "planner", "FILE": "planner.schema.json"}, says="wrote"
    ),
    "polyhop config docs": Run(
        values={"FILE": "configuration.md"}, optional={"[--check]": None}, says="wrote"
    ),
    "polyhop sim hop": Run(set={"--duration": "0.3"}, says="hops"),
    "polyhop sim track": Run(
        values={"PLAN.json": "plan.json", "S": "{tiny}", "P.png": "track.png"}
    ),
    "polyhop sim hil": Run(
        values={"K": "link.key", "S": "{tiny}"},
        optional={"[--pace wall|commands]": ["--pace", "commands"]},
        extra=(
            "--duration",
            "0.5",
            "--no-wait",
            "--port",
            "{udp_port}",
            "--controller-port",
            "{udp_port2}",
        ),
        process=True,
    ),
    "polyhop sim characterize": Run(extra=("--cases", "hold")),
    "polyhop calibrate": Run(
        values={"SOURCE": "rec/video.mkv", "M.yaml": "rec/markers.yaml"}, says="calibration ok"
    ),
    "polyhop record": Run(values={"S": "{tiny}", "D": "0.5", "DIR": "rec"}, stage=-1),
    "polyhop replay": Run(
        values={"VIDEO": "rec/video.mkv", "C": "rec/calib.yaml"},
        optional={"[--realtime | --fast]": ["--fast"]},
        extra=("--no-bus", "--out", "replay.jsonl"),
    ),
    "polyhop perception detect": Run(
        values={"IMAGE_OR_VIDEO": "rec/video.mkv", "C": "rec/calib.yaml"}
    ),
}

#: README command prefix -> why it is checked with ``--help`` and argument parsing only.
HELP_ONLY: dict[str, str] = {
    "polyhop up --mode hardware": "the real robot: its link, network and key, the overhead "
    "camera, a site's calibration",
    "polyhop bench planning": "minutes: it builds and times the forest-500 and maze-600 graphs "
    "and has no smaller case",
    "polyhop bench stack": "whole-stack runs, minutes (its refusals: tests/test_exit_codes.py)",
    "polyhop bench safety": "seeded whole-stack runs with faults, minutes "
    "(tests/integration/test_faults.py)",
    # the next ones take 10-20 s each even at their smallest (measured on the 2-core machine):
    # together more than this test's budget of all the other commands
    "polyhop bench quality": "~10 s for one scenario without peers "
    "(tests/planning/test_bench_quality.py)",
    "polyhop bench mpc": "~10 s at its smallest (20 ticks, one seed)",
    "polyhop bench control": "~10 s: a real-time loop against a HIL process it starts "
    "(tests/sim/test_cli.py runs it)",
    "polyhop bench perception": "~15 s for 20 frames of one segmenter",
    "polyhop perception train": "~20 s for three steps (tests/perception/test_promptable.py runs it)",
}

# --------------------------------------------------------------------- reading the README

_SPAN = re.compile(r"`([^`]+)`")
_PLACEHOLDER = re.compile(r"^[A-Z][A-Z0-9_]*(=[A-Z]+)?(\.[a-z0-9]+)?$")


@dataclass(frozen=True)
class Command:
    text: str  # as the README writes it (``\\|`` unescaped)
    line: int  # 1-based line of README.md


def _cells(row: str) -> list[str]:
    return [c.strip() for c in re.split(r"(?<!\\)\|", row.strip().strip("|"))]


def _complete(span: str, previous: str | None) -> str:
    """A command span of a table cell as a whole command line."""
    span = span.replace("\\|", "|").strip()
    if span.startswith("polyhop ") or previous is None:
        return span
    if span.startswith("-"):  # `--mermaid [--mode M]` after `polyhop graph --check`
        return f"{_head(previous)} {span}"
    return f"polyhop {span}"  # `bench control` after `polyhop bench mpc`


def readme_commands(text: str) -> list[Command]:
    """Every command line of the README's code blocks and command tables."""
    found: list[Command] = []
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            code = line.split(" #", 1)[0].strip()
            if code.startswith("polyhop "):
                found.append(Command(" ".join(code.split()), n))
        elif line.lstrip().startswith("|"):
            spans = _SPAN.findall(_cells(line)[0])
            if not spans or not spans[0].startswith("polyhop "):
                continue
            previous = None
            for span in spans:
                previous = _complete(span, previous)
                found.append(Command(" ".join(previous.split()), n))
    return found


def _head(command: str) -> str:
    """A command line's leading words, before its first option or optional part."""
    words = []
    for w in command.split():
        if w.startswith(("-", "[")):
            break
        words.append(w)
    return " ".join(words)


def prose_mentions(text: str) -> tuple[list[Command], list[Command]]:
    """Inline ``polyhop ...`` spans outside code blocks and the commands' own cells; and the
    ``--option`` spans of the other cells of a command row, as ``polyhop plan --robot``."""
    spans: list[Command] = []
    options: list[Command] = []
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if line.lstrip().startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        rest = line
        if line.lstrip().startswith("|"):
            cells = _cells(line)
            first = _SPAN.findall(cells[0])
            if first and first[0].startswith("polyhop "):
                head = _head(_complete(first[0], None))
                for cell in cells[1:]:
                    for span in _SPAN.findall(cell):
                        if span.startswith("--"):
                            options.append(Command(f"{head} {span.split()[0]}", n))
                rest = " | ".join(cells[1:])
        for span in _SPAN.findall(rest):
            if span.startswith("polyhop "):
                spans.append(Command(" ".join(span.replace("\\|", "|").split()), n))
    return spans, options


def _entry(command: str, table: dict) -> str | None:
    """The longest key of ``table`` that ``command`` starts with (whole words)."""
    keys = [k for k in table if command == k or command.startswith(k + " ")]
    return max(keys, key=len) if keys else None


# --------------------------------------------------------------------- README line -> argv


def _items(words: list[str]) -> list[str | tuple[str, list[str]]]:
    """Words, with each optional part ``[...]`` as ``(its text, its words)``."""
    out: list[str | tuple[str, list[str]]] = []
    group: list[str] | None = None
    for w in words:
        if group is None and w.startswith("["):
            group = []
        if group is None:
            out.append(w)
            continue
        group.append(w)
        if w.endswith("]"):
            text = " ".join(group)
            out.append((text, " ".join(group)[1:-1].split()))
            group = None
    if group is not None:
        raise ValueError(f"an unclosed [ in {' '.join(words)!r}")
    return out


def argv_for(command: str, run: Run, files: dict[str, str]) -> list[str]:
    """The argument list a README command line runs as (see the module docstring).

    Raises:
        ValueError: a placeholder the entry gives no value, an unclosed ``[``.
    """
    words: list[str] = []
    for item in _items(command.split()[1:]):
        if isinstance(item, str):
            words.append(item)
            continue
        text, inner = item
        if text in run.optional:
            words.extend(run.optional[text] or [])
        elif "|" not in inner and "..." not in inner:
            words.extend(inner)
    argv = []
    for w in words:
        if _PLACEHOLDER.match(w):
            if w not in run.values:
                raise ValueError(f"placeholder {w}: give it a value in the RUN entry")
            w = run.values[w]
        argv.append(w.format_map(files))
    for option, value in run.set.items():
        if option in argv:
            argv[argv.index(option) + 1] = value
        else:
            argv += [option, value]
    return argv + [a.format_map(files) for a in run.extra]


def _help_argv(command: str) -> list[str]:
    """A README line with each placeholder ``1``, optional parts left out: what argparse must
    accept."""
    words = [w for w in _items(command.split()[1:]) if isinstance(w, str)]
    return ["1" if _PLACEHOLDER.match(w) else w for w in words]  # a count, a number, a path


# ------------------------------------------------------------------------------ the tests

TEXT = README.read_text(encoding="utf-8")
COMMANDS = readme_commands(TEXT)


def test_the_readme_has_the_commands_this_test_expects():
    texts = [c.text for c in COMMANDS]
    assert "polyhop status" in texts  # a code block line
    assert any(t.startswith("polyhop plan SCENARIO") for t in texts)  # a table cell
    assert "polyhop link check FILE" in texts and "polyhop bench control" in texts
    assert any(t.startswith("polyhop graph --mermaid") for t in texts)
    assert len(texts) > 30


def test_every_readme_command_is_run_or_help_only_and_every_entry_is_used():
    missing = [
        f"README.md:{c.line}: {c.text}"
        for c in COMMANDS
        if _entry(c.text, RUN) is None and _entry(c.text, HELP_ONLY) is None
    ]
    assert not missing, (
        "README commands this test neither runs nor lists as help-only (add an entry to RUN, "
        "or to HELP_ONLY with the reason):\n" + "\n".join(missing)
    )
    used = {_entry(c.text, RUN) for c in COMMANDS} | {_entry(c.text, HELP_ONLY) for c in COMMANDS}
    stale = sorted(set(RUN) - used) + sorted(set(HELP_ONLY) - used)
    assert not stale, f"entries that match no README command (renamed there?): {stale}"
    both = sorted(set(RUN) & set(HELP_ONLY))
    assert not both, f"both run and help-only: {both}"


@functools.lru_cache(maxsize=1)
def _parser() -> argparse.ArgumentParser:
    return build_parser()


def _parser_of(words: list[str]) -> tuple[argparse.ArgumentParser, list[str]]:
    """The (sub)parser a command line's leading words name, and those words."""
    parser, path = _parser(), []
    for w in words:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or w not in subs[0].choices:
            break
        parser, path = subs[0].choices[w], [*path, w]
    return parser, path


@functools.lru_cache(maxsize=1)
def _all_options() -> set[str]:
    out = set()
    stack = [_parser()]
    while stack:
        parser = stack.pop()
        for a in parser._actions:
            out.update(a.option_strings)
            if isinstance(a, argparse._SubParsersAction):
                stack.extend(a.choices.values())
    return out


def _problems(c: Command, strict: bool) -> list[str]:
    words = c.text.split()[1:]
    parser, path = _parser_of(words)
    if not path and words and not words[0].startswith("-") and words[0] != "COMMAND":
        return [f"README.md:{c.line}: `{c.text}`: there is no command {words[0]!r}"]
    options = {o for a in parser._actions for o in a.option_strings}
    found = []
    for w in words[len(path) :]:
        flag = w.strip("[]").split("=")[0]
        if flag.startswith("--") and flag not in options:
            if strict or flag not in _all_options():
                found.append(
                    f"README.md:{c.line}: `{c.text}`: `polyhop {' '.join(path)}` has no option "
                    f"{flag}"
                )
    return found


def test_the_readme_names_only_commands_and_options_that_exist():
    """Every command line and inline ``polyhop ...`` span: its command exists and has every
    option it names. An option named in a command row's description must be the row
    command's, or (``an `--isolated` one``) at least some command's."""
    spans, row_options = prose_mentions(TEXT)
    problems = [p for c in [*COMMANDS, *spans] for p in _problems(c, strict=True)]
    problems += [p for c in row_options for p in _problems(c, strict=False)]
    assert not problems, "\n".join(problems)


def test_the_readme_names_only_files_that_exist():
    """A repository path in a code span (``configs/sites/example.yaml``, ``deploy/graph.yaml``)
    or a link exists (a glob matches something); ``configs/...`` and the like are not paths."""
    tops = {p.name for p in REPO.iterdir() if not p.name.startswith(".")}
    missing = []
    for n, line in enumerate(TEXT.splitlines(), 1):
        words = [w for span in _SPAN.findall(line) for w in span.split()]
        links = re.findall(r"\]\(([^)#\s]+)", line)
        for w in [*words, *links]:
            w = w.strip("(),;:'\"")
            if "/" not in w or "..." in w or "://" in w or w.split("/")[0] not in tops:
                continue
            if not (list(REPO.glob(w)) if "*" in w else (REPO / w).exists()):
                missing.append(f"README.md:{n}: {w}")
    assert not missing, "\n".join(missing)


@pytest.fixture(scope="module")
def names(tmp_path_factory) -> dict[str, str]:
    """The entries' ``{name}`` values, for parsing only."""
    return _inputs(tmp_path_factory.mktemp("names"))


@pytest.mark.parametrize("command", COMMANDS, ids=[c.text for c in COMMANDS])
def test_every_readme_command_takes_v_as_the_readme_says(command, names):
    """ "All commands accept `-v` / `-vv`": after the command's own arguments too."""
    from polyhop.cli import verbosity

    entry = _entry(command.text, RUN)
    argv = argv_for(command.text, RUN[entry], names) if entry else _help_argv(command.text)
    args = _parser().parse_args([*argv, "-vv"])
    assert verbosity(args) == 2


HELP_COMMANDS = [c for c in COMMANDS if _entry(c.text, HELP_ONLY) and not _entry(c.text, RUN)]


@pytest.mark.parametrize("command", HELP_COMMANDS, ids=[c.text for c in HELP_COMMANDS])
def test_a_help_only_command_has_help_and_its_readme_line_parses(command, capsys):
    words = _help_argv(command.text)
    _, path = _parser_of(words)
    with pytest.raises(SystemExit) as info:
        main([*path, "--help"])
    assert info.value.code == 0 and "Exit status" in capsys.readouterr().out
    args = build_parser().parse_args(words)  # exits 2 if the README's line no longer parses
    assert callable(args.func)


# ------------------------------------------------------------------------------ running

#: a scenario small enough for every command (4 x 4 m, a short path, one box off it)
TINY = """\
name: readme-tiny
workspace: [0, 0, 4, 4]
start: [0.5, 0.5, 0, 0]
goal: [1.5, 1.0, 0, 0]
obstacles:
  - [[2.6, 2.6], [3.2, 2.6], [3.2, 3.2], [2.6, 3.2]]
"""


def _free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _inputs(tmp: Path) -> dict[str, str]:
    """Files and values the entries' ``{name}`` placeholders refer to."""
    import json

    from polyhop.deploy.bus import load_profile
    from polyhop.deploy.registry import SERVICES

    (tmp / "tiny.yaml").write_text(TINY)
    run_dir = tmp / "finished-run"
    run_dir.mkdir()
    (run_dir / "launch.json").write_text(json.dumps({"mode": "sim"}))
    (run_dir / "launcher.json").write_text(json.dumps({"stopped_by": "duration"}))
    names = sorted({*SERVICES, *load_profile("local").listen})
    nobody = load_profile("local").with_listen(
        {n: [f"tcp/127.0.0.1:{_free_port()}"] for n in names}
    )
    movingai = REPO / "tests" / "data" / "movingai"
    return {
        "tiny": str(tmp / "tiny.yaml"),
        "run_dir": str(run_dir),
        "nobody": str(nobody.save(tmp / "nobody.json5")),
        "movingai_map": str(movingai / "arena.map"),
        "movingai_scen": str(movingai / "arena.map.scen"),
        "mpc_config": str(REPO / "configs" / "services" / "mpc.yaml"),
        "udp_port": str(_free_port(socket.SOCK_DGRAM)),
        "udp_port2": str(_free_port(socket.SOCK_DGRAM)),
    }


class _Timeout(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: float):
    """Raise :class:`_Timeout` in this (the main) thread after ``seconds``."""

    def ring(signum, frame):
        raise _Timeout(f"still running after {seconds:g} s")

    old = signal.signal(signal.SIGALRM, ring)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def _in_process(argv: list[str], capsys, timeout_s: float) -> tuple[int, str]:
    saved = (
        signal.getsignal(signal.SIGINT),
        signal.getsignal(signal.SIGTERM),
        sys.getswitchinterval(),
        os.getcwd(),
    )
    try:
        with _deadline(timeout_s):
            code = main(argv)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            print(e.code, file=sys.stderr)
    except _Timeout as e:
        code = -1
        print(f"timeout: {e}", file=sys.stderr)
    finally:
        signal.signal(signal.SIGINT, saved[0])
        signal.signal(signal.SIGTERM, saved[1])
        sys.setswitchinterval(saved[2])
        os.chdir(saved[3])
    cap = capsys.readouterr()
    return code, cap.out + cap.err


def _in_a_process(argv: list[str], timeout_s: float) -> tuple[int, str]:
    try:
        r = subprocess.run(
            [sys.executable, "-m", "polyhop.cli", *argv],
            capture_output=True,
            text=True,
            timeout=timeout_s,
            stdin=subprocess.DEVNULL,
        )
    except subprocess.TimeoutExpired as e:
        return -1, f"timeout after {timeout_s:g} s\n{e.stdout or ''}{e.stderr or ''}"
    return r.returncode, r.stdout + r.stderr


RUN_COMMANDS = sorted(
    (c for c in COMMANDS if _entry(c.text, RUN)),
    key=lambda c: RUN[_entry(c.text, RUN)].stage,  # sorted() is stable: README order within
)

#: each command's limit; the whole test stays well under two minutes on the 2-core machine
TIMEOUT_S = 60.0


def test_every_readme_command_runs(tmp_path, monkeypatch, capsys, caplog):
    """One test, the commands in README order (producers first): later commands read what
    earlier ones wrote (``sim track`` the plan, ``replay`` the recording), which separate,
    distributable test cases could not share."""
    import matplotlib.font_manager  # noqa: F401 - its font cache now, not under the new $XDG_CACHE_HOME

    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))  # plan's graph cache
    monkeypatch.setenv("MUJOCO_GL", os.environ.get("MUJOCO_GL", "egl"))
    files = _inputs(tmp_path)
    failures, timings = [], []
    for c in RUN_COMMANDS:
        run = RUN[_entry(c.text, RUN)]
        if run.needs and shutil.which(run.needs) is None:
            timings.append(f"  skipped (no {run.needs}): {c.text}")
            continue
        try:
            argv = argv_for(c.text, run, files)
        except ValueError as e:
            failures.append(f"README.md:{c.line}: `{c.text}`: {e}")
            continue
        t0 = time.monotonic()
        if run.process:
            code, out = _in_a_process(argv, TIMEOUT_S)
        else:
            code, out = _in_process(argv, capsys, TIMEOUT_S)
            out += caplog.text
            caplog.clear()
        took = time.monotonic() - t0
        timings.append(f"{took:6.1f} s  polyhop {' '.join(argv)}")
        if code != run.code or run.says not in out or "Traceback" in out:
            tail = "\n".join(out.strip().splitlines()[-12:])
            failures.append(
                f"README.md:{c.line}: `{c.text}`\n  ran: polyhop {' '.join(argv)}\n  exit "
                f"{code} (expected {run.code}{f', saying {run.says!r}' if run.says else ''})\n"
                + textwrap.indent(tail, "    | ")
            )
    print("\n".join(timings))
    assert not failures, f"{len(failures)} README command(s) failed:\n\n" + "\n\n".join(failures)
