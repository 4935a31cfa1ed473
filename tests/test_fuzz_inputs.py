"""A fuzz corpus through the user-facing commands: whatever a scenario file holds, `scenario
check`, `plan` and `up` answer with an exit code and a message, never a traceback (`up` through
its `--check` preflight, which is what runs before a stack starts: a hostile file never gets
as far as starting a service).

Files are built from a valid scenario by replacing one entry with a hostile value (wrong types,
NaN / inf / huge numbers, nesting, too many vertices, empty, text), or are raw bytes.
"""

from __future__ import annotations

import json

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polyhop.cli import main

VALID = {
    "name": "fuzz",
    "workspace": [0, 0, 4, 4],
    "start": [0.5, 0.5, 0, 0],
    "goal": [3.5, 3.5, 0, 0],
    "obstacles": [[[1.5, 1.5], [2.5, 1.5], [2.5, 2.5], [1.5, 2.5]]],
    "limits": {"vmax": 0.3},
}

hostile_scalar = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**30), 10**30),
    st.text(max_size=20),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([1e300, -1e300, 0.0, -0.0]),
)
hostile = st.recursive(
    hostile_scalar,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=30,
)
polygon = st.lists(
    st.lists(st.floats(-10, 10, allow_nan=False), min_size=2, max_size=2), min_size=0, max_size=70
)
mutation = st.one_of(
    st.tuples(st.sampled_from(sorted(VALID) + ["extra_key"]), hostile),
    st.tuples(st.just("obstacles"), st.lists(polygon, max_size=4)),
    st.tuples(
        st.just("limits"),
        st.dictionaries(
            st.sampled_from(["vmax", "amax", "margin", "x"]), hostile_scalar, max_size=3
        ),
    ),
)


def _doc(key, value) -> str:
    doc = dict(VALID)
    doc[key] = value
    try:
        return json.dumps(doc, allow_nan=True)
    except (TypeError, ValueError):
        return "{" + repr(doc)  # not JSON at all: a parse error


SETTINGS = dict(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture])


@settings(**SETTINGS)
@given(mutation)
def test_scenario_check_never_raises(tmp_path, capsys, mut) -> None:
    f = tmp_path / "s.json"
    f.write_text(_doc(*mut))
    assert main(["scenario", "check", str(f)]) in (0, 1)
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err


@settings(**SETTINGS)
@given(st.binary(max_size=300))
def test_scenario_check_of_raw_bytes_never_raises(tmp_path, capsys, data) -> None:
    f = tmp_path / "s.yaml"
    f.write_bytes(data)
    assert main(["scenario", "check", str(f)]) in (0, 1)


@settings(max_examples=20, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutation)
def test_plan_answers_every_file_with_a_documented_code(tmp_path, capsys, monkeypatch, mut):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    f = tmp_path / "s.json"
    f.write_text(_doc(*mut))
    out = tmp_path / "plan.json"
    rc = main(["plan", str(f), "--out", str(out)])
    assert rc in (0, 2, 3)
    doc = json.loads(out.read_text())  # a plan file is written in every case
    assert (
        doc["status"]
        in ("ok", "no_path", "invalid_input", "start_in_collision", "goal_in_collision")
        and doc["message"]
    )
    assert (rc == 2) == (doc["status"] == "invalid_input")


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("obstacles", [[[0, 0], [1, 0], [1, 1]]] * 2001, "2001 obstacles"),
        ("workspace", [0, 0, 1e5, 1e5], "graph.max_nodes"),
        ("limits", {"vmax": 1e300}, "limits.vmax"),
        ("start", [float("nan"), 0, 0, 0], "start"),
    ],
)
def test_named_hostile_files(tmp_path, monkeypatch, key, value, words) -> None:
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    f = tmp_path / "s.json"
    f.write_text(_doc(key, value))
    out = tmp_path / "plan.json"
    assert main(["plan", str(f), "--out", str(out)]) == 2
    assert words in json.loads(out.read_text())["message"]


@settings(max_examples=40, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(mutation)
def test_up_refuses_every_bad_file_before_starting(tmp_path, capsys, caplog, mut) -> None:
    """`up --check` exits 0 exactly when `scenario check` accepts the file and the robot can run
    it (limits within its own, start and goal clear of the inflated obstacles), else 2 with
    the reason logged; nothing is started or written."""
    f = tmp_path / "s.json"
    f.write_text(_doc(*mut))
    run = tmp_path / "run"
    caplog.clear()
    rc = main(["up", "--check", "--isolated", "--scenario", str(f), "--run-dir", str(run)])
    out = capsys.readouterr()
    assert rc in (0, 2) and "Traceback" not in out.out + out.err
    assert not run.exists()
    if rc == 2:
        assert caplog.records and caplog.records[-1].levelname == "ERROR"
    else:
        assert main(["scenario", "check", str(f)]) == 0


@pytest.mark.parametrize(
    "key, value, words",
    [
        ("obstacles", [[[0, 0], [1, 0], [1, 1]]] * 2001, "2001 obstacles"),
        ("limits", {"vmax": 1e300}, "limits.vmax"),
        ("start", [1.6, 1.6, 0, 0], "inside an obstacle"),
        ("obstacles", [[[float(i % 7), float(i // 7)] for i in range(65)]], "65 vertices"),
    ],
)
def test_up_names_what_is_wrong_with_a_file(tmp_path, caplog, key, value, words) -> None:
    f = tmp_path / "s.json"
    f.write_text(_doc(key, value))
    assert main(["up", "--check", "--isolated", "--scenario", str(f)]) == 2
    assert words in caplog.text
