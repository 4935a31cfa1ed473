"""The layers of docs/architecture.md hold (the import-linter contract in pyproject.toml), the
code is linted and formatted (ruff) and its types check (mypy).

The repository maps ``polyhop.planning`` to ``planning/`` and so on (pyproject.toml
``package-dir``), which neither import-linter's module finder nor mypy follows, so those checks
run on a copy of the sources laid out as the installed package is (:func:`_installed_layout`).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("planning", "control", "perception", "sim", "deploy", "tools")


def _installed_layout(dest: Path) -> Path:
    """A copy of the sources under ``dest`` as ``pip install`` lays them out (``dest/polyhop``,
    ``dest/polyhop/planning``, ...); returns ``dest``."""
    keep = shutil.ignore_patterns("__pycache__", "*.pt", "*.onnx", "*.npz", "*.mkv")
    shutil.copytree(REPO / "polyhop", dest / "polyhop", ignore=keep)
    for sub in SUBPACKAGES:
        shutil.copytree(REPO / sub, dest / "polyhop" / sub, ignore=keep)
    return dest


def _lint(root: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run(
        [
            sys.executable,
            "-c",
            "from importlinter.cli import lint_imports_command as c; c()",
            str(REPO / "pyproject.toml"),
            "--no-cache",
        ],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_the_layers_hold_and_the_check_can_fail(tmp_path) -> None:
    pytest.importorskip("importlinter", reason="the dev extra's import-linter checks the layers")
    root = _installed_layout(tmp_path)
    r = _lint(root)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert "polyhop layers KEPT" in r.stdout
    # the same check on a tree where planning imports the deploy layer: refused
    (root / "polyhop" / "planning" / "_upward.py").write_text(
        "from polyhop.deploy import messages  # noqa: F401\n"
    )
    r = _lint(root)
    assert r.returncode != 0 and "polyhop.planning._upward" in r.stdout, r.stdout[-2000:]


def test_ruff_finds_nothing() -> None:
    """The lint rules and the format of pyproject.toml ([tool.ruff]) hold everywhere
    (`make lint`)."""
    ruff = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if ruff is None:
        pytest.skip("the dev extra's ruff lints the code")
    for args in (["check", "--output-format", "concise"], ["format", "--check"]):
        r = subprocess.run(
            [ruff, *args, str(REPO)], cwd=REPO, capture_output=True, text=True, timeout=120
        )
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-1000:]


def _mypy(root: Path, cache: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--config-file",
            str(REPO / "pyproject.toml"),
            "--cache-dir",
            str(cache),
            "--no-color-output",
            "-p",
            "polyhop",
        ],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=900,
    )


def test_mypy_finds_nothing_and_planning_is_strict(request, tmp_path) -> None:
    """The types check with the settings of pyproject.toml ([tool.mypy]: the whole package,
    planning and control strict) (`make lint`), and the strict part really is strict.

    mypy's cache lives in pytest's cache directory (``.pytest_cache/d/mypy``, under tmp_path
    with ``-p no:cacheprovider``): a first run analyses numpy, torch and the rest once (about a
    minute on one core), later runs only what changed (seconds).
    """
    pytest.importorskip("mypy", reason="the dev extra's mypy checks the types")
    cache_provider = getattr(request.config, "cache", None)
    cache = cache_provider.mkdir("mypy") if cache_provider is not None else tmp_path / "mypy"
    root = _installed_layout(tmp_path / "src")
    r = _mypy(root, cache)
    assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
    # an unannotated function: fine in tools/, refused in planning/ (the strict override
    # names the installed modules, polyhop.planning.*)
    untyped = "def half(x):\n    return x / 2\n"
    (root / "polyhop" / "tools" / "_untyped.py").write_text(untyped)
    (root / "polyhop" / "planning" / "_untyped.py").write_text(untyped)
    r = _mypy(root, cache)
    assert r.returncode == 1, r.stdout[-3000:] + r.stderr[-2000:]
    errors = [ln for ln in r.stdout.splitlines() if ": error:" in ln]
    assert len(errors) == 1 and errors[0].startswith("polyhop/planning/_untyped.py:1:"), errors
    assert "[no-untyped-def]" in errors[0], errors
