"""Every message of the running stack: one frozen dataclass per zenoh key (docs/deploy.md).

``encode(msg) -> bytes`` and ``decode(kind, payload) -> msg`` are the only way to and from bytes.
Each message has a key suffix (``KIND``, e.g. ``"state"``; the full key is
``polyhop/<robot>/<KIND>``, see :mod:`polyhop.deploy.bus`), a schema version (``VERSION``) and a
:class:`Header`. Constructing a message validates it, so a sender cannot put a malformed one on
the bus and a receiver that decodes one gets a :class:`MessageError` it can count and drop.

Frames and units are in the field names: ``*_m`` metres, ``*_mps`` m/s, ``*_s`` seconds,
``*_ns`` nanoseconds, ``quat_wxyz`` scalar-first unit quaternion (MuJoCo's order). The world
frame is the planning frame of the scenario: x, y on the floor, z up. Times:

* ``Header.stamp_ns``: wall clock (``time.time_ns()``) of the sender when the message was made.
  Across machines it needs synchronised clocks (chrony/PTP); it is only used for latency figures.
* ``*.t_s`` / ``t0_s``: the **robot clock** (seconds, from the robot link's state), the time base
  that control evaluates references in. It never needs clock synchronisation.

Wire layout: ``b"PH"``, kind code ``<B``, version ``<B``, ``run_id <Q``, ``seq <q``,
``stamp_ns <q``, then the fields in declaration order as described in
:mod:`polyhop.deploy.wire`. Schema version 2 of every kind added ``run_id`` (and, for
``reference``, ``expires_s``, ``certified`` and status ``stop``).
"""

from __future__ import annotations

import dataclasses
import math
import struct
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Optional, Union

import numpy as np

from polyhop.deploy.wire import (
    ARRAY,
    BOOL,
    BYTES,
    F64,
    I64,
    MAP_F64,
    MAP_I64,
    STR,
    Codec,
    Reader,
    WireError,
    Writer,
)
from polyhop.planning.polygon import MAX_OBSTACLES as MAX_POLYGONS  # the shared bounds
from polyhop.planning.polygon import MAX_VERTICES

if TYPE_CHECKING:
    from polyhop.planning.trajectory import BezierTrajectory

F64_OR_INF = Codec("f64", finite=False)  # NaN is refused in the messages' checks

__all__ = [
    "MessageError",
    "Header",
    "Message",
    "Obstacles",
    "State",
    "Goal",
    "GraphPath",
    "Reference",
    "Camera",
    "Status",
    "MESSAGE_TYPES",
    "MAX_CAMERA_BYTES",
    "encode",
    "decode",
    "kind_of",
    "PLAN_STATUSES",
    "REFERENCE_STATUSES",
    "HEALTH_VALUES",
    "CAMERA_FORMATS",
]

MAGIC = b"PH"
_PRE = struct.Struct("<2sBBQqq")  # magic, kind code, version, run_id, seq, stamp_ns

PLAN_STATUSES = (
    "ok",
    "no_path",
    "invalid_input",
    "start_in_collision",
    "goal_in_collision",
    "no_goal",
    "stale_input",
)
"""``GraphPath.status``: :class:`polyhop.planning.planner.PlanStatus` values plus the service's
own ``no_goal`` (nothing to plan to yet) and ``stale_input`` (state or obstacles timed out)."""

REFERENCE_STATUSES = ("ok", "fallback", "hold", "stop")
"""``Reference.status``: ``ok`` MPC solution; ``fallback`` the warm start or the graph path (the
MPC failed its own check); ``hold`` no path yet: stay where the robot is; ``stop`` the reference
that would have been published failed its check against the obstacles of now (or the robot left
its tube, or the obstacles are stale): the certified prefix of what control tracks, then a
braking segment to rest (:func:`polyhop.planning.safety.certified_stop`)."""

HEALTH_VALUES = ("starting", "ok", "degraded", "error", "stopping")
CAMERA_FORMATS = {"jpeg": 0, "png": 0, "rgb8": 3, "bgr8": 3, "mono8": 1}
"""Camera ``format`` → bytes per pixel for raw formats (0: encoded, any length)."""

MAX_CAMERA_BYTES = 2048 * 2048 * 3
"""The largest camera frame on the bus (a 2048 x 2048 rgb8 frame, 12 MiB): with 2,000 obstacles
of 64 vertices (2 MB) the largest legal message, which the zenoh profiles'
``max_message_size`` (16 MiB) is sized to."""

_REPEAT_RTOL = 1e-9
_COLLINEAR_SIN = 1e-9


class MessageError(ValueError):
    """A message that fails its schema or its checks.

    Attributes:
        kind: message kind (``"state"``, …) or ``"?"`` when the payload did not say.
        reason: category, e.g. ``magic``, ``kind``, ``version``, ``truncated``, ``shape``,
            ``not_finite``, ``polygon``, ``value``, ``trailing``.
        field: the offending field ("" for the whole message).
    """

    def __init__(self, kind: str, reason: str, detail: str, field: str = "") -> None:
        self.kind = kind
        self.reason = reason
        self.field = field
        where = f"{kind}.{field}" if field else kind
        super().__init__(f"bad {where} message ({reason}): {detail}")


@dataclass(frozen=True, kw_only=True)
class Header:
    """Per-message metadata.

    Attributes:
        seq: sender's sequence number for this key (starts at 0, +1 per message).
        stamp_ns: sender's wall clock when the message was made, ns since the Unix epoch.
        version: schema version; ``0`` when building a message means "the current one".
        run_id: the run this message belongs to (64 bits, chosen by ``polyhop up``; ``0``: a
            sender outside any run). A service drops every message of another run.
    """

    seq: int = 0
    stamp_ns: int = field(default_factory=time.time_ns)
    version: int = 0
    run_id: int = 0


def _c(codec: Codec, **kw: Any) -> Any:
    """A dataclass field carrying its wire codec."""
    return field(metadata={"codec": codec}, **kw)


def _arr(dtype: str, shape: tuple, **kw: Any) -> Any:
    return _c(ARRAY(dtype, shape, **{k: kw.pop(k) for k in list(kw) if k in ("max_len",)}), **kw)


@dataclass(frozen=True, kw_only=True, eq=False)
class Message:
    """Base of every message: header handling, coercion and validation of the fields."""

    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 2  # 2: run_id in the header
    CODE: ClassVar[int] = 0
    header: Header = field(default_factory=Header)

    def __post_init__(self) -> None:
        h = self.header
        if not isinstance(h, Header):
            raise MessageError(self.KIND, "value", f"header must be a Header, got {h!r}", "header")
        if not (isinstance(h.run_id, int) and 0 <= h.run_id < 1 << 64):
            raise MessageError(
                self.KIND,
                "value",
                f"run_id must be a 64-bit unsigned integer, got {h.run_id!r}",
                "header.run_id",
            )
        if h.version == 0:
            object.__setattr__(self, "header", dataclasses.replace(h, version=self.VERSION))
        elif h.version != self.VERSION:
            raise MessageError(
                self.KIND,
                "version",
                f"schema version {h.version}, this build reads {self.VERSION}",
                "header.version",
            )
        for f in _codec_fields(type(self)):
            try:
                value = f.metadata["codec"].coerce(getattr(self, f.name), f.name)
            except WireError as e:
                raise MessageError(
                    self.KIND, e.reason, str(e).partition(": ")[2] or str(e), f.name
                ) from None
            object.__setattr__(self, f.name, value)
        self._validate()

    def _validate(self) -> None:
        """Semantic checks beyond the per-field schema (subclasses)."""

    def _fail(self, reason: str, detail: str, fld: str = "") -> None:
        raise MessageError(self.KIND, reason, detail, fld)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray):
                if a.shape != b.shape or a.dtype != b.dtype or not np.array_equal(a, b):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]


def _codec_fields(cls: type) -> tuple[dataclasses.Field, ...]:
    cached = cls.__dict__.get("_FIELDS_CACHE")
    if cached is None:
        cached = tuple(f for f in dataclasses.fields(cls) if "codec" in f.metadata)
        cls._FIELDS_CACHE = cached
    return cached


# ====================================================================== the messages


@dataclass(frozen=True, kw_only=True, eq=False)
class Obstacles(Message):
    """Convex obstacle polygons in the world frame (perception or the sim's ground truth).

    Build with :meth:`from_polygons`. The polygons are *not* inflated; the planner applies its
    margin.

    Attributes:
        vertices_m: ``(V, 2)`` float64, metres, world frame: every polygon's vertices, polygon
            after polygon, each counter-clockwise or clockwise, ring not closed.
        counts: ``(M,)`` int32, vertex count of each polygon (``>= 3``, sum ``V``).
        source: who produced them (``"sim_truth"``, ``"perception"``, …).
        t_s: robot/sim clock time of the observation, seconds (``-1`` if unknown).
    """

    KIND: ClassVar[str] = "obstacles"
    CODE: ClassVar[int] = 1
    vertices_m: np.ndarray = _arr("<f8", (None, 2), max_len=2 * MAX_POLYGONS * MAX_VERTICES)
    counts: np.ndarray = _arr("<i4", (None,), max_len=MAX_POLYGONS)
    source: str = _c(STR(128), default="")
    t_s: float = _c(F64, default=-1.0)

    @classmethod
    def from_polygons(
        cls, polygons: list, *, source: str, header: Optional[Header] = None, t_s: float = -1.0
    ) -> "Obstacles":
        """Pack ragged ``(k_i, 2)`` polygons (metres, world frame)."""
        arrays = [np.asarray(p, dtype=np.float64).reshape(-1, 2) for p in polygons]
        verts = np.concatenate(arrays) if arrays else np.zeros((0, 2))
        counts = np.array([len(a) for a in arrays], dtype=np.int32)
        return cls(
            header=header or Header(), vertices_m=verts, counts=counts, source=source, t_s=t_s
        )

    @property
    def polygons(self) -> list[np.ndarray]:
        """The polygons as a list of read-only ``(k_i, 2)`` views."""
        ends = np.cumsum(self.counts)
        return [self.vertices_m[e - k : e] for e, k in zip(ends.tolist(), self.counts.tolist())]

    def _validate(self) -> None:
        c = self.counts
        if np.any(c < 3) or np.any(c > MAX_VERTICES):
            i = int(np.flatnonzero((c < 3) | (c > MAX_VERTICES))[0])
            self._fail(
                "polygon", f"polygon {i} has {int(c[i])} vertices (3..{MAX_VERTICES})", "counts"
            )
        if int(c.sum()) != len(self.vertices_m):
            self._fail(
                "shape",
                f"counts sum to {int(c.sum())} but there are {len(self.vertices_m)} vertices",
                "counts",
            )
        bad = _bad_polygons(self.vertices_m, c)
        if bad is not None:
            self._fail("polygon", f"polygon {bad[0]} {bad[1]}", "vertices_m")


def _bad_polygons(v: np.ndarray, counts: np.ndarray) -> Optional[tuple[int, str]]:
    """Vectorised convexity check of ragged polygons; ``(index, problem)`` of the first bad one.

    The same rules as :func:`polyhop.planning.polygon.validate_convex_polygon` (no repeated or
    collinear vertex, one consistent turn direction, winding number one), for all polygons at
    once: a 500-polygon message is checked in well under a millisecond.
    """
    if len(counts) == 0:
        return None
    m = len(counts)
    ends = np.cumsum(counts)
    starts = ends - counts
    poly = np.repeat(np.arange(m), counts)
    idx = np.arange(len(v))
    nxt = idx + 1
    nxt[ends - 1] = starts
    prv = idx - 1
    prv[starts] = ends - 1
    e_next = v[nxt] - v
    e_prev = v - v[prv]
    length = np.hypot(e_next[:, 0], e_next[:, 1])
    lo = np.minimum.reduceat(v, starts, axis=0)
    hi = np.maximum.reduceat(v, starts, axis=0)
    scale = np.max(hi - lo, axis=1)[poly]
    rep = length <= _REPEAT_RTOL * scale
    if rep.any():
        return int(poly[np.argmax(rep)]), "has repeated consecutive vertices"
    cross = e_prev[:, 0] * e_next[:, 1] - e_prev[:, 1] * e_next[:, 0]
    dot = np.einsum("ij,ij->i", e_prev, e_next)
    sin = cross / (length[prv] * length)
    flat = np.abs(sin) <= _COLLINEAR_SIN
    if flat.any():
        return int(poly[np.argmax(flat)]), "has collinear vertices or folds back"
    pos = np.add.reduceat((cross > 0).astype(np.int64), starts)
    mixed = (pos != 0) & (pos != counts)
    if mixed.any():
        return int(np.argmax(mixed)), "is not convex"
    winding = np.add.reduceat(np.arctan2(cross, dot), starts) / (2 * np.pi)
    bad = np.abs(np.abs(winding) - 1.0) > 1e-6
    if bad.any():
        return int(np.argmax(bad)), "self-intersects (winds around more than once)"
    return None


@dataclass(frozen=True, kw_only=True, eq=False)
class State(Message):
    """Robot state from the robot link (control publishes it, ≈ 100–1000 Hz).

    Attributes:
        t_s: robot clock, seconds (the time base of :attr:`Reference.t0_s`).
        reduced: ``(4,)`` float64 ``[x m, y m, vx m/s, vy m/s]``, world frame: the reduced-order
            state Π(x) the planner and the MPC use (centre of mass on the floor plane).
        pos_m: ``(3,)`` float64 torso position, world frame.
        quat_wxyz: ``(4,)`` float64 torso orientation, world-from-body, scalar first.
        vel_mps: ``(3,)`` float64 torso linear velocity, world frame.
        omega_radps: ``(3,)`` float64 torso angular velocity, body frame.
        joint_pos: ``(J,)`` float64 measured joint positions, in the robot link's order
            (ARCHER: ``[foot compression m]``; the link does not report wheel angles).
        joint_vel: ``(Jv,)`` float64 measured joint velocities (ARCHER: ``[foot compression
            rate m/s, wheel 1..3 speed rad/s]``, wheel speeds relative to the torso).
        in_contact: foot on the ground (stance).
        link_ok: ``False`` when the robot link timed out and this is the last state received.
    """

    KIND: ClassVar[str] = "state"
    CODE: ClassVar[int] = 2
    t_s: float = _c(F64)
    reduced: np.ndarray = _arr("<f8", (4,))
    pos_m: np.ndarray = _arr("<f8", (3,), default_factory=lambda: np.zeros(3))
    quat_wxyz: np.ndarray = _arr("<f8", (4,), default_factory=lambda: np.array([1.0, 0, 0, 0]))
    vel_mps: np.ndarray = _arr("<f8", (3,), default_factory=lambda: np.zeros(3))
    omega_radps: np.ndarray = _arr("<f8", (3,), default_factory=lambda: np.zeros(3))
    joint_pos: np.ndarray = _arr("<f8", (None,), max_len=64, default_factory=lambda: np.zeros(0))
    joint_vel: np.ndarray = _arr("<f8", (None,), max_len=64, default_factory=lambda: np.zeros(0))
    in_contact: bool = _c(BOOL, default=False)
    link_ok: bool = _c(BOOL, default=True)

    def _validate(self) -> None:
        n = float(np.linalg.norm(self.quat_wxyz))
        if abs(n - 1.0) > 1e-3:
            self._fail("value", f"quaternion norm {n:.6g} is not 1", "quat_wxyz")


@dataclass(frozen=True, kw_only=True, eq=False)
class Goal(Message):
    """Goal of the planner: a reduced-order state.

    Attributes:
        pos_m: ``(2,)`` float64 goal position, world frame.
        vel_mps: ``(2,)`` float64 goal velocity, world frame (usually zero).
        goal_id: the sender's id for this goal (repeats of one goal share it); the planner's
            paths carry the id of the goal they answer (:attr:`GraphPath.goal_id`), which is
            how ``polyhop goal`` learns the verdict.
    """

    KIND: ClassVar[str] = "goal"
    CODE: ClassVar[int] = 3
    pos_m: np.ndarray = _arr("<f8", (2,))
    vel_mps: np.ndarray = _arr("<f8", (2,), default_factory=lambda: np.zeros(2))
    goal_id: int = _c(I64, default=0)

    @property
    def state(self) -> np.ndarray:
        """``(4,)`` ``[x, y, vx, vy]``."""
        return np.concatenate([self.pos_m, self.vel_mps])


def _check_segments(msg: Message, cp: np.ndarray, du: np.ndarray) -> None:
    if cp.shape[0] != du.shape[0]:
        msg._fail("shape", f"{cp.shape[0]} segments but {du.shape[0]} durations", "durations_s")
    if cp.shape[0] and cp.shape[1] < 2:
        msg._fail(
            "shape", f"segments need >= 2 control points, got {cp.shape[1]}", "control_points_m"
        )
    if np.any(du <= 0):
        msg._fail("value", f"durations must be > 0, min {float(du.min())!r}", "durations_s")


@dataclass(frozen=True, kw_only=True, eq=False)
class GraphPath(Message):
    """The planner's answer: a graph path and its Bézier edges (paper Algorithm 1).

    Attributes:
        plan_id: planner's counter of published plans.
        status: one of :data:`PLAN_STATUSES`.
        message: one line for a person.
        nodes: ``(K + 1, 4)`` float64 states ``[x, y, vx, vy]`` (m, m/s, world), start to goal;
            empty unless ``status == "ok"``.
        control_points_m: ``(S, p + 1, 2)`` float64, metres, world frame; ``S = K``.
        durations_s: ``(S,)`` float64 segment durations.
        t0_s: robot clock of the state the plan starts from.
        obstacles_seq: ``Header.seq`` of the obstacle message cut against (``-1``: none).
        obstacles_stamp_ns: that message's ``Header.stamp_ns`` (``-1``: none).
        cut_ms, search_ms: planner timings of this plan.
        goal_id: :attr:`Goal.goal_id` of the goal planned to (``-1``: the scenario's goal).
        goal_m: ``(4,)`` that goal ``[x, y, vx, vy]`` (empty before any).
        goal_accepted: ``False`` only on the answer that rejects a new goal (status
            ``goal_in_collision`` or ``invalid_input``: outside the workspace); the planner
            then keeps its previous goal, which the following paths carry again.
    """

    KIND: ClassVar[str] = "graph_path"
    CODE: ClassVar[int] = 4
    plan_id: int = _c(I64)
    status: str = _c(STR(32))
    message: str = _c(STR(), default="")
    nodes: np.ndarray = _arr("<f8", (None, 4), default_factory=lambda: np.zeros((0, 4)))
    control_points_m: np.ndarray = _arr(
        "<f8", (None, None, 2), default_factory=lambda: np.zeros((0, 4, 2))
    )
    durations_s: np.ndarray = _arr("<f8", (None,), default_factory=lambda: np.zeros(0))
    t0_s: float = _c(F64, default=0.0)
    obstacles_seq: int = _c(I64, default=-1)
    obstacles_stamp_ns: int = _c(I64, default=-1)
    cut_ms: float = _c(F64, default=0.0)
    search_ms: float = _c(F64, default=0.0)
    goal_id: int = _c(I64, default=-1)
    goal_m: np.ndarray = _arr("<f8", (None,), max_len=4, default_factory=lambda: np.zeros(0))
    goal_accepted: bool = _c(BOOL, default=True)

    def _validate(self) -> None:
        if self.goal_m.shape[0] not in (0, 4):
            self._fail(
                "shape",
                f"goal_m must be empty or [x, y, vx, vy], got {self.goal_m.shape[0]} values",
                "goal_m",
            )
        if self.status not in PLAN_STATUSES:
            self._fail("value", f"status {self.status!r} not in {PLAN_STATUSES}", "status")
        _check_segments(self, self.control_points_m, self.durations_s)
        s = self.control_points_m.shape[0]
        if self.status == "ok":
            if s == 0:
                self._fail("shape", "status ok needs at least one segment", "control_points_m")
            if self.nodes.shape[0] != s + 1:
                self._fail("shape", f"{self.nodes.shape[0]} nodes for {s} segments", "nodes")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def trajectory(self) -> "BezierTrajectory":
        """The path as a trajectory started at :attr:`t0_s` (robot clock)."""
        from polyhop.planning.trajectory import BezierTrajectory  # lazily: planning is heavier

        return BezierTrajectory(self.control_points_m, self.durations_s, self.t0_s)


@dataclass(frozen=True, kw_only=True, eq=False)
class Reference(Message):
    """The reference x_d(·) for the tracking controller (MPC output).

    Attributes:
        plan_id: the graph path this refines (``-1``: none).
        status: one of :data:`REFERENCE_STATUSES`.
        message: one line for a person.
        t0_s: robot clock at which the first segment starts; control evaluates at
            ``t - t0_s`` and holds the end point after the last segment.
        control_points_m: ``(S, p + 1, 2)`` float64, metres, world frame, ``S >= 1``.
        durations_s: ``(S,)`` float64 segment durations.
        obstacles_seq, obstacles_stamp_ns: provenance of the obstacle set behind the graph path
            (carried through for the obstacle-change → reference latency figure).
        graph_stamp_ns: ``Header.stamp_ns`` of that graph path (``-1``: none).
        solve_ms: MPC solve time of this reference.
        expires_s: robot clock after which control must not follow it any more: it brakes
            along it (:mod:`polyhop.control.monitor`) unless a newer one arrived (``inf``:
            control's own ``reference_timeout_s`` alone).
        certified: every piece passed :func:`polyhop.planning.safety.check` against the
            obstacles of its publication. ``False`` for a ``stop`` that no braking point could
            certify (braking is then still the best the robot can do) and for the ``hold``
            published before any obstacle set arrived (nothing to certify against; control
            follows no reference before it has obstacles of its own).
    """

    KIND: ClassVar[str] = "reference"
    CODE: ClassVar[int] = 5
    VERSION: ClassVar[int] = 2  # 2: run_id, expires_s, certified, status "stop"
    plan_id: int = _c(I64, default=-1)
    status: str = _c(STR(32))
    message: str = _c(STR(), default="")
    t0_s: float = _c(F64)
    control_points_m: np.ndarray = _arr("<f8", (None, None, 2))
    durations_s: np.ndarray = _arr("<f8", (None,))
    obstacles_seq: int = _c(I64, default=-1)
    obstacles_stamp_ns: int = _c(I64, default=-1)
    graph_stamp_ns: int = _c(I64, default=-1)
    solve_ms: float = _c(F64, default=0.0)
    expires_s: float = _c(F64_OR_INF, default=math.inf)
    certified: bool = _c(BOOL, default=True)

    def _validate(self) -> None:
        if math.isnan(self.expires_s) or self.expires_s == -math.inf:
            self._fail(
                "not_finite",
                f"expires_s must be a time or +inf, got {self.expires_s!r}",
                "expires_s",
            )
        if self.status not in REFERENCE_STATUSES:
            self._fail("value", f"status {self.status!r} not in {REFERENCE_STATUSES}", "status")
        if self.control_points_m.shape[0] == 0:
            self._fail("shape", "a reference needs at least one segment", "control_points_m")
        _check_segments(self, self.control_points_m, self.durations_s)

    def trajectory(self) -> "BezierTrajectory":
        """The reference as a trajectory started at :attr:`t0_s` (robot clock)."""
        from polyhop.planning.trajectory import BezierTrajectory

        return BezierTrajectory(self.control_points_m, self.durations_s, self.t0_s)


@dataclass(frozen=True, kw_only=True, eq=False)
class Camera(Message):
    """One camera frame (sim render → perception in sim mode).

    Attributes:
        format: a :data:`CAMERA_FORMATS` key; raw formats are row-major, no padding.
        width, height: pixels.
        data: encoded (jpeg/png) or raw bytes.
        t_s: robot/sim clock of the exposure, seconds.
    """

    KIND: ClassVar[str] = "camera"
    CODE: ClassVar[int] = 6
    format: str = _c(STR(16))
    width: int = _c(I64)
    height: int = _c(I64)
    data: bytes = _c(BYTES(MAX_CAMERA_BYTES))
    t_s: float = _c(F64, default=-1.0)

    def _validate(self) -> None:
        if self.format not in CAMERA_FORMATS:
            self._fail("value", f"format {self.format!r} not in {sorted(CAMERA_FORMATS)}", "format")
        if not (0 < self.width <= 16384 and 0 < self.height <= 16384):
            self._fail("value", f"size {self.width}x{self.height} out of range", "width")
        bpp = CAMERA_FORMATS[self.format]
        if bpp and len(self.data) != self.width * self.height * bpp:
            self._fail(
                "shape",
                f"{self.format} {self.width}x{self.height} needs "
                f"{self.width * self.height * bpp} bytes, got {len(self.data)}",
                "data",
            )
        if not bpp and not self.data:
            self._fail("shape", "empty encoded frame", "data")

    def image(self) -> np.ndarray:
        """Raw formats as ``(H, W, C)`` / ``(H, W)`` uint8 (encoded ones need a decoder)."""
        bpp = CAMERA_FORMATS[self.format]
        if not bpp:
            raise ValueError(f"{self.format} frames must be decoded (e.g. cv2.imdecode)")
        a = np.frombuffer(self.data, np.uint8)
        return (
            a.reshape(self.height, self.width)
            if bpp == 1
            else a.reshape(self.height, self.width, bpp)
        )


@dataclass(frozen=True, kw_only=True, eq=False)
class Status(Message):
    """A service heartbeat on ``status/<service>`` (≈ 4 Hz).

    Attributes:
        service: service name (the key's last part).
        health: one of :data:`HEALTH_VALUES`.
        pid: OS process id.
        rate_hz: achieved loop rate over the last window.
        target_hz: configured loop rate.
        uptime_s: seconds since the service started.
        cpu_percent: process CPU use over the last window (100 = one core).
        counters: monotonic counts (``steps``, ``overruns``, ``dropped.<kind>``, …).
        metrics: gauges (``step_ms_p99``, ``latency_ms_p50``, …).
        last_error: last error message ("" if none).
    """

    KIND: ClassVar[str] = "status"
    CODE: ClassVar[int] = 7
    service: str = _c(STR(64))
    health: str = _c(STR(16))
    pid: int = _c(I64, default=0)
    rate_hz: float = _c(F64, default=0.0)
    target_hz: float = _c(F64, default=0.0)
    uptime_s: float = _c(F64, default=0.0)
    cpu_percent: float = _c(F64, default=0.0)
    counters: dict = _c(MAP_I64, default_factory=dict)
    metrics: dict = _c(MAP_F64, default_factory=dict)
    last_error: str = _c(STR(), default="")

    def _validate(self) -> None:
        if self.health not in HEALTH_VALUES:
            self._fail("value", f"health {self.health!r} not in {HEALTH_VALUES}", "health")
        if not self.service or "/" in self.service:
            self._fail(
                "value", f"service name {self.service!r} must be non-empty, no '/'", "service"
            )


MESSAGE_TYPES: dict[str, type[Message]] = {
    c.KIND: c for c in (Obstacles, State, Goal, GraphPath, Reference, Camera, Status)
}
_BY_CODE = {c.CODE: c for c in MESSAGE_TYPES.values()}


def kind_of(kind: Union[str, type[Message]]) -> type[Message]:
    """The message class for a kind name (``"state"``) or class."""
    if isinstance(kind, type) and issubclass(kind, Message):
        return kind
    try:
        return MESSAGE_TYPES[kind]  # type: ignore[index]
    except (KeyError, TypeError):
        raise ValueError(f"unknown message kind {kind!r}; known: {sorted(MESSAGE_TYPES)}") from None


def encode(msg: Message) -> bytes:
    """The message as bytes (the only way onto the bus)."""
    cls = type(msg)
    h = msg.header
    parts = [_PRE.pack(MAGIC, cls.CODE, cls.VERSION, h.run_id, h.seq, h.stamp_ns)]
    w = Writer()
    for f in _codec_fields(cls):
        f.metadata["codec"].write(w, getattr(msg, f.name))
    parts.append(w.getvalue())
    return b"".join(parts)


def decode(kind: Union[str, type[Message]], payload: Any) -> Message:
    """Parse and validate a payload of the expected kind.

    Args:
        kind: expected kind name or class.
        payload: ``bytes``/``bytearray``/``memoryview``.

    Returns:
        The message; arrays are read-only views into ``payload``.

    Raises:
        MessageError: wrong magic, kind or version, truncated or trailing bytes, a field that
            fails its schema (dtype, shape, size, NaN) or a semantic check (e.g. a non-convex
            polygon). Nothing else, whatever the bytes.
    """
    cls = kind_of(kind)
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise MessageError(
            cls.KIND, "value", f"payload must be bytes, got {type(payload).__name__}"
        )
    r = Reader(payload)
    try:
        magic, code, version, run_id, seq, stamp = _PRE.unpack(r.take(_PRE.size, "header"))
    except WireError as e:
        raise MessageError(cls.KIND, e.reason, str(e), "header") from None
    if magic != MAGIC:
        raise MessageError(cls.KIND, "magic", f"starts with {bytes(magic)!r}, not {MAGIC!r}")
    if code != cls.CODE:
        other = _BY_CODE.get(code)
        raise MessageError(
            cls.KIND, "kind", f"payload is a {other.KIND if other else code!r} message"
        )
    if version != cls.VERSION:
        raise MessageError(
            cls.KIND,
            "version",
            f"schema version {version}, this build reads {cls.VERSION}",
            "header.version",
        )
    values: dict[str, Any] = {}
    for f in _codec_fields(cls):
        try:
            values[f.name] = f.metadata["codec"].read(r, f.name)
        except WireError as e:
            raise MessageError(
                cls.KIND, e.reason, str(e).partition(": ")[2] or str(e), f.name
            ) from None
    if r.remaining():
        raise MessageError(cls.KIND, "trailing", f"{r.remaining()} bytes after the last field")
    # Every field was read through its codec (dtype, shape, size, finiteness): skip the
    # constructor's coercion and run only the semantic checks.
    msg = object.__new__(cls)
    object.__setattr__(
        msg, "header", Header(seq=seq, stamp_ns=stamp, version=version, run_id=run_id)
    )
    for f in dataclasses.fields(cls):
        object.__setattr__(
            msg, f.name, values[f.name] if f.name in values else getattr(msg, f.name, None)
        )
    msg._validate()
    return msg
