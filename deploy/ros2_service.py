"""``polyhop service ros2``: the stack's state, obstacles and paths as ROS 2 topics, and goals
from rviz, over rmw_zenoh (docs/ros2.md).

A ROS 2 machine that runs ``rmw_zenoh_cpp`` talks zenoh itself, so no ROS installation and no
DDS bridge is needed here: this service opens a second zenoh session (a peer, connected to the
ROS side's zenoh router ``rmw_zenohd``, by default on this machine) and speaks rmw_zenoh's
conventions on it (its design document, "Topic and Service name mapping to Zenoh key
expressions" and "Graph Cache"):

* **Data keys** ``<domain_id>/<fully qualified topic without the leading />/<DDS type
  name>/<type hash>``, e.g. ``0/odom/nav_msgs::msg::dds_::Odometry_/RIHS01_3cc9…``
  (:func:`data_key`). The type hashes are RIHS01 (REP-2011) computed by ``rosbags`` from its
  ROS 2 Jazzy message definitions (:meth:`RosTypes.type_hash`); the tests compare them with the
  hashes ROS 2 itself publishes for these types.
* **Liveliness tokens** that make the node and its endpoints part of the ROS graph (``ros2
  topic list``, rviz's topic pickers): ``@ros2_lv/<domain>/<zenoh id>/<node id>/<node
  id>/NN/<enclave>/<namespace>/<node>`` for the node and ``…/<entity id>/MP|MS/…/<node>/
  <topic>/<type>/<hash>/<qos>`` for each publisher and subscription, names mangled (``/`` →
  ``%``; :func:`node_token`, :func:`entity_token`).
* **Payloads** in CDR, little-endian, XCDR1 with the 4-byte encapsulation header
  ``00 01 00 00``, serialised by ``rosbags`` (a maintained, pure-Python implementation of the
  ROS 2 message types; the optional extra ``ros2``), with the attachment every rmw_zenoh
  subscriber requires (it drops a sample without one): sequence number ``<q``, source
  timestamp ``<q`` (ns since the epoch), GID length ``B`` (16) and the 16-byte publisher GID
  (:func:`attachment`).

Topics (names relative to ``namespace``; frames: ``frame_id``, default ``map``, is the
planning frame of the scenario or site, x and y on the floor, z up, as REP-103's; the torso is
``child_frame_id``, default ``base_link``):

==================  ==================================  =========================================
``odom``            ``nav_msgs/msg/Odometry``           the state: torso pose in ``map``; twist
                                                        in ``base_link`` (the body frame, as
                                                        Odometry's convention asks)
``tf``              ``tf2_msgs/msg/TFMessage``          ``map`` → ``base_link`` (``publish_tf``)
``obstacles``       ``visualization_msgs/msg/           one closed ``LINE_STRIP`` per polygon,
                    MarkerArray``                       after a ``DELETEALL`` (no stale ones)
``plan``            ``nav_msgs/msg/Path``               the planner's graph path, sampled
``local_plan``      ``nav_msgs/msg/Path``               the MPC's reference, sampled
``goal_pose``       ``geometry_msgs/msg/PoseStamped``   subscribed: rviz's "2D Goal Pose" tool
==================  ==================================  =========================================

A goal from ``goal_pose`` (its ``header.frame_id`` must be ``frame_id`` or empty: this bridge
has no TF tree to transform with) becomes a :class:`~polyhop.deploy.messages.Goal` of the
stack (position only, at rest, a fresh ``goal_id``), put on ``polyhop/<robot>/goal`` and
repeated every ``goal_repeat_s`` until the planner's path answers it (its ``goal_id``) or
``goal_timeout_s`` passed, as ``polyhop goal`` does.

Why MarkerArray rather than ``geometry_msgs/PolygonStamped`` for the obstacles: a PolygonStamped
topic carries one polygon, and rviz's Polygon display shows one topic, so a changing number of
obstacles would need a changing number of topics; a MarkerArray carries every polygon in one
message, and its leading DELETEALL removes the polygons that went away.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import re
import secrets
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Literal, Optional

import numpy as np

from polyhop.config import ConfigError
from polyhop.deploy.messages import Goal, GraphPath, Obstacles, Reference, State
from polyhop.deploy.service import Service, ServiceContext
from polyhop.planning.bezier import bernstein

__all__ = [
    "Ros2ServiceConfig",
    "Ros2Service",
    "RosTypes",
    "TOPIC_TYPES",
    "qualified_name",
    "dds_type_name",
    "data_key",
    "mangle",
    "qos_text",
    "node_token",
    "entity_token",
    "attachment",
    "ROS_EXTRA_HINT",
]

log = logging.getLogger(__name__)

ROS_EXTRA_HINT = (
    "the ros2 service serialises ROS 2 messages with the `rosbags` package: install the "
    "extra with `pip install 'polyhop[ros2]'` (or `pip install rosbags`)"
)

#: The ROS 2 type of each topic the bridge has (the keys are the config's ``*_topic`` names).
TOPIC_TYPES = {
    "odom": "nav_msgs/msg/Odometry",
    "tf": "tf2_msgs/msg/TFMessage",
    "obstacles": "visualization_msgs/msg/MarkerArray",
    "plan": "nav_msgs/msg/Path",
    "local_plan": "nav_msgs/msg/Path",
    "goal": "geometry_msgs/msg/PoseStamped",
}

_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")  # one token of a ROS name (no "//", no "~")
_ADMIN = "@ros2_lv"  # rmw_zenoh's liveliness admin space
_NO_HASH = "TypeHashNotSupported"  # what rmw_zenoh writes on distributions without type hashes
_RELIABLE, _VOLATILE, _KEEP_LAST = 1, 2, 1  # rmw/types.h enum values (rmw_zenoh's defaults)
_DEFAULT_DEPTH = 42  # rmw_zenoh's default history depth (elided from a token when equal)


@dataclass(frozen=True, kw_only=True)
class Ros2ServiceConfig:
    """Settings of the ROS 2 bridge (docs/ros2.md). The costs quoted are rosbags' (it builds and
    serialises every pose and point in Python), measured on a loaded 2-core machine."""

    rate_hz: float = 20.0  # loop rate: odom and tf each tick there is a new state
    paths_hz: float = 5.0  # plan and local_plan at most this often (~10 ms a path of 80 poses)
    obstacles_hz: float = 2.0  # changed obstacles at most this often (~250 ms 500 polygons)
    republish_s: float = 1.0  # unchanged obstacles are put again this often (late viewers)
    domain_id: int = 0  # ROS_DOMAIN_ID of the ROS 2 side (the first chunk of every key)
    namespace: str = ""  # ROS namespace of the node and its relative topics, e.g. /archer
    node_name: str = "polyhop_bridge"  # the node ROS 2 lists (ros2 node list)
    frame_id: str = "map"  # the world (planning) frame: x, y on the floor, z up
    child_frame_id: str = "base_link"  # the robot's torso
    odom_topic: str = "odom"  # nav_msgs/msg/Odometry
    tf_topic: str = "/tf"  # tf2_msgs/msg/TFMessage: frame_id -> child_frame_id
    publish_tf: bool = True  # publish tf_topic (rviz's TF and RobotModel displays need it)
    obstacles_topic: str = "obstacles"  # visualization_msgs/msg/MarkerArray
    plan_topic: str = "plan"  # nav_msgs/msg/Path: the planner's graph path
    local_plan_topic: str = "local_plan"  # nav_msgs/msg/Path: the MPC's reference
    goal_topic: str = "goal_pose"  # geometry_msgs/msg/PoseStamped in (rviz's 2D Goal Pose)
    # the zenoh router of the ROS 2 side (`ros2 run rmw_zenoh_cpp rmw_zenohd` listens on
    # tcp/[::]:7447); retried in the background, the stack never waits for it
    connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
    listen: tuple[str, ...] = ()  # endpoints this session listens on (peer mode only)
    # peer: as an rmw_zenoh session (gossip, direct links to the ROS nodes the router names):
    # for a router on this machine; client: everything through the router, for a router on
    # another machine (its nodes listen on loopback only); the session opens once it answers
    mode: Literal["peer", "client"] = "peer"
    # type hashes in keys and tokens: rihs01 (Iron, Jazzy, Kilted, Rolling) or none (the
    # placeholder rmw_zenoh writes on Humble, which has no type hashes)
    type_hash: Literal["rihs01", "none"] = "rihs01"
    depth: int = 10  # QoS history depth the endpoints announce (reliable, volatile, keep last)
    line_width_m: float = 0.03  # obstacle outline width (Marker scale.x)
    obstacle_z_m: float = 0.0  # height at which the obstacle outlines are drawn
    curve_samples: int = 8  # poses per Bézier segment in plan and local_plan
    goal_repeat_s: float = 0.5  # a goal is put again this often until the planner answers it
    goal_timeout_s: float = 5.0  # and for at most this long
    timeout_s: float = 2.0  # inputs older than this are not published

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {self.rate_hz!r}")
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"domain_id must be 0..232 (ROS_DOMAIN_ID), got {self.domain_id!r}")
        if self.namespace not in ("", "/"):
            _check_name(self.namespace, "namespace", absolute=True)
        if not _TOKEN.match(self.node_name):
            raise ValueError(f"node_name {self.node_name!r}: letters, digits and _ only")
        for what in ("frame_id", "child_frame_id"):
            if not getattr(self, what) or any(c.isspace() for c in getattr(self, what)):
                raise ValueError(f"{what} must be a non-empty name without spaces")
        for what in TOPIC_TYPES:
            _check_name(getattr(self, f"{what}_topic"), f"{what}_topic")
        if not 1 <= self.depth <= 10_000:
            raise ValueError(f"depth must be 1..10000, got {self.depth!r}")
        if not 2 <= self.curve_samples <= 1000:
            raise ValueError(f"curve_samples must be 2..1000, got {self.curve_samples!r}")
        for what in (
            "paths_hz",
            "obstacles_hz",
            "republish_s",
            "line_width_m",
            "goal_repeat_s",
            "goal_timeout_s",
            "timeout_s",
        ):
            v = getattr(self, what)
            if not v > 0:
                raise ValueError(f"{what} must be > 0, got {v!r}")
        for e in self.connect + self.listen:
            if "/" not in e:
                raise ValueError(f"zenoh endpoint {e!r} must look like tcp/HOST:PORT")
        if self.mode == "client" and (self.listen or not self.connect):
            raise ValueError("mode client listens nowhere and needs the router in connect")

    def topic(self, what: str) -> str:
        """The fully qualified name of topic ``what`` (a :data:`TOPIC_TYPES` key)."""
        return qualified_name(self.namespace, getattr(self, f"{what}_topic"))


def _check_name(name: str, what: str, *, absolute: bool = False) -> None:
    """A ROS 2 topic name (relative or absolute) or an absolute namespace; no ``~``, no
    substitutions (the bridge resolves names itself)."""
    body = name[1:] if name.startswith("/") else name
    if absolute and not name.startswith("/"):
        raise ValueError(f"{what} {name!r} must be absolute (start with /)")
    if not body or not all(_TOKEN.match(t) for t in body.split("/")):
        raise ValueError(
            f"{what} {name!r} is not a ROS 2 name: tokens of letters, digits and _, not "
            f"starting with a digit, separated by single /"
        )


# ------------------------------------------------------------------------------ names and keys
def qualified_name(namespace: str, name: str) -> str:
    """A topic's fully qualified name: ``name`` if absolute, else under ``namespace``
    (``("", "odom")`` → ``/odom``; ``("/archer", "odom")`` → ``/archer/odom``)."""
    if name.startswith("/"):
        return name
    ns = namespace.strip("/")
    return f"/{ns}/{name}" if ns else f"/{name}"


def dds_type_name(ros_type: str) -> str:
    """The type as rmw_zenoh names it in keys (its DDS name):
    ``nav_msgs/msg/Odometry`` → ``nav_msgs::msg::dds_::Odometry_``."""
    pkg, kind, name = ros_type.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


def data_key(domain_id: int, topic: str, ros_type: str, type_hash: str) -> str:
    """The zenoh key of a topic's samples: ``<domain>/<topic without its leading
    slash>/<DDS type name>/<type hash>``."""
    return f"{domain_id}/{topic.strip('/')}/{dds_type_name(ros_type)}/{type_hash}"


def mangle(name: str) -> str:
    """A name as one key chunk of a liveliness token: every ``/`` becomes ``%``."""
    return name.replace("/", "%")


def qos_text(depth: int, *, reliability: int = _RELIABLE, durability: int = _VOLATILE) -> str:
    """A QoS profile as rmw_zenoh's liveliness tokens write it:
    ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
    <liveliness>,<lease s>,<ns>``, each value left empty where it is rmw_zenoh's default
    (reliable, volatile, keep last 42, infinite durations, automatic liveliness): reliable,
    volatile, keep last 10 is ``::,10:,:,:,,``."""
    rel = "" if reliability == _RELIABLE else str(reliability)
    dur = "" if durability == _VOLATILE else str(durability)
    dep = "" if depth == _DEFAULT_DEPTH else str(depth)
    return f"{rel}:{dur}:,{dep}:,:,:,,"


def node_token(
    domain_id: int, zid: str, node_id: int, namespace: str, node: str, enclave: str = "/"
) -> str:
    """The liveliness token of a node:
    ``@ros2_lv/<domain>/<zid>/<node id>/<node id>/NN/<enclave>/<namespace>/<node>`` (the
    root namespace and the default enclave ``/`` mangle to ``%``)."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    return (
        f"{_ADMIN}/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle(enclave)}/{mangle(ns)}/{node}"
    )


def entity_token(
    domain_id: int,
    zid: str,
    node_id: int,
    entity_id: int,
    kind: Literal["MP", "MS"],
    namespace: str,
    node: str,
    topic: str,
    ros_type: str,
    type_hash: str,
    qos: str,
    enclave: str = "/",
) -> str:
    """The liveliness token of a publisher (``MP``) or subscription (``MS``):
    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>/
    <topic>/<DDS type name>/<type hash>/<qos>``."""
    head = node_token(domain_id, zid, node_id, namespace, node, enclave).split("/")
    head[4], head[5] = str(entity_id), kind
    return "/".join(head + [mangle(topic), dds_type_name(ros_type), type_hash, qos])


def attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """What rmw_zenoh expects with every sample: sequence number and source timestamp
    (little-endian int64), the GID's length (one byte, 16) and the GID."""
    if len(gid) != 16:
        raise ValueError(f"a publisher GID has 16 bytes, got {len(gid)}")
    return struct.pack("<qqB", seq, stamp_ns, 16) + gid


def gid_of(token: str) -> bytes:
    """A publisher's GID: 16 bytes hashed from its liveliness token (rmw_zenoh hashes the same
    string with XXH3-128; any stable 16 bytes unique to the endpoint serve)."""
    return hashlib.blake2b(token.encode(), digest_size=16).digest()


# ------------------------------------------------------------------------------ CDR
class RosTypes:
    """The ROS 2 message types of the bridge and their CDR form, through ``rosbags``
    (``Stores.ROS2_JAZZY``: the same definitions and type hashes from Iron to Rolling for
    these types).

    Raises:
        ConfigError: ``rosbags`` is not installed (:data:`ROS_EXTRA_HINT`).
    """

    def __init__(self) -> None:
        try:
            from rosbags.typesys import Stores, get_typestore
        except ImportError:
            raise ConfigError(ROS_EXTRA_HINT, source="polyhop service ros2") from None
        self.store = get_typestore(Stores.ROS2_JAZZY)
        self.t = self.store.types

    def type_hash(self, ros_type: str) -> str:
        """``RIHS01_<sha256 hex>`` of ``ros_type``'s type description (REP-2011)."""
        return str(self.store.hash_rihs01(ros_type))

    def serialize(self, msg: Any, ros_type: str) -> bytes:
        """Little-endian CDR with its encapsulation header."""
        return bytes(self.store.serialize_cdr(msg, ros_type))

    def deserialize(self, data: bytes, ros_type: str) -> Any:
        return self.store.deserialize_cdr(data, ros_type)

    # -- the messages -----------------------------------------------------------------------
    def header(self, stamp_ns: int, frame_id: str) -> Any:
        t = self.t
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return t["std_msgs/msg/Header"](
            stamp=t["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec), frame_id=frame_id
        )

    def _pose(self, xyz, quat_xyzw) -> Any:
        t = self.t
        return t["geometry_msgs/msg/Pose"](
            position=t["geometry_msgs/msg/Point"](
                x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])
            ),
            orientation=t["geometry_msgs/msg/Quaternion"](
                x=float(quat_xyzw[0]),
                y=float(quat_xyzw[1]),
                z=float(quat_xyzw[2]),
                w=float(quat_xyzw[3]),
            ),
        )

    def _vector(self, v) -> Any:
        return self.t["geometry_msgs/msg/Vector3"](x=float(v[0]), y=float(v[1]), z=float(v[2]))

    def odometry(self, st: State, frame_id: str, child_frame_id: str) -> Any:
        """The state as Odometry: pose of the torso in ``frame_id``, twist in the body frame
        (``child_frame_id``): the linear velocity rotated from the world frame, the angular
        one as the state has it (body frame)."""
        t = self.t
        q = np.asarray(st.quat_wxyz, dtype=float)
        v_body = _rotation_wxyz(q).T @ np.asarray(st.vel_mps, dtype=float)
        return t["nav_msgs/msg/Odometry"](
            header=self.header(st.header.stamp_ns, frame_id),
            child_frame_id=child_frame_id,
            pose=t["geometry_msgs/msg/PoseWithCovariance"](
                pose=self._pose(st.pos_m, _xyzw(q)), covariance=np.zeros(36)
            ),
            twist=t["geometry_msgs/msg/TwistWithCovariance"](
                twist=t["geometry_msgs/msg/Twist"](
                    linear=self._vector(v_body), angular=self._vector(st.omega_radps)
                ),
                covariance=np.zeros(36),
            ),
        )

    def transform(self, st: State, frame_id: str, child_frame_id: str) -> Any:
        """``frame_id`` → ``child_frame_id`` (the torso) as a one-transform TFMessage."""
        t = self.t
        q = _xyzw(np.asarray(st.quat_wxyz, dtype=float))
        return t["tf2_msgs/msg/TFMessage"](
            transforms=[
                t["geometry_msgs/msg/TransformStamped"](
                    header=self.header(st.header.stamp_ns, frame_id),
                    child_frame_id=child_frame_id,
                    transform=t["geometry_msgs/msg/Transform"](
                        translation=self._vector(st.pos_m),
                        rotation=t["geometry_msgs/msg/Quaternion"](
                            x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])
                        ),
                    ),
                )
            ]
        )

    def markers(self, ob: Obstacles, frame_id: str, width_m: float, z_m: float) -> Any:
        """A DELETEALL, then one closed LINE_STRIP per polygon (ids 0.., namespace
        ``obstacles``, red, lasting until replaced). Stamped 0, which rviz reads as "the latest
        transform": the same bytes can be put again while the polygons do not change."""
        t = self.t
        Marker = t["visualization_msgs/msg/Marker"]
        hdr = self.header(0, frame_id)
        out = [self._marker(Marker, hdr, 0, Marker.DELETEALL, [], width_m)]
        Point = t["geometry_msgs/msg/Point"]
        for i, poly in enumerate(ob.polygons):
            ring = [Point(x=float(x), y=float(y), z=z_m) for x, y in poly.tolist()]
            out.append(self._marker(Marker, hdr, i, Marker.ADD, ring + ring[:1], width_m))
        return t["visualization_msgs/msg/MarkerArray"](markers=out)

    def _marker(self, Marker, hdr, i: int, action: int, points: list, width_m: float) -> Any:
        t = self.t
        return Marker(
            header=hdr,
            ns="obstacles",
            id=i,
            type=Marker.LINE_STRIP,
            action=action,
            pose=self._pose((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)),
            scale=t["geometry_msgs/msg/Vector3"](x=width_m, y=0.0, z=0.0),
            color=t["std_msgs/msg/ColorRGBA"](r=0.86, g=0.24, b=0.24, a=1.0),
            lifetime=t["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
            frame_locked=False,
            points=points,
            colors=[],
            texture_resource="",
            texture=t["sensor_msgs/msg/CompressedImage"](
                header=self.header(0, ""), format="", data=np.zeros(0, dtype=np.uint8)
            ),
            uv_coordinates=[],
            text="",
            mesh_resource="",
            mesh_file=t["visualization_msgs/msg/MeshFile"](
                filename="", data=np.zeros(0, dtype=np.uint8)
            ),
            mesh_use_embedded_materials=False,
        )

    def path(self, points: np.ndarray, stamp_ns: int, frame_id: str) -> Any:
        """``(N, 2)`` points (m, ``frame_id``) as a Path on the floor, each pose heading along
        the curve (the direction to the next point; the last keeps the one before)."""
        t = self.t
        hdr = self.header(stamp_ns, frame_id)
        yaw = _headings(points)
        poses = [
            t["geometry_msgs/msg/PoseStamped"](
                header=hdr,
                pose=self._pose((x, y, 0.0), (0.0, 0.0, math.sin(a / 2), math.cos(a / 2))),
            )
            for (x, y), a in zip(points.tolist(), yaw.tolist())
        ]
        return t["nav_msgs/msg/Path"](header=hdr, poses=poses)


def _xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.array([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])


def _rotation_wxyz(q: np.ndarray) -> np.ndarray:
    """World-from-body rotation matrix of a unit quaternion ``[w, x, y, z]``."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _headings(points: np.ndarray) -> np.ndarray:
    """The direction from each point to the next (radians); repeated points keep the last."""
    n = len(points)
    if n < 2:
        return np.zeros(n)
    d = np.diff(points, axis=0)
    yaw = np.arctan2(d[:, 1], d[:, 0])
    moving = np.hypot(d[:, 0], d[:, 1]) > 1e-12
    for i in range(1, len(yaw)):  # a zero-length step (a rest) keeps the heading before it
        if not moving[i]:
            yaw[i] = yaw[i - 1]
    return np.append(yaw, yaw[-1])


def sample_curve(cp: np.ndarray, n: int) -> np.ndarray:
    """``(S, p + 1, 2)`` Bézier control points → ``(S * n, 2)`` points along the chain."""
    cp = np.asarray(cp, dtype=float)
    if len(cp) == 0:
        return np.zeros((0, 2))
    b = bernstein(cp.shape[1] - 1, np.linspace(0.0, 1.0, n))  # (n, p + 1)
    return np.einsum("nj,sjd->snd", b, cp).reshape(-1, 2)


# ------------------------------------------------------------------------------ the service
@dataclass
class _Endpoint:
    """One publisher or subscription on the ROS side."""

    what: str  # a TOPIC_TYPES key
    topic: str  # fully qualified
    ros_type: str
    key: str
    token: str
    gid: bytes
    handle: Any = None  # the zenoh publisher or subscriber
    liveliness: Any = None  # its liveliness token
    seq: int = 0


class Ros2Service(Service):
    """The bridge; see the module docstring."""

    NAME = "ros2"
    CONFIG = Ros2ServiceConfig

    def __init__(self, config: Ros2ServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.inbox = ctx.inbox()
        self.types: Optional[RosTypes] = None
        self.session: Any = None  # the ROS side's zenoh session, once open
        self.zid = ""
        self._opening: Optional[threading.Thread] = None
        self._opened: list = []  # what the opening thread produced: [session] or [error]
        self._closed = False
        self.endpoints: dict[str, _Endpoint] = {}
        self._node_token: Any = None
        self._goal_pub: Any = None
        self._lock = threading.Lock()
        self._incoming: Optional[tuple[float, float]] = None  # the newest goal from ROS (x, y)
        self._goal: Optional[Goal] = None  # the goal being forwarded, until answered
        self._goal_since = 0.0
        self._goal_last_put = -math.inf
        self._answer: Optional[GraphPath] = None  # the planner's path that answered self._goal
        self._seen: dict[str, int] = {}  # input -> Header.seq of the message last published
        self._due: dict[str, float] = {}  # input -> when it may be published again
        self._obstacles: Optional[tuple[np.ndarray, np.ndarray, bytes, float]] = None
        self._next_link_check = 0.0
        self._logged: set[str] = set()

    @classmethod
    def check(cls, config: Any, *, mode: str, scenario: Any, site: Any) -> None:
        """``rosbags`` must be importable (the ``ros2`` extra)."""
        RosTypes()

    # -- start and stop ----------------------------------------------------------------------
    def configure(self) -> None:
        self.types = RosTypes()
        c = self.config
        bus = self.ctx.bus
        for name, kind in (("state", State), ("obstacles", Obstacles), ("reference", Reference)):
            bus.subscribe(self.inbox, name, kind, timeout_s=c.timeout_s)
        # every path, through a hook: the answer to a forwarded goal may be followed by the
        # next path before a step looks
        bus.subscribe(
            self.inbox, "graph_path", GraphPath, timeout_s=c.timeout_s, on_message=self._on_path
        )
        self._goal_pub = bus.publisher(Goal)
        self.warm_up()
        cfg = self._session_config()  # a bad endpoint is a ConfigError here, not in a thread
        self._opening = threading.Thread(
            target=self._open, args=(cfg,), name="ros2-session", daemon=True
        )
        self._opening.start()
        self._opening.join(timeout=2.0)  # a peer opens at once; a client once the router answers
        self._attach()
        if self.session is None:
            log.info(
                "ros2: waiting for the ROS side's zenoh router at %s (mode client)",
                ", ".join(c.connect),
            )

    def _session_config(self) -> Any:
        """rmw_zenoh's session settings (no multicast scouting, gossip on), connected to the ROS
        side's router and retrying in the background, in ``mode``."""
        import zenoh

        c = self.config
        settings: list[tuple[str, Any]] = [
            ("mode", c.mode),
            ("connect/endpoints", list(c.connect)),
            ("scouting/multicast/enabled", False),
            ("connect/timeout_ms", -1),
            ("connect/exit_on_failure", False),
        ]
        if c.mode == "peer":
            settings += [
                ("listen/endpoints", list(c.listen)),
                ("scouting/gossip/enabled", True),
                ("open/return_conditions/connect_scouted", False),
            ]
        try:
            cfg = zenoh.Config()
            for path, value in settings:
                cfg.insert_json5(path, json.dumps(value))
        except Exception as e:
            raise ConfigError(
                f"not a usable zenoh session for the ROS side (mode {c.mode}, connect "
                f"{list(c.connect)}, listen {list(c.listen)}): {e}",
                source="polyhop service ros2",
            ) from None
        return cfg

    def _open(self, cfg: Any) -> None:
        """The opening thread (a client's open waits for its router)."""
        import zenoh

        try:
            session = zenoh.open(cfg)
        except Exception as e:
            self._opened.append(e)
            return
        with self._lock:
            closed = self._closed
            if not closed:
                self._opened.append(session)
        if closed:  # the service stopped meanwhile
            session.close()

    def _attach(self) -> None:
        """Take the session the thread opened, if it did: declare the node and its endpoints.

        Raises:
            ConfigError: the session could not be opened (an endpoint zenoh cannot use).
        """
        if self.session is not None:
            return
        with self._lock:
            got = self._opened[0] if self._opened else None
        if got is None:
            return
        c = self.config
        if isinstance(got, Exception):
            raise ConfigError(
                f"cannot open the ROS 2 side's zenoh session (mode {c.mode}, connect "
                f"{list(c.connect)}, listen {list(c.listen)}): {got}",
                source="polyhop service ros2",
            )
        self.session = got
        self.zid = str(got.zid())
        self._declare()
        log.info(
            "ros2: node %s on ROS domain %d (zenoh %s %s, connecting to %s): %s",
            qualified_name(c.namespace, c.node_name),
            c.domain_id,
            c.mode,
            self.zid,
            ", ".join(c.connect) or "nobody",
            ", ".join(f"{e.topic} [{e.ros_type}]" for e in self.endpoints.values()),
        )

    def _declare(self) -> None:
        import zenoh

        c = self.config
        assert self.types is not None
        self._node_token = self.session.liveliness().declare_token(
            node_token(c.domain_id, self.zid, 0, c.namespace, c.node_name)
        )
        wanted = [w for w in TOPIC_TYPES if w != "tf" or c.publish_tf]
        qos = qos_text(c.depth)
        for entity_id, what in enumerate(wanted, start=1):
            ros_type = TOPIC_TYPES[what]
            h = self.types.type_hash(ros_type) if c.type_hash == "rihs01" else _NO_HASH
            topic = c.topic(what)
            kind: Literal["MP", "MS"] = "MS" if what == "goal" else "MP"
            token = entity_token(
                c.domain_id,
                self.zid,
                0,
                entity_id,
                kind,
                c.namespace,
                c.node_name,
                topic,
                ros_type,
                h,
                qos,
            )
            key = data_key(c.domain_id, topic, ros_type, h)
            ep = _Endpoint(what, topic, ros_type, key, token, gid_of(token))
            if kind == "MS":
                ep.handle = self.session.declare_subscriber(ep.key, self._on_goal_sample)
            else:
                ep.handle = self.session.declare_publisher(
                    ep.key,
                    encoding=zenoh.Encoding.APPLICATION_CDR.with_schema(ros_type),
                    congestion_control=zenoh.CongestionControl.DROP,
                )
            ep.liveliness = self.session.liveliness().declare_token(token)
            self.endpoints[what] = ep

    def shutdown(self) -> None:
        for ep in self.endpoints.values():
            for h in (ep.liveliness, ep.handle):
                try:
                    if h is not None:
                        h.undeclare()
                except Exception:  # already gone with the session
                    pass
        self.endpoints.clear()
        if self._node_token is not None:
            try:
                self._node_token.undeclare()
            except Exception:
                pass
            self._node_token = None
        with self._lock:
            self._closed = True
        s, self.session = self.session, None
        if s is not None:
            try:
                s.close()
            except Exception:
                pass
        super().shutdown()

    # -- ROS -> polyhop ----------------------------------------------------------------------
    def _on_goal_sample(self, sample) -> None:
        """zenoh's thread: a PoseStamped from the ROS side, kept until the next step."""
        self.counters["ros_goals_received"] += 1
        try:
            msg = self.types.deserialize(sample.payload.to_bytes(), TOPIC_TYPES["goal"])
            frame = str(msg.header.frame_id)
            x, y = float(msg.pose.position.x), float(msg.pose.position.y)
        except Exception as e:  # whatever the bytes, never raise into zenoh
            self._reject("cdr", f"a {TOPIC_TYPES['goal']} that does not decode ({e})")
            return
        if frame not in ("", self.config.frame_id):
            self._reject(
                "frame",
                f"a goal in frame {frame!r}: this bridge takes goals in {self.config.frame_id!r} "
                f"only (it has no TF tree); set rviz's fixed frame to {self.config.frame_id!r}",
            )
            return
        if not (math.isfinite(x) and math.isfinite(y)):
            self._reject("value", f"a goal at ({x}, {y})")
            return
        with self._lock:
            self._incoming = (x, y)

    def _on_path(self, msg: GraphPath, _recv_ns: int) -> None:
        """zenoh's thread: keep the path that answers the goal being forwarded."""
        with self._lock:
            g = self._goal
            if g is not None and msg.goal_id == g.goal_id and self._answer is None:
                self._answer = msg

    def _reject(self, reason: str, detail: str) -> None:
        self.counters[f"ros_goals_dropped.{reason}"] += 1
        self._once(f"reject.{reason}", logging.WARNING, f"ros2: dropped {detail}")

    def _once(self, key: str, level: int, text: str) -> None:
        if key not in self._logged:
            self._logged.add(key)
            log.log(level, "%s (further ones are only counted)", text)

    def _forward_goal(self, now_s: float) -> None:
        with self._lock:
            incoming, self._incoming = self._incoming, None
            if incoming is not None:  # a newer goal replaces the one being forwarded
                self._goal = Goal(
                    header=self._goal_pub.header(),
                    pos_m=list(incoming),
                    goal_id=secrets.randbits(62) + 1,
                )
                self._answer = None
            answer = self._answer
        if incoming is not None:
            self._goal_since, self._goal_last_put = now_s, -math.inf
            log.info(
                "ros2: goal (%.2f, %.2f) from %s, id %d",
                incoming[0],
                incoming[1],
                self.endpoints["goal"].topic,
                self._goal.goal_id,
            )
        g = self._goal
        if g is None:
            return
        if answer is not None:
            self.counters["goals_answered"] += 1
            if not answer.goal_accepted:
                self.counters["goals_refused"] += 1
                log.warning("ros2: the planner refused goal %d: %s", g.goal_id, answer.message)
            with self._lock:
                self._goal = None
            return
        if now_s - self._goal_since > self.config.goal_timeout_s:
            self.counters["goals_unanswered"] += 1
            log.warning(
                "ros2: no answer from the planner to goal %d within %.1f s (is it running?)",
                g.goal_id,
                self.config.goal_timeout_s,
            )
            with self._lock:
                self._goal = None
            return
        if now_s - self._goal_last_put >= self.config.goal_repeat_s:
            if self._goal_last_put != -math.inf:  # a repeat: the same goal, a new header
                g = Goal(
                    header=self._goal_pub.header(),
                    pos_m=g.pos_m,
                    vel_mps=g.vel_mps,
                    goal_id=g.goal_id,
                )
            self._goal_pub.put(g)
            self._goal_last_put = now_s
            self.counters["goals_put"] += 1

    # -- polyhop -> ROS ----------------------------------------------------------------------
    def _put(self, what: str, msg: Any) -> None:
        assert self.types is not None
        self._put_bytes(what, self.types.serialize(msg, TOPIC_TYPES[what]))

    def _put_bytes(self, what: str, data: bytes) -> None:
        ep = self.endpoints.get(what)
        if ep is None:
            return
        ep.handle.put(data, attachment=attachment(ep.seq, time.time_ns(), ep.gid))
        ep.seq += 1
        self.counters[f"published.{what}"] += 1

    def _latest(self, name: str, now_s: float, hz: Optional[float] = None):
        """The input's newest message if it is fresh, not published yet and (``hz``) its
        topic's rate allows one now; else ``None``."""
        got = self.inbox.get(name, mark=False)
        if got.msg is None or not got.fresh or self._seen.get(name) == got.msg.header.seq:
            return None
        if hz is not None:
            if now_s < self._due.get(name, -math.inf):
                return None
            self._due[name] = now_s + 1.0 / hz
        self._seen[name] = got.msg.header.seq
        return got.msg

    def warm_up(self) -> None:
        """Serialise one message of each type: rosbags generates its code on first use (0.1 to
        2 s on a loaded machine), which belongs to the start, not to a step."""
        assert self.types is not None
        st = State(t_s=0.0, reduced=[0.0, 0.0, 0.0, 0.0])
        c = self.config
        ob = Obstacles.from_polygons([[[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]], source="warm-up")
        for msg, ros_type in (
            (self.types.odometry(st, c.frame_id, c.child_frame_id), TOPIC_TYPES["odom"]),
            (self.types.transform(st, c.frame_id, c.child_frame_id), TOPIC_TYPES["tf"]),
            (self.types.markers(ob, c.frame_id, c.line_width_m, 0.0), TOPIC_TYPES["obstacles"]),
            (self.types.path(np.zeros((2, 2)), 0, c.frame_id), TOPIC_TYPES["plan"]),
        ):
            self.types.deserialize(self.types.serialize(msg, ros_type), ros_type)

    def step(self, now_s: float) -> None:
        c = self.config
        assert self.types is not None
        if self.session is None:
            self._attach()
            if self.session is None:  # a client waiting for its router
                self._check_link()
                return
        self._forward_goal(now_s)
        st = self._latest("state", now_s)
        if st is not None:
            self._put("odom", self.types.odometry(st, c.frame_id, c.child_frame_id))
            if c.publish_tf:
                self._put("tf", self.types.transform(st, c.frame_id, c.child_frame_id))
        self._step_obstacles(now_s)
        gp = self._latest("graph_path", now_s, c.paths_hz)
        if gp is not None:
            pts = sample_curve(gp.control_points_m, c.curve_samples) if gp.ok else np.zeros((0, 2))
            self._put("plan", self.types.path(pts, gp.header.stamp_ns, c.frame_id))
        ref = self._latest("reference", now_s, c.paths_hz)
        if ref is not None:
            pts = sample_curve(ref.control_points_m, c.curve_samples)
            self._put("local_plan", self.types.path(pts, ref.header.stamp_ns, c.frame_id))
        if now_s >= self._next_link_check:
            self._next_link_check = now_s + 1.0
            self._check_link()

    def _step_obstacles(self, now_s: float) -> None:
        """New polygons at most ``obstacles_hz``; the same ones again every ``republish_s``
        (the bytes of the last time: the producers repeat an unchanged set at 4-10 Hz, and
        serialising it costs)."""
        c = self.config
        assert self.types is not None
        got = self.inbox.get("obstacles", mark=False)
        if got.msg is None or not got.fresh:
            return
        ob, last = got.msg, self._obstacles
        same = (
            last is not None
            and np.array_equal(last[0], ob.counts)
            and np.array_equal(last[1], ob.vertices_m)
        )
        if not same and now_s >= self._due.get("obstacles", -math.inf):
            data = self.types.serialize(
                self.types.markers(ob, c.frame_id, c.line_width_m, c.obstacle_z_m),
                TOPIC_TYPES["obstacles"],
            )
            self._put_bytes("obstacles", data)
            self._obstacles = (ob.counts.copy(), ob.vertices_m.copy(), data, now_s)
            self._due["obstacles"] = now_s + 1.0 / c.obstacles_hz
        elif same and last is not None and now_s - last[3] >= c.republish_s:
            self._put_bytes("obstacles", last[2])
            self._obstacles = (last[0], last[1], last[2], now_s)

    def _check_link(self) -> None:
        """Health: ``degraded`` while this session reaches no other zenoh node (the ROS side's
        router not running or not reachable)."""
        links = 0
        if self.session is not None:
            info = self.session.info
            links = len(list(info.routers_zid())) + len(list(info.peers_zid()))
        self.metrics["ros_zenoh_links"] = float(links)
        if links:
            self.health, self.last_error = "ok", ""
            return
        self.health = "degraded"
        self.last_error = (
            f"no zenoh router of the ROS 2 side at {', '.join(self.config.connect) or '(none)'}: "
            f"start one with `ros2 run rmw_zenoh_cpp rmw_zenohd` (retrying)"
        )
        self._once("link", logging.WARNING, f"ros2: {self.last_error}")
