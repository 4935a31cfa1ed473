"""`polyhop sim ...` and `polyhop bench control` end to end (in-process `main`)."""

from __future__ import annotations

import json

import numpy as np
import yaml

from polyhop.cli import main
from polyhop.planning.trajectory import BezierTrajectory
from polyhop.robot import CONFIG_DIR


def test_sim_hop_writes_the_log(tmp_path, capsys):
    log, summary, png = tmp_path / "run.npz", tmp_path / "run.json", tmp_path / "run.png"
    assert (
        main(
            [
                "sim",
                "hop",
                "--duration",
                "3",
                "--log",
                str(log),
                "--summary",
                str(summary),
                "--plot",
                str(png),
            ]
        )
        == 0
    )
    d = np.load(log)
    n = d["t"].shape[0]
    assert n == 3000
    for key, shape in (
        ("torso_pos", (n, 3)),
        ("torso_vel", (n, 3)),
        ("quat", (n, 4)),
        ("wheel_speed", (n, 3)),
        ("wheel_torque", (n, 3)),
        ("wheel_torque_cmd", (n, 3)),
        ("contact", (n,)),
        ("ref_pos", (n, 2)),
        ("ref_vel", (n, 2)),
        ("ref_acc", (n, 2)),
    ):
        assert d[key].shape == shape, key
    assert d["contact"].dtype == bool and d["contact"].any()
    s = json.loads(summary.read_text())
    assert s["hop"]["hops"] >= 6 and s["loop"]["ticks"] == 3000
    assert png.stat().st_size > 10_000
    assert "hop:" in capsys.readouterr().out


def _plan_file(tmp_path, traj: BezierTrajectory) -> tuple:
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"status": "ok", "message": "", "trajectory": traj.to_dict()}))
    scen = tmp_path / "scen.yaml"
    end = traj.evaluate(traj.duration_s).tolist()
    scen.write_text(
        yaml.safe_dump(
            {
                "name": "cli",
                "workspace": [-1, -1, 2, 2],
                "start": [0, 0, 0, 0],
                "goal": [end[0], end[1], 0, 0],
                "obstacles": [[[0.6, 0.3], [0.9, 0.3], [0.9, 0.6], [0.6, 0.6]]],
            }
        )
    )
    return plan, scen


def test_sim_track_summary_and_plot(tmp_path):
    traj = BezierTrajectory.from_states(
        np.array([[0, 0, 0, 0], [0.5, 0, 0.2, 0], [1.0, 0, 0, 0]], float), 2.0
    )
    plan, scen = _plan_file(tmp_path, traj)
    out = {k: tmp_path / f"t.{k}" for k in ("npz", "json", "png")}
    rc = main(
        [
            "sim",
            "track",
            str(plan),
            "--scenario",
            str(scen),
            "--log",
            str(out["npz"]),
            "--summary",
            str(out["json"]),
            "--plot",
            str(out["png"]),
        ]
    )
    s = json.loads(out["json"].read_text())
    assert rc == 0, s
    for key in ("tracking", "contacts", "min_clearance_m", "goal_reached", "loop", "hop"):
        assert key in s
    t = s["tracking"]
    assert {"max_pos_m", "rms_pos_m", "max_vel_mps", "rms_vel_mps"} <= set(t)
    assert s["contacts"]["count"] == 0 and s["goal_reached"]
    assert 0.2 < s["min_centre_distance_m"] < 0.35  # the square is 0.3 m off the line
    assert s["loop"]["realtime_factor"] > 1.0
    assert out["png"].stat().st_size > 20_000


def test_sim_track_rejects_bad_input(tmp_path, capsys):
    plan, scen = _plan_file(
        tmp_path, BezierTrajectory.from_states(np.array([[0, 0, 0, 0], [0.1, 0, 0, 0]], float), 1.0)
    )
    bad = tmp_path / "bad.json"
    bad.write_text(
        json.dumps(
            {
                "status": "ok",
                "trajectory": {
                    "segments": [
                        {"duration": 1.0, "control_points": [[0, 0], ["x", 0], [1, 0], [1, 0]]}
                    ]
                },
            }
        )
    )
    assert main(["sim", "track", str(bad), "--scenario", str(scen)]) == 2
    nopath = tmp_path / "np.json"
    nopath.write_text(json.dumps({"status": "no_path", "trajectory": {"segments": []}}))
    assert main(["sim", "track", str(nopath), "--scenario", str(scen)]) == 2
    assert main(["sim", "hop", "--duration", "1", "--set", "robot.hop.nope=1"]) == 2
    assert "invalid_input" in capsys.readouterr().out


def test_sim_characterize_subset_and_render(tmp_path):
    out = tmp_path / "tube.yaml"
    rc = main(["sim", "characterize", "--out", str(out), "--cases", "hold,line_x"])
    doc = yaml.safe_load(out.read_text())
    assert rc == 0 and doc["contained"]
    assert [c["name"] for c in doc["cases"]] == ["hold", "line_x"]
    assert doc["tube"]["position_m"] <= doc["configured_tube"]["position_m"]
    png = tmp_path / "frame.png"
    assert (
        main(
            [
                "sim",
                "render",
                "--scenario",
                str(CONFIG_DIR / "scenarios" / "demo-forest.yaml"),
                "--out",
                str(png),
            ]
        )
        == 0
    )
    assert png.stat().st_size > 10_000


def test_bench_control_report(tmp_path):
    out = tmp_path / "control.json"
    # normal priority here: a test must not change the scheduling class of the test worker
    assert (
        main(["bench", "control", "--duration", "2", "--rt-priority", "-1", "--out", str(out)]) == 0
    )
    rep = json.loads(out.read_text())
    lp = rep["realtime_udp"]["loop"]
    assert lp["ticks"] > 100 and lp["realtime"]  # structure only: no timing asserted
    for k in ("achieved_rate_hz", "misses", "jitter_p50_us", "jitter_p99_us", "jitter_max_us"):
        assert k in lp
    assert rep["hil"]["loop"]["ticks"] > 100
    assert rep["lockstep"]["realtime_factor"] > 0
    assert set(rep["targets"]) == {
        "rate_hz",
        "rate_min_hz",
        "miss_fraction_max",
        "jitter_p99_us_max",
    }
    assert "empty_loop_floor" in rep["realtime_udp"]
