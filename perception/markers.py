"""Marker files and ArUco detection: known floor positions of markers, found in an image.

A marker file (``M.yaml``) lists ArUco markers lying flat on the floor::

    dictionary: DICT_4X4_50          # cv2.aruco predefined dictionary
    markers:                          # the black square of each marker, world frame, metres
      - {id: 0, center_m: [-0.4, 0.3], size_m: 0.2, yaw_rad: 0.0}
      - {id: 7, corners_m: [[x, y], [x, y], [x, y], [x, y]]}   # or the 4 corners TL TR BR BL
    camera:                           # optional intrinsics: enable height-aware footprints
      fovy_deg: 45.0                  # vertical field of view (square pixels, centred), or
      # matrix: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
      # distortion: [k1, k2, p1, p2, k3]

With yaw 0 the marker's top edge (as printed) faces world +y. Corner order is OpenCV's: top-left,
top-right, bottom-right, bottom-left of the printed marker.

A points file (manual calibration) lists four or more correspondences instead::

    points:
      - {pixel: [u, v], world: [x, y]}
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from polyhop.perception.errors import CalibrationError

__all__ = [
    "MarkerSet",
    "Intrinsics",
    "PointSet",
    "detect_markers",
    "load_marker_file",
    "load_points_file",
    "marker_set_from_floor_markers",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics.

    Attributes:
        fovy_deg: Vertical field of view (used when ``matrix`` is ``None``).
        matrix: ``(3, 3)`` float64 K, pixels, or ``None``.
        distortion: OpenCV distortion coefficients ``(k1, k2, p1, p2[, k3...])`` or ``()``.
    """

    fovy_deg: float | None = None
    matrix: tuple[tuple[float, ...], ...] | None = None
    distortion: tuple[float, ...] = ()

    def camera_matrix(self, size: tuple[int, int]) -> np.ndarray:
        """``(3, 3)`` float64 K for an image of ``size = (width, height)``."""
        if self.matrix is not None:
            return np.array(self.matrix, dtype=float)
        if self.fovy_deg is None:
            raise CalibrationError("intrinsics need fovy_deg or matrix, got neither")
        w, h = size
        f = 0.5 * h / math.tan(math.radians(self.fovy_deg) / 2.0)
        return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.matrix is not None:
            out["matrix"] = [list(r) for r in self.matrix]
        else:
            out["fovy_deg"] = self.fovy_deg
        if self.distortion:
            out["distortion"] = list(self.distortion)
        return out


def _intrinsics(data: Any, where: str) -> Intrinsics | None:
    if data is None:
        return None
    if not isinstance(data, Mapping):
        raise CalibrationError(f"{where}: must be a mapping with fovy_deg or matrix, got {data!r}")
    unknown = set(data) - {"fovy_deg", "matrix", "distortion"}
    if unknown:
        raise CalibrationError(
            f"{where}: unknown key {sorted(unknown)[0]!r} (valid: fovy_deg, matrix, distortion)"
        )
    fovy, mat = data.get("fovy_deg"), data.get("matrix")
    if (fovy is None) == (mat is None):
        raise CalibrationError(f"{where}: give exactly one of fovy_deg and matrix")
    if fovy is not None and not (isinstance(fovy, (int, float)) and 1.0 < float(fovy) < 179.0):
        raise CalibrationError(f"{where}.fovy_deg must be a number in (1, 179), got {fovy!r}")
    if mat is not None:
        try:
            k = np.array(mat, dtype=float)
        except (TypeError, ValueError):
            raise CalibrationError(f"{where}.matrix must be 3x3 numbers, got {mat!r}") from None
        if k.shape != (3, 3) or not np.isfinite(k).all() or k[0, 0] <= 0 or k[1, 1] <= 0:
            raise CalibrationError(f"{where}.matrix must be a 3x3 camera matrix, got {mat!r}")
        mat = tuple(tuple(float(v) for v in r) for r in k)
    dist = data.get("distortion", ()) or ()
    try:
        dist = tuple(float(v) for v in dist)
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}.distortion must be numbers, got {dist!r}") from None
    if len(dist) not in (0, 4, 5, 8, 12, 14):
        raise CalibrationError(
            f"{where}.distortion needs 4, 5, 8, 12 or 14 values, got {len(dist)}"
        )
    return Intrinsics(float(fovy) if fovy is not None else None, mat, dist)


@dataclass(frozen=True)
class MarkerSet:
    """Known markers on the floor.

    Attributes:
        dictionary: ``cv2.aruco`` dictionary name.
        corners_m: id → ``(4, 2)`` float64 corners (TL, TR, BR, BL), m, world frame.
        intrinsics: Optional camera intrinsics.
        source: File it came from (for messages).
    """

    dictionary: str
    corners_m: dict[int, np.ndarray]
    intrinsics: Intrinsics | None = None
    source: str = "<markers>"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "dictionary": self.dictionary,
            "markers": [
                {"id": int(i), "corners_m": np.round(c, 9).tolist()}
                for i, c in sorted(self.corners_m.items())
            ],
        }
        if self.intrinsics is not None:
            out["camera"] = self.intrinsics.to_dict()
        return out


def marker_set_from_floor_markers(
    markers: Sequence, dictionary: str, intrinsics: Intrinsics | None = None
) -> MarkerSet:
    """A :class:`MarkerSet` from :class:`polyhop.sim.markers.FloorMarker` objects."""
    from polyhop.sim.markers import marker_corners_m

    return MarkerSet(
        dictionary, {int(m.id): marker_corners_m(m) for m in markers}, intrinsics, "<sim scene>"
    )


def _read_yaml(path: str | Path) -> dict:
    import yaml

    from polyhop.config import DuplicateKeyError, parse_yaml

    p = Path(path)
    try:
        data = parse_yaml(p.read_text(encoding="utf-8"))
    except DuplicateKeyError as e:
        raise CalibrationError(f"{str(path)!r}: {e}") from None
    except OSError as e:
        raise CalibrationError(f"cannot read {str(path)!r}: {e.strerror or e}") from None
    except yaml.YAMLError as e:
        raise CalibrationError(f"{str(path)!r} is not valid YAML: {e}") from None
    if not isinstance(data, dict):
        raise CalibrationError(f"{str(path)!r}: top level must be a mapping")
    return data


def _pair(v: Any, where: str) -> np.ndarray:
    try:
        a = np.array(v, dtype=float)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (2,) or not np.isfinite(a).all():
        raise CalibrationError(f"{where} must be two finite numbers [x, y], got {v!r}")
    return a


def load_marker_file(path: str | Path) -> MarkerSet:
    """Reads a marker file (see the module docstring).

    Raises:
        CalibrationError: Unreadable file, unknown key, duplicate id, a marker without
            ``center_m``/``size_m`` or ``corners_m``, a bad dictionary name.
    """
    from polyhop.sim.markers import FloorMarker, aruco_dictionary, marker_corners_m

    src = str(path)
    data = _read_yaml(path)
    unknown = set(data) - {"dictionary", "markers", "camera"}
    if unknown:
        raise CalibrationError(
            f"{src}: unknown key {sorted(unknown)[0]!r} (valid: dictionary, markers, camera)"
        )
    name = str(data.get("dictionary", "DICT_4X4_50"))
    try:
        aruco_dictionary(name)
    except ValueError as e:
        raise CalibrationError(f"{src}: dictionary: {e}") from None
    items = data.get("markers")
    if not isinstance(items, list) or not items:
        raise CalibrationError(f"{src}: markers must be a non-empty list")
    corners: dict[int, np.ndarray] = {}
    for k, m in enumerate(items):
        where = f"{src}: markers[{k}]"
        if not isinstance(m, Mapping) or "id" not in m:
            raise CalibrationError(f"{where} must be a mapping with an id, got {m!r}")
        extra = set(m) - {"id", "center_m", "size_m", "yaw_rad", "corners_m"}
        if extra:
            raise CalibrationError(f"{where}: unknown key {sorted(extra)[0]!r}")
        mid = m["id"]
        if not isinstance(mid, int) or isinstance(mid, bool) or mid < 0:
            raise CalibrationError(f"{where}.id must be an integer >= 0, got {mid!r}")
        if mid in corners:
            raise CalibrationError(f"{where}: duplicate marker id {mid}")
        if "corners_m" in m:
            c = m["corners_m"]
            if not isinstance(c, list) or len(c) != 4:
                raise CalibrationError(f"{where}.corners_m must be 4 [x, y] pairs, got {c!r}")
            corners[mid] = np.array([_pair(p, f"{where}.corners_m[{j}]") for j, p in enumerate(c)])
        else:
            if "center_m" not in m or "size_m" not in m:
                raise CalibrationError(f"{where} needs center_m and size_m (or corners_m)")
            size = m["size_m"]
            if not isinstance(size, (int, float)) or not size > 0:
                raise CalibrationError(f"{where}.size_m must be > 0, got {size!r}")
            yaw = float(m.get("yaw_rad", 0.0))
            c = _pair(m["center_m"], f"{where}.center_m")
            corners[mid] = marker_corners_m(FloorMarker(mid, (c[0], c[1]), float(size), yaw))
    return MarkerSet(name, corners, _intrinsics(data.get("camera"), f"{src}: camera"), src)


@dataclass(frozen=True)
class PointSet:
    """Manual correspondences: ``pixel (N, 2)`` (u, v) px ↔ ``world (N, 2)`` (x, y) m."""

    pixel: np.ndarray
    world: np.ndarray
    intrinsics: Intrinsics | None = None
    source: str = "<points>"


def load_points_file(path: str | Path) -> PointSet:
    """Reads a points file (``points: [{pixel: [u, v], world: [x, y]}, ...]``, >= 4).

    Raises:
        CalibrationError: Unreadable, fewer than four points, a malformed point.
    """
    src = str(path)
    data = _read_yaml(path)
    unknown = set(data) - {"points", "camera"}
    if unknown:
        raise CalibrationError(f"{src}: unknown key {sorted(unknown)[0]!r} (valid: points, camera)")
    pts = data.get("points")
    if not isinstance(pts, list) or len(pts) < 4:
        n = len(pts) if isinstance(pts, list) else 0
        raise CalibrationError(f"{src}: points needs at least 4 correspondences, got {n}")
    pix, wld = [], []
    for k, p in enumerate(pts):
        if not isinstance(p, Mapping) or set(p) != {"pixel", "world"}:
            raise CalibrationError(
                f"{src}: points[{k}] must be {{pixel: [u, v], world: [x, y]}}, got {p!r}"
            )
        pix.append(_pair(p["pixel"], f"{src}: points[{k}].pixel"))
        wld.append(_pair(p["world"], f"{src}: points[{k}].world"))
    return PointSet(
        np.array(pix), np.array(wld), _intrinsics(data.get("camera"), f"{src}: camera"), src
    )


def detect_markers(image: np.ndarray, dictionary: str) -> dict[int, np.ndarray]:
    """Finds ArUco markers with sub-pixel corners.

    Args:
        image: ``(H, W, 3)`` uint8 BGR or ``(H, W)`` grey.
        dictionary: ``cv2.aruco`` dictionary name.

    Returns:
        id → ``(4, 2)`` float64 pixel ``(u, v)`` corners (TL, TR, BR, BL); a marker seen
        twice is dropped (ambiguous).
    """
    import cv2

    from polyhop.sim.markers import aruco_dictionary

    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 3
    params.cornerRefinementMinAccuracy = 0.01
    params.cornerRefinementMaxIterations = 50
    det = cv2.aruco.ArucoDetector(aruco_dictionary(dictionary), params)
    corners, ids, _ = det.detectMarkers(grey)
    out: dict[int, np.ndarray] = {}
    dup: set[int] = set()
    if ids is None:
        return out
    for c, i in zip(corners, ids.ravel().tolist()):
        marker = int(i)
        if marker in out:
            dup.add(marker)
        out[marker] = np.asarray(c, dtype=float).reshape(4, 2)
    for marker in dup:
        out.pop(marker)
    return out
