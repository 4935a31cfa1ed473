"""The config reference and schemas (polyhop.tools.config_reference, ``polyhop config``).

* ``docs/configuration.md`` is what the generator makes of the dataclasses now (a comment or a
  field changed without regenerating fails here, with the command that regenerates it);
* every schema is a valid draft 2020-12 schema, every shipped config file validates against
  the schema of its kind, and every file under ``configs/`` has a kind or is one of the files
  that are not dataclasses;
* wrong files (an unknown key, a wrong type, ...) fail the schema *and* the loader, and edge
  cases the loader accepts (an empty section, an integral float for an int, a typed section
  without ``type``) pass both: the schema says what the loader does.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from jsonschema import Draft7Validator, Draft202012Validator

from polyhop.cli import main
from polyhop.config import ConfigError, config_to_dict, load_dataclass, parse_yaml
from polyhop.tools import config_reference as ref

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"

#: Files under configs/ that are not loaded into a dataclass (described by hand in the
#: reference's header instead).
NOT_DATACLASSES = ("scenarios/*", "zenoh/*")


def _validator(kind: str) -> Draft202012Validator:
    return Draft202012Validator(ref.json_schema(kind))


def _load(kind: str, data):
    """What the loader makes of ``data`` as a file of ``kind`` (raises ConfigError)."""
    if kind == "perception":
        from polyhop.perception.config import perception_from_dict

        return perception_from_dict(data or {})
    return load_dataclass(ref.document(kind).cls, data)


def test_docs_configuration_md_is_current():
    text = ref.render_markdown()
    current = ref.DOCS_PATH.read_text(encoding="utf-8") if ref.DOCS_PATH.exists() else ""
    assert current == text, (
        f"docs/configuration.md is not what the config dataclasses say now: run "
        f"`{ref.REGENERATE}` (or `python -m polyhop.tools.config_reference`) and commit it"
    )


@pytest.mark.parametrize("kind", [d.kind for d in ref.documents()])
def test_every_schema_is_a_valid_2020_12_schema_its_defaults_pass(kind):
    schema = ref.json_schema(kind)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    Draft202012Validator.check_schema(schema)
    try:
        defaults = config_to_dict(ref.document(kind).cls())
    except TypeError:  # required keys (a site's workspace): no defaults to check
        return
    errors = [e.message for e in _validator(kind).iter_errors(defaults)]
    assert not errors, errors


def _shipped() -> list[Path]:
    return sorted(
        p for p in CONFIGS.rglob("*") if p.suffix in (".yaml", ".yml", ".json") and p.is_file()
    )


@pytest.mark.parametrize("path", _shipped(), ids=lambda p: str(p.relative_to(CONFIGS)))
def test_every_shipped_config_file_validates_against_its_schema(path):
    doc = ref.document_for_file(path, REPO)
    rel = path.relative_to(CONFIGS)
    if doc is None:
        assert any(rel.match(p) for p in NOT_DATACLASSES), (
            f"configs/{rel} has no config kind: add its dataclass to FILE_KINDS in "
            f"tools/config_reference.py (then `{ref.REGENERATE}`), or, if it is not loaded "
            f"into a dataclass, to NOT_DATACLASSES here and to the reference's header"
        )
        return
    data = parse_yaml(path.read_text(encoding="utf-8"))
    assert not list(Draft7Validator(ref.json_schema(doc.kind)).iter_errors(data)), "draft-07"
    errors = [
        f"{list(e.absolute_path)}: {e.message}" for e in _validator(doc.kind).iter_errors(data)
    ]
    assert not errors, f"configs/{rel} ({doc.kind}): {errors}"


def test_every_kind_with_files_has_a_shipped_file():
    kinds = {
        ref.document_for_file(p, REPO).kind for p in _shipped() if ref.document_for_file(p, REPO)
    }
    assert {d.kind for d in ref.documents() if d.files} <= kinds


# (kind, file text, why both the schema and the loader refuse it)
WRONG = [
    ("robot", "tube:\n  position_mm: 0.05\n", "unknown key"),
    ("robot", "nosuchsection: {}\n", "unknown section"),
    ("robot", "tube:\n  position_m: wide\n", "a string for a float"),
    ("robot", "attitude:\n  active_in_stance: 1\n", "an int for a bool"),
    ("robot", "mpc:\n  horizon_steps: 2.5\n", "a fractional float for an int"),
    ("robot", "tube: 0.05\n", "a number for a section"),
    ("robot", "wheels:\n  centres_m: [[0, 0, 1], [0, 1, 0]]\n", "two items of three"),
    ("robot", "attitude:\n  kp_nm_per_rad: [1, 2, 3, 4]\n", "four items of three"),
    ("planner", "objective: fastest\n", "a value outside the Literal"),
    ("planner", "graph:\n  n_nodes: many\n", "a string for an int | null"),
    ("perception", "camera:\n  type: webcam\n", "an unknown camera type"),
    ("perception", "camera:\n  type: video\n  index: 0\n", "a key of another camera type"),
    ("perception", "camera:\n  type: device\n  index: zero\n", "a wrong type in a typed section"),
    ("perception", "camera:\n  n_frames: 3\n  index: 0\n", "no type: the default type's keys"),
    ("perception", "segmenter:\n  type: opencv\n  weights: w.pt\n", "a promptable key"),
    ("service sim", "moves:\n  - {index: 2, xy_m: [1, 1]}\n", "a move without its t_s"),
    ("service sim", "moves:\n  - {t_s: 1, xy_m: [1, 1], speed: 2}\n", "an unknown key in a move"),
    ("service control", "link:\n  type: mujoco\n", "the control link is udp only"),
    ("service control", "link:\n  robot_port: '47001'\n", "a string for a port"),
    ("service viz", "live: yes\n", "a bool for a Literal of strings"),
    ("site", "calibration: calib.yaml\n", "a site without its workspace"),
    ("site", "workspace: [0, 0, 3]\ncalibration: c.yaml\n", "a workspace of three numbers"),
    ("service planner", "planner_overrides: objective=weighted\n", "a string for a list"),
]


@pytest.mark.parametrize("kind, text, why", WRONG, ids=[w for _, _, w in WRONG])
def test_a_wrong_file_fails_the_schema_and_the_loader(kind, text, why):
    data = parse_yaml(text)
    assert list(_validator(kind).iter_errors(data)), f"the schema accepts {why}: {text!r}"
    with pytest.raises(ConfigError):
        _load(kind, data)


# (kind, file text): files the loader takes, so the schema must too
ACCEPTED = [
    ("robot", ""),  # an empty file: all defaults
    ("robot", "tube:\n"),  # an empty section: all its defaults
    ("robot", "mpc:\n  horizon_steps: 50.0\n"),  # an integral float is an int
    ("robot", "body:\n  radius_m: 1\n"),  # an int is a float
    ("robot", "sim:\n  timestep_s: 1e-3\n"),  # exponent notation (polyhop's YAML reader)
    ("perception", "camera:\n  n_frames: 3\n"),  # no type: the default (fake)
    ("perception", "camera:\n  type: video\n  path: run/video.mkv\n  loop: true\n"),
    ("perception", "segmenter:\n  type: promptable\n  weights: w.pt\n"),
    ("perception", "camera:\n"),
    ("service sim", "moves:\n  - {t_s: 5, onto_path_ahead_m: 1.0}\n"),
    ("service control", "link:\n  type: udp\n  key_file: null\n"),
    ("service planner", "planner_overrides: [objective=weighted]\nlead_s: 0\n"),
    ("site", "workspace: [0, 0, 3, 2]\ncalibration: calib.yaml\ngoal: [1, 1]\n"),
]


@pytest.mark.parametrize("kind, text", ACCEPTED, ids=[f"{k}: {t!r}" for k, t in ACCEPTED])
def test_what_the_loader_accepts_the_schema_accepts(kind, text):
    data = parse_yaml(text)
    _load(kind, data)
    errors = [e.message for e in _validator(kind).iter_errors(data)]
    assert not errors, errors
    # an editor that reads the schema by draft-07's rules (VS Code's YAML extension) agrees
    assert not [e.message for e in Draft7Validator(ref.json_schema(kind)).iter_errors(data)]


# ------------------------------------------------------------------------------ the walk


def _keys(section: ref.Section) -> dict[str, ref.Key]:
    out = {}
    for key in section.keys:
        out[key.path] = key
        for sub in (key.section, key.items):
            if sub is not None:
                out.update(_keys(sub))
    return out


def test_the_walk_reads_comments_units_and_defaults_in_context():
    robot = _keys(ref.walk(ref.document("robot").cls))
    assert robot["tube.position_m"].unit == "m"
    assert "tracking-error half-width" in robot["tube.position_m"].meaning  # trailing comment
    assert robot["tracker.kff_rad_per_mps2"].unit == "rad/(m/s²)"
    assert "lean-back" in robot["tracker.kvff_rad_per_mps"].meaning  # the comment above
    assert "the margin covers them" in robot["sim.wheel_radius_m"].meaning  # a wrapped value
    assert robot["control.fall_height_m"].meaning == "see `fall_tilt_rad`"  # a shared comment
    control = _keys(ref.walk(ref.document("service control").cls))
    assert control["link.watchdog_s"].default == 0.05  # ControlServiceConfig's, not 0.02
    assert _keys(ref.walk(ref.document("link udp").cls))["watchdog_s"].default == 0.02
    sim = _keys(ref.walk(ref.document("service sim").cls))
    assert sim["moves[].t_s"].required and not sim["moves[].index"].required


def test_typed_sections_list_every_registered_type():
    from polyhop.perception.registry import REGISTRY

    section = ref.walk(ref.document("perception").cls)
    keys = {k.name: k for k in section.keys}
    for kind in ("camera", "segmenter"):
        assert set(keys[kind].variants) == set(REGISTRY[kind])
    assert keys["camera"].default_type == "fake" and keys["segmenter"].default_type == "opencv"


def test_every_document_class_is_a_config_dataclass():
    for d in ref.documents():
        assert dataclasses.is_dataclass(d.cls), d.kind


def test_the_docs_name_every_key():
    text = ref.render_markdown()
    for d in ref.documents():
        for path in _keys(ref.walk(d.cls)):
            assert f"`{path}`" in text, (d.kind, path)


# ------------------------------------------------------------------------------ the CLI


def test_config_schema_help_names_every_kind_of_file(capsys):
    with pytest.raises(SystemExit):
        main(["config", "schema", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for d in ref.documents():  # the names of services and link types: in the error message
        assert d.kind.split()[0] in text, f"`polyhop config schema --help` lacks {d.kind!r}"


def test_config_schema_writes_the_schema(tmp_path, capsys):
    out = tmp_path / "s" / "planner.schema.json"
    assert main(["config", "schema", "--kind", "service", "planner", "--out", str(out)]) == 0
    assert json.loads(out.read_text()) == ref.json_schema("service planner")
    capsys.readouterr()
    assert main(["config", "schema", "--kind", "robot"]) == 0
    assert json.loads(capsys.readouterr().out) == ref.json_schema("robot")


def test_config_docs_check_names_the_command_that_regenerates(tmp_path, capsys):
    stale = tmp_path / "configuration.md"
    stale.write_text("old\n")
    assert main(["config", "docs", "--check", str(stale)]) == 1
    assert f"polyhop config docs --out {stale}" in capsys.readouterr().out
    assert main(["config", "docs", "--out", str(stale)]) == 0
    assert main(["config", "docs", "--check", str(stale)]) == 0
    assert stale.read_text() == ref.render_markdown()
