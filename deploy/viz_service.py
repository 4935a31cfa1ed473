"""``polyhop service viz``: what the stack does, as a rerun recording (and a live viewer).

It writes ``<run_dir>/recording.rrd`` (open it with ``rerun <run_dir>/recording.rrd``) with a
default blueprint sent with the recording, so the viewer opens on the same layout every time:

* **World** (3-D, ``/world``, z up, metres): the floor (from the hopper's MJCF), the workspace,
  the obstacles (prisms ``obstacle_height_m`` high: a drawing height, the messages have none)
  and their inflated margins (what the planner avoids: ``O ⊕ [-margin, margin]²``), the graph
  path and its nodes, the reference (the MPC's horizon: from ``t0`` over its segments, the knots
  marked) and the point of it control tracks now, start and goal, the hopper drawn from its MJCF
  bodies (:mod:`polyhop.sim.model`, rerun's MJCF loader) posed by the state: torso position and
  orientation (``quat_wxyz``), foot compression (``joint_pos[0]`` where the link reports it), the
  foot marked green in stance (``in_contact``) and grey in flight, and its trail. The wheels
  are drawn at their reference angle: the link reports wheel speeds, not angles.
* **Camera** (2-D, ``/camera``; replay and hardware modes, or ``camera_view: on``): the newest
  frame on the ``camera`` topic (at most ``camera_hz``), the obstacles projected into it with
  the perception calibration (``calibration``, else the site config's, else the one the run's
  perception service uses; scaled with frames that come scaled down) and the robot's floor
  point. The frames are perception's (``camera_out_hz``, 2 Hz JPEG, in replay and hardware
  modes) or the sim's (``camera_hz > 0``, in sim mode).
* **Time series**: ``tracking/*`` (the robot's position and velocity error to the newest
  reference at the state's robot time, per-axis maximum, against the tube of the robot
  config), ``robot/*`` (velocity, tilt, foot compression, contact), ``rates/<service>`` (the
  heartbeats' achieved loop rates), ``latency/<service>/<metric>``, ``mpc/reference/<status>``
  and ``mpc/tube_exits`` (the MPC's own counters from its heartbeat) and ``events`` (plan and
  reference status changes, goal answers, health changes).

What never changes (the view coordinates, the hopper's geometry, the workspace, the scenario's
start) is logged once with ``static=True``; obstacles, paths, the reference and the goal only
when their content changes (compared with what was last logged; obstacles within
``redraw_tol_m``), not at every message. Timelines: ``robot_time`` (the robot clock of the
newest state; the world is drawn from the first state on) and ``wall_time`` (seconds since the
viz started).

It decodes only what it draws: states at :data:`STATE_HZ` (the trail's samples), obstacles,
paths and the reference at its step rate, camera frames at twice ``camera_hz``; the others are
skipped before decoding (``sampled_out.<input>`` counters; ``input_sampling: false`` decodes
every message). Decoding everything (control's
200 Hz states, the MPC's 100 Hz references) took most of its CPU, which a machine running the
real-time stack does not leave it.

The workspace, start, goal and margin come from ``--scenario`` / ``--site`` when given, else
from the run's ``launch.json`` (the planner's ``--scenario`` / ``--site``): the viz does not
need either to run, it then draws what the bus carries.

Live modes (``live``), besides the file:

* ``connect``: stream to a viewer or relay already running (``rerun``; ``url``).
* ``serve``: host a Rerun relay on ``bind:grpc_port``; a viewer connects at any time with
  ``rerun --connect rerun+http://HOST:PORT/proxy`` and gets the buffered history
  (``server_memory_limit``).
* ``web``: the relay and rerun's bundled web viewer on ``bind:web_port``: open the printed URL
  ``http://HOST:WEB_PORT/?url=rerun%2Bhttp%3A%2F%2FHOST%3APORT%2Fproxy`` in a browser.

Both listen on loopback by default (``bind: 127.0.0.1``); ``0.0.0.0`` serves other machines
too. The URLs are printed (the launcher echoes them) and written to ``metrics/viz.json``.
"""

from __future__ import annotations

import collections
import dataclasses
import ipaddress
import json
import logging
import math
import socket
import tempfile
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Optional

import numpy as np

from polyhop.config import ConfigError
from polyhop.deploy.messages import Camera, GraphPath, Obstacles, Reference, State, Status
from polyhop.deploy.service import Service, ServiceContext
from polyhop.planning.bezier import bernstein

__all__ = ["VizServiceConfig", "VizService", "web_viewer_url", "blueprint"]

log = logging.getLogger(__name__)

# colours (RGB): one per kind of thing, the same in every view
OBSTACLE = (200, 70, 50)
INFLATED = (240, 160, 60)
WORKSPACE = (90, 90, 90)
GRAPH = (0, 170, 170)
REF_COLORS = {"ok": (40, 80, 220), "fallback": (230, 140, 0), "hold": (140, 140, 140)}
REF_COLORS["stop"] = (220, 30, 30)
START = (120, 60, 200)
GOAL = (0, 180, 0)
TRAIL = (40, 120, 255)
STANCE, FLIGHT = (0, 200, 0), (150, 150, 150)
#: states decoded per second (the trail's samples; the pose is drawn at the step rate)
STATE_HZ = 25.0
ROBOT_FRAMES = "robot/"  # prefix of the hopper's transform frames (rerun's MJCF loader)


@dataclass(frozen=True, kw_only=True)
class VizServiceConfig:
    rate_hz: float = 20.0  # logging rate (latest values; the state trail keeps every sample)
    # stream to a viewer as well as the file: connect (to `url`), serve (a relay on
    # bind:grpc_port), web (that relay and the web viewer on bind:web_port)
    live: Literal["none", "connect", "serve", "web"] = "none"
    url: str = "rerun+http://127.0.0.1:9876/proxy"  # viewer address for live: connect
    bind: str = "127.0.0.1"  # address serve and web listen on (0.0.0.0: every interface)
    grpc_port: int = 9876  # serve, web: the relay's port (0: a free one)
    web_port: int = 9090  # web: the web viewer's HTTP port (0: a free one)
    # the host named in the printed URLs (null: the bind address, this machine's name when it
    # binds every interface)
    advertise_host: Optional[str] = None
    server_memory_limit: str = "1GiB"  # serve, web: history kept for viewers that come late
    trail_s: float = 10.0  # length of the drawn torso trail, robot-clock seconds
    curve_samples: int = 8  # samples per Bézier segment when drawing curves
    timeout_s: float = 2.0  # inputs older than this are not drawn as current
    redraw_tol_m: float = 0.001  # obstacles that moved less than this are not logged again
    obstacle_height_m: float = 0.1  # drawing height of the obstacle prisms (0: flat footprints)
    camera_view: Literal["auto", "on", "off"] = "auto"  # auto: in replay and hardware modes
    camera_hz: float = 2.0  # camera frames logged at most this often (0: none)
    calibration: Optional[str] = None  # camera calibration for the overlay (null: the run's)
    # decode only what is drawn (states at 25 Hz, the rest at rate_hz); false: every message
    input_sampling: bool = True

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        for name in ("grpc_port", "web_port"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 <= v <= 65535):
                raise ValueError(f"{name} must be a port 0..65535 (0: a free one), got {v!r}")
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ValueError(
                f"bind must be an IP address (127.0.0.1: this machine only, 0.0.0.0: every "
                f"interface), got {self.bind!r}"
            ) from None
        if self.live == "web" and self.grpc_port and self.grpc_port == self.web_port:
            raise ValueError(f"grpc_port and web_port are both {self.grpc_port}")
        for name in ("trail_s", "redraw_tol_m", "obstacle_height_m", "camera_hz"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        if self.curve_samples < 2:
            raise ValueError(f"curve_samples must be >= 2, got {self.curve_samples!r}")


def _sample_curve(cp: np.ndarray, n: int) -> np.ndarray:
    """``(S, p + 1, 2)`` control points → ``(S * n, 2)`` points along the chain."""
    if len(cp) == 0:
        return np.zeros((0, 2))
    b = bernstein(cp.shape[1] - 1, np.linspace(0.0, 1.0, n))  # (n, p + 1)
    return np.einsum("nj,sjd->snd", b, cp).reshape(-1, 2)


def _z(xy: np.ndarray, z: float) -> np.ndarray:
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.c_[xy, np.full(len(xy), z)]


def _ring(poly: np.ndarray) -> np.ndarray:
    return np.vstack([poly, poly[:1]])


def _prisms(polygons: list[np.ndarray], height: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertices ``(V, 3)`` and triangles ``(T, 3)`` of convex prisms (their top and sides;
    a flat footprint for ``height`` 0)."""
    verts, tris, base = [], [], 0
    for p in polygons:
        k = len(p)
        top = _z(p, max(height, 0.002))
        fan = [(base + k, base + k + i, base + k + i + 1) for i in range(1, k - 1)]
        verts += [_z(p, 0.0), top]
        tris += fan
        if height > 0:
            for i in range(k):
                j = (i + 1) % k
                a, b, c, d = base + i, base + j, base + k + j, base + k + i
                tris += [(a, b, c), (a, c, d)]
        base += 2 * k
    if not verts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.uint32)
    return np.vstack(verts), np.asarray(tris, np.uint32).reshape(-1, 3)


def _quat_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = np.asarray(q_wxyz, float) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _to_image(cal, xy: np.ndarray) -> np.ndarray:
    """Floor points → pixels of the image as the camera took it: the calibration's homography
    gives undistorted pixels, its lens distortion (if any) is applied on top."""
    uv = cal.world_to_pixel(xy)
    if not cal.distortion or cal.camera_matrix is None:
        return uv
    import cv2

    K = np.asarray(cal.camera_matrix, float)
    rays = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(K).T  # normalised camera coordinates
    out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, np.asarray(cal.distortion))
    return out.reshape(-1, 2)


def _advertised(host: str) -> str:
    """A host for a URL: IPv6 in brackets."""
    return f"[{host}]" if ":" in host else host


def web_viewer_url(web: str, relay: str) -> str:
    """The page of the web viewer at ``web`` (``http://HOST:PORT``) that opens ``relay``."""
    return f"{web.rstrip('/')}/?url={urllib.parse.quote(relay, safe='')}"


def _free_port(bind: str) -> int:
    fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        s.bind((bind, 0))
        return int(s.getsockname()[1])


def _port_free(bind: str, port: int) -> bool:
    fam = socket.AF_INET6 if ":" in bind else socket.AF_INET
    with socket.socket(fam, socket.SOCK_STREAM) as s:
        try:
            s.bind((bind, port))
        except OSError:
            return False
    return True


def blueprint(*, workspace=None, camera: bool = True):
    """The recording's default layout (also the live viewer's): the 3-D world on the left;
    on the right the camera (if ``camera``) above the time series."""
    import rerun.blueprint as rrb

    eye = None
    if workspace is not None:
        x0, y0, x1, y1 = workspace
        cx, cy, span = (x0 + x1) / 2, (y0 + y1) / 2, max(x1 - x0, y1 - y0)
        eye = rrb.EyeControls3D(
            position=[cx, cy - 1.1 * span, 0.9 * span], look_target=[cx, cy, 0.0]
        )
    world = rrb.Spatial3DView(origin="/world", name="World", eye_controls=eye)
    plots = [
        rrb.Tabs(
            rrb.TimeSeriesView(origin="/tracking", name="Tracking error vs tube"),
            rrb.TimeSeriesView(origin="/robot", name="Robot"),
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="/rates", name="Service rates"),
            rrb.TimeSeriesView(origin="/latency", name="Latency"),
        ),
        rrb.Tabs(
            rrb.TimeSeriesView(origin="/mpc", name="MPC status counts"),
            rrb.TextLogView(origin="/events", name="Events"),
        ),
    ]
    if camera:
        plots.insert(0, rrb.Spatial2DView(origin="/camera", name="Camera"))
    return rrb.Blueprint(
        rrb.Horizontal(world, rrb.Vertical(*plots), column_shares=[3, 2]),
        rrb.TimePanel(timeline="robot_time", state="collapsed"),
        collapse_panels=True,
    )


def _launch_argv(run_dir: Optional[Path]) -> dict[str, list[str]]:
    """The services' command lines of this run (``<run_dir>/launch.json``; ``{}`` if none)."""
    if run_dir is None:
        return {}
    try:
        data = json.loads((Path(run_dir) / "launch.json").read_text())
        return {str(k): [str(a) for a in v] for k, v in dict(data.get("argv") or {}).items()}
    except (OSError, ValueError, TypeError, AttributeError):
        return {}


def _path(value: Optional[str]) -> Optional[Path]:
    return None if value is None else Path(value)


def _flag(argv: list[str], flag: str) -> Optional[str]:
    out = None
    for a, b in zip(argv, argv[1:]):
        if a == flag:
            out = b
    return out


class VizService(Service):
    NAME = "viz"
    CONFIG = VizServiceConfig

    def __init__(self, config: VizServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.rr: Any = None
        self.rec: Any = None
        self._t0 = time.monotonic()
        self._trail: collections.deque = collections.deque()
        self._next_trail = 0.0
        self._next_camera = 0.0
        self.path: Optional[Path] = None
        self.urls: dict[str, str] = {}
        self.robot = None
        self.world: Optional[dict] = None  # workspace, start, goal, margin_m, source
        self.calibration = None
        self._tree = None
        self._joints: dict[str, Any] = {}
        self._last: dict[str, Any] = {}  # entity -> content last logged (change detection)
        self._started = False  # the first state arrived: robot_time exists
        self._logged: collections.Counter = collections.Counter()  # entity -> times logged
        self._obstacles_px: Optional[list] = None  # the obstacles in camera pixels

    # ------------------------------------------------------------------------ set-up

    def configure(self) -> None:
        import rerun as rr

        from polyhop.robot import load_robot

        self.rr = rr
        c = self.config
        self.robot = load_robot(self.ctx.robot_config)
        self.world = self._load_world()
        self.calibration = self._load_calibration()
        camera = c.camera_view == "on" or (
            c.camera_view == "auto" and self.ctx.mode in ("replay", "hardware")
        )
        ws = self.world["workspace"] if self.world else None
        bp = blueprint(workspace=ws, camera=camera)
        self.rec = rec = rr.RecordingStream(
            "polyhop", recording_id=f"polyhop-{self.ctx.name}-{time.time_ns()}"
        )
        sinks = []
        if self.ctx.run_dir is not None:
            self.path = self.ctx.output_path("recording.rrd")
            sinks.append(rr.FileSink(str(self.path)))
        if c.live == "connect":
            sinks.append(rr.GrpcSink(c.url))
            self.urls["connect"] = c.url
        elif c.live in ("serve", "web"):
            sinks.append(self._relay_sink())
        if sinks:
            rec.set_sinks(*sinks, default_blueprint=bp)
        else:
            log.warning("viz: no run directory and live: none, logging goes nowhere")
        if c.live == "web":
            self._serve_web()
        for what, url in self.urls.items():
            print(f"viz: {what}: {url}", flush=True)  # the launcher echoes it
            log.info("viz: %s: %s", what, url)
        self._log_static()
        self._subscribe()

    def _relay_sink(self):
        rr, c = self.rr, self.config
        port = c.grpc_port or _free_port(c.bind)
        if not _port_free(c.bind, port):
            raise ConfigError(
                f"viz: grpc_port {port} on {c.bind} is in use (another viewer or relay?): "
                f"set viz.grpc_port=0 for a free one",
                source="viz",
                path="grpc_port",
            )
        host = _advertised(self._host())
        self.urls["relay"] = f"rerun+http://{host}:{port}/proxy"
        return rr.RelayServerSink(c.bind, port, server_memory_limit=c.server_memory_limit)

    def _serve_web(self) -> None:
        rr, c = self.rr, self.config
        port = c.web_port or _free_port(c.bind)
        try:
            rr.serve_web_viewer(
                bind_ip=c.bind, web_port=port, open_browser=False, connect_to=self.urls["relay"]
            )
        except RuntimeError as e:
            raise ConfigError(
                f"viz: the web viewer cannot listen on {c.bind}:{port} ({e}): set "
                f"viz.web_port=0 for a free port",
                source="viz",
                path="web_port",
            ) from None
        web = f"http://{_advertised(self._host())}:{port}"
        self.urls["web"] = web_viewer_url(web, self.urls["relay"])

    def _host(self) -> str:
        c = self.config
        if c.advertise_host:
            return c.advertise_host
        if ipaddress.ip_address(c.bind).is_unspecified:
            return socket.gethostname()
        return c.bind

    def _load_world(self) -> Optional[dict]:
        """Workspace, start, initial goal and margin of this run (module docstring), or
        ``None`` when the viz has neither a scenario nor a site config."""
        scenario, site = self.ctx.scenario, self.ctx.site
        if scenario is None and site is None:
            for argv in _launch_argv(self.ctx.run_dir).values():  # the planner's, resolved
                scenario = scenario or _path(_flag(argv, "--scenario"))
                site = site or _path(_flag(argv, "--site"))
            if scenario is not None and site is not None:  # the mode's own source
                scenario, site = (None, site) if self.ctx.mode == "hardware" else (scenario, None)
        if scenario is None and site is None:
            log.info("viz: no scenario or site config: workspace, start and goal not drawn")
            return None
        ctx = dataclasses.replace(self.ctx, scenario=scenario, site=site, drops=self.ctx.drops)
        try:
            w = ctx.world(self.robot)
            start = None
            if scenario is not None:
                from polyhop.planning.scenario import load_scenario

                start = np.asarray(load_scenario(scenario).start[:2], float)
        except ConfigError as e:  # the planner says so too; the viz draws what the bus carries
            log.warning("viz: workspace, start and goal not drawn: %s", e)
            return None
        return {
            "workspace": tuple(float(v) for v in w.workspace),
            "start": start,
            "goal": None if w.goal is None else np.asarray(w.goal[:2], float),
            "margin_m": float(w.limits.margin_m),
            "source": w.source,
        }

    def _load_calibration(self):
        """The camera calibration for the overlay: the config's, the site's, or the one the
        run's perception service uses (its command line in ``launch.json``); ``None``."""
        path = self.config.calibration
        site = self.ctx.site
        argv = _launch_argv(self.ctx.run_dir).get("perception")
        if path is None and site is None and argv:
            site = _flag(argv, "--site")
        if path is None and site is not None:
            from polyhop.deploy.site import load_site

            try:
                path = str(load_site(site).calibration)
            except ConfigError as e:  # the planner and perception refuse it too
                log.warning("viz: no camera overlay: %s", e)
                return None
        if path is None and argv:
            from polyhop.config import load_config
            from polyhop.deploy.perception_service import (
                PerceptionServiceConfig,
                perception_config,
            )

            try:
                cfg = load_config(
                    PerceptionServiceConfig,
                    _flag(argv, "--config"),
                    overrides=[b for a, b in zip(argv, argv[1:]) if a == "--set"],
                )
                cal = perception_config(cfg).calibration
                path = None if cal is None else str(cal)
            except (ConfigError, OSError, ValueError) as e:
                log.warning("viz: the perception config gives no calibration: %s", e)
        if path is None:
            return None
        from polyhop.perception.calibration import load_calibration
        from polyhop.perception.errors import CalibrationError

        try:
            return load_calibration(path)
        except CalibrationError as e:
            log.warning("viz: calibration %s unusable, no camera overlay: %s", path, e)
            return None

    def _log_static(self) -> None:
        rr = self.rr
        self._static("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP)
        ws = self.world["workspace"] if self.world else None
        self._log_hopper(ws)
        if ws is not None:
            x0, y0, x1, y1 = ws
            ring = _z([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]], 0.003)
            self._static(
                "world/workspace",
                rr.LineStrips3D([ring], colors=[WORKSPACE], radii=0.008),
            )
        start = self.world["start"] if self.world else None
        if start is not None:
            self._log_start(start, "start")
        # series styles: names and colours once
        styles = {
            "tracking/position_error_m": ("position error (max axis)", (40, 80, 220)),
            "tracking/tube_position_m": ("tube (position)", (220, 30, 30)),
            "tracking/velocity_error_mps": ("velocity error (max axis)", (0, 170, 170)),
            "tracking/tube_velocity_mps": ("tube (velocity)", (240, 160, 60)),
        }
        for path, (name, color) in styles.items():
            self._static(path, rr.SeriesLines(names=[name], colors=[color]))
        for status, color in REF_COLORS.items():
            self._static(f"mpc/reference/{status}", rr.SeriesLines(names=[status], colors=[color]))

    def _log_hopper(self, workspace) -> None:
        """The hopper's bodies and geoms from its MJCF (static), frames ``robot/...``, tied to
        the world entity's frame; the state poses its free and foot joints (``_log_state``)."""
        from polyhop.sim.model import build_mjcf

        rr = self.rr
        kw = {} if workspace is None else {"workspace": workspace}
        xml = build_mjcf(self.robot, **kw)
        with tempfile.TemporaryDirectory() as d:
            p = Path(d) / "hopper.xml"
            p.write_text(xml)
            tree = rr.mjcf.MjcfTree.from_file_path(
                p,
                "world/robot/model",
                frame_prefix=ROBOT_FRAMES,
                static_transform_entity_path="world/robot/model/joints",
            )
        tree.log_to_recording(self.rec)
        self._static(
            "world/robot/model/origin",
            rr.Transform3D(parent_frame="tf#/world", child_frame=f"{ROBOT_FRAMES}world"),
        )
        self._tree = tree
        self._joints = {j.name: j for j in tree.joints()}

    def _subscribe(self) -> None:
        """Every input sampled at what the drawing uses (module docstring), the rest skipped
        before it is decoded: decoding all of control's 200 Hz states and the MPC's 100 Hz
        references took most of the viz's CPU, which a loaded machine does not have."""
        c, bus = self.config, self.ctx.bus
        step = c.rate_hz if c.input_sampling else None
        bus.subscribe(
            self.inbox,
            "state",
            State,
            timeout_s=c.timeout_s,
            on_message=self._on_state,
            sample_hz=max(STATE_HZ, c.rate_hz) if c.input_sampling else None,
        )
        for name, kind, hz in (
            ("obstacles", Obstacles, step),
            ("goal", "goal", None),  # rare, and each one is an event
            ("graph_path", GraphPath, step),
            ("reference", Reference, step),
            ("camera", Camera, 2 * max(c.camera_hz, 0.05) if c.input_sampling else None),
        ):
            bus.subscribe(self.inbox, name, kind, timeout_s=c.timeout_s, sample_hz=hz)
        # every service's heartbeats on one input: not sampled (one rate for all of them)
        bus.subscribe(self.inbox, "status", Status, sub="*", timeout_s=c.timeout_s)

    # ------------------------------------------------------------------------ logging helpers

    def _static(self, path: str, *archetypes) -> None:
        self.rec.log(path, *archetypes, static=True)
        self._logged[path] += 1

    def _log(self, path: str, *archetypes) -> None:
        self.rec.log(path, *archetypes)
        self._logged[path] += 1

    def _changed(self, key: str, content, tol: float = 0.0) -> bool:
        """Whether ``content`` differs from what was last logged under ``key`` (and remember
        it). Arrays compare by shape and values (within ``tol``), the rest with ``==``."""
        old = self._last.get(key, _MISSING)
        self._last[key] = content
        if old is _MISSING:
            return True
        return not _same(old, content, tol)

    def _log_start(self, xy, label: str) -> None:
        self._static(
            "world/start",
            self.rr.Points3D(_z(xy, 0.02), radii=0.05, colors=[START], labels=[label]),
        )

    def _event(self, text: str, level: str = "INFO") -> None:
        self._log("events", self.rr.TextLog(text, level=level))

    # ------------------------------------------------------------------------ the loop

    def _on_state(self, msg: State, _recv_ns: int) -> None:
        # zenoh thread: only keep the trail (every sample); drawing happens in step()
        self._trail.append((msg.t_s, float(msg.pos_m[0]), float(msg.pos_m[1]), float(msg.pos_m[2])))
        while self._trail and self._trail[0][0] < msg.t_s - self.config.trail_s:
            self._trail.popleft()

    def step(self, now_s: float) -> None:
        rec = self.rec
        rec.set_time("wall_time", duration=now_s - self._t0)
        st = self.inbox.get("state")
        if st.msg is not None:
            rec.set_time("robot_time", duration=st.msg.t_s)
            if not self._started:
                self._started = True
                if self.world is None or self.world["start"] is None:
                    self._log_start(st.msg.reduced[:2], "first state")
            if st.new:
                self._log_state(st.msg, now_s)
        self._log_status()
        if not self._started:  # nothing of the world before robot_time exists (docstring)
            return
        self._log_obstacles()
        self._log_goal()
        self._log_graph_path()
        self._log_reference(st.msg)
        self._log_camera(now_s, st.msg)

    def _log_state(self, msg: State, now_s: float) -> None:
        rr = self.rr
        pos, q = np.asarray(msg.pos_m, float), np.asarray(msg.quat_wxyz, float)
        root = self._joints.get("root")
        if root is not None:
            self._log("world/robot", root.compute_transform([*pos, *q], clamp=False))
        foot = self._joints.get("foot")
        stroke = float(self.robot.leg.stroke_m)
        compression = float(np.clip(msg.joint_pos[0], 0.0, stroke)) if len(msg.joint_pos) else 0.0
        if foot is not None and len(msg.joint_pos):
            self._log("world/robot/leg", foot.compute_transform([compression], clamp=False))
        R = _quat_matrix(q)
        leg = self.robot.leg
        tip = pos + R @ np.array([0.0, 0.0, compression - leg.length_m - leg.foot_radius_m])
        self._log(
            "world/robot/foot",
            rr.Points3D(
                [tip],
                radii=0.025,
                colors=[STANCE if msg.in_contact else FLIGHT],
                labels=["stance" if msg.in_contact else "flight"],
                show_labels=False,
            ),
        )
        if now_s >= self._next_trail:  # the trail is the costly entity: 2 Hz is plenty
            self._next_trail = now_s + 0.5
            trail = np.array([t[1:] for t in list(self._trail)[::2]] + [list(pos)])
            if len(trail) >= 2:
                self._log("world/trail", rr.LineStrips3D([trail], colors=[TRAIL], radii=0.006))
        self._log("robot/vx", rr.Scalars(float(msg.reduced[2])))
        self._log("robot/vy", rr.Scalars(float(msg.reduced[3])))
        self._log("robot/tilt_deg", rr.Scalars(math.degrees(math.acos(min(1.0, R[2, 2])))))
        self._log("robot/in_contact", rr.Scalars(float(msg.in_contact)))
        if len(msg.joint_pos):
            self._log("robot/foot_compression_m", rr.Scalars(float(msg.joint_pos[0])))
        first = "link_ok" not in self._last
        if self._changed("link_ok", bool(msg.link_ok)) and not (first and msg.link_ok):
            if msg.link_ok:
                self._event("robot link up again")
            else:
                self._event("robot link down: the state is the last one received", "WARN")

    def _log_status(self) -> None:
        rr = self.rr
        for svc, latest in self.inbox.all("status").items():
            m = latest.msg
            if m is None or not latest.new:
                continue
            self._log(f"rates/{svc}", rr.Scalars(m.rate_hz))
            for k, v in m.metrics.items():
                if k.startswith("latency_ms"):
                    self._log(f"latency/{svc}/{k}", rr.Scalars(v))
            if self._changed(f"health/{svc}", (m.health, m.last_error)):
                level = {"ok": "INFO", "degraded": "WARN", "error": "ERROR"}.get(m.health, "DEBUG")
                why = f": {m.last_error}" if m.last_error else ""
                self._event(f"{svc}: {m.health}{why}", level)
            if svc == "mpc":
                for k, v in m.counters.items():
                    if k.startswith("reference.") and k != "reference.superseded":
                        path = f"mpc/reference/{k.split('.', 1)[1]}"
                    elif k == "tube_exits":
                        path = "mpc/tube_exits"
                    else:
                        continue
                    if self._changed(path, int(v)):
                        self._log(path, rr.Scalars(float(v)))

    def _log_obstacles(self) -> None:
        rr = self.rr
        ob = self.inbox.get("obstacles")
        if ob.msg is None or not ob.new:
            return
        m = ob.msg
        content = (np.asarray(m.counts).copy(), np.asarray(m.vertices_m).copy())
        if not self._changed("obstacles", content, self.config.redraw_tol_m):
            return
        polys = m.polygons
        h = self.config.obstacle_height_m
        verts, tris = _prisms(polys, h)
        rings = [_z(_ring(p), max(h, 0.002)) for p in polys]
        self._log(
            "world/obstacles",
            rr.Mesh3D(
                vertex_positions=verts,
                triangle_indices=tris,
                albedo_factor=OBSTACLE,
            ),
            rr.LineStrips3D(rings, colors=[OBSTACLE], radii=0.004),
        )
        if self.world is not None:
            from polyhop.planning.obstacles import ObstacleSet

            margin = self.world["margin_m"]
            q = ObstacleSet.from_flat(m.vertices_m, m.counts, margin).inflated_polygons()
            self._log(
                "world/inflated",
                rr.LineStrips3D([_z(_ring(p), 0.004) for p in q], colors=[INFLATED], radii=0.004),
            )
        self._obstacles_px = None  # projected again for the camera

    def _log_goal(self) -> None:
        """``world/goal``: the goal the planner plans to (the one its paths carry; before the
        first, the scenario's or site's); ``world/goal/sent``: the newest goal sent on the bus
        (``polyhop goal``), accepted or not (the planner's answer is an event)."""
        rr = self.rr
        g = self.inbox.get("goal")
        if g.msg is not None and g.new:
            xy = np.asarray(g.msg.pos_m, float)
            if self._changed("goal_sent", (g.msg.goal_id, xy)):
                self._log(
                    "world/goal/sent",
                    rr.Points3D(
                        _z(xy, 0.03),
                        radii=0.04,
                        colors=[(160, 230, 160)],
                        labels=[f"goal #{g.msg.goal_id} sent"],
                    ),
                )
        goal, label = None, "goal"
        gp = self.inbox.get("graph_path", mark=False)
        if gp.msg is not None and len(gp.msg.goal_m) and gp.msg.goal_accepted:
            goal = np.asarray(gp.msg.goal_m[:2], float)
            label = "goal" if gp.msg.goal_id < 0 else f"goal #{gp.msg.goal_id}"
        elif self.world is not None and self.world["goal"] is not None and "goal" not in self._last:
            goal, label = self.world["goal"], f"goal ({self.world['source']})"
        if goal is None or not self._changed("goal", goal, 1e-9):
            return
        self._log(
            "world/goal", rr.Points3D(_z(goal, 0.02), radii=0.06, colors=[GOAL], labels=[label])
        )

    def _log_graph_path(self) -> None:
        rr = self.rr
        gp = self.inbox.get("graph_path")
        if gp.msg is None or not gp.new:
            return
        m = gp.msg
        if self._changed("plan_status", (m.status, m.goal_accepted)) and not m.ok:
            what = "goal rejected" if not m.goal_accepted else "no plan"
            self._event(f"planner: {what}: {m.status} {m.message}".rstrip(), "WARN")
        if not m.ok:
            return
        cp = np.asarray(m.control_points_m)
        if not self._changed("graph_path", cp, 1e-9):
            return
        pts = _sample_curve(cp, self.config.curve_samples)
        self._log(
            "world/graph_path", rr.LineStrips3D([_z(pts, 0.008)], colors=[GRAPH], radii=0.006)
        )
        self._log(
            "world/graph_path/nodes",
            rr.Points3D(_z(np.asarray(m.nodes)[:, :2], 0.008), colors=[GRAPH], radii=0.012),
        )

    def _log_reference(self, state: Optional[State]) -> None:
        rr = self.rr
        ref = self.inbox.get("reference")
        m = ref.msg
        if m is None:
            return
        if ref.new:
            if self._changed("reference_status", m.status) and m.status != "ok":
                self._event(f"mpc: reference {m.status}: {m.message}".rstrip(), "WARN")
            cp = np.asarray(m.control_points_m)
            if self._changed("reference", (m.status, cp, np.asarray(m.durations_s)), 1e-9):
                color = REF_COLORS.get(m.status, REF_COLORS["ok"])
                pts = _sample_curve(cp, self.config.curve_samples)
                knots = np.vstack([cp[:, 0], cp[-1:, -1]])
                self._log(
                    "world/reference",
                    rr.LineStrips3D(
                        [_z(pts, 0.012)],
                        colors=[color],
                        radii=0.008,
                        labels=[m.status],
                        show_labels=m.status != "ok",  # a fallback, hold or stop is named
                    ),
                )
                self._log(
                    "world/reference/knots",
                    rr.Points3D(_z(knots, 0.012), colors=[color], radii=0.014),
                )
        if state is None or not self.inbox.get("state", mark=False).fresh:
            return
        from polyhop.planning.safety import state_at

        r = state_at(m.trajectory(), state.t_s)
        x = np.asarray(state.reduced, float)
        self._log(
            "world/reference/now",
            rr.Points3D(_z(r[:2], 0.012), colors=[(255, 255, 255)], radii=0.02),
        )
        tube = self.robot.tube
        self._log("tracking/position_error_m", rr.Scalars(float(np.max(np.abs(x[:2] - r[:2])))))
        self._log("tracking/velocity_error_mps", rr.Scalars(float(np.max(np.abs(x[2:] - r[2:])))))
        self._log("tracking/tube_position_m", rr.Scalars(float(tube.position_m)))
        self._log("tracking/tube_velocity_mps", rr.Scalars(float(tube.velocity_mps)))

    def _log_camera(self, now_s: float, state: Optional[State]) -> None:
        rr, c = self.rr, self.config
        cam = self.inbox.get("camera", mark=False)
        if c.camera_hz <= 0 or cam.msg is None or now_s < self._next_camera or not cam.new:
            return
        self.inbox.get("camera")  # mark it seen
        self._next_camera = now_s + 1.0 / c.camera_hz
        m = cam.msg
        if m.format in ("jpeg", "png"):
            img = rr.EncodedImage(contents=bytes(m.data), media_type=f"image/{m.format}")
        else:
            model = {"rgb8": "RGB", "bgr8": "BGR", "mono8": "L"}[m.format]
            img = rr.Image(m.image(), color_model=model)
        self._log("camera/image", img)
        cal = self.calibration
        if cal is None:
            return
        # frames may come scaled down (perception's camera_out_width): the calibration's pixels
        # scale with them when the aspect ratio is the calibration's (to a pixel of rounding)
        cw, ch = cal.image_size
        scale = np.array([m.width / cw, m.height / ch])
        if abs(m.height - round(ch * scale[0])) > 1:
            if self._changed("camera_size", (m.width, m.height)):
                log.warning(
                    "viz: camera frames are %dx%d px, the calibration's %dx%d (another aspect "
                    "ratio): no overlay",
                    m.width,
                    m.height,
                    *cal.image_size,
                )
            return
        if self._changed("camera_scale", tuple(np.round(scale, 6))):
            self._obstacles_px = None  # drawn again at the new scale
        ob = self.inbox.get("obstacles", mark=False).msg
        if ob is not None and self._obstacles_px is None:
            self._obstacles_px = [_to_image(cal, _ring(p)) * scale for p in ob.polygons]
            self._log(
                "camera/obstacles",
                rr.LineStrips2D(self._obstacles_px, colors=[OBSTACLE], radii=1.5, draw_order=10),
            )
        if state is not None:
            uv = _to_image(cal, np.asarray(state.reduced[:2], float).reshape(1, 2)) * scale
            self._log(
                "camera/robot",
                rr.Points2D(uv, colors=[TRAIL], radii=5.0, labels=["robot"], draw_order=11),
            )

    # ------------------------------------------------------------------------ end

    def shutdown(self) -> None:
        if self.rec is not None and not self._shut:
            try:
                self.rec.disconnect()  # flushes the .rrd (and stops a relay)
            except Exception:
                log.exception("viz: flushing the recording failed")
        super().shutdown()

    def report(self) -> dict:
        return {
            "recording": str(self.path) if self.path else None,
            "live": self.config.live,
            "urls": dict(self.urls),
            "logged": dict(self._logged),
        }


_MISSING = object()


def _same(a, b, tol: float) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y, tol) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            return False
        if a.dtype.kind in "fc" or b.dtype.kind in "fc":
            return bool(np.all(np.abs(a - b) <= tol)) if a.size else True
        return bool(np.array_equal(a, b))
    return bool(a == b)
