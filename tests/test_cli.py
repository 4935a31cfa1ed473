"""The command line's own conventions (every subcommand): ``-v`` anywhere."""

from __future__ import annotations

import logging

import pytest

from polyhop import cli


@pytest.mark.parametrize(
    "argv, count",
    [
        (["-v", "plan", "s.yaml", "--out", "p.json"], 1),
        (["plan", "s.yaml", "--out", "p.json", "-v"], 1),
        (["plan", "s.yaml", "-vv", "--out", "p.json"], 2),
        (["-v", "bench", "-v", "planning", "--verbose"], 3),
        (["sim", "render", "--scenario", "s.yaml", "--out", "x.png", "-v"], 1),
        (["plan", "s.yaml"], 0),
    ],
)
def test_verbose_is_accepted_after_any_command(argv, count):
    args = cli.build_parser().parse_args(argv)
    assert cli.verbosity(args) == count


def test_every_subcommand_takes_verbose():
    parser = cli.build_parser()
    subs = cli._subparsers(parser)
    assert len(subs) > 20  # the walk found the nested commands (bench planning, sim render, ...)
    for _, sub in subs:
        assert any("-v" in a.option_strings for a in sub._actions), sub.prog


def test_verbose_after_the_command_sets_the_log_level(monkeypatch):
    seen = {}

    def fake(args):
        seen["level"] = logging.getLogger().level
        return 0

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser._subparsers._group_actions[0].choices["graph"].set_defaults(func=fake)
    root = logging.getLogger()
    old = root.level, list(root.handlers)
    try:
        root.handlers.clear()
        assert cli.main(["graph", "--check", "-vv"]) == 0
        assert seen["level"] == logging.DEBUG
    finally:
        root.setLevel(old[0])
        root.handlers[:] = old[1]
