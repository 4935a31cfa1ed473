"""Pixel ↔ floor-plane calibration: a homography from ArUco markers or manual points.

:class:`Calibration` maps undistorted pixels ``(u, v)`` to world floor coordinates ``(x, y)``
(metres, z = 0) by a 3×3 homography, and back. With camera intrinsics it also knows the camera
centre in the world (from ``cv2.solvePnP`` on the same points), which the height-aware
footprint of :mod:`polyhop.perception.footprint` needs.

:func:`calibrate_markers` detects the markers of a :class:`~polyhop.perception.markers.MarkerSet`
in an image (all four corners of each); :func:`calibrate_points` uses manual correspondences.
Both fit the homography by least squares (DLT, then Levenberg–Marquardt on the reprojection
error), report the RMS and largest reprojection error in pixels and refuse (raise
:class:`CalibrationError`) when the RMS exceeds ``max_error_px`` or the points are too few or
degenerate. The calibration file (``calib.yaml``) written by :meth:`Calibration.save` is read
back by :func:`load_calibration`.
"""

from __future__ import annotations

import datetime
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from polyhop.perception.errors import CalibrationError
from polyhop.perception.markers import Intrinsics, MarkerSet, PointSet, detect_markers

__all__ = [
    "Calibration",
    "calibrate_markers",
    "calibrate_points",
    "load_calibration",
    "DEFAULT_MAX_ERROR_PX",
]

DEFAULT_MAX_ERROR_PX = 1.5
"""Largest accepted RMS reprojection error, pixels."""

FILE_VERSION = 1


def _h(points: np.ndarray) -> np.ndarray:
    return np.c_[points, np.ones(len(points))]


def _apply(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    p = _h(np.asarray(points, dtype=float).reshape(-1, 2)) @ H.T
    return p[:, :2] / p[:, 2:3]


@dataclass(frozen=True, eq=False)
class Calibration:
    """A floor-plane calibration.

    Attributes:
        world_from_pixel: ``(3, 3)`` float64 homography: undistorted pixel ``(u, v, 1)`` →
            world floor ``(x, y, 1)`` (metres) up to scale.
        image_size: ``(width, height)`` of the images it applies to, pixels.
        rms_error_px: RMS reprojection error of the calibration points, pixels.
        max_point_error_px: Largest single-point reprojection error, pixels.
        n_points: Number of correspondences used.
        method: ``"aruco"`` or ``"manual"``.
        camera_matrix: ``(3, 3)`` K or ``None``.
        distortion: Distortion coefficients (``()``: none).
        camera_position_m: ``(3,)`` camera centre, m, world frame (``None`` without K).
        marker_ids: Markers used (ArUco).
        marker_corners_m: id → ``(4, 2)`` black-square corners of the markers used, m, world
            (perception masks the markers out so that they are not taken for obstacles).
        created: ISO time of the calibration.
    """

    world_from_pixel: np.ndarray
    image_size: tuple[int, int]
    rms_error_px: float
    max_point_error_px: float
    n_points: int
    method: str
    camera_matrix: np.ndarray | None = None
    distortion: tuple[float, ...] = ()
    camera_position_m: np.ndarray | None = None
    marker_ids: tuple[int, ...] = ()
    marker_corners_m: dict[int, np.ndarray] = field(default_factory=dict)
    created: str = field(
        default_factory=lambda: datetime.datetime.now(datetime.timezone.utc).isoformat(
            timespec="seconds"
        )
    )

    @property
    def pixel_from_world(self) -> np.ndarray:
        """``(3, 3)`` inverse homography: world floor → undistorted pixel."""
        return np.linalg.inv(self.world_from_pixel)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Pixels with lens distortion removed (identity without distortion coefficients).

        Args:
            uv: ``(N, 2)`` float pixel ``(u, v)`` as seen in the image.
        """
        uv = np.asarray(uv, dtype=float).reshape(-1, 2)
        if not self.distortion or self.camera_matrix is None:
            return uv
        import cv2

        k = self.camera_matrix
        out = cv2.undistortPoints(uv.reshape(-1, 1, 2), k, np.array(self.distortion), P=k)
        return out.reshape(-1, 2)

    def pixel_to_world(self, uv: np.ndarray) -> np.ndarray:
        """Image pixels → floor points.

        Args:
            uv: ``(N, 2)`` float pixel ``(u, v)``, image frame (as seen, distorted).

        Returns:
            ``(N, 2)`` float64 ``(x, y)``, metres, world frame, on the floor z = 0.
        """
        return _apply(self.world_from_pixel, self.undistort(uv))

    def world_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """Floor points → undistorted pixels ``(N, 2)`` (inverse of :meth:`pixel_to_world`
        without distortion)."""
        return _apply(self.pixel_from_world, xy)

    def check_image(self, size: tuple[int, int], what: str = "image") -> None:
        """Raises :class:`CalibrationError` if ``size`` differs from :attr:`image_size`."""
        if tuple(size) != tuple(self.image_size):
            raise CalibrationError(
                f"{what} is {size[0]}x{size[1]} px but the calibration is for "
                f"{self.image_size[0]}x{self.image_size[1]} px"
            )

    # -- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "version": FILE_VERSION,
            "method": self.method,
            "image_size": list(self.image_size),
            "world_from_pixel": np.asarray(self.world_from_pixel).tolist(),
            "rms_error_px": float(self.rms_error_px),
            "max_point_error_px": float(self.max_point_error_px),
            "n_points": int(self.n_points),
            "marker_ids": [int(i) for i in self.marker_ids],
            "created": self.created,
        }
        if self.camera_matrix is not None:
            out["camera_matrix"] = np.asarray(self.camera_matrix).tolist()
        if self.distortion:
            out["distortion"] = list(self.distortion)
        if self.camera_position_m is not None:
            out["camera_position_m"] = np.asarray(self.camera_position_m).tolist()
        if self.marker_corners_m:
            out["marker_corners_m"] = {
                int(k): np.round(v, 9).tolist() for k, v in sorted(self.marker_corners_m.items())
            }
        return out

    def save(self, path: str | Path) -> Path:
        """Writes the calibration YAML (parent folders are created)."""
        import yaml

        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        text = (
            "# polyhop floor calibration: undistorted pixel (u, v) -> world floor (x, y) m\n"
            + yaml.safe_dump(self.to_dict(), sort_keys=False, default_flow_style=None)
        )
        p.write_text(text, encoding="utf-8")
        return p

    @classmethod
    def from_dict(cls, data: dict[str, Any], *, source: str = "<dict>") -> "Calibration":
        def get(key: str, default: Any = ...) -> Any:
            if key not in data:
                if default is ...:
                    raise CalibrationError(f"{source}: missing key {key!r}")
                return default
            return data[key]

        if get("version", FILE_VERSION) != FILE_VERSION:
            raise CalibrationError(
                f"{source}: version {data['version']!r}, this build reads {FILE_VERSION}"
            )
        try:
            H = np.array(get("world_from_pixel"), dtype=float)
            size = tuple(int(v) for v in get("image_size"))
            K = data.get("camera_matrix")
            K = None if K is None else np.array(K, dtype=float)
            cam = data.get("camera_position_m")
            cam = None if cam is None else np.array(cam, dtype=float)
            mc = {
                int(k): np.array(v, dtype=float).reshape(4, 2)
                for k, v in (data.get("marker_corners_m") or {}).items()
            }
        except (TypeError, ValueError) as e:
            raise CalibrationError(f"{source}: malformed value: {e}") from None
        if H.shape != (3, 3) or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-300:
            raise CalibrationError(f"{source}: world_from_pixel must be an invertible 3x3 matrix")
        if len(size) != 2 or min(size) < 8:
            raise CalibrationError(f"{source}: image_size must be [width, height], got {size!r}")
        if K is not None and K.shape != (3, 3):
            raise CalibrationError(f"{source}: camera_matrix must be 3x3")
        if cam is not None and cam.shape != (3,):
            raise CalibrationError(f"{source}: camera_position_m must be [x, y, z]")
        return cls(
            world_from_pixel=H,
            image_size=(size[0], size[1]),
            rms_error_px=float(get("rms_error_px", math.nan)),
            max_point_error_px=float(get("max_point_error_px", math.nan)),
            n_points=int(get("n_points", 0)),
            method=str(get("method", "manual")),
            camera_matrix=K,
            distortion=tuple(float(v) for v in data.get("distortion", ())),
            camera_position_m=cam,
            marker_ids=tuple(int(i) for i in data.get("marker_ids", ())),
            marker_corners_m=mc,
            created=str(data.get("created", "")),
        )


def load_calibration(path: str | Path) -> Calibration:
    """Reads a calibration file.

    Raises:
        CalibrationError: Missing or unreadable file, or malformed content.
    """
    import yaml

    from polyhop.config import DuplicateKeyError, parse_yaml

    src = str(path)
    try:
        data = parse_yaml(Path(path).read_text(encoding="utf-8"))
    except DuplicateKeyError as e:
        raise CalibrationError(f"calibration {src!r}: {e}") from None
    except FileNotFoundError:
        raise CalibrationError(f"calibration file {src!r} does not exist") from None
    except OSError as e:
        raise CalibrationError(f"cannot read calibration {src!r}: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise CalibrationError(f"calibration {src!r} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"calibration {src!r}: top level must be a mapping")
    return Calibration.from_dict(data, source=src)


# ----------------------------------------------------------------------------- fitting


def _fit(
    pixel: np.ndarray,
    world: np.ndarray,
    size: tuple[int, int],
    method: str,
    intrinsics: Intrinsics | None,
    max_error_px: float,
    ids: tuple[int, ...] = (),
) -> Calibration:
    """Least-squares homography (+ camera pose with intrinsics); refuses a poor fit."""
    import cv2

    pixel = np.asarray(pixel, dtype=float).reshape(-1, 2)
    world = np.asarray(world, dtype=float).reshape(-1, 2)
    n = len(pixel)
    if n < 4:
        raise CalibrationError(f"a floor homography needs at least 4 points, got {n}")
    K = intrinsics.camera_matrix(size) if intrinsics is not None else None
    dist = tuple(intrinsics.distortion) if intrinsics is not None else ()
    und = pixel
    if K is not None and dist:
        und = cv2.undistortPoints(pixel.reshape(-1, 1, 2), K, np.array(dist), P=K).reshape(-1, 2)
    # Collinear or coincident points make the homography meaningless.
    centred = world - world.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[-1] < 1e-6 * max(sv[0], 1e-12):
        raise CalibrationError(
            f"the {n} world points are (nearly) collinear: a floor homography "
            f"needs points spread over an area"
        )
    # Image → floor, fitted so that the *pixel* reprojection error is least squares: fit the
    # floor → image map (the error lives in the image), then invert it.
    H_img, _ = cv2.findHomography(world, und, 0)
    if H_img is None or not np.isfinite(H_img).all():
        raise CalibrationError(f"cannot fit a homography to the {n} points (degenerate layout)")
    H_img = _refine(H_img, world, und)
    err = np.hypot(*(_apply(H_img, world) - und).T)
    rms = float(np.sqrt(np.mean(err**2)))
    worst = float(err.max())
    if not rms <= max_error_px:
        raise CalibrationError(
            f"reprojection error {rms:.3f} px RMS (worst point {worst:.3f} px) "
            f"is above the threshold {max_error_px:g} px: check the marker "
            f"positions in the marker file, or that they lie flat"
        )
    cam = None
    if K is not None:
        obj = np.c_[world, np.zeros(n)].astype(np.float64)
        ok, rvec, tvec = cv2.solvePnP(
            obj,
            pixel.reshape(-1, 1, 2),
            K,
            np.array(dist) if dist else None,
            flags=cv2.SOLVEPNP_IPPE if n >= 4 else 0,
        )
        if ok:
            ok, rvec, tvec = cv2.solvePnP(
                obj,
                pixel.reshape(-1, 1, 2),
                K,
                np.array(dist) if dist else None,
                rvec,
                tvec,
                useExtrinsicGuess=True,
                flags=cv2.SOLVEPNP_ITERATIVE,
            )
        if ok:
            R, _ = cv2.Rodrigues(rvec)
            cam = (-R.T @ tvec).ravel()
            if cam[2] < 0:  # the mirror solution: the camera is above the floor
                cam = None
    H = np.linalg.inv(H_img)
    H = H / H[2, 2]
    return Calibration(
        world_from_pixel=H,
        image_size=(int(size[0]), int(size[1])),
        rms_error_px=rms,
        max_point_error_px=worst,
        n_points=n,
        method=method,
        camera_matrix=K,
        distortion=dist,
        camera_position_m=cam,
        marker_ids=ids,
        marker_corners_m={i: world[4 * k : 4 * k + 4].copy() for k, i in enumerate(ids)},
    )


def _refine(H: np.ndarray, world: np.ndarray, pixel: np.ndarray) -> np.ndarray:
    """Levenberg–Marquardt on the pixel reprojection error (8 parameters, H[2, 2] = 1)."""
    from scipy.optimize import least_squares

    H = H / H[2, 2]

    def resid(p: np.ndarray) -> np.ndarray:
        return (_apply(np.append(p, 1.0).reshape(3, 3), world) - pixel).ravel()

    sol = least_squares(resid, H.ravel()[:8], method="lm")
    return np.append(sol.x, 1.0).reshape(3, 3)


def calibrate_markers(
    image: np.ndarray,
    markers: MarkerSet,
    *,
    max_error_px: float = DEFAULT_MAX_ERROR_PX,
    min_markers: int = 1,
    intrinsics: Intrinsics | None = None,
) -> Calibration:
    """Calibrates from the ArUco markers of ``markers`` visible in ``image``.

    Args:
        image: ``(H, W, 3)`` uint8 BGR image of the floor.
        markers: Known marker positions (and optional intrinsics).
        max_error_px: Refuse above this RMS reprojection error.
        min_markers: Fewest known markers that must be seen (each gives 4 points).
        intrinsics: Overrides ``markers.intrinsics``.

    Raises:
        CalibrationError: No known marker seen ("no markers" lists what was found), fewer than
            ``min_markers``, or the error is above the threshold.
    """
    size = (int(image.shape[1]), int(image.shape[0]))
    found = detect_markers(image, markers.dictionary)
    known = sorted(set(found) & set(markers.corners_m))
    if not known:
        seen = f"ids {sorted(found)} (none of them in the marker file)" if found else "none"
        raise CalibrationError(
            f"no markers of {markers.source} found in the {size[0]}x{size[1]} image (dictionary "
            f"{markers.dictionary}, expected ids {sorted(markers.corners_m)}; detected: {seen})"
        )
    if len(known) < min_markers:
        raise CalibrationError(
            f"only {len(known)} of the {len(markers.corners_m)} markers seen "
            f"(ids {known}); need at least {min_markers}"
        )
    pixel = np.concatenate([found[i] for i in known])
    world = np.concatenate([markers.corners_m[i] for i in known])
    return _fit(
        pixel, world, size, "aruco", intrinsics or markers.intrinsics, max_error_px, tuple(known)
    )


def calibrate_points(
    points: PointSet,
    image_size: tuple[int, int],
    *,
    max_error_px: float = DEFAULT_MAX_ERROR_PX,
    intrinsics: Intrinsics | None = None,
) -> Calibration:
    """Calibrates from four or more manual pixel ↔ floor correspondences.

    Raises:
        CalibrationError: Fewer than 4 points, a pixel outside the image, a degenerate layout,
            or an RMS error above ``max_error_px``.
    """
    w, h = image_size
    bad = np.flatnonzero(
        (points.pixel[:, 0] < -0.5)
        | (points.pixel[:, 0] > w - 0.5)
        | (points.pixel[:, 1] < -0.5)
        | (points.pixel[:, 1] > h - 0.5)
    )
    if bad.size:
        u, v = points.pixel[bad[0]]
        raise CalibrationError(
            f"{points.source}: points[{bad[0]}].pixel ({u:g}, {v:g}) is outside the {w}x{h} image"
        )
    return _fit(
        points.pixel, points.world, (w, h), "manual", intrinsics or points.intrinsics, max_error_px
    )
