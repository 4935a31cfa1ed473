"""Tests for polyhop.config: strict dataclass loading, overrides, dumping and hashing."""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import math
from typing import Literal, Optional

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.config import (
    ConfigError,
    apply_overrides,
    config_hash,
    config_to_dict,
    load_config,
    load_dataclass,
    load_yaml,
    parse_override,
)


class Mode(enum.Enum):
    HOP = "hop"
    WALK = "walk"


@dataclasses.dataclass(frozen=True, kw_only=True)
class Tube:
    position_m: float = 0.1  # tube half-width in position
    velocity_mps: float = 0.5  # tube half-width in velocity

    def __post_init__(self) -> None:
        if self.position_m <= 0:
            raise ValueError(f"position_m must be > 0, got {self.position_m!r}")


@dataclasses.dataclass(frozen=True, kw_only=True)
class Waypoint:
    name: str  # required: no default
    pos_m: tuple[float, float] = (0.0, 0.0)  # world frame


@dataclasses.dataclass(frozen=True, kw_only=True)
class ReducedOrder:
    vmax_state_mps: float = 2.0  # speed limit
    horizon: int = 10  # knots
    tube: Tube = dataclasses.field(default_factory=Tube)
    backup: Optional[Tube] = None  # Optional[...] spelling
    spare: Tube | None = None  # X | None spelling


@dataclasses.dataclass(frozen=True, kw_only=True)
class Robot:
    name: str = "archer"
    enabled: bool = True
    mode: Mode = Mode.HOP
    solver: Literal["osqp", "qp", "none"] = "osqp"
    rate_hz: int = 1000
    gains: tuple[float, ...] = (1.0, 2.0)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    reduced_order: ReducedOrder = dataclasses.field(default_factory=ReducedOrder)
    waypoints: list[Waypoint] = dataclasses.field(default_factory=list)
    limits: dict[str, float] = dataclasses.field(default_factory=dict)
    note: str | None = None


def _error(cls, data, **kw) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_dataclass(cls, data, **kw)
    return info.value


# ----------------------------------------------------------------------------- load_dataclass


def test_empty_and_none_keep_all_defaults():
    assert load_dataclass(Robot, {}) == Robot()
    assert load_dataclass(Robot, None) == Robot()
    assert load_dataclass(Robot, {"reduced_order": None}) == Robot()


def test_partial_nested_keeps_other_defaults():
    cfg = load_dataclass(Robot, {"reduced_order": {"tube": {"position_m": 0.3}}})
    assert cfg.reduced_order.tube == Tube(position_m=0.3, velocity_mps=0.5)
    assert cfg.reduced_order.vmax_state_mps == 2.0
    assert cfg.rate_hz == 1000


def test_all_kinds_convert():
    cfg = load_dataclass(
        Robot,
        {
            "mode": "walk",
            "solver": "qp",
            "rate_hz": 500.0,
            "gains": [1, 2.5, 3],
            "quat_wxyz": [0, 1, 0, 0],
            "reduced_order": {"backup": {"position_m": 1}, "spare": None},
            "waypoints": [{"name": "a", "pos_m": [1, 2]}],
            "limits": {"x_m": 3},
            "note": "hi",
        },
    )
    assert cfg.mode is Mode.WALK
    assert cfg.rate_hz == 500 and type(cfg.rate_hz) is int
    assert cfg.gains == (1.0, 2.5, 3.0) and all(type(g) is float for g in cfg.gains)
    assert cfg.quat_wxyz == (0.0, 1.0, 0.0, 0.0)
    assert cfg.reduced_order.backup == Tube(position_m=1.0)
    assert cfg.waypoints == [Waypoint(name="a", pos_m=(1.0, 2.0))]
    assert cfg.limits == {"x_m": 3.0}
    assert load_dataclass(Robot, {"mode": "WALK"}).mode is Mode.WALK  # by name


def test_unknown_key_suggests_closest_with_dotted_path():
    e = _error(Robot, {"reduced_order": {"vmax_mps": 1.0}}, source="configs/robots/archer.yaml")
    assert str(e) == (
        "configs/robots/archer.yaml: unknown key 'reduced_order.vmax_mps' "
        "(did you mean 'reduced_order.vmax_state_mps'?)"
    )
    assert e.source == "configs/robots/archer.yaml"
    assert e.path == "reduced_order.vmax_mps"


def test_unknown_key_deep_and_inside_list():
    e = _error(Robot, {"reduced_order": {"tube": {"positon_m": 1}}})
    assert e.path == "reduced_order.tube.positon_m"
    assert "did you mean 'reduced_order.tube.position_m'?" in str(e)
    e = _error(Robot, {"waypoints": [{"name": "a"}, {"name": "b", "pos": [0, 0]}]})
    assert e.path == "waypoints[1].pos"
    assert "did you mean 'waypoints[1].pos_m'?" in str(e)
    e = _error(Robot, {"zzzz": 1})
    assert "valid keys:" in str(e) and "rate_hz" in str(e)


def test_missing_required_key_is_named():
    e = _error(Robot, {"waypoints": [{"pos_m": [0, 0]}]}, source="w.yaml")
    assert e.path == "waypoints[0].name"
    assert str(e) == "w.yaml: missing required key 'waypoints[0].name'"


@pytest.mark.parametrize(
    ("data", "path", "needle"),
    [
        ({"enabled": 1}, "enabled", "expected bool"),
        ({"enabled": "yes please"}, "enabled", "expected bool"),
        ({"rate_hz": True}, "rate_hz", "expected int"),
        ({"rate_hz": 2.5}, "rate_hz", "expected int"),
        ({"rate_hz": "500"}, "rate_hz", "expected int"),
        ({"reduced_order": {"vmax_state_mps": False}}, "reduced_order.vmax_state_mps", "float"),
        ({"reduced_order": {"vmax_state_mps": "fast"}}, "reduced_order.vmax_state_mps", "float"),
        ({"name": 3}, "name", "expected str"),
        ({"gains": "1, 2"}, "gains", "tuple"),
        ({"gains": [1, "x"]}, "gains[1]", "float"),
        ({"limits": {"x_m": "big"}}, "limits.x_m", "float"),
        ({"reduced_order": 3}, "reduced_order", "expected a mapping for ReducedOrder"),
        ({"note": 5}, "note", "expected str"),
    ],
)
def test_type_errors_name_path_and_value(data, path, needle):
    e = _error(Robot, data)
    assert e.path == path
    assert needle in str(e)
    assert path in str(e)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_floats_rejected(bad):
    e = _error(Robot, {"gains": [1.0, bad]})
    assert e.path == "gains[1]"
    assert "finite" in str(e)


def test_literal_error_lists_allowed_values():
    e = _error(Robot, {"solver": "ipopt"})
    assert e.path == "solver"
    assert "'osqp', 'qp', 'none'" in str(e) and "'ipopt'" in str(e)


def test_enum_error_lists_values():
    e = _error(Robot, {"mode": "fly"})
    assert "'hop', 'walk'" in str(e)


def test_fixed_tuple_length_error():
    e = _error(Robot, {"quat_wxyz": [1, 0, 0]})
    assert e.path == "quat_wxyz"
    assert "expected 4 items" in str(e) and "got 3" in str(e)


def test_optional_nested_keeps_inner_error():
    e = _error(Robot, {"reduced_order": {"spare": {"velocty_mps": 1}}})
    assert e.path == "reduced_order.spare.velocty_mps"
    assert "did you mean 'reduced_order.spare.velocity_mps'?" in str(e)


def test_post_init_error_prefixed_with_source_and_path():
    e = _error(Robot, {"reduced_order": {"tube": {"position_m": -1}}}, source="a.yaml")
    assert e.path == "reduced_order.tube"
    assert str(e) == "a.yaml: reduced_order.tube: position_m must be > 0, got -1.0"
    assert isinstance(e.__cause__, ValueError)
    e = _error(Tube, {"position_m": 0})
    assert str(e) == "<dict>: Tube: position_m must be > 0, got 0.0"


def test_not_a_dataclass_is_type_error():
    with pytest.raises(TypeError):
        load_dataclass(dict, {})


# ----------------------------------------------------------------------------- files


def test_load_yaml_files(tmp_path):
    f = tmp_path / "r.yaml"
    f.write_text("rate_hz: 500\nreduced_order:\n  tube: {position_m: 1e-3}\n")
    data = load_yaml(f)
    assert data == {"rate_hz": 500, "reduced_order": {"tube": {"position_m": 1e-3}}}
    (tmp_path / "empty.yaml").write_text("# nothing\n")
    assert load_yaml(tmp_path / "empty.yaml") == {}
    (tmp_path / "r.json").write_text(json.dumps({"rate_hz": 250}))
    assert load_yaml(tmp_path / "r.json") == {"rate_hz": 250}


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    f = tmp_path / "bad.yaml"
    f.write_text("rate_hz: 500\nreduced_order: [1, 2\nname: x\n")
    with pytest.raises(ConfigError) as info:
        load_yaml(f)
    assert info.value.source == str(f)
    assert str(info.value).startswith(f"{f}: line ")
    assert "invalid YAML" in str(info.value)


def test_bad_json_and_non_mapping_and_missing_file(tmp_path):
    (tmp_path / "b.json").write_text('{"a": 1,,}')
    with pytest.raises(ConfigError, match=r"b\.json: line 1, column \d+: invalid JSON"):
        load_yaml(tmp_path / "b.json")
    (tmp_path / "l.yaml").write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="top level must be a mapping, got list"):
        load_yaml(tmp_path / "l.yaml")
    with pytest.raises(ConfigError, match="cannot read"):
        load_yaml(tmp_path / "missing.yaml")


# ----------------------------------------------------------------------------- overrides


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("control.rate_hz=500", ("control.rate_hz", 500)),
        ("a=[1, 2]", ("a", [1, 2])),
        ("a=true", ("a", True)),
        ("a=0.5", ("a", 0.5)),
        ("a=1e-3", ("a", 1e-3)),
        ("a=foo", ("a", "foo")),
        ("a=null", ("a", None)),
        ("a={b: 1}", ("a", {"b": 1})),
        (" a.b = x=y", ("a.b", "x=y")),
    ],
)
def test_parse_override(text, expected):
    assert parse_override(text) == expected


@pytest.mark.parametrize("text", ["rate_hz", "=5", " =5", "a..b=1", ".a=1", "a=[1, 2"])
def test_parse_override_malformed(text):
    with pytest.raises(ConfigError):
        parse_override(text)


def test_apply_overrides_nested_and_creating_keys():
    data = {"reduced_order": {"tube": {"position_m": 0.2}, "horizon": 5}, "x": None}
    out = apply_overrides(
        data, ["reduced_order.tube.velocity_mps=0.7", "new.deep.key=1", "x.y=2", "rate_hz=5"]
    )
    assert out == {
        "reduced_order": {"tube": {"position_m": 0.2, "velocity_mps": 0.7}, "horizon": 5},
        "new": {"deep": {"key": 1}},
        "x": {"y": 2},
        "rate_hz": 5,
    }
    assert "velocity_mps" not in data["reduced_order"]["tube"]  # input untouched


def test_apply_overrides_under_scalar_is_error():
    with pytest.raises(ConfigError) as info:
        apply_overrides({"rate_hz": 500}, ["rate_hz.x=1"], source="--set")
    assert info.value.path == "rate_hz"
    assert "not a mapping" in str(info.value)
    with pytest.raises(TypeError):
        apply_overrides({}, "a=1")


def test_load_config_base_file_overrides(tmp_path):
    f = tmp_path / "archer.yaml"
    f.write_text("reduced_order:\n  horizon: 20\n  tube:\n    velocity_mps: 0.9\n")
    base = {"rate_hz": 200, "reduced_order": {"horizon": 7, "tube": {"position_m": 0.4}}}
    cfg = load_config(Robot, f, overrides=["rate_hz=300", "solver=qp"], base=base)
    assert cfg.rate_hz == 300 and cfg.solver == "qp"
    assert cfg.reduced_order.horizon == 20
    assert cfg.reduced_order.tube == Tube(position_m=0.4, velocity_mps=0.9)
    assert base["reduced_order"]["horizon"] == 7
    assert load_config(Robot) == Robot()


def test_load_config_errors_name_file_or_override(tmp_path):
    f = tmp_path / "archer.yaml"
    f.write_text("reduced_order:\n  vmax_mps: 1\n")
    with pytest.raises(ConfigError) as info:
        load_config(Robot, f)
    assert info.value.source == str(f)
    assert "did you mean 'reduced_order.vmax_state_mps'" in str(info.value)
    with pytest.raises(ConfigError) as info:
        load_config(Robot, overrides=["reduced_order.tube.position_m=-2"])
    assert info.value.source == "--set reduced_order.tube.position_m=-2"
    assert info.value.path == "reduced_order.tube"
    with pytest.raises(ConfigError) as info:
        load_config(Robot, overrides=["rate_hz=fast"])
    assert str(info.value).startswith("--set rate_hz=fast: rate_hz: expected int")
    with pytest.raises(ConfigError, match="--set control.rate_hz=5: unknown key 'control'"):
        load_config(Robot, overrides=["control.rate_hz=5"])


# ----------------------------------------------------------------------------- dump and hash


def test_round_trip_and_plain_types():
    cfg = load_dataclass(
        Robot,
        {"mode": "walk", "waypoints": [{"name": "a"}], "reduced_order": {"backup": {}}},
    )
    plain = config_to_dict(cfg)
    assert plain["mode"] == "walk"
    assert plain["quat_wxyz"] == [1.0, 0.0, 0.0, 0.0]
    assert plain["reduced_order"]["spare"] is None
    json.dumps(plain)  # plain python data only
    assert load_dataclass(Robot, plain) == cfg
    with pytest.raises(TypeError):
        config_to_dict({"a": 1})


def test_hash_stable_across_key_order_and_sensitive_to_values():
    a = load_dataclass(Robot, {"rate_hz": 500, "limits": {"a": 1.0, "b": 2.0}})
    b = load_dataclass(Robot, {"limits": {"b": 2.0, "a": 1.0}, "rate_hz": 500})
    c = load_dataclass(Robot, {"rate_hz": 501, "limits": {"a": 1.0, "b": 2.0}})
    assert config_hash(a) == config_hash(b)
    assert len(config_hash(a)) == 64 and set(config_hash(a)) <= set("0123456789abcdef")
    assert config_hash(a) != config_hash(c)
    d = load_dataclass(Robot, {"reduced_order": {"tube": {"position_m": 0.1 + 1e-12}}})
    assert config_hash(d) != config_hash(Robot())
    # Pinned canonical form: changing it silently invalidates every cache keyed on config_hash.
    expected = hashlib.sha256(b'{"position_m":0.1,"velocity_mps":0.5}').hexdigest()
    assert config_hash(Tube()) == expected


_finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
_names = st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=8)
_robot_data = st.fixed_dictionaries(
    {},
    optional={
        "name": _names,
        "enabled": st.booleans(),
        "mode": st.sampled_from(["hop", "walk", "HOP"]),
        "solver": st.sampled_from(["osqp", "qp", "none"]),
        "rate_hz": st.integers(-(2**40), 2**40),
        "gains": st.lists(_finite, max_size=4),
        "quat_wxyz": st.lists(_finite, min_size=4, max_size=4),
        "reduced_order": st.fixed_dictionaries(
            {},
            optional={
                "vmax_state_mps": _finite,
                "tube": st.fixed_dictionaries({"position_m": st.floats(1e-6, 1e6)}),
                "spare": st.none() | st.fixed_dictionaries({"velocity_mps": _finite}),
            },
        ),
        "waypoints": st.lists(
            st.fixed_dictionaries(
                {"name": _names}, optional={"pos_m": st.tuples(_finite, _finite)}
            ),
            max_size=3,
        ),
        "limits": st.dictionaries(_names, _finite, max_size=3),
        "note": st.none() | _names,
    },
)


@settings(max_examples=60, deadline=None)
@given(_robot_data)
def test_hypothesis_round_trip(data):
    cfg = load_dataclass(Robot, data)
    plain = config_to_dict(cfg)
    again = load_dataclass(Robot, json.loads(json.dumps(plain)))
    assert again == cfg
    assert config_hash(again) == config_hash(cfg)


def test_a_duplicate_key_is_an_error_in_every_file_polyhop_reads(tmp_path) -> None:
    """One YAML loader (polyhop.config.parse_yaml): configs, scenarios, calibrations, marker
    layouts and the process graph all refuse a key given twice, naming it."""
    from polyhop.config import ConfigError, DuplicateKeyError, load_yaml, parse_json, parse_yaml
    from polyhop.deploy.graph import GraphError, load_graph
    from polyhop.perception.calibration import load_calibration
    from polyhop.perception.errors import CalibrationError
    from polyhop.planning.scenario import ScenarioError, load_scenario

    with pytest.raises(DuplicateKeyError, match="duplicate key 'a' at line 2"):
        parse_yaml("a: 1\na: 2\n")
    with pytest.raises(DuplicateKeyError, match="duplicate key 'a'"):
        parse_json('{"a": 1, "a": 2}')
    assert parse_yaml("dt: 1e-3")["dt"] == 1e-3  # the YAML 1.2 float rule
    f = tmp_path / "c.yaml"
    f.write_text("rate_hz: 1\nrate_hz: 2\n")
    with pytest.raises(ConfigError, match="duplicate key 'rate_hz'"):
        load_yaml(f)
    with pytest.raises(CalibrationError, match="duplicate key"):
        load_calibration(f)
    scen = tmp_path / "s.yaml"
    scen.write_text("name: a\nname: b\nworkspace: [0, 0, 1, 1]\n")
    with pytest.raises(ScenarioError, match="duplicate key 'name'"):
        load_scenario(scen)
    graph = tmp_path / "g.yaml"
    graph.write_text("version: 1\nversion: 1\n")
    with pytest.raises(GraphError, match="duplicate key 'version'"):
        load_graph(graph)
