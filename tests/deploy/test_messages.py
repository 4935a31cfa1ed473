"""Messages: round trips for every kind, and every way a payload can be rejected."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.deploy.messages import (
    MESSAGE_TYPES,
    Camera,
    Goal,
    GraphPath,
    Header,
    MessageError,
    Obstacles,
    Reference,
    State,
    Status,
    decode,
    encode,
)

SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
TRI_CW = np.array([[2.0, 2.0], [2.5, 3.0], [3.0, 2.0]])


def samples() -> dict[str, object]:
    cp = np.arange(2 * 4 * 2, dtype=float).reshape(2, 4, 2)
    return {
        "obstacles": Obstacles.from_polygons(
            [SQUARE, TRI_CW], source="sim_truth", t_s=1.5, header=Header(seq=7, stamp_ns=123)
        ),
        "state": State(
            t_s=2.0,
            reduced=[1, 2, 0.1, -0.2],
            pos_m=[1, 2, 0.4],
            quat_wxyz=[1, 0, 0, 0],
            joint_pos=np.zeros(4),
            joint_vel=np.ones(4),
            in_contact=True,
        ),
        "goal": Goal(pos_m=[3.0, 4.0]),
        "graph_path": GraphPath(
            plan_id=3,
            status="ok",
            message="m",
            nodes=np.zeros((3, 4)),
            control_points_m=cp,
            durations_s=[0.5, 0.5],
            t0_s=1.0,
            obstacles_seq=7,
            obstacles_stamp_ns=123,
            cut_ms=1.0,
        ),
        "reference": Reference(
            plan_id=3,
            status="ok",
            t0_s=2.0,
            control_points_m=cp,
            durations_s=[0.1, 0.1],
            solve_ms=0.3,
        ),
        "camera": Camera(format="rgb8", width=4, height=2, data=bytes(24), t_s=0.1),
        "status": Status(
            service="planner",
            health="ok",
            pid=11,
            rate_hz=49.5,
            target_hz=50,
            counters={"steps": 10, "dropped.state": 1},
            metrics={"step_ms_p99": 3.2},
            last_error="x",
        ),
    }


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
def test_round_trip_every_kind(kind: str) -> None:
    msg = samples()[kind]
    assert type(msg).KIND == kind
    payload = encode(msg)
    assert isinstance(payload, bytes)
    back = decode(kind, payload)
    assert back == msg
    assert back.header.version == type(msg).VERSION
    assert encode(back) == payload


def test_obstacle_polygons_and_readonly_arrays() -> None:
    o = decode("obstacles", encode(samples()["obstacles"]))
    polys = o.polygons
    assert [p.shape for p in polys] == [(4, 2), (3, 2)]
    np.testing.assert_array_equal(polys[1], TRI_CW)
    with pytest.raises(ValueError):
        o.vertices_m[0, 0] = 5.0


def test_constructor_does_not_freeze_the_callers_array() -> None:
    mine = np.array([1.0, 2.0, 0.0, 0.0])
    s = State(t_s=0.0, reduced=mine)
    mine[0] = 9.0  # still writeable, and the message kept its own copy
    assert s.reduced[0] == 1.0


def test_arrays_carry_dtype_and_shape() -> None:
    s = State(t_s=0.0, reduced=np.arange(4, dtype=np.int64))  # lossless to float64
    assert s.reduced.dtype == np.float64
    with pytest.raises(MessageError, match="shape"):
        State(t_s=0.0, reduced=np.zeros(3))
    with pytest.raises(MessageError, match="dtype"):
        State(t_s=0.0, reduced=np.array(["a", "b", "c", "d"]))


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
def test_every_truncation_is_a_message_error(kind: str) -> None:
    payload = encode(samples()[kind])
    for n in range(len(payload)):
        with pytest.raises(MessageError):
            decode(kind, payload[:n])


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
def test_trailing_bytes_rejected(kind: str) -> None:
    with pytest.raises(MessageError, match="trailing"):
        decode(kind, encode(samples()[kind]) + b"\0")


def test_wrong_kind_magic_version() -> None:
    payload = encode(samples()["state"])
    with pytest.raises(MessageError, match=r"\(kind\).*'state' message"):
        decode("goal", payload)
    with pytest.raises(MessageError, match="magic"):
        decode("state", b"XX" + payload[2:])
    bumped = payload[:3] + bytes([payload[3] + 1]) + payload[4:]
    with pytest.raises(MessageError, match="version"):
        decode("state", bumped)
    with pytest.raises(MessageError, match="version"):
        State(header=Header(version=99), t_s=0.0, reduced=np.zeros(4))
    with pytest.raises(MessageError, match="bytes"):
        decode("state", "not bytes")
    with pytest.raises(ValueError, match="unknown message kind"):
        decode("nope", payload)


def _patch_f64(payload: bytes, old: float, new: float) -> bytes:
    a, b = struct.pack("<d", old), struct.pack("<d", new)
    assert payload.count(a) >= 1
    return payload.replace(a, b, 1)


def test_nan_rejected_on_decode_and_construct() -> None:
    s = State(t_s=0.0, reduced=[1.25, 2, 0, 0])
    bad = _patch_f64(encode(s), 1.25, float("nan"))
    with pytest.raises(MessageError, match=r"state\.reduced.*not_finite"):
        decode("state", bad)
    with pytest.raises(MessageError, match="not_finite"):
        decode(
            "state", _patch_f64(encode(State(t_s=0.375, reduced=np.zeros(4))), 0.375, float("inf"))
        )
    with pytest.raises(MessageError, match="not_finite"):
        Goal(pos_m=[np.nan, 0.0])


def test_polygon_sanity() -> None:
    bowtie = [[0, 0], [1, 1], [1, 0], [0, 1]]
    notch = [[0, 0], [2, 0], [1, 0.5], [2, 2], [0, 2]]
    collinear = [[0, 0], [1, 0], [2, 0], [2, 2]]
    repeated = [[0, 0], [1, 0], [1, 0], [0, 1]]
    star = [[np.cos(a), np.sin(a)] for a in np.arange(5) * 4 * np.pi / 5]
    for poly, reason in (
        (bowtie, "not convex"),
        (notch, "not convex"),
        (collinear, "collinear"),
        (repeated, "repeated"),
        (star, "winds around"),
    ):
        with pytest.raises(MessageError, match=reason):
            Obstacles.from_polygons([SQUARE, poly], source="t")
    with pytest.raises(MessageError, match=r"has 2 vertices \(3\.\.64\)"):
        Obstacles.from_polygons([SQUARE[:2]], source="t")
    with pytest.raises(MessageError, match="counts sum"):
        Obstacles(vertices_m=SQUARE, counts=[3], source="t")
    # and on the wire: a convex square with one vertex moved inside
    good = encode(Obstacles.from_polygons([[[0, 0], [4, 0], [4, 4], [0, 4]]], source="t"))
    bad = _patch_f64(good, 4.0, 0.5)  # first 4.0 is vertex 1's x: (0.5, 0) keeps it convex …
    decode("obstacles", bad)
    idx = good.index(struct.pack("<d", 4.0) * 2)  # vertex 2 = (4, 4) -> (1, 1): reflex
    bad = good[:idx] + struct.pack("<dd", 1.0, 1.0) + good[idx + 16 :]
    with pytest.raises(MessageError, match="polygon 0 is not convex"):
        decode("obstacles", bad)


def test_semantic_checks() -> None:
    cp = np.zeros((1, 4, 2))
    with pytest.raises(MessageError, match="status"):
        Reference(status="great", t0_s=0, control_points_m=cp, durations_s=[0.1])
    with pytest.raises(MessageError, match="at least one segment"):
        Reference(status="ok", t0_s=0, control_points_m=np.zeros((0, 4, 2)), durations_s=[])
    with pytest.raises(MessageError, match="durations"):
        Reference(status="ok", t0_s=0, control_points_m=cp, durations_s=[0.0])
    with pytest.raises(MessageError, match="nodes"):
        GraphPath(
            plan_id=0, status="ok", nodes=np.zeros((1, 4)), control_points_m=cp, durations_s=[0.5]
        )
    GraphPath(plan_id=0, status="no_path")  # empty path is fine when not ok
    with pytest.raises(MessageError, match="quaternion"):
        State(t_s=0, reduced=np.zeros(4), quat_wxyz=[2, 0, 0, 0])
    with pytest.raises(MessageError, match="needs 24 bytes"):
        Camera(format="rgb8", width=4, height=2, data=bytes(23))
    with pytest.raises(MessageError, match="format"):
        Camera(format="h264", width=4, height=2, data=b"x")
    with pytest.raises(MessageError, match="health"):
        Status(service="a", health="fine")
    with pytest.raises(MessageError, match="service name"):
        Status(service="a/b", health="ok")


def test_camera_image() -> None:
    c = Camera(format="rgb8", width=4, height=2, data=bytes(range(24)))
    img = decode("camera", encode(c)).image()
    assert img.shape == (2, 4, 3) and img[1, 3, 2] == 23


def test_string_and_size_limits() -> None:
    with pytest.raises(MessageError, match="too_large"):
        Status(service="s" * 65, health="ok")
    # a declared array far larger than the payload must not allocate or over-read
    payload = bytearray(
        encode(State(t_s=0.0, reduced=np.zeros(4), joint_pos=np.zeros(2), joint_vel=np.zeros(2)))
    )
    idx = payload.index(struct.pack("<BBI", 0, 1, 2))  # joint_pos header: f8, ndim 1, shape 2
    payload[idx + 2 : idx + 6] = struct.pack("<I", 10**9)
    with pytest.raises(MessageError, match="too_large"):
        decode("state", bytes(payload))


@settings(max_examples=300, deadline=None)
@given(kind=st.sampled_from(sorted(MESSAGE_TYPES)), data=st.data())
def test_corrupted_payloads_never_raise_anything_else(kind: str, data: st.DataObject) -> None:
    payload = bytearray(encode(samples()[kind]))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(payload) - 1))
        payload[i] = data.draw(st.integers(0, 255))
    try:
        msg = decode(kind, bytes(payload))
    except MessageError:
        return
    assert type(msg).KIND == kind  # a corruption that still parses is a valid message


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(st.floats(-50, 50), st.floats(-50, 50), st.floats(0.05, 3), st.integers(3, 12)),
        min_size=0,
        max_size=30,
    )
)
def test_random_convex_polygons_round_trip(specs: list) -> None:
    polys = [
        np.c_[
            cx + r * np.cos(np.linspace(0, 2 * np.pi, k, endpoint=False)),
            cy + r * np.sin(np.linspace(0, 2 * np.pi, k, endpoint=False)),
        ]
        for cx, cy, r, k in specs
    ]
    msg = Obstacles.from_polygons(polys, source="hyp")
    back = decode("obstacles", encode(msg))
    assert len(back.polygons) == len(polys)
    for a, b in zip(back.polygons, polys):
        np.testing.assert_array_equal(a, b)
