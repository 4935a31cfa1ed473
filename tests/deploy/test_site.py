"""The site config (hardware mode's workspace, goal, calibration, camera; polyhop.deploy.site) and
the services that read it: strict loading, the robot's and the camera's checks, the planner
without a goal until one arrives, the MPC's box."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from polyhop.config import ConfigError, load_config
from polyhop.deploy.bus import Bus
from polyhop.deploy.messages import Goal, GraphPath, Header, Obstacles, State, encode
from polyhop.deploy.planner_service import PlannerService, PlannerServiceConfig
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext
from polyhop.deploy.site import (
    SiteConfig,
    check_site_for_robot,
    load_site,
    workspace_outside_view,
)
from polyhop.robot import load_robot

#: two boxes in a 3.5 x 2.5 m workspace (the small forest's first and fourth obstacles)
OBSTACLES = [
    np.array([[1.55, 1.05], [1.95, 1.05], [1.95, 1.45], [1.55, 1.45]]),
    np.array([[2.55, 0.2], [2.9, 0.2], [2.9, 0.5], [2.55, 0.5]]),
]


def write_site_files(folder: Path) -> dict[str, str]:
    """A calibration (0.01 m per pixel, camera 3.5 m above the middle of a 640 x 480 view:
    the floor [0, 6.4] x [0, 4.8] m), a short grey video of that size, and site files that use
    them: ``site`` (good, no goal), and one per refusal. Returns name -> path."""
    import cv2

    from polyhop.perception.calibration import Calibration
    from polyhop.tools.record import open_writer

    folder.mkdir(parents=True, exist_ok=True)
    Calibration(
        world_from_pixel=np.diag([0.01, 0.01, 1.0]),
        image_size=(640, 480),
        rms_error_px=0.1,
        max_point_error_px=0.2,
        n_points=4,
        method="manual",
        camera_position_m=np.array([3.2, 2.4, 3.5]),
    ).save(folder / "calib.yaml")
    w = open_writer(folder / "video.mkv", "ffv1", 10.0, (640, 480))
    for _ in range(3):
        w.write(np.full((480, 640, 3), 128, np.uint8))
    w.release()
    cv2.imwrite(str(folder / "small.png"), np.full((240, 320, 3), 128, np.uint8))
    cam = "camera: {type: video, path: video.mkv}\n"
    texts = {
        "site": "workspace: [0.0, 0.0, 3.5, 2.5]\ncalibration: calib.yaml\n" + cam,
        "site_goal": "workspace: [0, 0, 3.5, 2.5]\ngoal: [3.0, 1.25]\ncalibration: calib.yaml\n"
        + cam,
        "site_typo": "workspace: [0, 0, 3.5, 2.5]\ncalibration: calib.yaml\ngaol: [1, 1]\n",
        "site_tiny": "workspace: [0, 0, 0.1, 2.5]\ncalibration: calib.yaml\n" + cam,
        "site_edge_goal": "workspace: [0, 0, 3.5, 2.5]\ngoal: [0.01, 1.0]\n"
        "calibration: calib.yaml\n" + cam,
        "site_no_calib": "workspace: [0, 0, 3.5, 2.5]\ncalibration: none.yaml\n" + cam,
        "site_no_video": "workspace: [0, 0, 3.5, 2.5]\ncalibration: calib.yaml\n"
        "camera: {type: video, path: none.mkv}\n",
        "site_small_frames": "workspace: [0, 0, 3.5, 2.5]\ncalibration: calib.yaml\n"
        "camera: {type: folder, path: .}\n",
        "site_no_device": "workspace: [0, 0, 3.5, 2.5]\ncalibration: calib.yaml\n"
        "camera: {type: device, index: 97}\n",
        "site_fake_camera": "workspace: [0, 0, 3.5, 2.5]\ncalibration: calib.yaml\n"
        "camera: {type: fake}\n",
        "site_out_of_view": "workspace: [0, 0, 7.0, 2.5]\ncalibration: calib.yaml\n" + cam,
    }
    out = {}
    for name, text in texts.items():
        (folder / f"{name}.yaml").write_text(text)
        out[name] = str(folder / f"{name}.yaml")
    return out


def test_the_example_site_loads_and_paths_are_relative_to_it() -> None:
    site = load_site(REPO_ROOT / "configs" / "sites" / "example.yaml")
    assert site.workspace == (0.0, 0.0, 3.5, 2.5) and site.goal is None
    assert site.calibration == REPO_ROOT / "configs" / "sites" / "calib.yaml"
    assert site.camera == {"type": "device", "index": 0}
    check_site_for_robot(site, load_robot())


def test_relative_paths_and_the_goal_state(tmp_path) -> None:
    files = write_site_files(tmp_path)
    site = load_site(files["site_goal"])
    assert site.name == "site_goal"  # the stem when the file names none
    assert site.calibration == tmp_path / "calib.yaml"
    assert site.camera == {"type": "video", "path": str(tmp_path / "video.mkv")}
    assert site.goal_state == (3.0, 1.25, 0.0, 0.0)
    assert SiteConfig(
        workspace=(0, 0, 1, 1), goal=(0.5, 0.5, 0.1, 0), calibration=Path("c")
    ).goal_state == (
        0.5,
        0.5,
        0.1,
        0.0,
    )


@pytest.mark.parametrize(
    "text, words",
    [
        ("calibration: c.yaml\n", "missing required key 'workspace'"),
        ("workspace: [0, 0, 1, 1]\n", "missing required key 'calibration'"),
        ("workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ngaol: [1, 1]\n", "did you mean 'goal'"),
        ("workspace: [0, 0, 1]\ncalibration: c.yaml\n", "expected 4 items"),
        ("workspace: [0, 0, .nan, 1]\ncalibration: c.yaml\n", "workspace[2]: expected a finite"),
        ("workspace: [1, 0, 0, 1]\ncalibration: c.yaml\n", "xmin < xmax"),
        ("workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ngoal: [0.5, 0.5, 1]\n", "got 3 values"),
        ("workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ngoal: [2, 0.5]\n", "outside the workspace"),
        ("workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ngoal: [a, 0.5]\n", "goal[0]"),
        (
            "workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ncamera: {type: video, pth: v.mkv}\n",
            "did you mean 'camera.path'",
        ),
        (
            "workspace: [0, 0, 1, 1]\ncalibration: c.yaml\ncamera: {type: webcam}\n",
            "camera.type",
        ),
        ("workspace: [0, 0, 1, 1]\nworkspace: [0, 0, 2, 2]\ncalibration: c\n", "duplicate key"),
    ],
)
def test_a_bad_site_file_is_an_error_naming_the_key(tmp_path, text, words) -> None:
    p = tmp_path / "site.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_site(p)
    assert words in str(info.value) and str(p) in str(info.value)


def test_a_missing_site_file_is_named(tmp_path) -> None:
    with pytest.raises(ConfigError, match="no such site file"):
        load_site(tmp_path / "none.yaml")


@pytest.mark.parametrize(
    "workspace, goal, words",
    [
        ((0, 0, 0.1, 2.5), None, "twice its tracking tube"),
        ((0, 0, 3.5, 2.5), (0.01, 1.0), "outside the plannable box"),
        ((0, 0, 3.5, 2.5), (1.0, 1.0, 5.0, 0.0), "exceeds the robot's vmax"),
    ],
)
def test_what_the_robot_cannot_use_is_refused(workspace, goal, words) -> None:
    site = SiteConfig(workspace=workspace, goal=goal, calibration=Path("c.yaml"))
    with pytest.raises(ConfigError, match=words):
        check_site_for_robot(site, load_robot())


def test_the_workspace_must_be_in_the_cameras_view(tmp_path) -> None:
    from polyhop.perception.calibration import load_calibration

    write_site_files(tmp_path)
    cal = load_calibration(tmp_path / "calib.yaml")  # the floor [0, 6.4] x [0, 4.8] m
    assert workspace_outside_view((0.0, 0.0, 3.5, 2.5), cal) is None
    assert workspace_outside_view((0.0, 0.0, 6.39, 4.79), cal) is None
    x, y = workspace_outside_view((0.0, 0.0, 7.0, 2.5), cal)
    assert x > 6.4
    assert workspace_outside_view((-1.0, 0.0, 3.0, 2.0), cal)[0] < 0


# ----------------------------------------------------------------------------- the planner


@pytest.fixture
def bus(make_profile):
    b = Bus(make_profile(["planner"]), "planner").open()
    yield b
    b.close()


def _planner(bus, site: str) -> PlannerService:
    cfg = load_config(
        PlannerServiceConfig,
        REPO_ROOT / "configs/services/planner-small.yaml",
        overrides=["state_timeout_s=60", "obstacles_timeout_s=60", "reference_timeout_s=60"],
    )
    svc = PlannerService(
        cfg, ServiceContext(name="planner", bus=bus, site=Path(site), mode="hardware")
    )
    svc.configure()
    return svc


def _feed(svc, t: float) -> None:
    svc.inbox.feed("state", encode(State(t_s=t, reduced=[0.5, 1.25, 0, 0], pos_m=[0.5, 1.25, 0.4])))
    svc.inbox.feed(
        "obstacles",
        encode(Obstacles.from_polygons(OBSTACLES, source="test", header=Header(seq=1, stamp_ns=9))),
    )


def test_a_site_without_a_goal_plans_nothing_until_one_arrives(bus, tmp_path) -> None:
    svc = _planner(bus, write_site_files(tmp_path)["site"])
    assert svc.planner.workspace == (0.0, 0.0, 3.5, 2.5)
    out: list = []
    svc.pub.put = out.append
    _feed(svc, 0.0)
    svc.step(1.0)
    assert out[-1].status == "no_goal" and "polyhop goal" in out[-1].message
    assert out[-1].goal_m.shape == (0,) and svc.counters["plans.ok"] == 0
    svc.inbox.feed("goal", encode(Goal(pos_m=[3.0, 1.25], goal_id=7)))
    svc.step(1.1)
    gp: GraphPath = out[-1]
    assert gp.ok and gp.goal_id == 7, gp.message
    np.testing.assert_allclose(gp.nodes[0, :2], [0.5, 1.25])  # from the measured state
    np.testing.assert_allclose(gp.nodes[-1, :2], [3.0, 1.25])


def test_a_goal_rejected_before_any_goal_keeps_none(bus, tmp_path) -> None:
    svc = _planner(bus, write_site_files(tmp_path)["site"])
    out: list = []
    svc.pub.put = out.append
    _feed(svc, 0.0)
    svc.step(1.0)
    svc.inbox.feed("goal", encode(Goal(pos_m=[1.75, 1.25], goal_id=3)))  # inside a box
    svc.step(1.1)
    assert not out[-1].goal_accepted and "no goal until one is accepted" in out[-1].message
    svc.step(2.0)
    assert out[-1].status == "no_goal"


def test_the_sites_goal_is_the_first_goal(bus, tmp_path) -> None:
    svc = _planner(bus, write_site_files(tmp_path)["site_goal"])
    out: list = []
    svc.pub.put = out.append
    _feed(svc, 0.0)
    svc.step(1.0)
    assert out[-1].ok, out[-1].message
    np.testing.assert_allclose(out[-1].goal_m, [3.0, 1.25, 0.0, 0.0])


def test_scenario_and_site_together_are_refused(bus, tmp_path) -> None:
    files = write_site_files(tmp_path)
    ctx = ServiceContext(
        name="planner", bus=bus, site=Path(files["site"]), scenario=Path(files["site"])
    )
    with pytest.raises(ConfigError, match="not both"):
        ctx.world(load_robot())


def test_the_mpc_keeps_to_the_sites_workspace(tmp_path, make_profile) -> None:
    from polyhop.deploy.mpc_service import MpcService, MpcServiceConfig

    b = Bus(make_profile(["mpc"]), "mpc").open()
    try:
        svc = MpcService(
            MpcServiceConfig(driver="graph"),
            ServiceContext(name="mpc", bus=b, site=Path(write_site_files(tmp_path)["site"])),
        )
        svc.configure()
        e = load_robot().reference_limits().tube_position_m
        np.testing.assert_allclose(svc.envelope.position_box, (e, e, 3.5 - e, 2.5 - e))
    finally:
        b.close()


# ----------------------------------------------------------------------------- graph, launcher


def test_the_graph_says_which_services_read_the_site(tmp_path) -> None:
    import yaml

    from polyhop.deploy.graph import GRAPH_PATH, GraphError, load_graph
    from polyhop.deploy.launcher import Launcher, LaunchOptions

    g = load_graph()
    assert g.services["planner"].scenario == ("sim", "replay")
    assert g.services["planner"].site == g.services["mpc"].site == ("hardware",)
    assert g.services["perception"].site == ("hardware",) and not g.services["perception"].scenario
    assert g.services["sim"].scenario == ("sim", "replay") and not g.services["sim"].site
    site = tmp_path / "site.yaml"
    launcher = Launcher(g, LaunchOptions(mode="hardware", site=site, run_dir=tmp_path / "run"))
    for name in ("perception", "control", "planner", "mpc", "viz"):
        argv = launcher.argv(g.services[name], [])
        assert "--scenario" not in argv
        assert ("--site" in argv) == (name in ("perception", "planner", "mpc")), name
        if "--site" in argv:
            assert argv[argv.index("--site") + 1] == str(site.resolve())
    doc = yaml.safe_load(GRAPH_PATH.read_text())
    doc["services"]["perception"]["site"] = ["sim"]  # not a mode of perception
    bad = tmp_path / "graph.yaml"
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(GraphError, match="site: 'sim' is not a mode of the service"):
        load_graph(bad)
    doc["services"]["perception"]["site"] = "yes"
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(GraphError, match="must be true, false or a list of modes"):
        load_graph(bad)


def test_the_launcher_refuses_a_missing_site_before_touching_the_run_dir(tmp_path) -> None:
    from polyhop.deploy.graph import load_graph
    from polyhop.deploy.launcher import Launcher, LaunchError, LaunchOptions

    run = tmp_path / "run"
    for opts, words in (
        (
            LaunchOptions(mode="hardware", run_dir=run),
            "needs a site config for perception, planner, mpc",
        ),
        (
            LaunchOptions(
                mode="sim", scenario=tmp_path / "sc.yaml", site=tmp_path / "s.yaml", run_dir=run
            ),
            "no service of mode sim reads a site config",
        ),
    ):
        with pytest.raises(LaunchError, match=words):
            Launcher(load_graph(), opts).run()
        assert not run.exists()
