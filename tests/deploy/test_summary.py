"""summary.json: clearance from ground truth, obstacle log replay, metrics collection."""

from __future__ import annotations

import json

import numpy as np
import pytest

from polyhop.deploy.summary import load_obstacle_log, min_clearance_m, summarize

SQ = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]


def test_obstacle_log_snapshots_and_single_changes(tmp_path) -> None:
    p = tmp_path / "obstacles.jsonl"
    p.write_text(
        json.dumps({"t_s": 0.0, "event": "initial", "polygons": [SQ, SQ]})
        + "\n"
        + json.dumps(
            {"t_s": 2.0, "event": "jitter", "index": 1, "polygon": (np.array(SQ) + 5).tolist()}
        )
        + "\n"
    )
    log = load_obstacle_log(p)
    assert [t for t, _ in log] == [0.0, 2.0]
    np.testing.assert_array_equal(log[1][1][0], SQ)
    np.testing.assert_array_equal(log[1][1][1], np.array(SQ) + 5)


def test_min_clearance_follows_obstacle_moves() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0])
    torso = np.array([[2.0, 0.5, 0.4]] * 4)
    foot = torso - [0.0, 0.0, 0.36]
    obstacles = [
        (0.0, [np.array(SQ)]),  # 1 m from the torso
        (2.5, [np.array(SQ) + [0.6, 0.0]]),
    ]  # 0.4 m from it from t = 2.5
    c = min_clearance_m({"t": t, "torso_pos": torso, "foot_pos": foot}, obstacles, 0.05, 0.02)
    assert c == pytest.approx(0.4 - 0.05)
    assert min_clearance_m(
        {"t": t, "torso_pos": torso}, obstacles[:1], 0.05, 0.02
    ) == pytest.approx(0.95)
    inside = {"t": t[:1], "torso_pos": np.array([[0.5, 0.5, 0.4]])}
    assert min_clearance_m(inside, obstacles[:1], 0.05, 0.02) == pytest.approx(-0.55)


def test_summarize_reads_what_the_services_left(tmp_path) -> None:
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "sim.json").write_text(
        json.dumps(
            {
                "exit_code": 0,
                "target_hz": 1000,
                "achieved_hz_median": 900,
                "contacts": 0,
                "contact_steps": 0,
                "goal_reached": True,
                "time_to_goal_s": 7.5,
                "metrics": {"goal_x": 3.0, "goal_y": 1.0},
                "cpu_percent_mean": 20,
            }
        )
    )
    (tmp_path / "metrics" / "control.json").write_text(
        json.dumps(
            {
                "exit_code": 0,
                "latency_ms": {"p50": 10.0, "p99": 30.0},
                "latency_samples_ms": [10.0, 30.0],
                "tracking_error_m": {"p50": 0.01},
            }
        )
    )
    np.savez(
        tmp_path / "robot.npz",
        t=np.arange(3) * 0.005,
        torso_pos=np.array([[2.0, 0.5, 0.4]] * 3),
        foot_pos=np.array([[2.0, 0.5, 0]] * 3),
    )
    (tmp_path / "obstacles.jsonl").write_text(json.dumps({"t_s": 0.0, "polygons": [SQ]}) + "\n")
    s = summarize(tmp_path, restarts={"sim": 0})
    assert s["goal_reached"] and s["time_to_goal_s"] == 7.5 and s["goal"] == [3.0, 1.0]
    assert s["contacts"] == 0 and s["min_clearance_m"] == pytest.approx(0.95)
    assert s["latency_obstacle_to_reference_ms"]["p99"] == 30.0
    assert s["latency_obstacle_to_reference_ms"]["n"] == 2
    assert s["rates_hz"]["sim"]["achieved_median"] == 900
    assert json.loads((tmp_path / "summary.json").read_text()) == s


def test_tracking_error_against_the_tube_from_controls_record(tmp_path) -> None:
    from polyhop.deploy.summary import tracking_summary

    n = 1000
    t = np.arange(n) * 1e-3
    ref = np.c_[0.3 * t, np.zeros(n)]
    torso = np.c_[ref + [0.01, 0.0], np.full(n, 0.4)]
    torso[500] = [ref[500, 0] + 0.05, 0.05, 0.4]  # one tick 5 cm off on both axes
    status = np.zeros(n, dtype=np.int8)
    status[900] = 1  # a tick without a state: not counted
    torso[900] = np.nan
    np.savez(tmp_path / "control.npz", t=t, torso_pos=torso, ref_pos=ref, status=status)
    s = tracking_summary(tmp_path, {}, 0.07)
    assert s["source"] == "control.npz" and s["samples"] == n - 1
    assert s["p50_m"] == pytest.approx(0.01)
    assert s["max_m"] == pytest.approx(np.hypot(0.05, 0.05))  # > 0.07 ...
    assert s["axis_max_m"] == pytest.approx(0.05) and s["within_tube"]  # ... inside the box
    assert not tracking_summary(tmp_path, {}, 0.04)["within_tube"]
    # without control's record: control's own figures
    s = tracking_summary(tmp_path / "none", {"tracking_error_m": {"p99": 0.02, "max": 0.03}}, 0.07)
    assert s["source"] == "metrics" and s["max_m"] == 0.03 and s["within_tube"]
    assert tracking_summary(tmp_path / "none", {}, 0.07)["source"] is None


def test_run_png_draws_what_the_run_left(tmp_path) -> None:
    """run.png from the run directory alone: obstacles, the planner's paths.jsonl, control's
    reference and the robot's trail; the picture's pixels change where each is drawn."""
    import matplotlib.image

    from polyhop.deploy.summary import plot_run
    from polyhop.planning.generators import forest

    assert plot_run(tmp_path) is None  # nothing to draw yet
    sc = forest(5, seed=1, size_m=3.0)
    (tmp_path / "obstacles.jsonl").write_text(
        json.dumps({"t_s": 0.0, "polygons": [p.tolist() for p in sc.obstacles]}) + "\n"
    )
    line = np.linspace(sc.start[:2], sc.goal[:2], 4)  # a straight cubic from start to goal
    (tmp_path / "paths.jsonl").write_text(
        json.dumps(
            {"plan_id": 1, "t0_s": 0.0, "durations_s": [5.0], "control_points_m": [line.tolist()]}
        )
        + "\n"
    )
    t = np.linspace(0.0, 1.0, 50)[:, None]
    xy = sc.start[:2] + t * (np.asarray(sc.goal[:2]) - sc.start[:2])
    np.savez(tmp_path / "robot.npz", t=t[:, 0], torso_pos=np.c_[xy, np.full(50, 0.4)])
    np.savez(tmp_path / "control.npz", ref_pos=xy, torso_pos=np.c_[xy, np.full(50, 0.4)])
    out = plot_run(tmp_path, sc)
    assert out == tmp_path / "run.png" and out.is_file()
    img = matplotlib.image.imread(out)
    assert img.shape[0] > 300 and img[..., :3].std() > 0.05  # a drawing, not a blank canvas
