"""``polyhop bench perception``: segmenter speed at 640×480 and frame → obstacles latency.

For each segmenter (``opencv``; ``promptable`` on CPU and, where torch sees one, on CUDA;
``sam2`` only where it is installed and ``POLYHOP_SAM2_CHECKPOINT`` is set) the bench runs the
whole per-frame pipeline — segmentation, marker masking, polygons in the world frame — on
rendered 640×480 sim frames of a 7-obstacle scene and reports frames per second (from the median
frame time), the segment/polygon split and percentiles. The promptable model is prompted with
one click per obstacle (its tracking mode: no opencv proposer in the loop). Finally the
perception *service* runs on a recorded video at 10 fps over a loopback zenoh session and the
bench reports the latency from frame acquisition to the ``obstacles`` message being published,
and to it being received by a subscriber in another session.

Timings on a shared machine vary; the report records the CPU model, thread counts and load.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from polyhop.headless import ensure_headless_gl
from polyhop.machine import machine_info
from polyhop.progress import progress

__all__ = ["bench_perception"]

log = logging.getLogger(__name__)


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs, dtype=float)
    return {
        "p50": float(np.percentile(a, 50)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
    }


def _frames(tmp: Path):
    """Rendered sim frames (a static and a moving recording) with their calibration."""
    ensure_headless_gl()
    import dataclasses

    from polyhop.planning import generators
    from polyhop.planning.scenario import save_scenario
    from polyhop.tools.record import RecordOptions, record_sim

    sc = generators.forest(
        7, seed=4, size_m=2.6, min_gap_m=0.08, clearance_m=0.25, radius_m=(0.13, 0.3)
    )
    sc = dataclasses.replace(
        sc,
        workspace=(0.0, 0.0, 3.0, 3.0),
        obstacles=tuple(p + 0.2 for p in sc.obstacles),
        start=(0.45, 0.45, 0.0, 0.0),
        goal=(2.55, 2.55, 0.0, 0.0),
    )
    save_scenario(sc, tmp / "scenario.yaml")
    rec = tmp / "rec"
    record_sim(
        RecordOptions(
            scenario=tmp / "scenario.yaml",
            out=rec,
            duration_s=3.0,
            fps=10.0,
            moving=3,
            lighting="varying",
        )
    )
    return rec


def _run_segmenter(name: str, seg_cfg, rec: Path, frames: int, prompted: bool) -> dict:
    from polyhop.perception.cameras import VideoCamera, VideoCameraConfig
    from polyhop.perception.config import load_perception_config
    from polyhop.perception.pipeline import Perception
    from polyhop.perception.registry import create
    from polyhop.perception.segmenter import Prompt

    cfg = load_perception_config(rec / "perception.yaml")
    images = []
    with VideoCamera(VideoCameraConfig(path=rec / "video.mkv")) as cam:
        images = [f for f in cam]
    seg = create("segmenter", seg_cfg)
    with Perception(cfg, segmenter=seg) as per:
        prompts = None
        if prompted:
            from polyhop.tools.record import load_ground_truth

            gt = load_ground_truth(rec)[0]["polygons"]
            cal = per.calibration
            assert cal is not None  # the recording's perception.yaml names its calibration
            prompts = []
            for p in gt:
                u, v = cal.world_to_pixel(p).mean(axis=0)
                prompts.append(Prompt(float(u), float(v)))
        per.process(images[0], prompts)  # warm-up (and the prompts)
        per.process(images[1])
        seg_ms, poly_ms, total = [], [], []
        for k in range(frames):
            f = images[(k + 2) % len(images)]
            t0 = time.perf_counter()
            res = per.process(f)
            total.append(1e3 * (time.perf_counter() - t0))
            seg_ms.append(res.timings_ms["segment"])
            poly_ms.append(res.timings_ms["polygons"])
    return {
        "segmenter": name,
        "device": getattr(seg, "device", "cpu"),
        "frames": frames,
        "size": [640, 480],
        "fps": 1e3 / float(np.median(total)),
        "segment_ms": _pct(seg_ms),
        "polygons_ms": _pct(poly_ms),
        "latency_ms": _pct(total),
        "obstacles": len(res.polygons),
    }


def _service_latency(rec: Path) -> dict:
    """The perception service on the recording at 10 fps over loopback zenoh."""
    import socket
    import threading

    from polyhop.deploy.bus import Bus, Inbox, load_profile
    from polyhop.deploy.perception_service import PerceptionService, PerceptionServiceConfig
    from polyhop.deploy.service import Runner, RunnerConfig, ServiceContext

    socks = [socket.socket() for _ in range(2)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    profile = load_profile("local").with_listen(
        {"perception": [f"tcp/127.0.0.1:{ports[0]}"], "bench": [f"tcp/127.0.0.1:{ports[1]}"]}
    )
    received: list[float] = []
    inbox = Inbox("bench")
    sub = Bus(profile, "bench").open()
    sub.subscribe(
        inbox,
        "obstacles",
        "obstacles",
        timeout_s=10.0,
        on_message=lambda msg, ns: received.append((ns - msg.header.stamp_ns) / 1e6),
    )
    bus = Bus(profile, "perception").open()
    try:
        cfg = PerceptionServiceConfig(
            rate_hz=60.0,
            perception_config=str(rec / "perception.yaml"),
            perception_overrides=(
                f"camera={{type: video, path: '{rec / 'video.mkv'}', realtime: true}}",
            ),
            wait_for_subscriber_s=5.0,
        )
        svc = PerceptionService(cfg, ServiceContext(name="perception", bus=bus))
        runner = Runner(svc, RunnerConfig(rate_hz=cfg.rate_hz))
        svc.on_finished = runner.stop
        th = threading.Thread(target=runner.run)
        th.start()
        th.join(timeout=60)
        time.sleep(0.2)
    finally:
        bus.close()
        sub.close()
    rep = svc.report()
    return {
        "frames": rep["frames"],
        "fps_video": 10.0,
        "latency_ms": rep["latency_ms"],  # frame acquired -> obstacles published
        "transport_ms": _pct(received) if received else None,
        "process_ms": rep["process_ms"],
    }


def bench_perception(which: list[str] | None = None, *, frames: int = 60) -> dict:
    """Runs the bench (module docstring) and returns its report."""
    from polyhop.perception.opencv_segmenter import OpenCVSegmenterConfig
    from polyhop.perception.promptable import DEFAULT_WEIGHTS, PromptableSegmenterConfig
    from polyhop.perception.sam2_adapter import Sam2SegmenterConfig, sam2_available

    which = which or ["opencv", "promptable", "sam2"]
    report: dict = {"machine": machine_info(), "segmenters": []}
    with tempfile.TemporaryDirectory() as tmp:
        rec = _frames(Path(tmp))
        for name in progress(which, "bench perception", unit="segmenter"):
            if name == "opencv":
                report["segmenters"].append(
                    _run_segmenter("opencv", OpenCVSegmenterConfig(), rec, frames, False)
                )
            elif name == "promptable":
                if not DEFAULT_WEIGHTS.is_file():
                    report["segmenters"].append(
                        {"segmenter": name, "skipped": f"no weights at {DEFAULT_WEIGHTS}"}
                    )
                    continue
                report["segmenters"].append(
                    _run_segmenter(
                        "promptable",
                        PromptableSegmenterConfig(device="cpu", auto_prompt="none"),
                        rec,
                        frames,
                        True,
                    )
                )
                try:
                    import torch

                    cuda = torch.cuda.is_available()
                except ImportError:
                    cuda = False
                if cuda:
                    report["segmenters"].append(
                        _run_segmenter(
                            "promptable",
                            PromptableSegmenterConfig(device="cuda", auto_prompt="none"),
                            rec,
                            frames,
                            True,
                        )
                    )
            elif name == "sam2":
                ckpt = os.environ.get("POLYHOP_SAM2_CHECKPOINT")
                if not sam2_available() or not ckpt:
                    report["segmenters"].append(
                        {
                            "segmenter": "sam2",
                            "skipped": (
                                "sam2 not installed"
                                if not sam2_available()
                                else "POLYHOP_SAM2_CHECKPOINT not set"
                            ),
                        }
                    )
                    continue
                cfg = Sam2SegmenterConfig(
                    checkpoint=Path(ckpt),
                    mode="image",
                    model_cfg=os.environ.get(
                        "POLYHOP_SAM2_MODEL_CFG", "configs/sam2.1/sam2.1_hiera_s.yaml"
                    ),
                )
                report["segmenters"].append(_run_segmenter("sam2", cfg, rec, frames, True))
            else:
                raise ValueError(f"unknown segmenter {name!r} (opencv, promptable, sam2)")
        report["service"] = _service_latency(rec)
    return report
