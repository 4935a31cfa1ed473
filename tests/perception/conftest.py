"""Shared fixtures of the perception tests: rendered sim scenes and recordings (made once)."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (before mujoco is imported)

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def bench_scenario(seed: int = 4, n: int = 7):
    """A 3 x 3 m forest whose obstacles (r 0.13–0.3 m, 0.3 m tall) stay 0.2 m inside the
    workspace, so the camera sees their tops whole."""
    from polyhop.planning import generators

    sc = generators.forest(
        n, seed=seed, size_m=2.6, min_gap_m=0.08, clearance_m=0.25, radius_m=(0.13, 0.3)
    )
    return dataclasses.replace(
        sc,
        name=f"perception-bench-s{seed}",
        workspace=(0.0, 0.0, 3.0, 3.0),
        obstacles=tuple(p + 0.2 for p in sc.obstacles),
        start=(0.45, 0.45, 0.0, 0.0),
        goal=(2.55, 2.55, 0.0, 0.0),
    )


@pytest.fixture(scope="session")
def scenario_file(tmp_path_factory) -> Path:
    from polyhop.planning.scenario import save_scenario

    p = tmp_path_factory.mktemp("scn") / "bench.yaml"
    save_scenario(bench_scenario(), p)
    return p


@pytest.fixture(scope="session")
def sim_frame():
    """``(bgr image, scene, renderer intrinsics K, camera position)`` of the sim scene."""
    from polyhop.perception.scene import SceneRenderer, sim_scene

    scene = sim_scene(bench_scenario())
    with SceneRenderer(scene) as r:
        img = np.ascontiguousarray(r.render()[:, :, ::-1])
        return img, scene, r.camera_matrix(), r.camera_position_m(), r.polygons()


def _record(out: Path, scenario: Path, **kw) -> Path:
    from polyhop.tools.record import RecordOptions, record_sim

    record_sim(RecordOptions(scenario=scenario, out=out, **kw))
    return out


@pytest.fixture(scope="session")
def recording_static(tmp_path_factory, scenario_file) -> Path:
    return _record(
        tmp_path_factory.mktemp("rec") / "static", scenario_file, duration_s=1.0, fps=10.0
    )


@pytest.fixture(scope="session")
def recording_moving(tmp_path_factory, scenario_file) -> Path:
    """Three moving obstacles and varying lighting (intensity and the shadow light)."""
    return _record(
        tmp_path_factory.mktemp("rec") / "moving",
        scenario_file,
        duration_s=3.0,
        fps=10.0,
        moving=3,
        lighting="varying",
        seed=1,
    )


@pytest.fixture
def make_profile():
    """``make_profile(["a", "b"])``: the local zenoh profile listening on free loopback ports."""
    import socket

    from polyhop.deploy.bus import load_profile

    def make(processes: list[str]):
        socks = []
        try:
            for _ in processes:
                s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
                s.bind(("127.0.0.1", 0))
                socks.append(s)
            ports = [s.getsockname()[1] for s in socks]
        finally:
            for s in socks:
                s.close()
        return load_profile("local").with_listen(
            {p: [f"tcp/127.0.0.1:{port}"] for p, port in zip(processes, ports)}
        )

    return make
