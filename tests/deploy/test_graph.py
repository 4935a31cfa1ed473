"""Process graph: the shipped file is valid; every kind of mistake is reported."""

from __future__ import annotations

import copy

import pytest
import yaml

from polyhop.deploy.graph import (
    GRAPH_PATH,
    GraphError,
    check_graph,
    graph_warnings,
    load_graph,
    mermaid,
)


def _write(tmp_path, doc) -> str:
    p = tmp_path / "graph.yaml"
    p.write_text(yaml.safe_dump(doc))
    return p


@pytest.fixture
def doc() -> dict:
    return yaml.safe_load(GRAPH_PATH.read_text())


def test_shipped_graph_is_valid() -> None:
    g = load_graph()
    assert check_graph(g) == []
    sim = [s.name for s in g.active("sim")]
    hw = [s.name for s in g.active("hardware")]
    assert {"sim", "control", "planner", "mpc", "viz"} <= set(sim) and "perception" not in sim
    assert "perception" in hw and "sim" not in hw
    assert g.services["planner"].inputs["obstacles"].source("hardware") == "perception/obstacles"
    from polyhop.deploy.registry import SERVICES

    assert [w.split(":")[0] for w in graph_warnings(g)] == [
        n for n in g.services if n not in SERVICES
    ]


def test_mermaid_has_every_edge() -> None:
    text = mermaid(load_graph(), "sim")
    assert text.startswith("flowchart LR")
    for edge in (
        "sim -- obstacles --> planner",
        "control -- state --> planner",
        "planner -- graph_path --> mpc",
        "mpc -- reference --> control",
        "user -- goal --> planner",
        "control <-. robot link UDP 1000 Hz .-> sim",
        "viz_keys((every key)) -.-> viz",
    ):
        assert edge in text
    assert "perception -- obstacles --> planner" in mermaid(load_graph(), "hardware")


def test_missing_producer(tmp_path, doc) -> None:
    d = copy.deepcopy(doc)
    d["services"]["planner"]["inputs"]["state"]["from"] = "ghost/state"
    assert any("no service 'ghost'" in p for p in check_graph(load_graph(_write(tmp_path, d))))
    d = copy.deepcopy(doc)
    d["services"]["planner"]["inputs"]["obstacles"]["from"] = "sim/obstacles"
    probs = check_graph(load_graph(_write(tmp_path, d)))
    assert any("[hardware]" in p and "'sim' does not run in mode hardware" in p for p in probs)


def test_type_mismatch_and_bad_output_name(tmp_path, doc) -> None:
    d = copy.deepcopy(doc)
    d["services"]["mpc"]["inputs"]["state"]["type"] = "Goal"
    assert any(
        "type mismatch, input is Goal but control/state is State" in p
        for p in check_graph(load_graph(_write(tmp_path, d)))
    )
    d = copy.deepcopy(doc)
    d["services"]["control"]["outputs"] = {"pose": {"type": "State", "rate_hz": 200}}
    probs = check_graph(load_graph(_write(tmp_path, d)))
    assert any("must be named 'state'" in p for p in probs)
    assert any("control has no output 'state'" in p for p in probs)


def test_timeout_disagreeing_with_config(tmp_path, doc) -> None:
    d = copy.deepcopy(doc)
    d["services"]["planner"]["inputs"]["state"]["timeout_s"] = 3.0
    probs = check_graph(load_graph(_write(tmp_path, d)))
    assert any(
        "planner.inputs.state: timeout_s 3 in the graph but state_timeout_s: 0.5" in p
        for p in probs
    )


def test_strict_keys(tmp_path, doc) -> None:
    d = copy.deepcopy(doc)
    d["services"]["mpc"]["restart"]["max_restart"] = 2
    with pytest.raises(GraphError, match="unknown key 'max_restart'.*did you mean 'max_restarts'"):
        load_graph(_write(tmp_path, d))
    d = copy.deepcopy(doc)
    d["services"]["mpc"]["modes"] = ["simulation"]
    with pytest.raises(GraphError, match="unknown mode 'simulation'"):
        load_graph(_write(tmp_path, d))
    d = copy.deepcopy(doc)
    d["services"]["mpc"]["inputs"]["state"]["delivery"] = "queue"
    with pytest.raises(GraphError, match="only 'latest'"):
        load_graph(_write(tmp_path, d))


def test_an_optional_service_runs_only_when_turned_on(tmp_path, doc) -> None:
    from polyhop.deploy.graph import MODES

    g = load_graph()
    assert g.services["record"].optional
    for mode in MODES:
        assert "record" not in [s.name for s in g.active(mode)]
        on = [s.name for s in g.enabling("record").active(mode)]
        assert on[0] == "record"  # started first, stopped last
    assert check_graph(g.enabling("record")) == []
    for name in ("planner", "ghost"):
        with pytest.raises(GraphError, match=f"no optional service '{name}'"):
            g.enabling(name)
    d = copy.deepcopy(doc)
    d["services"]["record"]["optional"] = "yes"
    with pytest.raises(GraphError, match="optional: must be true or false"):
        load_graph(_write(tmp_path, d))
