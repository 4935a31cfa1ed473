"""Bounded inputs: files, polygons, obstacle counts and graph sizes are checked before anything
large is read or allocated, each with a specific error naming what was too large."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from polyhop.cli import main
from polyhop.planning.polygon import MAX_OBSTACLES, MAX_VERTICES
from polyhop.planning.scenario import ScenarioError, load_scenario

REPO = Path(__file__).resolve().parents[1]
HEAD = "name: s\nworkspace: [0, 0, 4, 4]\nstart: [0.5, 0.5, 0, 0]\ngoal: [3.5, 3.5, 0, 0]\n"


def _circle(k: int, r: float = 0.2, c=(2.0, 2.0)) -> list:
    a = np.linspace(0, 2 * np.pi, k, endpoint=False)
    return np.c_[c[0] + r * np.cos(a), c[1] + r * np.sin(a)].round(6).tolist()


def test_special_and_oversized_files_are_refused_before_reading(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    t0 = time.monotonic()
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(fifo)  # a reader would hang on it
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario("/dev/zero")  # a reader would never finish
    big = tmp_path / "big.yaml"
    with open(big, "wb") as f:
        f.truncate(9 << 20)  # sparse: 9 MiB of nothing, written in no time
    with pytest.raises(ScenarioError, match=r"9437184 bytes, at most 8388608"):
        load_scenario(big)
    assert time.monotonic() - t0 < 30  # (generous: nothing was read)


def test_polygon_and_obstacle_counts_are_bounded(tmp_path):
    ok = tmp_path / "ok.yaml"
    ok.write_text(HEAD + f"obstacles: [{_circle(MAX_VERTICES)}]\n")
    assert len(load_scenario(ok).obstacles[0]) == MAX_VERTICES
    many = tmp_path / "many.yaml"
    many.write_text(HEAD + f"obstacles: [{_circle(MAX_VERTICES + 1)}]\n")
    with pytest.raises(
        ScenarioError, match=rf"obstacles\[0\].*65 vertices, at most {MAX_VERTICES}"
    ):
        load_scenario(many)
    tri = "[[3.9, 0.0], [4.0, 0.0], [4.0, 0.1]]"
    crowd = tmp_path / "crowd.yaml"
    crowd.write_text(HEAD + "obstacles: [" + ", ".join([tri] * (MAX_OBSTACLES + 1)) + "]\n")
    with pytest.raises(ScenarioError, match=f"{MAX_OBSTACLES + 1} obstacles, at most"):
        load_scenario(crowd)
    # the bus messages carry what the scenario allows, and refuse more
    from polyhop.deploy.messages import MessageError, Obstacles

    Obstacles.from_polygons([np.array(_circle(MAX_VERTICES))], source="t")
    with pytest.raises(MessageError, match="vertices"):
        Obstacles.from_polygons([np.array(_circle(MAX_VERTICES + 1))], source="t")


def test_a_huge_workspace_is_refused_before_the_graph_is_allocated(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    scen = tmp_path / "huge.yaml"
    scen.write_text(
        "name: huge\nworkspace: [0, 0, 100000, 100000]\nstart: [1, 1, 0, 0]\n"
        "goal: [99999, 99999, 0, 0]\nobstacles: []\n"
    )
    t0 = time.monotonic()
    assert main(["plan", str(scen), "--out", str(tmp_path / "p.json")]) == 2
    assert time.monotonic() - t0 < 60
    doc = (tmp_path / "p.json").read_text()
    assert "more than graph.max_nodes" in doc and "99999.9 x 99999.9 m workspace gives" in doc


def test_up_refuses_an_unknown_key_at_once(tmp_path):
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "up",
            "--mode",
            "sim",
            "--run-dir",
            str(tmp_path / "run"),
            "--quiet",
            "--set",
            "planner.nonexistent_key=3",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "service planner" in r.stderr and "nonexistent_key" in r.stderr
    assert not (tmp_path / "run" / "logs").exists()  # nothing started


def test_up_ends_with_code_2_when_the_planner_refuses_a_huge_workspace(tmp_path):
    """The planner refuses the graph size at its start (a configuration error): not restarted,
    and `up` exits 2 naming the limit (was: three restarts and exit 0)."""
    scen = tmp_path / "huge.yaml"
    scen.write_text(
        "name: huge\nworkspace: [0, 0, 100000, 100000]\nstart: [1, 1, 0, 0]\n"
        "goal: [99999, 99999, 0, 0]\nobstacles: []\n"
    )
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "up",
            "--mode",
            "sim",
            "--run-dir",
            str(tmp_path / "run"),
            "--quiet",
            "--isolated",
            "--duration",
            "60",
            "--scenario",
            str(scen),
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    assert "more than graph.max_nodes" in r.stdout + r.stderr
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["restarts"]["planner"] == 0


def test_up_check_runs_the_preflight_and_starts_nothing(tmp_path):
    run = tmp_path / "run"
    assert main(["up", "--check", "--isolated", "--run-dir", str(run)]) == 0
    assert not run.exists()
    bad = tmp_path / "s.yaml"
    bad.write_text(
        "name: s\nworkspace: [0, 0, 4, 4]\nstart: [2, 2, 0, 0]\ngoal: [3.5, 3.5, 0, 0]\n"
        "obstacles: [[[1.9, 1.9], [2.1, 1.9], [2.1, 2.1], [1.9, 2.1]]]\n"
    )
    assert main(["up", "--check", "--isolated", "--scenario", str(bad)]) == 2
