"""ArUco markers on the sim's floor, so the sim camera is calibrated like a real one.

A clearly separate add-on to :mod:`polyhop.sim.model` (it edits no other sim file):
:func:`marker_layout` places markers in the floor margin between the workspace and the edge
of the overhead camera's view, and :func:`add_markers` inserts them into any MJCF document as
thin textured boxes that do not collide (``contype=0``), returning the PNG textures as an
``assets`` dict for ``mujoco.MjModel.from_xml_string(xml, assets)`` (no files are written).

A marker is described by its **black square**: centre and side in metres in the world frame,
yaw about +z. With yaw 0 the marker image's top edge points along world +y and its left edge
along -x, so OpenCV's corner order (top-left, top-right, bottom-right, bottom-left) is, in the
world: ``(-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2), (-s/2, -s/2)`` about the centre. A white
quiet zone one module wide surrounds it in the texture.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FloorMarker",
    "marker_layout",
    "marker_corners_m",
    "marker_png",
    "add_markers",
    "DEFAULT_DICTIONARY",
    "view_rectangle",
    "markers_for_camera",
]

DEFAULT_DICTIONARY = "DICT_4X4_50"
_HEIGHT_M = 0.0005  # half-thickness of the marker box; its top sits 1 mm above the floor


@dataclass(frozen=True)
class FloorMarker:
    """One marker: ``id`` in the dictionary, black-square centre (m, world) and side (m)."""

    id: int
    center_m: tuple[float, float]
    size_m: float
    yaw_rad: float = 0.0


def marker_corners_m(marker: FloorMarker) -> np.ndarray:
    """The black square's corners in OpenCV's order (TL, TR, BR, BL).

    Returns:
        ``(4, 2)`` float64, metres, world frame (z = 0).
    """
    h = marker.size_m / 2.0
    local = np.array([[-h, h], [h, h], [h, -h], [-h, -h]])
    c, s = math.cos(marker.yaw_rad), math.sin(marker.yaw_rad)
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.asarray(marker.center_m, dtype=float)


def view_rectangle(
    center_xy: Sequence[float], cam_height_m: float, fovy_deg: float, aspect: float
) -> tuple[float, float, float, float]:
    """Floor area seen by a camera looking straight down: ``(xmin, ymin, xmax, ymax)`` m."""
    hy = cam_height_m * math.tan(math.radians(fovy_deg) / 2.0)
    hx = hy * aspect
    cx, cy = float(center_xy[0]), float(center_xy[1])
    return cx - hx, cy - hy, cx + hx, cy + hy


def marker_layout(
    workspace: Sequence[float],
    view: Sequence[float],
    *,
    per_side: int = 3,
    max_size_m: float = 0.3,
    first_id: int = 0,
) -> list[FloorMarker]:
    """Markers in the floor margin between ``workspace`` and the camera's ``view``.

    The two opposite margins (left/right or bottom/top) that are wider get ``per_side``
    markers each, spread along the side; a marker with its quiet zone fills at most 80 % of
    the margin. If neither pair of margins can hold a marker of 4 cm, four markers go inside
    the workspace corners (where obstacles may hide them).

    Args:
        workspace: ``(xmin, ymin, xmax, ymax)`` m, world frame.
        view: The same for the floor area the camera sees (:func:`view_rectangle`).
        per_side: Markers per margin (>= 2; 2 × 2 gives the four a homography needs).
        max_size_m: Largest black-square side.
        first_id: Id of the first marker (ids are consecutive).

    Returns:
        ``2 * per_side`` markers (or 4 in the fallback).
    """
    wx0, wy0, wx1, wy1 = (float(v) for v in workspace)
    vx0, vy0, vx1, vy1 = (float(v) for v in view)
    lr = min(wx0 - vx0, vx1 - wx1)
    bt = min(wy0 - vy0, vy1 - wy1)
    quiet = 8.0 / 6.0  # 4x4 marker: 6 modules with its border, + 1 white module each side
    out: list[FloorMarker] = []
    if max(lr, bt) * 0.8 / quiet >= 0.04:
        if lr >= bt:
            size = min(max_size_m, 0.8 * lr / quiet, (wy1 - wy0) / (per_side + 1))
            ys_ = np.linspace(wy0 + size, wy1 - size, per_side)
            xs_ = ((wx0 + vx0) / 2.0, (wx1 + vx1) / 2.0)
            pts = [(x, y) for x in xs_ for y in ys_]
        else:
            size = min(max_size_m, 0.8 * bt / quiet, (wx1 - wx0) / (per_side + 1))
            xs = np.linspace(wx0 + size, wx1 - size, per_side)
            ys = ((wy0 + vy0) / 2.0, (wy1 + vy1) / 2.0)
            pts = [(x, y) for y in ys for x in xs]
    else:
        size = min(max_size_m, 0.1 * min(wx1 - wx0, wy1 - wy0))
        d = 0.75 * size * quiet
        pts = [(wx0 + d, wy0 + d), (wx1 - d, wy0 + d), (wx1 - d, wy1 - d), (wx0 + d, wy1 - d)]
    for k, (x, y) in enumerate(pts):
        out.append(FloorMarker(first_id + k, (float(x), float(y)), float(size)))
    return out


def markers_for_camera(
    workspace: Sequence[float], fovy_deg: float, aspect: float
) -> list[FloorMarker]:
    """The default layout for the sim's overhead camera (placed as :mod:`polyhop.sim.model`
    places it: straight down over the workspace centre, the workspace in view with a 5 %
    border).

    For :class:`polyhop.sim.simulator.HopperSim` to carry them::

        xml, assets = add_markers(xml, markers_for_camera(ws, s.camera_fovy_deg,
                                                          s.camera_width_px / s.camera_height_px))
        model = mujoco.MjModel.from_xml_string(xml, assets)
    """
    w, h = workspace[2] - workspace[0], workspace[3] - workspace[1]
    cz = max(h, w / aspect) / 2.0 * 1.05 / math.tan(math.radians(fovy_deg) / 2.0)
    cx, cy = (workspace[0] + workspace[2]) / 2.0, (workspace[1] + workspace[3]) / 2.0
    return marker_layout(workspace, view_rectangle((cx, cy), cz, fovy_deg, aspect))


def marker_png(
    marker_id: int, dictionary: str = DEFAULT_DICTIONARY, *, module_px: int = 16
) -> bytes:
    """PNG bytes of the marker with a one-module white quiet zone (RGB, square).

    Raises:
        ValueError: Unknown dictionary name or an id outside it.
    """
    import cv2

    d = aruco_dictionary(dictionary)
    n = d.markerSize + 2
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(
            f"marker id {marker_id} is not in {dictionary} (0..{d.bytesList.shape[0] - 1})"
        )
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n * module_px, borderBits=1)
    img = cv2.copyMakeBorder(
        img, module_px, module_px, module_px, module_px, cv2.BORDER_CONSTANT, value=255
    )
    ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_GRAY2RGB))
    assert ok
    return png.tobytes()


def aruco_dictionary(name: str):
    """``cv2.aruco`` predefined dictionary by name (``"DICT_4X4_50"``)."""
    import cv2

    code = getattr(cv2.aruco, str(name), None)
    if not isinstance(code, int) or not str(name).startswith("DICT_"):
        raise ValueError(f"unknown ArUco dictionary {name!r} (e.g. 'DICT_4X4_50')")
    return cv2.aruco.getPredefinedDictionary(code)


def add_markers(
    xml: str, markers: Sequence[FloorMarker], dictionary: str = DEFAULT_DICTIONARY
) -> tuple[str, dict[str, bytes]]:
    """Inserts floor markers into an MJCF document.

    Args:
        xml: MJCF text with an ``<asset>`` and a ``<worldbody>`` element.
        markers: What to add.
        dictionary: ArUco dictionary of the ids.

    Returns:
        ``(xml, assets)``: the new document and ``{"aruco_<id>.png": bytes}`` for
        ``MjModel.from_xml_string(xml, assets)``.

    Raises:
        ValueError: The document has no ``</asset>`` or ``</worldbody>``, or a bad id.
    """
    if "</asset>" not in xml or "</worldbody>" not in xml:
        raise ValueError("add_markers needs an MJCF document with <asset> and <worldbody>")
    assets: dict[str, bytes] = {}
    tex, geoms = [], []
    ms = aruco_dictionary(dictionary).markerSize
    quiet = (ms + 4) / (ms + 2)  # texture side / black-square side (one white module around)
    for m in markers:
        name = f"aruco_{m.id}"
        assets[f"{name}.png"] = marker_png(m.id, dictionary)
        tex.append(
            f'<texture name="{name}" type="2d" file="{name}.png"/>'
            f'<material name="{name}" texture="{name}" specular="0" shininess="0"/>'
        )
        half = m.size_m * quiet / 2.0
        qw, qz = math.cos(m.yaw_rad / 2.0), math.sin(m.yaw_rad / 2.0)
        geoms.append(
            f'<geom name="{name}" type="box" material="{name}" contype="0" '
            f'conaffinity="0" group="0" pos="{m.center_m[0]:.9g} {m.center_m[1]:.9g} '
            f'{_HEIGHT_M:.9g}" quat="{qw:.9g} 0 0 {qz:.9g}" '
            f'size="{half:.9g} {half:.9g} {_HEIGHT_M:.9g}"/>'
        )
    xml = xml.replace("</asset>", "".join(tex) + "</asset>", 1)
    xml = xml.replace("</worldbody>", "".join(geoms) + "</worldbody>", 1)
    return xml, assets
