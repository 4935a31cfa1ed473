"""``polyhop calibrate SOURCE --markers M.yaml --out calib.yaml``: pixel → floor homography.

SOURCE is an image, a video (its first frame with markers), a folder of images or a camera
device index. The markers file gives the ArUco markers' floor positions (and optionally the
camera intrinsics, which add the camera position to the calibration); ``--points P.yaml``
calibrates from four or more manual pixel ↔ floor correspondences instead.

Prints the RMS and worst reprojection error; refuses (nothing written) a calibration whose RMS
error is above ``--max-error-px``, a frame with no known marker, or a degenerate point set.

Exit status: 0 the calibration was written; 1 refused, nothing written (RMS error above
``--max-error-px``, no known marker in the frames looked at, no frame could be read, a
degenerate point set); 2 a missing or unreadable SOURCE, marker or points file,
``--max-error-px`` not above 0, an ``--out`` that cannot be written (checked before the
frames are read), or bad arguments.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

log = logging.getLogger(__name__)

__all__ = ["register", "run"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "calibrate",
        help="floor calibration from ArUco markers or manual points",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("source", help="image, video, folder of images or camera index")
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--markers", type=Path, metavar="M.yaml", help="ArUco marker floor positions")
    g.add_argument(
        "--points",
        type=Path,
        metavar="P.yaml",
        help="manual correspondences {pixel: [u, v], world: [x, y]} (>= 4)",
    )
    p.add_argument("--out", type=Path, required=True, metavar="calib.yaml")
    p.add_argument(
        "--max-error-px",
        type=float,
        default=None,
        metavar="PX",
        help="refuse above this RMS reprojection error (default 1.5)",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=30,
        metavar="N",
        help="look at up to N frames of a video or device for the markers (default 30)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from polyhop.commands.common import output_problem
    from polyhop.perception.calibration import (
        DEFAULT_MAX_ERROR_PX,
        calibrate_markers,
        calibrate_points,
    )
    from polyhop.perception.cameras import camera_for_source
    from polyhop.perception.errors import CalibrationError, CameraError
    from polyhop.perception.markers import MarkerSet, load_marker_file, load_points_file

    limit = DEFAULT_MAX_ERROR_PX if args.max_error_px is None else args.max_error_px
    if not limit > 0:
        print(f"polyhop calibrate: error: --max-error-px must be > 0, got {limit}", file=sys.stderr)
        return 2
    why = output_problem(args.out, "--out")
    if why:
        print(f"polyhop calibrate: error: {why}", file=sys.stderr)
        return 2
    try:
        spec = load_marker_file(args.markers) if args.markers else load_points_file(args.points)
        cam = camera_for_source(args.source)
        cam.open()
    except (CalibrationError, CameraError) as e:
        print(f"polyhop calibrate: error: {e}", file=sys.stderr)
        return 2
    calib = None
    last: Exception | None = None
    try:
        for _ in range(max(args.frames, 1)):
            frame = cam.read()
            if frame is None:
                if cam.finished:
                    break
                continue
            try:
                if isinstance(spec, MarkerSet):  # --markers
                    calib = calibrate_markers(frame.image, spec, max_error_px=limit)
                else:
                    calib = calibrate_points(spec, frame.size, max_error_px=limit)
                break
            except CalibrationError as e:
                last = e
                if args.points or "no markers" not in str(e):
                    break
    except CameraError as e:
        print(f"polyhop calibrate: error: {e}", file=sys.stderr)
        return 2
    finally:
        cam.close()
    if calib is None:
        refusal = last or CalibrationError(f"no frame could be read from {args.source!r}")
        print(f"polyhop calibrate: refused: {refusal}", file=sys.stderr)
        return 1
    try:
        calib.save(args.out)
    except OSError as e:
        print(
            f"polyhop calibrate: error: --out {args.out}: cannot write: {e.strerror or e}",
            file=sys.stderr,
        )
        return 2
    pos = calib.camera_position_m
    where = "" if pos is None else (f"; camera at ({pos[0]:.3f}, {pos[1]:.3f}, {pos[2]:.3f}) m")
    print(
        f"calibration ok: {calib.n_points} points ({calib.method}"
        f"{', markers ' + str(list(calib.marker_ids)) if calib.marker_ids else ''}), "
        f"reprojection error {calib.rms_error_px:.3f} px RMS, worst {calib.max_point_error_px:.3f}"
        f" px (threshold {limit:g} px){where}"
    )
    print(f"wrote {args.out}")
    return 0
