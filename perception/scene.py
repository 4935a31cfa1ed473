"""MuJoCo scenes for perception: the sim's own scene with floor markers, and randomised benches.

Two builders, one renderer:

* :func:`sim_scene` — the simulator's MJCF (:func:`polyhop.sim.model.build_mjcf`: its floor,
  its overhead camera, its obstacle prisms) plus ArUco floor markers
  (:mod:`polyhop.sim.markers`) and an optional off-axis light that casts shadows; the robot is
  parked out of view. This is what ``polyhop record --source sim`` renders.
* :func:`bench_scene` — a scene of the same geometry with a randomised look (floor texture
  and colours, obstacle colours and heights, lights, shadows): test bench and training data.

:class:`SceneRenderer` opens a ``mujoco.Renderer`` (needs ``MUJOCO_GL=egl`` or ``osmesa`` on a
headless machine), moves obstacles, changes lights, and renders RGB images and ground-truth
obstacle-index images. Its :meth:`SceneRenderer.camera_matrix` and
:meth:`SceneRenderer.camera_position_m` are the exact intrinsics and pose of the camera.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from polyhop.headless import ensure_headless_gl
from polyhop.perception.errors import NotOpenError

__all__ = [
    "Scene",
    "SceneStyle",
    "SceneRenderer",
    "sim_scene",
    "bench_scene",
    "random_style",
    "camera_height_m",
]


@dataclass(frozen=True)
class Scene:
    """An MJCF document ready to render.

    Attributes:
        xml: MJCF text.
        assets: In-memory files it names (marker textures).
        polygons: ``(k, 2)`` float64 obstacle footprints at home, m, world frame (body
            ``obstacle_<i>``, a mocap prism).
        heights_m: Prism height of each obstacle, m.
        markers: The :class:`polyhop.sim.markers.FloorMarker` list on the floor.
        dictionary: Their ArUco dictionary.
        width_px, height_px: Image size.
        camera: Camera name.
    """

    xml: str
    assets: dict[str, bytes]
    polygons: tuple[np.ndarray, ...]
    heights_m: tuple[float, ...]
    markers: tuple = ()
    dictionary: str = "DICT_4X4_50"
    width_px: int = 640
    height_px: int = 480
    camera: str = "overhead"


def camera_height_m(workspace: Sequence[float], fovy_deg: float, aspect: float) -> float:
    """Height that shows the whole workspace with a 5 % border (as :mod:`polyhop.sim.model`)."""
    w, h = workspace[2] - workspace[0], workspace[3] - workspace[1]
    return max(h, w / aspect) / 2.0 * 1.05 / math.tan(math.radians(fovy_deg) / 2.0)


def _markers_for(workspace: Sequence[float], fovy_deg: float, aspect: float):
    from polyhop.sim.markers import markers_for_camera

    return markers_for_camera(workspace, fovy_deg, aspect)


def sim_scene(scenario, robot=None, *, markers: bool = True, shadow_light: bool = True) -> Scene:
    """The simulator's scene for ``scenario`` with floor markers, robot out of view.

    Args:
        scenario: A :class:`polyhop.planning.scenario.Scenario`.
        robot: Robot config (default: ``configs/robots/archer.yaml``).
        markers: Put ArUco markers in the floor margin.
        shadow_light: Add an off-axis light that casts shadows (see :meth:`SceneRenderer.open`).
    """
    from polyhop.robot import load_robot
    from polyhop.sim.markers import DEFAULT_DICTIONARY, add_markers
    from polyhop.sim.model import build_mjcf

    robot = robot or load_robot(None)
    s = robot.sim
    xml = build_mjcf(robot, workspace=scenario.workspace, obstacles=list(scenario.obstacles))
    assets: dict[str, bytes] = {}
    placed = ()
    if markers:
        placed = tuple(
            _markers_for(
                scenario.workspace, s.camera_fovy_deg, s.camera_width_px / s.camera_height_px
            )
        )
        xml, assets = add_markers(xml, placed, DEFAULT_DICTIONARY)
    if shadow_light:
        xml = xml.replace("</worldbody>", _shadow_light(scenario.workspace) + "</worldbody>", 1)
    return Scene(
        xml=xml,
        assets=assets,
        polygons=tuple(np.asarray(p) for p in scenario.obstacles),
        heights_m=tuple(s.obstacle_height_m for _ in scenario.obstacles),
        markers=placed,
        width_px=s.camera_width_px,
        height_px=s.camera_height_px,
    )


def _shadow_light(
    workspace: Sequence[float], direction=(0.35, 0.25, -1.0), diffuse: float = 0.25
) -> str:
    """An off-axis directional light that casts shadows. Its position sets the shadow map's
    frustum: a low one (1.5 m) keeps the map tight on the scene, without shadow acne."""
    cx, cy = (workspace[0] + workspace[2]) / 2.0, (workspace[1] + workspace[3]) / 2.0
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    return (
        f'<light name="shadow_light" directional="true" castshadow="true" '
        f'pos="{cx:.6g} {cy:.6g} 1.5" dir="{d[0]:.6g} {d[1]:.6g} {d[2]:.6g}" '
        f'diffuse="{diffuse:.3g} {diffuse:.3g} {diffuse:.3g}" specular="0 0 0"/>'
    )


@dataclass(frozen=True)
class SceneStyle:
    """The look of a bench scene (every colour RGB in [0, 1]).

    Attributes:
        floor: ``checker`` | ``speckle`` | ``gradient`` | ``flat`` (MuJoCo builtin textures).
        floor_rgb1, floor_rgb2: The texture's two colours.
        floor_repeat_per_m: Texture repetitions per metre.
        obstacle_rgb: One colour per obstacle (cycled).
        lights: ``(direction (3,), diffuse, castshadow)`` per light.
        ambient: Ambient light level.
        specular: Floor specular reflectance (highlights: uneven lighting).
    """

    floor: str = "checker"
    floor_rgb1: tuple[float, float, float] = (0.82, 0.82, 0.80)
    floor_rgb2: tuple[float, float, float] = (0.72, 0.72, 0.70)
    floor_repeat_per_m: float = 1.0
    obstacle_rgb: tuple[tuple[float, float, float], ...] = ((0.80, 0.25, 0.15),)
    lights: tuple = (((0.0, 0.0, -1.0), 0.8, False),)
    ambient: float = 0.15
    specular: float = 0.3
    mark: str = "none"
    random_fraction: float = 0.0


def random_style(
    rng: np.random.Generator,
    n_obstacles: int,
    *,
    min_delta_e: float = 25.0,
    max_shadow_depth: float = 0.4,
) -> SceneStyle:
    """A random plausible look: grey/beige floors (checker, speckle, gradient, flat), varied
    obstacle colours, one to three lights from random directions, one of which may cast
    shadows, random ambient and highlights.

    Args:
        rng: Random generator.
        n_obstacles: Colours to draw.
        min_delta_e: Every obstacle colour differs from the floor colours by at least this
            CIELAB distance (a floor model cannot see an obstacle of the floor's colour).
        max_shadow_depth: A cast shadow removes at most this fraction of the light (indoor
            shadows are soft: other lights and bounce light fill them).
    """
    kind = rng.choice(["checker", "speckle", "gradient", "flat"], p=[0.35, 0.35, 0.15, 0.15])
    base = rng.uniform(0.45, 0.85) * np.array([1.0, rng.uniform(0.9, 1.0), rng.uniform(0.75, 1.0)])
    other = np.clip(base * rng.uniform(0.8, 1.1), 0, 1)
    floor_lab = [_rgb_to_lab(base), _rgb_to_lab(other)]
    cols: list[tuple[float, float, float]] = []
    while len(cols) < max(n_obstacles, 1):
        if rng.random() < 0.75:  # saturated
            rgb = _hsv_to_rgb(rng.uniform(0, 360), rng.uniform(0.5, 1.0), rng.uniform(0.35, 0.95))
        else:  # dull: dark grey, cardboard, white-ish
            rgb = _hsv_to_rgb(
                rng.uniform(20, 40),
                rng.uniform(0.0, 0.45),
                float(rng.choice([rng.uniform(0.05, 0.15), rng.uniform(0.45, 0.95)])),
            )
        if min(np.linalg.norm(_rgb_to_lab(rgb) - f) for f in floor_lab) >= min_delta_e:
            cols.append((float(rgb[0]), float(rgb[1]), float(rgb[2])))
    n_lights = int(rng.integers(1, 4))
    total = rng.uniform(0.7, 1.0)
    shares = rng.dirichlet(np.ones(n_lights)) * total
    shadow = rng.random() < 0.7
    if shadow:  # the shadow caster carries at most max_shadow_depth of all light
        ambient = float(rng.uniform(0.15, 0.3))
        cap = max_shadow_depth * (total + ambient)
        shares[0] = min(shares[0], cap)
    else:
        ambient = float(rng.uniform(0.1, 0.3))
    lights = []
    for k in range(n_lights):
        tilt = rng.uniform(0.0, 0.6)
        az = rng.uniform(0, 2 * math.pi)
        d = (tilt * math.cos(az), tilt * math.sin(az), -1.0)
        lights.append((d, float(shares[k]), bool(k == 0 and shadow)))
    return SceneStyle(
        floor=str(kind),
        floor_rgb1=(float(base[0]), float(base[1]), float(base[2])),
        floor_rgb2=(float(other[0]), float(other[1]), float(other[2])),
        floor_repeat_per_m=float(rng.uniform(0.5, 4.0)),
        obstacle_rgb=tuple(cols),
        lights=tuple(lights),
        ambient=ambient,
        specular=float(rng.uniform(0.0, 0.5)),
        mark=str(rng.choice(["none", "random"])),
        random_fraction=float(rng.uniform(0.02, 0.15)),
    )


def _rgb_to_lab(rgb) -> np.ndarray:
    import cv2

    return cv2.cvtColor(np.array([[rgb]], np.float32), cv2.COLOR_RGB2Lab)[0, 0]


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    c = v * s
    x = c * (1 - abs((h / 60.0) % 2 - 1))
    m = v - c
    i = int(h // 60) % 6
    rgb = [(c, x, 0), (x, c, 0), (0, c, x), (0, x, c), (x, 0, c), (c, 0, x)][i]
    return np.array(rgb) + m


def _f(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def bench_scene(
    workspace: Sequence[float],
    polygons: Sequence[np.ndarray],
    *,
    heights_m: Iterable[float] | float = 0.3,
    style: SceneStyle | None = None,
    markers: bool = True,
    width_px: int = 640,
    height_px: int = 480,
    fovy_deg: float = 45.0,
) -> Scene:
    """A scene with the sim's camera geometry and a chosen look.

    Args:
        workspace: ``(xmin, ymin, xmax, ymax)`` m; the camera looks straight down at its
            centre from :func:`camera_height_m`.
        polygons: Convex obstacle footprints ``(k, 2)`` m, world frame.
        heights_m: Prism heights (one, or one per obstacle).
        style: The look (default: the sim's).
        markers: Floor markers in the margin.
    """
    from polyhop.sim.markers import DEFAULT_DICTIONARY, add_markers

    style = style or SceneStyle()
    polys = [np.asarray(p, dtype=float) for p in polygons]
    hs = (
        [float(heights_m)] * len(polys)
        if isinstance(heights_m, (int, float, np.generic))  # a scalar
        else [float(h) for h in heights_m]
    )
    if len(hs) != len(polys):
        raise ValueError(f"heights_m has {len(hs)} values for {len(polys)} polygons")
    aspect = width_px / height_px
    cz = camera_height_m(workspace, fovy_deg, aspect)
    cx, cy = (workspace[0] + workspace[2]) / 2.0, (workspace[1] + workspace[3]) / 2.0
    half = max(workspace[2] - workspace[0], workspace[3] - workspace[1]) / 2.0 + 2.0
    rep = 2 * half * style.floor_repeat_per_m
    mark = (
        ""
        if style.mark == "none"
        else (
            f' mark="random" random="{style.random_fraction:.3g}"'
            f' markrgb="{_f(np.array(style.floor_rgb2) * 0.8)}"'
        )
    )
    assets_xml, bodies = [], []
    for i, (p, h) in enumerate(zip(polys, hs)):
        c = p.mean(axis=0)
        loc = p - c
        verts = np.concatenate([np.c_[loc, np.zeros(len(loc))], np.c_[loc, np.full(len(loc), h)]])
        rgb = style.obstacle_rgb[i % len(style.obstacle_rgb)]
        assets_xml.append(
            f'<mesh name="obstacle_{i}_mesh" vertex="{_f(verts.ravel())}"/>'
            f'<material name="obstacle_{i}" rgba="{_f(rgb)} 1" specular="0.2"/>'
        )
        bodies.append(
            f'<body name="obstacle_{i}" mocap="true" pos="{_f([*c, 0.0])}">'
            f'<geom name="obstacle_{i}" type="mesh" mesh="obstacle_{i}_mesh" '
            f'material="obstacle_{i}"/></body>'
        )
    lights = []
    for k, (d, diffuse, shadow) in enumerate(style.lights):
        d = np.asarray(d, float) / np.linalg.norm(d)
        lights.append(
            f'<light name="light_{k}" directional="true" pos="{_f([cx, cy, 1.5])}" '
            f'dir="{_f(d)}" diffuse="{_f([diffuse] * 3)}" specular="{_f([0.3] * 3)}" '
            f'castshadow="{"true" if shadow else "false"}"/>'
        )
    tex = (
        "checker"
        if style.floor == "checker"
        else ("gradient" if style.floor == "gradient" else "flat")
    )
    xml = f"""<mujoco model="perception_bench">
  <visual>
    <global offwidth="{width_px}" offheight="{height_px}"/>
    <quality shadowsize="2048"/>
    <headlight ambient="{_f([style.ambient] * 3)}" diffuse="0 0 0" specular="0 0 0"/>
    <map znear="0.01" zfar="{max(100.0, 4 * cz):.3f}"/>
  </visual>
  <asset>
    <texture name="floor" type="2d" builtin="{tex}" rgb1="{_f(style.floor_rgb1)}"
             rgb2="{_f(style.floor_rgb2)}" width="256" height="256"{mark}/>
    <material name="floor" texture="floor" texrepeat="{rep:.3f} {rep:.3f}"
              specular="{style.specular:.3g}" shininess="0.3"/>
    {"".join(assets_xml)}
  </asset>
  <worldbody>
    {"".join(lights)}
    <geom name="floor" type="plane" pos="{_f([cx, cy, 0])}" size="{half:.3f} {half:.3f} 0.1"
          material="floor"/>
    <camera name="overhead" pos="{_f([cx, cy, cz])}" quat="1 0 0 0" fovy="{fovy_deg}"/>
    {"".join(bodies)}
  </worldbody>
</mujoco>
"""
    placed = ()
    assets: dict[str, bytes] = {}
    if markers:
        placed = tuple(_markers_for(workspace, fovy_deg, aspect))
        xml, assets = add_markers(xml, placed, DEFAULT_DICTIONARY)
    return Scene(
        xml=xml,
        assets=assets,
        polygons=tuple(polys),
        heights_m=tuple(hs),
        markers=placed,
        width_px=width_px,
        height_px=height_px,
    )


@dataclass
class SceneRenderer:
    """Renders a :class:`Scene`; obstacles move as mocap bodies.

    Args:
        scene: What to render.
        shadows: Render shadow maps (slower; the sim scene's extra light needs them).
    """

    scene: Scene
    shadows: bool = True
    # mujoco's model, data and renderers (Any: mujoco has no type information), set by open()
    _model: Any = field(default=None, init=False, repr=False)
    _data: Any = field(default=None, init=False, repr=False)
    _renderer: Any = field(default=None, init=False, repr=False)
    _seg: Any = field(default=None, init=False, repr=False)

    def open(self) -> "SceneRenderer":
        if self._renderer is not None:
            return self
        ensure_headless_gl()  # before mujoco is imported
        import mujoco

        m = mujoco.MjModel.from_xml_string(self.scene.xml, self.scene.assets)
        if self.shadows:
            m.vis.quality.shadowsize = max(int(m.vis.quality.shadowsize), 4096)
        d = mujoco.MjData(m)
        root = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "root")
        if root >= 0:  # the sim's hopper: park it far outside the view
            adr = int(m.jnt_qposadr[root])
            d.qpos[adr : adr + 3] = [1e3, 1e3, 0.5]
        self._model, self._data = m, d
        self._cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, self.scene.camera)
        if self._cam < 0:
            raise ValueError(f"scene has no camera {self.scene.camera!r}")
        self._mocap = []
        self._obs_geom = []
        for i in range(len(self.scene.polygons)):
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"obstacle_{i}")
            self._mocap.append(int(m.body_mocapid[b]))
            self._obs_geom.append(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"obstacle_{i}"))
        self._home = [np.asarray(p, float).mean(axis=0) for p in self.scene.polygons]
        self._local = [np.asarray(p, float) - c for p, c in zip(self.scene.polygons, self._home)]
        self._pose = [(c.copy(), 0.0) for c in self._home]
        mujoco.mj_forward(m, d)
        self._renderer = mujoco.Renderer(m, self.scene.height_px, self.scene.width_px)
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(self.shadows)
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0
        self._light0 = (
            m.light_diffuse.copy(),
            m.light_dir.copy() if hasattr(m, "light_dir") else None,
        )
        return self

    def close(self) -> None:
        r, self._renderer = self._renderer, None
        if r is not None:
            r.close()

    def __enter__(self) -> "SceneRenderer":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _need(self) -> None:
        if self._renderer is None:
            raise NotOpenError("SceneRenderer")

    # -- camera -------------------------------------------------------------------------------
    def camera_matrix(self) -> np.ndarray:
        """``(3, 3)`` float64 intrinsics K of the camera, pixels (OpenCV: centres at integers)."""
        self._need()
        fovy = float(self._model.cam_fovy[self._cam])
        h, w = self.scene.height_px, self.scene.width_px
        f = 0.5 * h / math.tan(math.radians(fovy) / 2.0)
        return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])

    def camera_position_m(self) -> np.ndarray:
        """``(3,)`` float64 camera centre, m, world frame."""
        self._need()
        return np.array(self._data.cam_xpos[self._cam], dtype=float)

    # -- scene edits --------------------------------------------------------------------------
    def set_obstacle_pose(self, index: int, xy_m: Sequence[float], yaw_rad: float = 0.0) -> None:
        """Puts obstacle ``index``'s centroid at ``xy_m`` (m, world), rotated by ``yaw_rad``
        about +z relative to its home shape."""
        import mujoco

        self._need()
        mid = self._mocap[index]
        self._data.mocap_pos[mid] = [float(xy_m[0]), float(xy_m[1]), 0.0]
        self._data.mocap_quat[mid] = [math.cos(yaw_rad / 2), 0, 0, math.sin(yaw_rad / 2)]
        self._pose[index] = (np.asarray(xy_m, float).copy(), float(yaw_rad))
        mujoco.mj_kinematics(self._model, self._data)

    def home_xy(self, index: int) -> np.ndarray:
        """``(2,)`` home centroid of obstacle ``index``, m, world."""
        return self._home[index].copy()

    def polygons(self) -> list[np.ndarray]:
        """Current footprints: ``(k, 2)`` float64, m, world frame, CCW as given."""
        out = []
        for loc, (xy, yaw) in zip(self._local, self._pose):
            c, s = math.cos(yaw), math.sin(yaw)
            out.append(loc @ np.array([[c, s], [-s, c]]) + xy)
        return out

    def set_lighting(self, gain: float = 1.0, shadow_diffuse: float | None = None) -> None:
        """Scales every light's diffuse by ``gain`` (1 = as built); sets the shadow light's."""
        self._need()
        base = self._light0[0]
        self._model.light_diffuse[:] = base * gain
        if shadow_diffuse is not None:
            import mujoco

            k = mujoco.mj_name2id(self._model, mujoco.mjtObj.mjOBJ_LIGHT, "shadow_light")
            if k >= 0:
                self._model.light_diffuse[k] = shadow_diffuse

    # -- images -------------------------------------------------------------------------------
    def render(self) -> np.ndarray:
        """``(H, W, 3)`` uint8 **RGB** image of the current scene."""
        self._need()
        self._renderer.disable_segmentation_rendering()
        self._renderer.update_scene(self._data, self.scene.camera)
        return self._renderer.render().copy()

    def render_labels(self) -> np.ndarray:
        """``(H, W)`` int32 ground truth: obstacle index per pixel, -1 elsewhere."""
        self._need()
        r = self._renderer
        r.enable_segmentation_rendering()
        try:
            r.update_scene(self._data, self.scene.camera)
            seg = r.render()
        finally:
            r.disable_segmentation_rendering()
        geom = seg[:, :, 0].astype(np.int64)
        lut = np.full(self._model.ngeom + 1, -1, np.int32)
        for i, g in enumerate(self._obs_geom):
            lut[g] = i
        return lut[np.where(geom < 0, self._model.ngeom, geom)]
