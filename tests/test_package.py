"""polyhop is a real package: the wheel built from this checkout, installed into a fresh folder,
finds its shipped files (configs, built-in scenarios, the process graph, the perception weights)
from any directory, with nothing of the checkout or of the editable install on the way.

The build and the install use no network: no dependencies (``--no-deps``, ``--no-index``), the
environment's own setuptools (``--no-build-isolation``; the dev extra's ``setuptools>=77``).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _build_requirement() -> tuple[int, ...]:
    """The setuptools version pyproject.toml's [build-system] asks for, e.g. (77,)."""
    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    for req in doc["build-system"]["requires"]:
        m = re.fullmatch(r"setuptools\s*>=\s*([\d.]+)", req)
        if m:
            return tuple(int(x) for x in m.group(1).split("."))
    return ()


def _source_copy(dest: Path) -> Path:
    """What a build reads (pyproject.toml's package folders, README, the licence), copied: the
    build's build/ and egg-info stay out of the checkout, and no stale build/lib file of an
    earlier build can reach the wheel."""
    doc = tomllib.loads((REPO / "pyproject.toml").read_text())
    keep = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for folder in sorted(set(doc["tool"]["setuptools"]["package-dir"].values())):
        shutil.copytree(REPO / folder, dest / folder, ignore=keep)
    for name in ["pyproject.toml", doc["project"]["readme"], *doc["project"]["license-files"]]:
        shutil.copy2(REPO / name, dest / name)
    return dest


#: ``python -m polyhop ARGS`` with the editable install's import hook taken out (a module the
#: wheel lacks must fail to import, not come from the checkout), then every polyhop module that
#: was loaded checked to come from the install folder (exit 99 naming the others).
_RUNNER = """
import os, runpy, sys
target = os.path.realpath(sys.argv[1])
sys.meta_path[:] = [f for f in sys.meta_path if "__editable__" not in getattr(f, "__module__", "")]
sys.argv = ["polyhop", *sys.argv[2:]]
try:
    runpy.run_module("polyhop", run_name="__main__", alter_sys=True)
    code = 0
except SystemExit as e:
    code = e.code
foreign = sorted(
    n for n, m in list(sys.modules.items())
    if n.split(".")[0] == "polyhop" and getattr(m, "__file__", None)
    and not os.path.realpath(m.__file__).startswith(target + os.sep)
)
if foreign:
    print("polyhop modules from outside", target, ":", foreign, file=sys.stderr)
    sys.exit(99)
sys.exit(code)
"""


def _run(argv: list[str], *, cwd: Path, env: dict[str, str], timeout: float = 120) -> str:
    r = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, (
        f"{[a if a != _RUNNER else '<runner>' for a in argv[1:]]} exit {r.returncode}\n"
        f"{r.stdout[-2000:]}{r.stderr[-3000:]}"
    )
    return r.stdout


def test_the_wheel_runs_from_any_directory(tmp_path: Path) -> None:
    import setuptools

    have = tuple(int(x) for x in re.findall(r"\d+", setuptools.__version__)[:3])
    assert have >= _build_requirement(), (
        f"setuptools {setuptools.__version__} is older than pyproject.toml's build requirement "
        "(the dev extra installs it)"
    )
    pip_env = {**os.environ, "PIP_DISABLE_PIP_VERSION_CHECK": "1", "PIP_NO_INPUT": "1"}
    src = _source_copy(tmp_path / "src")
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip"]
    _run(
        pip
        + ["wheel", "--no-deps", "--no-index", "--no-build-isolation", "-q", "-w", str(dist)]
        + [str(src)],
        cwd=tmp_path,
        env=pip_env,
        timeout=300,
    )
    (wheel,) = dist.glob("polyhop-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    for package, folder in project["tool"]["setuptools"]["package-dir"].items():
        for init in sorted((src / folder).rglob("__init__.py")):  # every package of the sources
            sub = init.parent.relative_to(src / folder).parts
            inside = "/".join([*package.split("."), *sub, "__init__.py"])
            assert inside in names, f"{inside} is not in {wheel.name} (pyproject.toml's packages)"
    for shipped in (
        "polyhop/configs/robots/archer.yaml",
        "polyhop/configs/planner/default.yaml",
        "polyhop/configs/services/planner.yaml",
        "polyhop/configs/perception/default.yaml",
        "polyhop/configs/zenoh/local.json5",
        "polyhop/configs/scenarios/forest-small.yaml",
        "polyhop/configs/scenarios/maze-small.yaml",
        "polyhop/configs/scenarios/demo-forest.yaml",
        "polyhop/deploy/graph.yaml",
        "polyhop/perception/weights/promptable.pt",
        "polyhop/__main__.py",
    ):
        assert shipped in names, f"{shipped} is not in {wheel.name}"
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)

    target = tmp_path / "site"
    _run(
        pip
        + ["install", "--no-deps", "--no-index", "--no-compile", "-q", "--target"]
        + [str(target), str(wheel)],
        cwd=tmp_path,
        env=pip_env,
    )
    cwd = tmp_path / "elsewhere"  # no configs/ here: every shipped file comes from the wheel
    cwd.mkdir()
    env = {
        **os.environ,
        "PYTHONPATH": str(target),
        "XDG_CACHE_HOME": str(tmp_path / "cache"),  # the graph cache, fresh
    }
    py = [sys.executable]
    polyhop = py + ["-c", _RUNNER, str(target)]  # python -m polyhop, from the wheel only

    where = json.loads(
        _run(
            py
            + [
                "-c",
                "import json, polyhop, polyhop.resources as r, polyhop.deploy.graph as g; "
                "print(json.dumps([polyhop.__file__, str(r.config_dir()), str(g.GRAPH_PATH)]))",
            ],
            cwd=cwd,
            env=env,
        )
    )
    for path in where:  # the import is the wheel's, not the editable install's checkout
        assert Path(path).resolve().is_relative_to(target.resolve()), (path, target)

    # the real `python -m polyhop` once (the editable install's hook left in place), then the runner
    version = _run(py + ["-m", "polyhop", "--version"], cwd=cwd, env=env).strip()
    assert _run(polyhop + ["--version"], cwd=cwd, env=env).strip() == version
    (info,) = target.glob("polyhop-*.dist-info")
    meta = (info / "METADATA").read_text()
    assert f"polyhop {re.search(r'^Version: (.+)$', meta, re.M).group(1)}" == version
    assert re.search(r"^License-Expression: Apache-2.0$", meta, re.M)

    scenario = target / "polyhop" / "configs" / "scenarios" / "forest-small.yaml"
    out = _run(polyhop + ["plan", str(scenario), "--out", "plan.json"], cwd=cwd, env=env)
    doc = json.loads((cwd / "plan.json").read_text())
    assert doc["status"] == "ok", out
    # the graph's service configs, spelled configs/..., resolve to the wheel's from here
    _run(polyhop + ["graph", "--check"], cwd=cwd, env=env)
