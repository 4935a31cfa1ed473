"""polyhop.resources: the shipped files and the rule for the config paths users write."""

from __future__ import annotations

from pathlib import Path

import pytest

from polyhop import resources


def test_shipped_files_are_found() -> None:
    assert resources.shipped_config("robots", "archer.yaml").is_file()
    assert (resources.config_dir() / "scenarios" / "forest-small.yaml").is_file()
    assert resources.package_file("polyhop.deploy", "graph.yaml").is_file()
    assert resources.package_file("polyhop.perception", "weights", "promptable.pt").is_file()


def test_an_unknown_package_is_named() -> None:
    with pytest.raises(ModuleNotFoundError, match="polyhop.nothing"):
        resources.package_file("polyhop.nothing", "x.yaml")


def test_absolute_paths_are_kept(tmp_path: Path) -> None:
    p = tmp_path / "nowhere.yaml"
    assert resources.resolve_path(p) == p
    assert resources.resolve_path(str(p)) == p


def test_relative_paths_are_the_current_directorys(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "mine.yaml").write_text("{}\n")
    assert resources.resolve_path("mine.yaml") == tmp_path / "mine.yaml"
    # a path that names nothing comes back where the user would look (the error names it)
    assert resources.resolve_path("sub/missing.yaml") == tmp_path / "sub" / "missing.yaml"


def test_the_shipped_spelling_works_from_anywhere(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    got = resources.resolve_path("configs/planner/default.yaml")
    assert got == resources.shipped_config("planner", "default.yaml") and got.is_file()
    assert resources.resolve_path("./configs/services/mpc.yaml").is_file()
    # no shipped file of that name: the current directory's path, for the error to name
    assert resources.resolve_path("configs/planner/nope.yaml") == (
        tmp_path / "configs" / "planner" / "nope.yaml"
    )


def test_a_file_of_the_users_at_the_shipped_spelling_wins(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    own = tmp_path / "configs" / "planner" / "default.yaml"
    own.parent.mkdir(parents=True)
    own.write_text("{}\n")
    assert resources.resolve_path("configs/planner/default.yaml") == own
