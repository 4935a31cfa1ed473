"""Recordings of sim scenes: video, calibration and per-frame ground truth (``polyhop record``).

A recording folder holds:

* ``video.mkv`` — the overhead camera (FFV1, lossless; ``--codec mjpg|mp4v`` for .avi/.mp4);
* ``frames.jsonl`` — one line per frame: ``{"index", "t_s", "polygons"}``, the ground-truth
  obstacle footprints (m, world frame) at that frame;
* ``markers.yaml`` — the floor markers of the scene (a marker file for ``polyhop calibrate``);
* ``calib.yaml`` — the calibration, computed from the first frame exactly as for a real camera;
* ``perception.yaml`` — a perception config for this recording (calibration, the prisms'
  height as ``obstacle_min_height_m``), which ``polyhop replay`` picks up next to the video;
* ``recording.json`` — what was recorded and how.

Motion and lighting: ``moving`` obstacles circle around their home position (radius at most
0.4 × their clearance to the nearest other obstacle, so nothing ever touches) while turning
slowly; ``lighting="varying"`` swings the lights' intensity and the shadow light over the run.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from polyhop.perception.errors import CameraError, PerceptionError
from polyhop.progress import progress

__all__ = ["RecordOptions", "record_sim", "CODECS", "open_writer", "load_ground_truth"]

log = logging.getLogger(__name__)

CODECS = {"ffv1": ("FFV1", ".mkv"), "mjpg": ("MJPG", ".avi"), "mp4v": ("mp4v", ".mp4")}
"""Codec name → (fourcc, file suffix). OpenCV 5.1 here has no H.264 encoder."""


def open_writer(path: Path, codec: str, fps: float, size: tuple[int, int]):
    """An open ``cv2.VideoWriter``.

    Raises:
        CameraError: Unknown codec, or the writer did not open (OpenCV fails silently).
    """
    import cv2

    if codec not in CODECS:
        raise CameraError(f"unknown codec {codec!r} (choose {', '.join(CODECS)})")
    fourcc, _ = CODECS[codec]
    w = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*fourcc), float(fps), size)
    if not w.isOpened():
        raise CameraError(
            f"cannot write {str(path)!r} with codec {codec} ({fourcc}): this "
            f"OpenCV build has no such encoder"
        )
    return w


@dataclass(frozen=True, kw_only=True)
class RecordOptions:
    """What ``polyhop record`` records."""

    scenario: Path  # scenario file (workspace and obstacles)
    out: Path  # recording folder
    duration_s: float = 5.0  # length of the recording, s
    fps: float = 10.0  # frames per second
    moving: int = 0  # obstacles that move (the first N in scenario order)
    lighting: str = "fixed"  # fixed | varying
    codec: str = "ffv1"  # ffv1 | mjpg | mp4v
    seed: int = 0  # motion phases
    robot: Path | None = None  # robot config (camera size, obstacle height)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s!r}")
        if not (math.isfinite(self.fps) and 0 < self.fps <= 120):
            raise ValueError(f"fps must be in (0, 120], got {self.fps!r}")
        if self.lighting not in ("fixed", "varying"):
            raise ValueError(f"lighting must be 'fixed' or 'varying', got {self.lighting!r}")
        if self.codec not in CODECS:
            raise ValueError(f"codec must be one of {', '.join(CODECS)}, got {self.codec!r}")
        if self.moving < 0:
            raise ValueError(f"moving must be >= 0, got {self.moving!r}")


def _clearances(polys: list[np.ndarray]) -> np.ndarray:
    from polyhop.perception.geometry import point_polygon_distance

    n = len(polys)
    out = np.full(n, np.inf)
    for i in range(n):
        for j in range(n):
            if i != j:
                d = min(
                    point_polygon_distance(polys[i], polys[j]).min(),
                    point_polygon_distance(polys[j], polys[i]).min(),
                )
                out[i] = min(out[i], d)
    return out


def record_sim(opts: RecordOptions) -> dict:
    """Renders the recording (module docstring).

    Returns:
        The ``recording.json`` content.

    Raises:
        ScenarioError: Bad scenario. CameraError: The video cannot be written.
        CalibrationError: The first frame cannot be calibrated (markers not visible).
    """
    import yaml

    from polyhop.perception.calibration import calibrate_markers
    from polyhop.perception.markers import Intrinsics, marker_set_from_floor_markers
    from polyhop.perception.scene import SceneRenderer, sim_scene
    from polyhop.planning.scenario import load_scenario
    from polyhop.robot import load_robot

    scenario = load_scenario(opts.scenario)
    robot = load_robot(opts.robot)
    scene = sim_scene(scenario, robot)
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    _, suffix = CODECS[opts.codec]
    video = out / f"video{suffix}"
    size = (scene.width_px, scene.height_px)
    writer = open_writer(video, opts.codec, opts.fps, size)
    n_frames = max(int(round(opts.duration_s * opts.fps)), 1)
    rng = np.random.default_rng(opts.seed)
    polys = [np.asarray(p) for p in scenario.obstacles]
    moving = list(range(min(opts.moving, len(polys))))
    clear = _clearances(polys) if polys else np.zeros(0)
    radius = {
        i: float(min(0.15, 0.4 * clear[i])) if np.isfinite(clear[i]) else 0.15 for i in moving
    }
    phase = {i: float(rng.uniform(0, 2 * math.pi)) for i in moving}
    markers = marker_set_from_floor_markers(
        scene.markers, scene.dictionary, Intrinsics(fovy_deg=robot.sim.camera_fovy_deg)
    )
    t0 = time.perf_counter()
    calib = None
    with SceneRenderer(scene) as r, (out / "frames.jsonl").open("w") as fj:
        for k in progress(range(n_frames), "recording", unit="frame"):
            t = k / opts.fps
            for i in moving:
                # a circle of `radius` in `duration` (at most two turns), yaw swinging ±0.35 rad
                w = 2 * math.pi * min(2.0, max(1.0, opts.duration_s / 4.0)) / opts.duration_s
                home = r.home_xy(i)
                a = phase[i] + w * t
                xy = (
                    home
                    + radius[i] * np.array([math.cos(a), math.sin(a)])
                    - radius[i] * np.array([math.cos(phase[i]), math.sin(phase[i])])
                )
                r.set_obstacle_pose(i, xy, 0.35 * math.sin(w * t))
            if opts.lighting == "varying":
                g = 0.8 + 0.25 * (
                    0.5 + 0.5 * math.sin(2 * math.pi * t / max(opts.duration_s, 1e-3))
                )
                r.set_lighting(
                    gain=g,
                    shadow_diffuse=0.1
                    + 0.25 * (0.5 + 0.5 * math.cos(2 * math.pi * t / max(opts.duration_s, 1e-3))),
                )
            bgr = np.ascontiguousarray(r.render()[:, :, ::-1])
            if calib is None:
                calib = calibrate_markers(bgr, markers)
            writer.write(bgr)
            fj.write(
                json.dumps(
                    {
                        "index": k,
                        "t_s": round(t, 9),
                        "polygons": [np.round(p, 6).tolist() for p in r.polygons()],
                    }
                )
                + "\n"
            )
    writer.release()
    if not video.is_file() or video.stat().st_size == 0:
        raise CameraError(f"the video writer produced no file at {str(video)!r}")
    assert calib is not None  # calibrated on the first frame (the video has one)
    calib.save(out / "calib.yaml")
    (out / "markers.yaml").write_text(
        "# floor markers of the recorded sim scene (polyhop calibrate --markers)\n"
        + yaml.safe_dump(markers.to_dict(), sort_keys=False, default_flow_style=None)
    )
    (out / "perception.yaml").write_text(
        "# perception settings for this recording (polyhop replay picks this file up)\n"
        + yaml.safe_dump(
            {
                "calibration": "calib.yaml",
                "geometry": {"obstacle_min_height_m": float(robot.sim.obstacle_height_m)},
            },
            sort_keys=False,
        )
    )
    info = {
        "scenario": str(opts.scenario),
        "video": video.name,
        "codec": opts.codec,
        "fps": opts.fps,
        "frames": n_frames,
        "duration_s": opts.duration_s,
        "size": list(size),
        "moving": moving,
        "lighting": opts.lighting,
        "seed": opts.seed,
        "obstacle_height_m": float(robot.sim.obstacle_height_m),
        "calibration_rms_px": calib.rms_error_px,
        "render_s": time.perf_counter() - t0,
    }
    (out / "recording.json").write_text(json.dumps(info, indent=1) + "\n")
    return info


def load_ground_truth(folder: str | Path) -> list[dict]:
    """The ``frames.jsonl`` of a recording as a list of ``{"index", "t_s", "polygons"}`` with
    polygons as ``(k, 2)`` arrays (m, world).

    Raises:
        PerceptionError: Missing or malformed file.
    """
    p = Path(folder) / "frames.jsonl"
    try:
        rows = [json.loads(line) for line in p.read_text().splitlines() if line.strip()]
    except (OSError, ValueError) as e:
        raise PerceptionError(f"cannot read ground truth {str(p)!r}: {e}") from None
    for r in rows:
        r["polygons"] = [np.asarray(q, dtype=float) for q in r["polygons"]]
    return rows
