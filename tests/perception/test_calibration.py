"""Calibration: ArUco markers on the sim floor, manual points, refusals, files, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from polyhop.cli import main
from polyhop.perception.calibration import (
    Calibration,
    calibrate_markers,
    calibrate_points,
    load_calibration,
)
from polyhop.perception.errors import CalibrationError
from polyhop.perception.markers import (
    Intrinsics,
    MarkerSet,
    PointSet,
    load_marker_file,
    marker_set_from_floor_markers,
)


def _markers(scene, **kw) -> MarkerSet:
    return marker_set_from_floor_markers(scene.markers, scene.dictionary, Intrinsics(fovy_deg=45.0))


def test_markers_calibrate_the_sim_camera(sim_frame) -> None:
    img, scene, K, cam, _ = sim_frame
    cal = calibrate_markers(img, _markers(scene))
    assert cal.method == "aruco" and len(cal.marker_ids) == len(scene.markers) >= 4
    assert cal.rms_error_px < 0.8
    np.testing.assert_allclose(cal.camera_position_m, cam, atol=0.01)
    # the floor mapping agrees with the pinhole camera to a fraction of a pixel
    xy = np.array([[0.3, 0.3], [2.7, 0.4], [1.5, 1.5], [0.2, 2.8]])
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    uv = np.c_[cx + f * (xy[:, 0] - cam[0]) / cam[2], cy - f * (xy[:, 1] - cam[1]) / cam[2]]
    assert np.abs(cal.world_to_pixel(xy) - uv).max() < 0.3
    np.testing.assert_allclose(cal.pixel_to_world(uv), xy, atol=2e-3)


def test_calibration_file_round_trip(tmp_path, sim_frame) -> None:
    img, scene, *_ = sim_frame
    cal = calibrate_markers(img, _markers(scene))
    back = load_calibration(cal.save(tmp_path / "sub" / "calib.yaml"))
    np.testing.assert_allclose(back.world_from_pixel, cal.world_from_pixel)
    np.testing.assert_allclose(back.camera_position_m, cal.camera_position_m)
    assert back.marker_ids == cal.marker_ids and set(back.marker_corners_m) == set(cal.marker_ids)
    with pytest.raises(CalibrationError, match="does not exist"):
        load_calibration(tmp_path / "nope.yaml")
    (tmp_path / "bad.yaml").write_text(
        "world_from_pixel: [[1, 0], [0, 1]]\nimage_size: [640, 480]\n"
    )
    with pytest.raises(CalibrationError, match="invertible 3x3"):
        load_calibration(tmp_path / "bad.yaml")


def test_manual_points_and_their_errors() -> None:
    H = np.array([[0.01, 0.001, -3.0], [0.0005, -0.012, 2.5], [1e-5, 2e-5, 1.0]])
    pix = np.array([[50, 40], [600, 60], [620, 450], [30, 430], [320, 240.0]])
    w = np.c_[pix, np.ones(5)] @ H.T
    world = w[:, :2] / w[:, 2:]
    cal = calibrate_points(PointSet(pix, world), (640, 480))
    assert cal.rms_error_px < 1e-6 and cal.method == "manual" and cal.camera_position_m is None
    np.testing.assert_allclose(cal.pixel_to_world(pix), world, atol=1e-9)
    with pytest.raises(CalibrationError, match="at least 4"):
        calibrate_points(PointSet(pix[:3], world[:3]), (640, 480))
    with pytest.raises(CalibrationError, match="collinear"):
        calibrate_points(PointSet(pix[:4], np.c_[np.arange(4.0), np.arange(4.0)]), (640, 480))
    with pytest.raises(CalibrationError, match=r"points\[1\]\.pixel \(700, 60\) is outside"):
        calibrate_points(
            PointSet(np.array([[50, 40], [700, 60], [620, 450], [30, 430]]), world[:4]), (640, 480)
        )
    noisy = world.copy()
    noisy[4] += 0.3  # one point 30 cm off: the fit cannot explain it
    with pytest.raises(CalibrationError, match=r"reprojection error .* above the threshold 1\.5"):
        calibrate_points(PointSet(pix, noisy), (640, 480))


def test_wrong_marker_positions_are_refused_and_no_markers_is_clear(sim_frame) -> None:
    img, scene, *_ = sim_frame
    ms = _markers(scene)
    moved = dict(ms.corners_m)
    first = sorted(moved)[0]
    moved[first] = moved[first] + np.array([0.1, 0.0])  # a marker 10 cm off its listed place
    with pytest.raises(CalibrationError, match="above the threshold"):
        calibrate_markers(img, MarkerSet(ms.dictionary, moved, ms.intrinsics))
    blank = np.full_like(img, 180)
    with pytest.raises(CalibrationError, match="no markers .* detected: none"):
        calibrate_markers(blank, ms)


def _write_markers(path, scene) -> None:
    from polyhop.sim.markers import FloorMarker

    path.write_text(
        yaml.safe_dump(
            {
                "dictionary": scene.dictionary,
                "markers": [
                    {"id": m.id, "center_m": list(m.center_m), "size_m": m.size_m}
                    for m in scene.markers
                ],
                "camera": {"fovy_deg": 45.0},
            }
        )
    )
    assert isinstance(scene.markers[0], FloorMarker)


def test_calibrate_cli_reports_and_refuses(tmp_path, sim_frame, capsys) -> None:
    import cv2

    img, scene, *_ = sim_frame
    cv2.imwrite(str(tmp_path / "floor.png"), img)
    _write_markers(tmp_path / "m.yaml", scene)
    assert load_marker_file(tmp_path / "m.yaml").intrinsics.fovy_deg == 45.0
    rc = main(
        [
            "calibrate",
            str(tmp_path / "floor.png"),
            "--markers",
            str(tmp_path / "m.yaml"),
            "--out",
            str(tmp_path / "calib.yaml"),
        ]
    )
    out = capsys.readouterr().out
    assert rc == 0 and "reprojection error" in out and "px RMS" in out
    assert isinstance(load_calibration(tmp_path / "calib.yaml"), Calibration)
    rc = main(
        [
            "calibrate",
            str(tmp_path / "floor.png"),
            "--markers",
            str(tmp_path / "m.yaml"),
            "--out",
            str(tmp_path / "strict.yaml"),
            "--max-error-px",
            "0.01",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "refused" in err and "above the threshold 0.01" in err
    assert not (tmp_path / "strict.yaml").exists()
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full_like(img, 200))
    rc = main(
        [
            "calibrate",
            str(blank),
            "--markers",
            str(tmp_path / "m.yaml"),
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    assert rc == 1 and "no markers" in capsys.readouterr().err
    rc = main(
        [
            "calibrate",
            str(tmp_path / "missing.png"),
            "--markers",
            str(tmp_path / "m.yaml"),
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    assert rc == 2 and "missing.png" in capsys.readouterr().err
    (tmp_path / "bad.yaml").write_text("markers:\n  - {id: 0, centre_m: [0, 0], size_m: 0.2}\n")
    rc = main(
        [
            "calibrate",
            str(tmp_path / "floor.png"),
            "--markers",
            str(tmp_path / "bad.yaml"),
            "--out",
            str(tmp_path / "c.yaml"),
        ]
    )
    assert rc == 2 and "unknown key 'centre_m'" in capsys.readouterr().err


def test_marker_layout_and_mjcf_insertion() -> None:
    from polyhop.sim.markers import add_markers, marker_corners_m, marker_layout, markers_for_camera

    ms = markers_for_camera((0.0, 0.0, 3.0, 3.0), 45.0, 4 / 3)
    assert len(ms) == 6 and all(m.center_m[0] < 0 or m.center_m[0] > 3 for m in ms)  # margins
    c = marker_corners_m(ms[0])
    np.testing.assert_allclose(c[1] - c[0], [ms[0].size_m, 0.0])  # TL → TR along +x
    inside = marker_layout((0, 0, 4, 4), (0, 0, 4, 4))  # no margin: the workspace corners
    assert len(inside) == 4
    xml, assets = add_markers("<mujoco><asset></asset><worldbody></worldbody></mujoco>", ms[:2])
    assert set(assets) == {"aruco_0.png", "aruco_1.png"} and 'contype="0"' in xml
    with pytest.raises(ValueError, match="needs an MJCF document"):
        add_markers("<mujoco/>", ms)
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        add_markers("<mujoco><asset></asset><worldbody></worldbody></mujoco>", ms, "4X4")


def test_live_sim_scene_carries_markers_and_calibrates() -> None:
    """The running sim (HopperSim) has the floor markers, so its camera calibrates like a real one."""
    import cv2

    from polyhop.perception.calibration import calibrate_markers
    from polyhop.perception.markers import MarkerSet
    from polyhop.planning import generators
    from polyhop.robot import load_robot
    from polyhop.sim.markers import DEFAULT_DICTIONARY, marker_corners_m
    from polyhop.sim.simulator import HopperSim

    scen = generators.forest(4, seed=3, size_m=3.0, radius_m=(0.1, 0.2), clearance_m=0.5)
    sim = HopperSim(load_robot(), scen)
    rgb = sim.render()
    markers = MarkerSet(DEFAULT_DICTIONARY, {m.id: marker_corners_m(m) for m in sim.markers})
    cal = calibrate_markers(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), markers, min_markers=4)
    assert cal.rms_error_px < 1.0
    # the sim camera looks straight down at the workspace centre: the image centre maps there
    h, w = rgb.shape[:2]
    centre = cal.pixel_to_world(np.array([[(w - 1) / 2.0, (h - 1) / 2.0]]))[0]
    np.testing.assert_allclose(centre, [1.5, 1.5], atol=0.02)
    geoms = [sim.model.geom(i).name for i in range(sim.model.ngeom)]
    assert sum(n.startswith("aruco") for n in geoms) == len(sim.markers) >= 4
