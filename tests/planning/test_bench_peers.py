"""Peer adapters of ``polyhop bench quality``: the judge-facing trajectory wrappers (everywhere),
the report's peer entries and targets with peers skipped or faked (CI has no peers), and each
real adapter on a tiny scenario where its library is installed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.cli import main
from polyhop.planning.generators import boxes
from polyhop.planning.scenario import Limits, Scenario
from polyhop.tools import bench_peers, bench_quality
from polyhop.tools.bench_peers import BezierPieces, PeerResult, rest_to_rest
from polyhop.tools.free_boxes import free_boxes
from polyhop.tools.judge import judge

LIM = Limits(vmax_mps=0.5, amax_mps2=1.0, margin_m=0.1)
EMPTY = Scenario(
    name="empty",
    workspace=(0.0, 0.0, 4.0, 4.0),
    start=(0.5, 0.5, 0.0, 0.0),
    goal=(3.5, 3.5, 0.0, 0.0),
    obstacles=(),
    limits=LIM,
)


def _judge(traj, sc=EMPTY):
    return judge(
        traj,
        obstacles=sc.obstacles,
        margin_m=0.1,
        vmax_mps=0.5,
        amax_mps2=1.0,
        start=sc.start,
        goal=sc.goal,
        workspace=sc.workspace,
    )


@pytest.fixture
def no_peers(monkeypatch):
    monkeypatch.setattr(bench_peers, "_find_spec", lambda module: None)


# ----------------------------------------------------------------------------- wrappers


def test_rest_to_rest_is_the_bang_bang_time_and_passes_the_judge():
    # 3 m along x: 0.5 s to 0.5 m/s over 0.125 m, 5.5 s cruise, 0.5 s to stop
    t = rest_to_rest([[0.5, 0.5], [3.5, 0.5]], 0.5, 1.0)
    assert t.duration_s == pytest.approx(6.5)
    # diagonal: both axes at their limits, so the same time for 3 m per axis
    t = rest_to_rest([[0.5, 0.5], [3.5, 3.5]], 0.5, 1.0)
    assert t.duration_s == pytest.approx(6.5)
    j = _judge(t)
    assert j.ok, j.failures
    assert j.max_speed_mps == pytest.approx(0.5, abs=1e-9)
    assert j.length_m == pytest.approx(3 * np.sqrt(2), rel=1e-6)
    # a short hop is a triangle; a corner stops
    t = rest_to_rest([[0.5, 0.5], [0.6, 0.5], [0.6, 3.5], [3.5, 3.5]], 0.5, 1.0)
    assert t.evaluate(t.breaks_s[2], 1) == pytest.approx([0.0, 0.0], abs=1e-12)
    assert _judge(t).ok


def test_bezier_pieces_elevate_and_retime():
    line = np.array([[0.0, 0.0], [1.0, 2.0]])
    cubic = np.array([[1.0, 2.0], [1.5, 2.0], [2.0, 2.5], [2.0, 3.0]])
    b = BezierPieces([5.0, 6.0, 8.0], [line, cubic])  # shifted to start at 0
    assert b.degree == 3 and b.duration_s == 3.0
    np.testing.assert_allclose(b.evaluate(0.5), [0.5, 1.0])
    np.testing.assert_allclose(b.evaluate(0.25, 1), [1.0, 2.0])
    np.testing.assert_allclose(b.durations_s, [1.0, 2.0])
    slow = b.retimed(2.0)
    np.testing.assert_allclose(slow.evaluate(0.5), b.evaluate(0.25))
    np.testing.assert_allclose(slow.evaluate(0.5, 1), 0.5 * b.evaluate(0.25, 1))
    np.testing.assert_allclose(slow.evaluate(0.5, 2), 0.25 * b.evaluate(0.25, 2))
    back = BezierPieces.from_payload(b.to_payload())
    np.testing.assert_allclose(
        back.evaluate(np.linspace(0, 3, 7)), b.evaluate(np.linspace(0, 3, 7))
    )
    with pytest.raises(ValueError):
        BezierPieces([0.0, 1.0, 1.0], [line, cubic])


# ----------------------------------------------------------------------------- report


def test_missing_peers_are_skipped_with_the_install_hint(no_peers):
    for name, module in bench_peers.PEERS.items():
        r = bench_peers.ADAPTERS[name](EMPTY, LIM, None)
        assert r.status == "skipped" and r.trajectory is None
        assert r.message == f"skipped: {module} is not installed (pip install '.[peers]')"


def test_report_structure_with_peers_skipped(no_peers, tmp_path):
    out = tmp_path / "q.json"
    assert (
        main(
            ["bench", "quality", "--scenarios", "boxes-50-s1", "--repeats", "1", "--out", str(out)]
        )
        == 0
    )
    rep = json.loads(out.read_text())
    assert set(rep["peers"]) == set(bench_peers.PEERS)
    assert all(v.startswith("skipped: ") for v in rep["peers"].values())
    assert set(rep["peer_settings"]) == set(bench_peers.PEERS)
    case = rep["cases"][0]
    assert "free_boxes" not in case  # no box-based peer ran
    for name, e in case["peers"].items():
        assert e == {"status": "skipped", "message": rep["peers"][name]}
    for key in ("boxes-50-s1_duration_vs_gcs", "boxes-50-s1_length_vs_peers"):
        t = rep["targets"][key]
        assert t["met"] is None and t["note"].startswith("no peer answer (")
    assert (
        "drake_gcs: skipped (skipped: pydrake is not installed"
        in rep["targets"]["boxes-50-s1_duration_vs_gcs"]["note"]
    )
    assert rep["peers_judged"] == {p: {} for p in bench_peers.PEERS}


def test_peers_option():
    assert bench_quality.select_peers(None) == list(bench_peers.PEERS)
    assert bench_quality.select_peers("all") == list(bench_peers.PEERS)
    assert bench_quality.select_peers("none") == []
    assert bench_quality.select_peers(" ompl_bitstar, drake_gcs") == ["ompl_bitstar", "drake_gcs"]
    with pytest.raises(ValueError, match="unknown peers"):
        bench_quality.select_peers("gcs")


def test_cli_rejects_an_unknown_peer(tmp_path, capsys):
    assert main(["bench", "quality", "--peers", "rrt", "--out", str(tmp_path / "q.json")]) == 2
    assert "unknown peers" in capsys.readouterr().err


def _fake_adapters(monkeypatch, calls):
    straight = rest_to_rest([EMPTY.start[:2], EMPTY.goal[:2]], 0.5, 1.0)
    detour = rest_to_rest([EMPTY.start[:2], (3.5, 0.5), EMPTY.goal[:2]], 0.5, 1.0)
    through_wall = rest_to_rest([EMPTY.start[:2], (5.0, 0.5), EMPTY.goal[:2]], 0.5, 1.0)

    def fake(name, traj, status="ok"):
        def adapter(scenario, limits, boxes, **kw):
            calls.append((name, boxes is not None, kw))
            return PeerResult(
                status,
                "" if status == "ok" else "fake",
                traj,
                12.0,
                {"free_boxes": 1.0},
                {"fake": True},
            )

        return adapter

    monkeypatch.setattr(bench_peers, "_find_spec", lambda module: object())
    monkeypatch.setattr(
        bench_peers,
        "ADAPTERS",
        {
            "drake_gcs": fake("drake_gcs", detour),
            "fastpathplanning": fake("fastpathplanning", through_wall),
            "ompl_bitstar": fake("ompl_bitstar", straight),
        },
    )
    return straight, detour


def test_peer_entries_are_judged_and_targets_compare(monkeypatch):
    calls = []
    straight, detour = _fake_adapters(monkeypatch, calls)
    peers, facts = bench_quality.bench_peers_on(
        "empty", EMPTY, list(bench_peers.PEERS), time_limit_s=7.0, bitstar_budget_s=0.5
    )
    assert facts["boxes"] == 1 and facts["uncovered_points"] == []
    assert [c[0] for c in calls] == list(bench_peers.PEERS)
    assert calls[0][2] == {"time_limit_s": 7.0} and calls[2][2]["budget_s"] == 0.5
    assert peers["drake_gcs"]["judge"]["ok"] and peers["ompl_bitstar"]["judge"]["ok"]
    assert not peers["fastpathplanning"]["judge"]["ok"]  # left the workspace
    assert peers["ompl_bitstar"]["length_m"] == pytest.approx(3 * np.sqrt(2), abs=1e-3)
    assert peers["drake_gcs"]["duration_s"] == pytest.approx(detour.duration_s, abs=1e-3)

    case = {"scenario": "empty", "length_m": 4.5, "duration_s": 6.0, "peers": peers}
    t = bench_quality._peer_targets(case)
    d = t["empty_duration_vs_gcs"]
    assert d["met"] and d["gcs_s"] == peers["drake_gcs"]["duration_s"] and d["over_by_s"] == 0
    ln = t["empty_length_vs_peers"]
    assert ln["shortest_peer"] == "ompl_bitstar"  # fpp's shorter-looking answer failed the judge
    assert ln["met"] is False and ln["ratio"] == pytest.approx(4.5 / (3 * np.sqrt(2)), abs=1e-3)
    assert ln["over_by_m"] == pytest.approx(
        4.5 - 1.02 * peers["ompl_bitstar"]["length_m"], abs=1e-3
    )
    # GCS without an answer: the duration target says so
    peers["drake_gcs"] = {"status": "timeout", "message": "no answer within 7 s"}
    t = bench_quality._peer_targets(case)
    assert t["empty_duration_vs_gcs"]["met"] is None
    assert "drake_gcs: timeout (no answer within 7 s)" in t["empty_duration_vs_gcs"]["note"]


def test_unselected_peers_are_skipped(monkeypatch):
    calls = []
    _fake_adapters(monkeypatch, calls)
    peers, facts = bench_quality.bench_peers_on("empty", EMPTY, ["ompl_bitstar"])
    assert facts is None  # BIT* needs no boxes
    assert [c[0] for c in calls] == ["ompl_bitstar"]
    assert peers["drake_gcs"] == {"status": "skipped", "message": "skipped: not selected (--peers)"}


# ----------------------------------------------------------------------------- real adapters

TINY = boxes(3, seed=2, size_m=3.0, vmax_mps=0.5, amax_mps2=1.0, margin_m=0.1)


def _tiny_boxes():
    return free_boxes(TINY.workspace, TINY.obstacles, 0.1, points=[TINY.start[:2], TINY.goal[:2]])


def _check_ok(r: PeerResult):
    assert r.status == "ok", r.message
    j = _judge(r.trajectory, TINY)
    assert j.ok, j.failures
    assert r.online_ms > 0 and r.preprocessing_ms
    return j


@pytest.mark.slow
def test_drake_gcs_on_a_tiny_scenario():
    pytest.importorskip("pydrake")
    fb = _tiny_boxes()
    j = _check_ok(bench_peers.drake_gcs(TINY, LIM, fb, time_limit_s=300))
    assert j.length_m >= np.hypot(*(np.subtract(TINY.goal[:2], TINY.start[:2]))) - 1e-9
    r = bench_peers.drake_gcs(TINY, LIM, fb, time_limit_s=0.01)
    assert r.status == "timeout" and "time limit" in r.message


def test_fastpathplanning_on_a_tiny_scenario():
    pytest.importorskip("fastpathplanning")
    r = bench_peers.fastpathplanning(TINY, LIM, _tiny_boxes(), time_limit_s=120)
    j = _check_ok(r)
    assert j.max_speed_mps <= 0.5 and r.info["retimed_by"] > 0


def test_ompl_bitstar_on_a_tiny_scenario():
    pytest.importorskip("ompl")
    r = bench_peers.ompl_bitstar(TINY, LIM, None, budget_s=0.5)
    j = _check_ok(r)
    assert j.length_m == pytest.approx(r.info["geometric_length_m"], rel=1e-4)
    assert j.length_m >= np.hypot(*(np.subtract(TINY.goal[:2], TINY.start[:2]))) - 1e-9


def test_length_target_counts_paths_that_fail_only_timing_checks():
    def peer(length, failures):
        return {
            "status": "ok",
            "length_m": length,
            "duration_s": 10.0,
            "judge": {"ok": not failures, "failures": failures},
        }

    case = {
        "scenario": "s",
        "length_m": 10.0,
        "duration_s": 9.0,
        "peers": {
            "drake_gcs": peer(9.0, ["velocity jumps 1e-05 m/s at a piece boundary"]),
            "fastpathplanning": peer(8.0, ["0.0900 m from an obstacle (margin 0.1 m) at t = 1 s"]),
            "ompl_bitstar": peer(9.9, []),
        },
    }
    t = bench_quality._peer_targets(case)
    ln = t["s_length_vs_peers"]
    assert ln["shortest_peer"] == "drake_gcs" and ln["shortest_peer_judge_ok"] is False
    assert ln["met"] is False and ln["over_by_m"] == pytest.approx(10.0 - 9.18)
    d = t["s_duration_vs_gcs"]  # the duration needs the whole judgement
    assert d["met"] is None and "velocity jumps" in d["note"]


def test_peer_time_limits():
    f = bench_quality.peer_time_limits
    assert f(None) == {n: bench_peers.DEFAULT_TIME_LIMIT_S for n in bench_peers.PEERS}
    assert set(f("30").values()) == {30.0}
    lim = f("30,fastpathplanning=600")
    assert lim["fastpathplanning"] == 600 and lim["drake_gcs"] == 30
    for bad in ("x", "gcs=3", "0"):
        with pytest.raises(ValueError):
            f(bad)


def test_the_judge_reads_a_trajectory_on_its_own_clock():
    """A BezierTrajectory started at t0_s is judged exactly as the same curve from 0."""
    from polyhop.planning.trajectory import BezierTrajectory

    x = np.array([[0.5, 0.5, 0.0, 0.0], [1.5, 1.0, 0.3, 0.1], [3.5, 3.5, 0.0, 0.0]])
    curve = BezierTrajectory.from_states(x, 8.0)
    at_zero, later = _judge(curve), _judge(curve.starting_at(123.4))
    assert at_zero.length_m == pytest.approx(later.length_m, rel=1e-9)
    assert at_zero.failures == later.failures
    assert later.max_speed_mps == pytest.approx(at_zero.max_speed_mps, rel=1e-9)
