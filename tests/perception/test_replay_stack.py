"""Replay drives the planner end to end: ``polyhop replay`` (its own process) publishes the
recording's obstacles over zenoh; the planner service plans around them."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import time

import numpy as np
import pytest

from polyhop.config import load_config
from polyhop.deploy.bus import Bus
from polyhop.deploy.messages import State, encode
from polyhop.deploy.planner_service import PlannerService, PlannerServiceConfig
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext
from polyhop.planning.scenario import load_scenario
from polyhop.tools.perception_metrics import match_obstacles

SCENARIO = REPO_ROOT / "configs" / "scenarios" / "forest-small.yaml"


@pytest.fixture(scope="module")
def small_recording(tmp_path_factory):
    from polyhop.tools.record import RecordOptions, record_sim

    out = tmp_path_factory.mktemp("small") / "rec"
    record_sim(RecordOptions(scenario=SCENARIO, out=out, duration_s=1.0, fps=10.0))
    return out


def test_replay_feeds_the_planner_service(small_recording, tmp_path, make_profile) -> None:
    profile = make_profile(["planner", "perception"])
    path = profile.save(tmp_path / "profile.json5")
    bus = Bus(profile, "planner").open()
    try:
        cfg = load_config(PlannerServiceConfig, REPO_ROOT / "configs/services/planner-small.yaml")
        # the replay process ends (interpreter shutdown included) before the planner steps: on a
        # loaded machine that can pass the 2 s obstacle timeout, which this test does not test
        cfg = dataclasses.replace(cfg, obstacles_timeout_s=60.0)
        planner = PlannerService(cfg, ServiceContext(name="planner", bus=bus, scenario=SCENARIO))
        planner.configure()
        out: list = []
        planner.pub.put = out.append
        proc = subprocess.run(
            [
                sys.executable,
                "-m",
                "polyhop.cli",
                "replay",
                str(small_recording / "video.mkv"),
                "--calib",
                str(small_recording / "calib.yaml"),
                "--fast",
                "--zenoh",
                str(path),
                "--wait-subscriber",
                "10",
                "--run-dir",
                str(tmp_path / "run"),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert "published 10 obstacle sets" in proc.stdout
        deadline = time.monotonic() + 5.0
        while planner.inbox.get("obstacles", mark=False).count < 10 and time.monotonic() < deadline:
            time.sleep(0.05)
        got = planner.inbox.get("obstacles", mark=False)
        assert got.count == 10 and got.msg.source == "perception"
        truth = load_scenario(SCENARIO).obstacles
        rep = match_obstacles(got.msg.polygons, list(truth))
        assert rep.missed == 0 and not rep.false_positives and rep.iou.min() > 0.85
        planner.inbox.feed(
            "state", encode(State(t_s=0.0, reduced=[0.5, 1.25, 0.0, 0.0], pos_m=[0.5, 1.25, 0.4]))
        )
        planner.step(time.monotonic())
        gp = out[-1]
        assert gp.ok, gp.message
        assert 0 <= gp.obstacles_seq <= got.msg.header.seq  # planned on perception's obstacles
        np.testing.assert_allclose(gp.nodes[-1, :2], [3.0, 1.25])
        assert (tmp_path / "run" / "metrics" / "perception.json").is_file()
    finally:
        bus.close()
