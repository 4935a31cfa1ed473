"""Tests for polyhop.planning.scenario: the scenario file contract (README, "Scenario file")."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from polyhop.planning.generators import forest, maze
from polyhop.planning.scenario import (
    Limits,
    Scenario,
    ScenarioError,
    load_scenario,
    save_scenario,
    scenario_from_dict,
    scenario_to_dict,
)

VALID = {
    "name": "unit",
    "workspace": [0, 0, 10, 5],
    "start": [1, 1, 0, 0],
    "goal": [9, 4, 0.5, -0.5],
    "obstacles": [
        [[2, 2], [2, 3], [3, 3], [3, 2]],  # clockwise
        [[5, 1], [6, 1], [5.5, 2]],
    ],
    "limits": {"vmax": 1.0, "amax": 2.0, "margin": 0.1},
}


def _with(path: str, value: object) -> dict:
    """VALID with the entry at a dotted/indexed path replaced (or deleted for ``...``)."""
    data = copy.deepcopy(VALID)
    parts = path.replace("]", "").replace("[", ".").split(".")
    node = data
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = int(parts[-1]) if isinstance(node, list) else parts[-1]
    if value is ...:
        del node[last]
    else:
        node[last] = value
    return data


def _error(data: object) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, source="scen.yaml")
    assert str(info.value).startswith("scen.yaml: ")
    return info.value


# ----------------------------------------------------------------------------- valid input


def test_valid_dict_is_normalised():
    s = scenario_from_dict(VALID, source="scen.yaml")
    assert s.name == "unit"
    assert s.workspace == (0.0, 0.0, 10.0, 5.0)
    assert all(type(v) is float for v in (*s.workspace, *s.start, *s.goal))
    assert s.goal == (9.0, 4.0, 0.5, -0.5)
    assert len(s.obstacles) == 2
    np.testing.assert_array_equal(s.obstacles[0], [[2, 2], [3, 2], [3, 3], [2, 3]])  # now CCW
    assert all(o.dtype == np.float64 and not o.flags.writeable for o in s.obstacles)
    assert s.limits == Limits(vmax_mps=1.0, amax_mps2=2.0, margin_m=0.1)


def test_optional_keys_default():
    data = {k: v for k, v in VALID.items() if k not in ("name", "limits")}
    s = scenario_from_dict(data, source="some/dir/my-scene.yaml")
    assert s.name == "my-scene"
    assert s.limits == Limits()
    assert scenario_from_dict(data).name == "unnamed"
    assert scenario_from_dict({**data, "obstacles": []}).obstacles == ()


def test_partial_limits_and_null_means_unset():
    s = scenario_from_dict(_with("limits", {"vmax": 3, "margin": None}))
    assert s.limits == Limits(vmax_mps=3.0)
    assert s.limits.to_dict() == {"vmax": 3.0}
    robot = Limits(vmax_mps=1.0, amax_mps2=2.0, margin_m=0.1)
    assert robot.with_overrides(s.limits) == Limits(vmax_mps=3.0, amax_mps2=2.0, margin_m=0.1)


def test_zero_margin_is_allowed():
    assert scenario_from_dict(_with("limits.margin", 0)).limits.margin_m == 0.0


def test_start_inside_an_obstacle_is_not_a_load_error():
    s = scenario_from_dict(_with("start", [2.5, 2.5, 0, 0]))
    assert s.start[:2] == (2.5, 2.5)


def test_start_on_the_workspace_boundary_is_inside():
    assert scenario_from_dict(_with("start", [0, 5, 0, 0])).start[:2] == (0.0, 5.0)


def test_equality_compares_obstacles_by_value():
    a = scenario_from_dict(VALID)
    b = scenario_from_dict(copy.deepcopy(VALID))
    assert a == b
    assert a != scenario_from_dict(_with("obstacles.1.2", [5.5, 2.5]))
    assert a != scenario_from_dict(_with("limits.vmax", 1.5))


def test_scenario_is_frozen():
    s = scenario_from_dict(VALID)
    with pytest.raises(AttributeError):
        s.name = "other"  # type: ignore[misc]
    with pytest.raises(ValueError):
        s.obstacles[0][0, 0] = 9.0


# ----------------------------------------------------------------------------- rejections


@pytest.mark.parametrize(
    ("data", "field", "needle"),
    [
        pytest.param(_with("workspace", ...), "workspace", "missing required key", id="missing"),
        pytest.param(_with("obstacles", ...), "obstacles", "missing", id="missing-obstacles"),
        pytest.param({**VALID, "obstacle": []}, "obstacle", "did you mean 'obstacles'", id="typo"),
        pytest.param({**VALID, "colour": 1}, "colour", "valid keys", id="unknown-key"),
        pytest.param(_with("name", ""), "name", "non-empty", id="empty-name"),
        pytest.param(_with("name", 3), "name", "string", id="name-type"),
        pytest.param(_with("workspace", [0, 0, 10]), "workspace", "4 entries", id="ws-len"),
        pytest.param(_with("workspace", "0 0 10 5"), "workspace", "list", id="ws-str"),
        pytest.param(_with("workspace.1", "0"), "workspace[1]", "number", id="ws-str-entry"),
        pytest.param(_with("workspace.2", math.inf), "workspace[2]", "finite", id="ws-inf"),
        pytest.param(_with("workspace", [5, 0, 5, 5]), "workspace", "xmin < xmax", id="ws-x"),
        pytest.param(_with("workspace", [0, 6, 10, 5]), "workspace", "ymin < ymax", id="ws-y"),
        pytest.param(_with("start.2", math.nan), "start[2]", "finite", id="start-nan"),
        pytest.param(_with("start.3", True), "start[3]", "number", id="start-bool"),
        pytest.param(_with("start.1", None), "start[1]", "number", id="start-null"),
        pytest.param(_with("start", [1, 1]), "start", "4 entries", id="start-len"),
        pytest.param(_with("start", {"x": 1}), "start", "list", id="start-dict"),
        pytest.param(_with("start.0", -0.1), "start[0]", "outside the workspace", id="start-x"),
        pytest.param(_with("goal.1", 5.01), "goal[1]", "outside the workspace", id="goal-y"),
        pytest.param(_with("goal.0", math.nan), "goal[0]", "finite", id="goal-nan"),
        pytest.param(_with("obstacles", None), "obstacles", "list", id="obstacles-null"),
        pytest.param(_with("obstacles", {"a": 1}), "obstacles", "list", id="obstacles-dict"),
        pytest.param(
            _with("obstacles.1", [[0, 0], [1, 1]]), "obstacles[1]", "at least 3", id="poly-too-few"
        ),
        pytest.param(_with("obstacles.1.1.0", math.nan), "obstacles[1]", "finite", id="poly-nan"),
        pytest.param(_with("obstacles.0.1", [2, 3, 0]), "obstacles[0]", "pair", id="poly-3d"),
        pytest.param(_with("obstacles.0.1", "2, 3"), "obstacles[0]", "pair", id="poly-str"),
        pytest.param(
            _with("obstacles.0", [[0, 0], [1, 1], [1, 0], [0, 1]]),
            "obstacles[0]",
            "self-intersecting",
            id="poly-bowtie",
        ),
        pytest.param(
            _with("obstacles.0", [[0, 0], [4, 0], [4, 4], [2, 1], [0, 4]]),
            "obstacles[0]",
            "not convex",
            id="poly-dart",
        ),
        pytest.param(
            _with("obstacles.1", [[0, 0], [1, 0], [2, 0], [1, 1]]),
            "obstacles[1]",
            "collinear",
            id="poly-collinear",
        ),
        pytest.param(
            _with("obstacles.1", [[0, 0], [1, 0], [1, 0], [1, 1]]),
            "obstacles[1]",
            "repeated",
            id="poly-repeated",
        ),
        pytest.param(
            _with("obstacles.1", [[0, 0], [1, 0], [0.5, 1e-9]]),
            "obstacles[1]",
            "sliver",
            id="poly-sliver",
        ),
        pytest.param(_with("limits.vmax", -1), "limits.vmax", "positive", id="vmax-negative"),
        pytest.param(_with("limits.amax", 0), "limits.amax", "positive", id="amax-zero"),
        pytest.param(
            _with("limits.margin", -0.1), "limits.margin", "non-negative", id="margin-negative"
        ),
        pytest.param(_with("limits.vmax", math.nan), "limits.vmax", "finite", id="vmax-nan"),
        pytest.param(_with("limits.vmax", "fast"), "limits.vmax", "number", id="vmax-str"),
        pytest.param(_with("limits.vmx", 1), "limits.vmx", "did you mean 'vmax'", id="lim-typo"),
        pytest.param(_with("limits", [1, 2]), "limits", "mapping", id="limits-list"),
        pytest.param([VALID], "", "top level must be a mapping", id="top-list"),
    ],
)
def test_rejections_name_the_field(data, field, needle):
    err = _error(data)
    assert err.field == field
    assert needle in str(err)
    if field:
        assert f": {field}: " in str(err)


def test_error_quotes_the_bad_value():
    err = _error(_with("limits.vmax", -2.5))
    assert "(got -2.5)" in str(err)
    assert err.value == -2.5 and err.source == "scen.yaml"


def test_limits_dataclass_validates_directly():
    with pytest.raises(ScenarioError) as info:
        Limits(amax_mps2=-1.0)
    assert info.value.field == "limits.amax"


def test_scenario_constructor_validates_directly():
    with pytest.raises(ScenarioError) as info:
        Scenario(name="x", workspace=(0, 0, 1, 1), start=(0, 0, 0, 0), goal=(2, 0, 0, 0))
    assert info.value.field == "goal[0]"


# ----------------------------------------------------------------------------- files


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


YAML_TEXT = """\
# a comment
name: from-yaml
workspace: [0, 0, 10, 5]
start: [1, 1, 0, 0]
goal: [9, 4, 0, 0]
obstacles:
  - [[2, 2], [2, 3], [3, 3], [3, 2]]
limits: {vmax: 1e0, amax: 2.5e-0, margin: 1e-1}
"""


def test_load_yaml_reads_exponent_floats(tmp_path):
    s = load_scenario(_write(tmp_path, "s.yaml", YAML_TEXT))
    assert s.limits == Limits(vmax_mps=1.0, amax_mps2=2.5, margin_m=0.1)


@pytest.mark.parametrize("name", ["s.json", "s.txt", "s"])
def test_load_json_by_extension_or_content(tmp_path, name):
    s = load_scenario(_write(tmp_path, name, json.dumps(VALID)))
    assert s == scenario_from_dict(VALID)


@pytest.mark.parametrize(
    ("name", "text", "field", "needle"),
    [
        pytest.param("e.yaml", "", "", "file is empty", id="empty"),
        pytest.param("e.yaml", "\n  \n", "", "file is empty", id="blank"),
        pytest.param("e.yaml", "# nothing\n", "", "only comments", id="comments"),
        pytest.param("e.json", "   ", "", "file is empty", id="empty-json"),
        pytest.param("e.yaml", "workspace: [0, 0, 1\nstart: 3\n", "", "line 2", id="bad-yaml"),
        pytest.param("e.json", '{"workspace": [0, 0,]}', "", "could not parse JSON", id="bad-json"),
        pytest.param("e.yaml", "- 1\n- 2\n", "", "top level must be a mapping", id="list"),
        pytest.param("e.yaml", "just text\n", "", "top level must be a mapping", id="scalar"),
        pytest.param(
            "e.yaml", YAML_TEXT + "start: [2, 2, 0, 0]\n", "start", "duplicate key", id="dup-yaml"
        ),
        pytest.param("e.json", '{"goal": 1, "goal": 2}', "goal", "duplicate key", id="dup-json"),
        pytest.param(
            "e.yaml",
            YAML_TEXT.replace("margin: 1e-1", "margin: .nan"),
            "limits.margin",
            "finite",
            id="yaml-nan",
        ),
        pytest.param(
            "e.json", json.dumps(_with("goal.2", math.inf)), "goal[2]", "finite", id="json-inf"
        ),
        pytest.param(
            "e.yaml",
            YAML_TEXT.replace("start: [1, 1, 0, 0]", "start: [1, 1, 0, '0']"),
            "start[3]",
            "number",
            id="quoted-number",
        ),
    ],
)
def test_bad_files(tmp_path, name, text, field, needle):
    path = _write(tmp_path, name, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert info.value.field == field
    assert str(info.value).startswith(str(path))
    assert needle in str(info.value)


def test_missing_file_and_directory(tmp_path):
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "nope.yaml")
    with pytest.raises(ScenarioError, match="not a regular file"):
        load_scenario(tmp_path)


def test_binary_file(tmp_path):
    path = tmp_path / "b.yaml"
    path.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ScenarioError, match="UTF-8"):
        load_scenario(path)


# ----------------------------------------------------------------------------- round trip


@pytest.mark.parametrize("suffix", [".yaml", ".yml", ".json"])
def test_round_trip_hand_written(tmp_path, suffix):
    s = scenario_from_dict(_with("goal", [math.pi, 1 / 3, 1e-7, -2.5e-12]))
    assert load_scenario(save_scenario(s, tmp_path / f"s{suffix}")) == s


@pytest.mark.parametrize("suffix", [".yaml", ".json"])
def test_round_trip_generated(tmp_path, suffix):
    for s in (forest(40, seed=3), maze(4, 5, seed=1, cell_m=0.3)):
        path = save_scenario(s, tmp_path / f"{s.name}{suffix}")
        assert load_scenario(path) == s


def test_round_trip_without_limits_omits_key(tmp_path):
    s = scenario_from_dict({k: v for k, v in VALID.items() if k != "limits"})
    assert "limits" not in scenario_to_dict(s)
    assert load_scenario(save_scenario(s, tmp_path / "s.yaml")) == s


def test_saved_yaml_is_compact(tmp_path):
    s = scenario_from_dict(VALID)
    text = save_scenario(s, tmp_path / "s.yaml").read_text()
    assert "- [[2.0, 2.0], [3.0, 2.0], [3.0, 3.0], [2.0, 3.0]]" in text
    assert "workspace: [0.0, 0.0, 10.0, 5.0]" in text


def test_save_rejects_unknown_suffix(tmp_path):
    with pytest.raises(ValueError, match=r"\.yaml, \.yml or \.json"):
        save_scenario(scenario_from_dict(VALID), tmp_path / "s.txt")


def test_every_independent_problem_is_reported():
    """A bad start does not hide a bad obstacle: the error carries every problem of the file,
    each with its source and field (what `polyhop scenario check` prints)."""
    data = copy.deepcopy(VALID)
    data["extra"] = 1
    data["start"] = [20, 1, 0, 0]
    data["goal"] = [1, 1, 0]
    data["obstacles"][1] = [[5, 1], [5, 1], [5, 1]]
    data["obstacles"].append("bad")
    data["limits"] = {"vmax": -1, "bogus": 3}
    err = _error(data)
    fields = [p.field for p in err.problems]
    assert fields == [
        "extra",
        "limits.bogus",
        "limits.vmax",
        "start[0]",
        "goal",
        "obstacles[1]",
        "obstacles[2]",
    ]
    assert all(str(p).startswith("scen.yaml: ") for p in err.problems)
    assert err.problems[0] is err and err.field == "extra"
    one = _error(_with("start", [20, 1, 0, 0]))  # a single problem is a list of one
    assert [p.field for p in one.problems] == ["start[0]"]


def test_scenario_check_prints_every_problem(tmp_path, capsys):
    from polyhop.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "workspace: [0, 0, 5, 5]\nstart: [9, 1, 0, 0]\ngoal: [1, 1, 0, 0]\n"
        "obstacles: [[[1, 1], [1, 1], [1, 1]]]\nlimits: {amax: 0}\n"
    )
    assert main(["scenario", "check", str(bad)]) == 1
    err = capsys.readouterr().err.splitlines()
    assert err[0].startswith("invalid (3 problems): ")
    assert [line.split(": ")[2] for line in err] == ["limits.amax", "start[0]", "obstacles[0]"]
