"""The layers of docs/architecture.md hold: the import-linter contract in pyproject.toml.

The repository maps ``polyhop.planning`` to ``planning/`` and so on (pyproject.toml
``package-dir``), which import-linter's module finder does not follow, so the check runs on a
copy of the sources laid out as the installed package is.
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

pytest.importorskip("importlinter", reason="the dev extra's import-linter checks the layers")


def _installed_layout(dest: Path) -> Path:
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
    r = subprocess.run(
        [ruff, "check", "--output-format", "concise", str(REPO)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-1000:]
