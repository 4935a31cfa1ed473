"""The polyhop CLI as a user runs it: plan contract, exit codes, errors naming the field."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from polyhop.cli import main

REPO = Path(__file__).resolve().parents[1]
KEYS = {
    "status",
    "message",
    "limits",
    "graph",
    "graph_path",
    "graph_trajectory",
    "trajectory",
    "timings_ms",
}


@pytest.fixture()
def cache_env(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    return tmp_path


def test_plan_demo_scenario_writes_contract(cache_env, capsys):
    out = cache_env / "plan.json"
    png = cache_env / "plan.png"
    rc = main(
        [
            "plan",
            str(REPO / "configs/scenarios/demo-forest.yaml"),
            "--out",
            str(out),
            "--plot",
            str(png),
            "--check",
        ]
    )
    assert rc == 0, capsys.readouterr().out
    doc = json.loads(out.read_text())
    assert set(doc) == KEYS
    assert doc["status"] == "ok"
    assert set(doc["limits"]) == {"vmax", "amax", "margin"}
    assert set(doc["graph"]) == {"nodes", "edges", "edges_after_cut"}
    assert set(doc["timings_ms"]) == {"build", "cut", "search", "refine"}
    seg = doc["graph_trajectory"]["segments"][0]
    assert set(seg) == {"duration", "control_points"} and len(seg["control_points"]) == 4
    assert doc["graph_path"][0] == [1.0, 1.0, 0.0, 0.0]
    assert png.stat().st_size > 10_000
    assert "check passed" in capsys.readouterr().out


@pytest.mark.parametrize(
    "text, field",
    [
        (
            "workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3, 3, 0, 0]\n"
            "obstacles: [[[1, 1], [2, 1], [1.5, 1.5], [2, 2], [1, 2]]]\n",
            "obstacles[0]",
        ),
        (
            "workspace: [0, 0, 4, 4]\nstart: [1, .nan, 0, 0]\ngoal: [3, 3, 0, 0]\nobstacles: []\n",
            "start",
        ),
        (
            "workspace: [0, 0, 4, 4]\nstart: [9, 1, 0, 0]\ngoal: [3, 3, 0, 0]\nobstacles: []\n",
            "start",
        ),
        ("workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\nobstacles: []\n", "goal"),
        (
            "workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3, 3, 0, 0]\nobstacles: []\n"
            "limits: {vmax: -1}\n",
            "limits.vmax",
        ),
        (
            "workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3, 3, 0, 0]\nobstacles: []\n"
            "limits: {vmax: 1.0e300}\n",
            "limits.vmax",
        ),  # beyond the robot's 0.4 m/s
        (
            "workspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3, 3, 0, 0]\nobstacles: []\n"
            "limits: {margin: 0.01}\n",
            "limits.margin",
        ),  # below the robot's body-plus-tube cover
    ],
)
def test_bad_scenario_gives_invalid_input_naming_the_field(cache_env, capsys, text, field):
    scen = cache_env / "bad.yaml"
    scen.write_text(text)
    out = cache_env / "plan.json"
    rc = main(["plan", str(scen), "--out", str(out)])
    assert rc == 2
    doc = json.loads(out.read_text())
    assert doc["status"] == "invalid_input"
    assert field in doc["message"], doc["message"]
    assert set(doc) == KEYS


def test_no_path_and_collision_exit_codes(cache_env):
    scen = cache_env / "wall.yaml"
    scen.write_text(
        "workspace: [0, 0, 3, 3]\nstart: [0.5, 0.5, 0, 0]\ngoal: [2.5, 2.5, 0, 0]\n"
        "obstacles: [[[1.4, -1], [1.6, -1], [1.6, 4], [1.4, 4]]]\n"
    )
    out = cache_env / "plan.json"
    assert main(["plan", str(scen), "--out", str(out)]) == 3
    assert json.loads(out.read_text())["status"] == "no_path"
    scen.write_text(
        "workspace: [0, 0, 3, 3]\nstart: [0.5, 0.5, 0, 0]\ngoal: [2.5, 2.5, 0, 0]\n"
        "obstacles: [[[0.4, 0.4], [0.6, 0.4], [0.6, 0.6], [0.4, 0.6]]]\n"
    )
    assert main(["plan", str(scen), "--out", str(out)]) == 3
    assert json.loads(out.read_text())["status"] == "start_in_collision"


def test_config_overrides_and_unknown_key(cache_env, capsys):
    scen = REPO / "configs/scenarios/demo-forest.yaml"
    out = cache_env / "plan.json"
    rc = main(
        [
            "plan",
            str(scen),
            "--out",
            str(out),
            "--set",
            "planner.graph.density_per_m2=1.0",
            "--set",
            "robot.tube.position_m=0.06",
        ]
    )
    assert rc == 0
    doc = json.loads(out.read_text())
    from polyhop.robot import load_robot

    assert doc["limits"]["margin"] == pytest.approx(load_robot().body_cover_m() + 0.06)
    rc = main(["plan", str(scen), "--out", str(out), "--set", "planner.graph.densty_per_m2=1"])
    assert rc == 2
    msg = json.loads(out.read_text())["message"]
    assert "densty_per_m2" in msg and "density_per_m2" in msg


def test_paper_polytope_and_paper_cut_method(cache_env):
    scen = cache_env / "p.yaml"
    scen.write_text(
        "workspace: [-2, -2, 2, 2]\nstart: [-1.5, -1.5, 0, 0]\ngoal: [1.5, 1.5, 0, 0]\n"
        "obstacles: [[[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]]\n"
    )
    out = cache_env / "plan.json"
    rc = main(
        [
            "plan",
            str(scen),
            "--out",
            str(out),
            "--set",
            "planner.polytope=paper",
            "--set",
            "planner.cut_method=paper",
            "--set",
            "planner.graph.density_per_m2=0",
            "--check",
        ]
    )
    assert rc == 0
    assert json.loads(out.read_text())["status"] == "ok"


def test_scenario_generators_via_cli(cache_env):
    out = cache_env / "m.yaml"
    assert main(["scenario", "maze", "--cells", "4x5", "--out", str(out)]) == 0
    assert main(["scenario", "check", str(out)]) == 0


def test_console_script_entry_point(cache_env):
    r = subprocess.run(
        [sys.executable, "-m", "polyhop.cli", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("plan", "scenario", "bench"):
        assert cmd in r.stdout


FAST = (
    "name: fast\nworkspace: [0, 0, 4, 4]\nstart: [0.5, 0.5, 0, 0]\ngoal: [3.5, 3.5, 0, 0]\n"
    "obstacles: []\nlimits: {vmax: 1.0, amax: 3.0, margin: 0.05}\n"
)


def test_point_mass_takes_the_scenarios_limits_and_says_so(cache_env, capsys):
    scen = cache_env / "fast.yaml"
    scen.write_text(FAST)
    out = cache_env / "plan.json"
    assert main(["plan", str(scen), "--out", str(out)]) == 2
    assert "may only tighten" in capsys.readouterr().out
    assert main(["plan", str(scen), "--out", str(out), "--point-mass"]) == 0
    doc = json.loads(out.read_text())
    assert doc["limits"] == {"vmax": 1.0, "amax": 3.0, "margin": 0.05}
    assert doc["message"].startswith("point-mass study")
    assert main(["scenario", "check", str(scen)]) == 1  # named by check as well


@pytest.mark.parametrize(
    "text, words",
    [
        (FAST, "limits.vmax: 1 m/s exceeds the robot's 0.4 m/s"),
        (
            "name: s\nworkspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3.5, 3.5, 0, 0]\n"
            "obstacles: [[[0.9, 0.9], [1.1, 0.9], [1.1, 1.1], [0.9, 1.1]]]\n",
            "start: (1, 1) is inside an obstacle",
        ),
        (
            "name: s\nworkspace: [0, 0, 4, 4]\nstart: [1, 1, 0, 0]\ngoal: [3.1, 3.1, 0, 0]\n"
            "obstacles: [[[3.0, 3.0], [3.5, 3.0], [3.5, 3.5], [3.0, 3.5]]]\n",
            "goal: (3.1, 3.1) is inside an obstacle",
        ),
    ],
)
def test_up_refuses_a_scenario_the_robot_cannot_run_at_once(tmp_path, text, words):
    scen = tmp_path / "s.yaml"
    scen.write_text(text)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "up",
            "--mode",
            "sim",
            "--scenario",
            str(scen),
            "--run-dir",
            str(tmp_path / "run"),
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert r.returncode == 2 and words in r.stderr, r.stderr
    assert not (tmp_path / "run").exists()  # nothing started
