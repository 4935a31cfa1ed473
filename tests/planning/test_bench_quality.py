"""``polyhop bench quality``: one small scenario end to end, judged; peers reported, not hidden."""

import json

from polyhop.cli import main
from polyhop.tools import bench_peers
from polyhop.tools.bench_quality import SCENARIOS, bench_one


def test_one_scenario_is_planned_timed_and_judged():
    make, cfg = SCENARIOS["boxes-50-s1"]
    e = bench_one("boxes-50-s1", make(), cfg, repeats=1)
    assert e["status"] == "ok", e["message"]
    j = e["judge"]
    assert j["ok"], j["failures"]
    assert j["min_clearance_m"] >= 0.1 and j["max_speed_mps"] <= 0.5 and j["max_accel_mps2"] <= 1.0
    assert e["duration_s"] < e["graph_path_duration_s"]  # the re-timed plan, not the graph's
    assert e["online_ms"]["n"] == 1 and "planner_ready" in e["preprocessing_ms"]


def test_cli_writes_the_report_and_names_every_peer(tmp_path, capsys, monkeypatch):
    # as on CI, whatever this machine has installed: no peer
    monkeypatch.setattr(bench_peers, "_find_spec", lambda module: None)
    out = tmp_path / "q.json"
    assert (
        main(
            [
                "bench",
                "quality",
                "--scenarios",
                "movingai-arena-r1",
                "--repeats",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    rep = json.loads(out.read_text())
    assert set(rep["peers"]) == {"drake_gcs", "fastpathplanning", "ompl_bitstar"}
    assert all(v.startswith("skipped: ") for v in rep["peers"].values())
    assert rep["cases"][0]["judge"]["ok"] and rep["all_judged_ok"]
    assert "movingai-arena-r1" in capsys.readouterr().out


def test_unknown_scenario_is_a_clear_error(tmp_path, capsys):
    assert main(["bench", "quality", "--scenarios", "nope", "--out", str(tmp_path / "q.json")]) == 2
    assert "unknown scenarios" in capsys.readouterr().err
