"""The ros2 bridge (deploy/ros2_service.py) against rmw_zenoh's documented conventions.

* Key expressions and liveliness tokens: rmw_zenoh's design document's own examples, and the
  bridge's endpoints for a domain id and a namespace, as literal strings.
* Type hashes: the RIHS01 values ROS 2 (Jazzy) publishes for these types, as literals.
* Payloads: what the bridge serialises (with rosbags) is decoded here by an independent CDR
  reader written from the XCDR1 rules (little-endian, 4-byte encapsulation header, primitives
  aligned to their size from the end of that header, strings as length with NUL, sequences as
  a count); a PoseStamped is also checked byte for byte against a hand-assembled vector.
* End to end over zenoh loopback: a "ROS node" session sees the tokens and the samples (with
  rmw_zenoh's attachment), and a PoseStamped it puts on the goal key reaches the planner's goal
  input on the stack's (memory) bus.
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rosbags")
zenoh = pytest.importorskip("zenoh")

from polyhop.config import ConfigError, load_config  # noqa: E402
from polyhop.deploy import ros2_service as r2  # noqa: E402
from polyhop.deploy.bus import encoding_for  # noqa: E402
from polyhop.deploy.memory_bus import MemoryNetwork  # noqa: E402
from polyhop.deploy.messages import (  # noqa: E402
    Goal,
    GraphPath,
    Header,
    Obstacles,
    Reference,
    State,
)
from polyhop.deploy.registry import default_config_path, service_class  # noqa: E402
from polyhop.deploy.service import ServiceContext  # noqa: E402

from .conftest import free_ports  # noqa: E402

#: What ROS 2 publishes for these types (``ros2 topic info -v``; the type description files
#: of Jazzy's interface packages), the same from Iron to Rolling.
ROS_HASHES = {
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "visualization_msgs/msg/MarkerArray": (
        "RIHS01_86cb8800b6fb05b5eff1abd7a56f62a5641d3ae9a1c29e78e67e704f1d067dcf"
    ),
    "geometry_msgs/msg/PoseStamped": (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
}
STRING = ROS_HASHES["std_msgs/msg/String"]


# ------------------------------------------------------------------ an independent CDR reader
class Cdr:
    """XCDR1 little-endian reader (no rosbags): what a ROS 2 subscriber's typesupport does."""

    def __init__(self, data: bytes) -> None:
        assert data[:4] == b"\x00\x01\x00\x00", f"encapsulation {data[:4].hex()} is not CDR_LE"
        self.b = data[4:]
        self.o = 0

    def _prim(self, fmt: str) -> float | int:
        size = struct.calcsize(fmt)
        self.o += (-self.o) % size  # aligned to its size, from the end of the header
        (v,) = struct.unpack_from("<" + fmt, self.b, self.o)
        self.o += size
        return v

    def i32(self) -> int:
        return int(self._prim("i"))

    def u32(self) -> int:
        return int(self._prim("I"))

    def f32(self) -> float:
        return float(self._prim("f"))

    def f64(self) -> float:
        return float(self._prim("d"))

    def boolean(self) -> bool:
        v = int(self._prim("B"))
        assert v in (0, 1)
        return bool(v)

    def string(self) -> str:
        n = self.u32()
        raw = self.b[self.o : self.o + n]
        assert n >= 1 and raw[-1:] == b"\x00", "a CDR string ends with its NUL"
        self.o += n
        return raw[:-1].decode()

    def octets(self) -> bytes:
        n = self.u32()
        raw = self.b[self.o : self.o + n]
        self.o += n
        return raw

    def done(self) -> None:
        assert self.o == len(self.b), f"{len(self.b) - self.o} bytes left over"

    # -- the types ----------------------------------------------------------------------
    def time(self) -> tuple[int, int]:
        return self.i32(), self.u32()

    def header(self) -> dict:
        return {"stamp": self.time(), "frame_id": self.string()}

    def vec3(self) -> tuple[float, float, float]:
        return self.f64(), self.f64(), self.f64()

    def quat(self) -> tuple[float, float, float, float]:
        return self.f64(), self.f64(), self.f64(), self.f64()

    def pose(self) -> dict:
        return {"position": self.vec3(), "orientation": self.quat()}

    def pose_stamped(self) -> dict:
        return {"header": self.header(), "pose": self.pose()}

    def odometry(self) -> dict:
        out = {"header": self.header(), "child_frame_id": self.string(), "pose": self.pose()}
        out["pose_cov"] = [self.f64() for _ in range(36)]
        out["linear"], out["angular"] = self.vec3(), self.vec3()
        out["twist_cov"] = [self.f64() for _ in range(36)]
        return out

    def path(self) -> dict:
        hdr = self.header()
        return {"header": hdr, "poses": [self.pose_stamped() for _ in range(self.u32())]}

    def tf(self) -> list[dict]:
        out = []
        for _ in range(self.u32()):
            hdr, child = self.header(), self.string()
            out.append({"header": hdr, "child": child, "t": self.vec3(), "q": self.quat()})
        return out

    def marker(self) -> dict:
        m = {"header": self.header(), "ns": self.string()}
        m["id"], m["type"], m["action"] = self.i32(), self.i32(), self.i32()
        m["pose"], m["scale"] = self.pose(), self.vec3()
        m["color"] = (self.f32(), self.f32(), self.f32(), self.f32())
        m["lifetime"], m["frame_locked"] = self.time(), self.boolean()
        m["points"] = [self.vec3() for _ in range(self.u32())]
        m["colors"] = [(self.f32(), self.f32(), self.f32(), self.f32()) for _ in range(self.u32())]
        m["texture_resource"] = self.string()
        m["texture"] = (self.header(), self.string(), self.octets())  # CompressedImage
        m["uv"] = [(self.f32(), self.f32()) for _ in range(self.u32())]
        m["text"], m["mesh_resource"] = self.string(), self.string()
        m["mesh_file"] = (self.string(), self.octets())  # MeshFile
        m["mesh_use_embedded_materials"] = self.boolean()
        return m

    def marker_array(self) -> list[dict]:
        return [self.marker() for _ in range(self.u32())]


def _decode(data: bytes, what: str):
    r = Cdr(data)
    out = {
        "odom": r.odometry,
        "tf": r.tf,
        "obstacles": r.marker_array,
        "plan": r.path,
        "local_plan": r.path,
        "goal": r.pose_stamped,
    }[what]()
    r.done()
    return out


def pose_stamped_bytes(x: float, y: float, frame: str = "map", sec: int = 7) -> bytes:
    """A PoseStamped as rviz's goal tool would send it, assembled by hand."""
    name = frame.encode() + b"\x00"
    body = struct.pack("<iII", sec, 5, len(name)) + name
    body += b"\x00" * ((-len(body)) % 8)  # the doubles are 8-aligned
    body += struct.pack("<7d", x, y, 0.0, 0.0, 0.0, 0.0, 1.0)
    return b"\x00\x01\x00\x00" + body


# ------------------------------------------------------------------ names, keys, tokens
def test_keys_and_tokens_are_rmw_zenohs_documented_examples() -> None:
    """rmw_zenoh's design document ("Topic and Service name mapping", "Graph Cache") gives
    these strings for demo_nodes_cpp's talker and listener."""
    t = "std_msgs/msg/String"
    assert r2.dds_type_name(t) == "std_msgs::msg::dds_::String_"
    assert r2.data_key(0, "/chatter", t, STRING) == (
        "0/chatter/std_msgs::msg::dds_::String_/" + STRING
    )
    assert r2.data_key(0, r2.qualified_name("/robot1", "chatter"), t, STRING) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING
    )
    zid = "aac3178e146ba6f1fc6e6a4085e77f21"
    assert r2.node_token(2, zid, 0, "", "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    assert r2.entity_token(
        2, zid, 0, 10, "MS", "", "listener", "/chatter", t, STRING, r2.qos_text(10)
    ) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING + "/::,10:,:,:,,"
    )
    talker = "8b20917502ee955ac4476e0266340d5c"
    assert r2.entity_token(
        2, talker, 0, 10, "MP", "/", "talker", "/chatter", t, STRING, r2.qos_text(7)
    ) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        "std_msgs::msg::dds_::String_/" + STRING + "/::,7:,:,:,,"
    )
    # rmw_zenoh leaves out what equals its defaults (reliable, volatile, keep last 42)
    assert r2.qos_text(42) == "::,:,:,:,,"
    assert r2.qos_text(5, reliability=2, durability=1) == "2:1:,5:,:,:,,"


def test_the_bridges_keys_for_a_domain_and_a_namespace() -> None:
    cfg = r2.Ros2ServiceConfig(domain_id=7, namespace="/archer")
    assert cfg.topic("odom") == "/archer/odom"
    assert cfg.topic("tf") == "/tf"  # absolute: not under the namespace
    assert cfg.topic("goal") == "/archer/goal_pose"
    odom = ROS_HASHES["nav_msgs/msg/Odometry"]
    assert r2.data_key(7, cfg.topic("odom"), "nav_msgs/msg/Odometry", odom) == (
        "7/archer/odom/nav_msgs::msg::dds_::Odometry_/" + odom
    )
    assert r2.node_token(7, "ab12", 0, cfg.namespace, cfg.node_name) == (
        "@ros2_lv/7/ab12/0/0/NN/%/%archer/polyhop_bridge"
    )
    assert r2.entity_token(
        7,
        "ab12",
        0,
        3,
        "MP",
        "/archer/",
        "polyhop_bridge",
        "/archer/obstacles",
        "visualization_msgs/msg/MarkerArray",
        "TypeHashNotSupported",
        r2.qos_text(10),
    ) == (
        "@ros2_lv/7/ab12/0/3/MP/%/%archer/polyhop_bridge/%archer%obstacles/"
        "visualization_msgs::msg::dds_::MarkerArray_/TypeHashNotSupported/::,10:,:,:,,"
    )
    for bad in (
        {"namespace": "archer"},  # a namespace is absolute
        {"odom_topic": "od om"},
        {"odom_topic": "a//b"},
        {"odom_topic": "1odom"},
        {"goal_topic": "~/goal"},
        {"node_name": "a/b"},
        {"domain_id": 233},
        {"connect": ("localhost",)},
    ):
        with pytest.raises(ValueError):
            r2.Ros2ServiceConfig(**bad)


def test_rihs01_type_hashes_are_the_ones_ros2_publishes() -> None:
    types = r2.RosTypes()
    for ros_type, h in ROS_HASHES.items():
        assert types.type_hash(ros_type) == h, ros_type


def test_the_attachment_is_rmw_zenohs() -> None:
    gid = bytes(range(16))
    a = r2.attachment(3, 1_700_000_000_123_456_789, gid)
    assert len(a) == 8 + 8 + 1 + 16
    assert struct.unpack("<qqB", a[:17]) == (3, 1_700_000_000_123_456_789, 16) and a[17:] == gid
    with pytest.raises(ValueError):
        r2.attachment(0, 0, b"short")


# ------------------------------------------------------------------ payloads
def _state(yaw: float = math.pi / 2) -> State:
    return State(
        header=Header(seq=4, stamp_ns=1_700_000_001_250_000_000),
        t_s=3.5,
        reduced=[1.0, 2.0, 0.0, 0.5],
        pos_m=[1.0, 2.0, 0.45],
        quat_wxyz=[math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)],
        vel_mps=[0.0, 0.5, 0.0],  # world frame: along +y, which is the body's +x at yaw 90°
        omega_radps=[0.0, 0.0, 0.25],
    )


def test_odometry_and_tf_decode_independently() -> None:
    t = r2.RosTypes()
    st = _state()
    od = _decode(t.serialize(t.odometry(st, "map", "base_link"), "nav_msgs/msg/Odometry"), "odom")
    assert od["header"] == {"stamp": (1_700_000_001, 250_000_000), "frame_id": "map"}
    assert od["child_frame_id"] == "base_link"
    assert od["pose"]["position"] == (1.0, 2.0, 0.45)
    s = math.sin(math.pi / 4)
    np.testing.assert_allclose(od["pose"]["orientation"], (0.0, 0.0, s, s))  # x, y, z, w
    np.testing.assert_allclose(od["linear"], (0.5, 0.0, 0.0), atol=1e-12)  # body frame
    assert od["angular"] == (0.0, 0.0, 0.25)
    assert od["pose_cov"] == [0.0] * 36 == od["twist_cov"]
    (tf,) = _decode(
        t.serialize(t.transform(st, "map", "base_link"), "tf2_msgs/msg/TFMessage"), "tf"
    )
    assert tf["header"]["frame_id"] == "map" and tf["child"] == "base_link"
    assert tf["t"] == (1.0, 2.0, 0.45)
    np.testing.assert_allclose(tf["q"], (0.0, 0.0, s, s))


def test_obstacles_are_closed_line_strips_after_a_deleteall() -> None:
    t = r2.RosTypes()
    tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    sq = [[3.0, 3.0], [4.0, 3.0], [4.0, 4.0], [3.0, 4.0]]
    ob = Obstacles.from_polygons([tri, sq], source="t")
    data = t.serialize(t.markers(ob, "map", 0.05, 0.1), "visualization_msgs/msg/MarkerArray")
    first, *lines = _decode(data, "obstacles")
    assert first["action"] == 3  # DELETEALL: polygons that went away are removed
    assert [m["id"] for m in lines] == [0, 1]
    for m, poly in zip(lines, (tri, sq)):
        assert m["type"] == 4 and m["action"] == 0 and m["ns"] == "obstacles"  # LINE_STRIP, ADD
        assert m["header"] == {"stamp": (0, 0), "frame_id": "map"}
        assert m["scale"][0] == 0.05 and m["color"][3] == 1.0 and m["lifetime"] == (0, 0)
        assert m["pose"] == {"position": (0.0, 0.0, 0.0), "orientation": (0.0, 0.0, 0.0, 1.0)}
        ring = [(x, y, 0.1) for x, y in poly]
        assert m["points"] == ring + ring[:1]  # closed
        assert m["colors"] == [] and m["uv"] == [] and m["text"] == ""


def test_paths_decode_independently_and_head_along_the_curve() -> None:
    t = r2.RosTypes()
    cp = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])  # a line along +x
    pts = r2.sample_curve(cp, 4)
    path = _decode(t.serialize(t.path(pts, 2_000_000_007, "map"), "nav_msgs/msg/Path"), "plan")
    assert path["header"] == {"stamp": (2, 7), "frame_id": "map"}
    np.testing.assert_allclose(
        [p["pose"]["position"] for p in path["poses"]], [(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)]
    )
    for p in path["poses"]:
        assert p["header"] == path["header"]
        np.testing.assert_allclose(p["pose"]["orientation"], (0, 0, 0, 1), atol=1e-12)
    up = t.path(np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 1.0]]), 0, "map")  # +y, then a rest
    poses = _decode(t.serialize(up, "nav_msgs/msg/Path"), "plan")["poses"]
    s = math.sin(math.pi / 4)
    for p in poses:
        np.testing.assert_allclose(p["pose"]["orientation"], (0, 0, s, s), atol=1e-12)
    empty = _decode(t.serialize(t.path(np.zeros((0, 2)), 0, "map"), "nav_msgs/msg/Path"), "plan")
    assert empty["poses"] == []


def test_a_pose_stamped_matches_a_hand_assembled_vector() -> None:
    """Both ways: the hand-made bytes decode (rosbags) to the pose, and the bridge's own
    serialisation of that pose is those bytes exactly."""
    t = r2.RosTypes()
    golden = pose_stamped_bytes(1.5, -2.25)
    assert golden.hex() == (
        "00010000"
        "07000000"
        "05000000"
        "04000000"
        "6d617000"
        "000000000000f83f"
        "00000000000002c0"
        "0000000000000000"
        "0000000000000000"
        "0000000000000000"
        "0000000000000000"
        "000000000000f03f"
    )
    msg = t.deserialize(golden, "geometry_msgs/msg/PoseStamped")
    assert (msg.pose.position.x, msg.pose.position.y, msg.header.frame_id) == (1.5, -2.25, "map")
    mine = t.t["geometry_msgs/msg/PoseStamped"](
        header=t.header(7_000_000_005, "map"),
        pose=t._pose((1.5, -2.25, 0.0), (0.0, 0.0, 0.0, 1.0)),
    )
    assert t.serialize(mine, "geometry_msgs/msg/PoseStamped") == golden
    assert _decode(golden, "goal")["pose"]["position"] == (1.5, -2.25, 0.0)


# ------------------------------------------------------------------ the service
def test_without_rosbags_the_service_refuses_to_start(monkeypatch) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "rosbags.typesys", None)  # import fails
    with pytest.raises(ConfigError, match=r"polyhop\[ros2\]"):
        r2.Ros2Service.check(r2.Ros2ServiceConfig(), mode="sim", scenario=None, site=None)


def test_the_shipped_config_loads() -> None:
    cls = service_class("ros2")
    cfg = load_config(cls.CONFIG, default_config_path("ros2"))
    assert cfg == r2.Ros2ServiceConfig()


def _until(cond, what: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    wake = threading.Event()
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        wake.wait(0.01)


@pytest.fixture
def bridge():
    """The service on a memory bus, its ROS side listening on a free loopback port, and a
    "ROS node": a zenoh peer connected to it (as an rmw_zenoh session would be, through the
    router)."""
    (port,) = free_ports(1)
    net = MemoryNetwork()
    bus = net.bus("ros2", run_id=9)
    cfg = r2.Ros2ServiceConfig(
        connect=(), listen=(f"tcp/127.0.0.1:{port}",), paths_hz=1000.0, obstacles_hz=1000.0
    )
    svc = r2.Ros2Service(cfg, ServiceContext(name="ros2", bus=bus))
    svc.configure()
    zc = zenoh.Config()
    zc.insert_json5("mode", '"peer"')
    zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    zc.insert_json5("scouting/multicast/enabled", "false")
    ros = zenoh.open(zc)
    try:
        yield svc, net, ros
    finally:
        svc.shutdown()
        ros.close()


def _tokens(ros) -> set[str]:
    return {str(r.ok.key_expr) for r in ros.liveliness().get("@ros2_lv/0/**", timeout=1.0) if r.ok}


def test_a_ros_node_sees_the_graph_and_the_topics(bridge) -> None:
    svc, net, ros = bridge
    zid = svc.zid
    assert len(zid) == 32 and int(zid, 16) >= 0
    _until(lambda: len(_tokens(ros)) == 7, "the bridge's liveliness tokens")
    h = ROS_HASHES
    tail = "/::,10:,:,:,,"
    head = f"@ros2_lv/0/{zid}/0"
    assert _tokens(ros) == {
        f"{head}/0/NN/%/%/polyhop_bridge",
        f"{head}/1/MP/%/%/polyhop_bridge/%odom/nav_msgs::msg::dds_::Odometry_/"
        + h["nav_msgs/msg/Odometry"]
        + tail,
        f"{head}/2/MP/%/%/polyhop_bridge/%tf/tf2_msgs::msg::dds_::TFMessage_/"
        + h["tf2_msgs/msg/TFMessage"]
        + tail,
        f"{head}/3/MP/%/%/polyhop_bridge/%obstacles/visualization_msgs::msg::dds_::MarkerArray_/"
        + h["visualization_msgs/msg/MarkerArray"]
        + tail,
        f"{head}/4/MP/%/%/polyhop_bridge/%plan/nav_msgs::msg::dds_::Path_/"
        + h["nav_msgs/msg/Path"]
        + tail,
        f"{head}/5/MP/%/%/polyhop_bridge/%local_plan/nav_msgs::msg::dds_::Path_/"
        + h["nav_msgs/msg/Path"]
        + tail,
        f"{head}/6/MS/%/%/polyhop_bridge/%goal_pose/geometry_msgs::msg::dds_::PoseStamped_/"
        + h["geometry_msgs/msg/PoseStamped"]
        + tail,
    }
    got: dict[str, list] = {}
    lock = threading.Lock()

    def on_sample(s) -> None:
        with lock:
            got.setdefault(str(s.key_expr), []).append(
                (s.payload.to_bytes(), str(s.encoding), s.attachment.to_bytes())
            )

    ros.declare_subscriber("0/**", on_sample)
    time.sleep(0.3)  # the subscription reaches the bridge's session
    prod = net.bus("producers", run_id=9)
    pubs = {k: prod.publisher(k) for k in (State, Obstacles, GraphPath, Reference)}
    cp = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    for i in range(2):
        pubs[State].put(
            State(
                header=pubs[State].header(), t_s=float(i), reduced=[i, 0, 0, 0], pos_m=[i, 0, 0.4]
            )
        )
        tri = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0 + i]]
        pubs[Obstacles].put(
            Obstacles.from_polygons([tri], source="t", header=pubs[Obstacles].header())
        )
        pubs[GraphPath].put(
            GraphPath(
                header=pubs[GraphPath].header(),
                plan_id=i,
                status="ok",
                nodes=np.zeros((2, 4)),
                control_points_m=cp,
                durations_s=[1.0],
            )
        )
        pubs[Reference].put(
            Reference(
                header=pubs[Reference].header(),
                status="ok",
                t0_s=0.0,
                control_points_m=cp,
                durations_s=[1.0],
            )
        )
        svc.step(time.monotonic())
    keys = {what: ep.key for what, ep in svc.endpoints.items() if what != "goal"}
    _until(lambda: all(len(got.get(k, [])) == 2 for k in keys.values()), "two samples a topic")
    for what, key in keys.items():
        for seq, (data, enc, att) in enumerate(got[key]):
            assert enc == f"application/cdr;{r2.TOPIC_TYPES[what]}"
            n, _stamp, glen = struct.unpack("<qqB", att[:17])
            assert (n, glen, att[17:]) == (seq, 16, svc.endpoints[what].gid)
            _decode(data, what)  # an independent reader takes every one of them whole
    odom = _decode(got[keys["odom"]][-1][0], "odom")
    assert odom["pose"]["position"][0] == 1.0
    assert _decode(got[keys["obstacles"]][-1][0], "obstacles")[1]["points"][2][1] == 2.0
    assert (
        len(_decode(got[keys["plan"]][-1][0], "plan")["poses"])
        == r2.Ros2ServiceConfig().curve_samples
    )
    # an unchanged obstacle set is put again (its bytes of last time) after republish_s
    n = len(got[keys["obstacles"]])
    svc.step(time.monotonic() + svc.config.republish_s + 0.1)
    _until(lambda: len(got[keys["obstacles"]]) == n + 1, "the obstacles again")
    assert got[keys["obstacles"]][-1][0] == got[keys["obstacles"]][-2][0]


def test_a_goal_pose_from_ros_reaches_the_planners_goal_input(bridge) -> None:
    svc, net, ros = bridge
    _until(lambda: len(_tokens(ros)) == 7, "the bridge")
    planner = net.bus("planner", run_id=9)
    inbox = planner.inbox("planner")
    planner.subscribe(inbox, "goal", "goal", timeout_s=math.inf)  # as the planner does
    rec = planner.record(Goal)
    key = svc.endpoints["goal"].key
    assert key == (
        "0/goal_pose/geometry_msgs::msg::dds_::PoseStamped_/"
        + ROS_HASHES["geometry_msgs/msg/PoseStamped"]
    )
    pub = ros.declare_publisher(key)
    gid = bytes(16)

    def send(data: bytes, seq: int) -> None:
        pub.put(data, attachment=r2.attachment(seq, time.time_ns(), gid))

    def received() -> int:
        return svc.counters["ros_goals_received"]

    # rviz's goal (frame map), one in another frame and junk: only the first is forwarded
    _until(lambda: (send(b"junk", 0), time.sleep(0.05), received() >= 1)[-1], "a sample")
    send(pose_stamped_bytes(4.0, 1.5, frame="odom"), 1)
    _until(lambda: svc.counters["ros_goals_dropped.frame"] == 1, "the odom goal dropped")
    assert svc.counters["ros_goals_dropped.cdr"] >= 1
    assert inbox.get("goal").count == 0
    send(pose_stamped_bytes(4.0, 1.5), 2)
    _until(lambda: svc._incoming is not None, "the goal at the bridge")
    t0 = time.monotonic()
    svc.step(t0)  # forwards it
    assert inbox.get("goal", mark=False).count == 1
    g = inbox.get("goal").msg
    assert isinstance(g, Goal) and g.header.run_id == 9
    np.testing.assert_array_equal(g.pos_m, [4.0, 1.5])
    np.testing.assert_array_equal(g.vel_mps, [0.0, 0.0])
    assert g.goal_id > 0
    assert rec.encodings == [encoding_for(Goal)]
    # repeated, same id, until the planner's path answers it
    svc.step(t0 + svc.config.goal_repeat_s + 0.1)
    assert inbox.get("goal", mark=False).count == 2
    assert inbox.get("goal").msg.goal_id == g.goal_id
    answer = planner.publisher(GraphPath)
    answer.put(GraphPath(header=answer.header(), plan_id=1, status="no_path", goal_id=g.goal_id))
    svc.step(t0 + 2 * svc.config.goal_repeat_s + 0.2)
    svc.step(t0 + 3 * svc.config.goal_repeat_s + 0.3)
    assert inbox.get("goal", mark=False).count == 2
    assert svc.counters["goals_answered"] == 1 and svc.counters["goals_put"] == 2


def test_polyhop_up_turns_the_bridge_on_with_ros2_or_a_ros2_setting(tmp_path, capsys) -> None:
    from polyhop.cli import main

    run = ["up", "--check", "--isolated", "--run-dir", str(tmp_path / "run")]
    for extra, on in (
        ([], False),
        (["--ros2"], True),
        (["--set", "ros2.domain_id=3"], True),
    ):
        assert main(run + extra) == 0
        line = capsys.readouterr().out.strip().splitlines()[-1]
        assert line.startswith("polyhop up --check: ready")
        assert ("ros2" in line.split("services ")[1].split(", ")) is on, (extra, line)
    assert main(run + ["--ros2", "--set", "ros2.domain_id=300"]) == 2  # checked before a start


def test_the_graph_has_the_bridge_in_every_mode_off_until_turned_on() -> None:
    from polyhop.deploy.bus_access import key_owners
    from polyhop.deploy.graph import MODES, check_graph, load_graph

    g = load_graph()
    spec = g.services["ros2"]
    assert spec.optional and set(spec.modes) == set(MODES)
    assert set(spec.inputs) == {"state", "obstacles", "graph_path", "reference"}
    for mode in MODES:
        assert "ros2" not in [s.name for s in g.active(mode)]
        assert "ros2" in [s.name for s in g.enabling("ros2").active(mode)]
    assert check_graph(g.enabling("ros2")) == []
    # on an authenticated bus the bridge may put goals, as the operator's tools may
    owners = key_owners(g, "sim")
    assert "goal" in owners["ros2"] and "goal" in owners["operator"]


def test_in_client_mode_the_bridge_waits_for_the_router_without_holding_the_stack() -> None:
    """A router on another machine: the bridge is a zenoh client, its session opens once the
    router answers (configure and step never wait for it), then the ROS side sees it through
    the router."""
    (port,) = free_ports(1)
    net = MemoryNetwork()
    cfg = r2.Ros2ServiceConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    svc = r2.Ros2Service(cfg, ServiceContext(name="ros2", bus=net.bus("ros2")))
    router = ros = None
    try:
        t0 = time.monotonic()
        svc.configure()
        assert svc.session is None and time.monotonic() - t0 < 30.0
        svc.step(time.monotonic())
        assert svc.health == "degraded" and "rmw_zenohd" in svc.last_error
        rc = zenoh.Config()
        rc.insert_json5("mode", '"router"')
        rc.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        rc.insert_json5("scouting/multicast/enabled", "false")
        router = zenoh.open(rc)
        _until(lambda: (svc.step(time.monotonic()), svc.session is not None)[-1], "the session")
        assert len(svc.endpoints) == 6
        zc = zenoh.Config()
        zc.insert_json5("mode", '"peer"')
        zc.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
        zc.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')  # as rmw_zenoh's sessions
        zc.insert_json5("scouting/multicast/enabled", "false")
        ros = zenoh.open(zc)
        _until(lambda: len(_tokens(ros)) == 7, "the bridge's tokens through the router")
        svc.step(time.monotonic() + 2.0)
        assert svc.health == "ok" and svc.metrics["ros_zenoh_links"] >= 1
    finally:
        svc.shutdown()
        for s in (ros, router):
            if s is not None:
                s.close()
    with pytest.raises(ValueError, match="mode client"):
        r2.Ros2ServiceConfig(mode="client", listen=("tcp/127.0.0.1:0",))
