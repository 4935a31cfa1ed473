"""Bus recordings (MCAP): the record service over the in-memory bus, the file as the ``mcap``
reader sees it, and the player putting the very same bytes back (deploy/bus_mcap.py,
deploy/record_service.py). A SIGTERM'd ``polyhop service record`` leaves a valid file."""

from __future__ import annotations

import json
import math
import signal
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from polyhop.deploy.bus import DEFAULT_ENCODING, encoding_for
from polyhop.deploy.bus_mcap import (
    DEFAULT_KINDS,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    BusMcapWriter,
    RecordingError,
    decode_record,
    iter_records,
    open_recording,
    parse_kinds,
    play,
)
from polyhop.deploy.memory_bus import MemoryNetwork
from polyhop.deploy.messages import (
    Goal,
    GraphPath,
    Header,
    Obstacles,
    Reference,
    State,
    decode,
    encode,
)
from polyhop.deploy.record_service import RecordService, RecordServiceConfig
from polyhop.deploy.registry import REPO_ROOT
from polyhop.deploy.service import ServiceContext

RUN = 0x1234_5678_9ABC_DEF0
SQUARE = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]


def _state(i: int) -> State:
    return State(t_s=0.005 * i, reduced=[0.1 * i, 0.2, 1 / 3, -0.5], joint_vel=np.ones(4))


def _traffic(net: MemoryNetwork, n_states: int = 300) -> dict[str, list[bytes]]:
    """Publish a little of everything from 'other processes'; returns the bytes per kind."""
    bus = net.bus("control", run_id=RUN)
    out: dict[str, list[bytes]] = {}
    pubs = {k: bus.publisher(k) for k in ("state", "obstacles", "goal", "graph_path", "reference")}

    def put(kind: str, msg) -> None:
        pub = pubs[kind]
        msg = type(msg)(**{**msg.__dict__, "header": pub.header()})
        pub.put(msg)
        out.setdefault(kind, []).append(encode(msg))

    put("obstacles", Obstacles.from_polygons([SQUARE], source="sim_truth"))
    put("goal", Goal(pos_m=[3.0, 1.25], goal_id=7))
    for i in range(n_states):
        put("state", _state(i))
        if i % 50 == 0:  # an empty path (shape (0, 4, 2)) and a reference expiring at +inf
            put("graph_path", GraphPath(plan_id=i, status="no_path", message="none"))
            put(
                "reference",
                Reference(
                    status="hold",
                    t0_s=0.1,
                    control_points_m=np.zeros((1, 4, 2)),
                    durations_s=[0.5],
                    expires_s=math.inf,
                ),
            )
    # a payload no service decodes, on a known key and on a key of no known kind
    bus.session.put("polyhop/archer/state", b"garbage")
    bus.session.put("polyhop/archer/mystery/x", b"\x00\x01")
    return out


def _record(tmp_path, net: MemoryNetwork, n_states: int = 300):
    rec_bus = net.bus("record", run_id=RUN)
    svc = RecordService(
        RecordServiceConfig(chunk_bytes=4096),
        ServiceContext(name="record", bus=rec_bus, run_dir=tmp_path),
    )
    svc.configure()
    sent = _traffic(net, n_states)
    svc.step(0.0)
    svc.shutdown()
    return svc, sent


def test_preamble_layout_is_the_messages_one() -> None:
    from polyhop.deploy import bus_mcap

    s = State(header=Header(seq=41, stamp_ns=123, run_id=RUN), t_s=1.0, reduced=np.zeros(4))
    magic, code, version, run_id, seq, stamp = bus_mcap._PRE.unpack_from(encode(s))
    assert (magic, code, version, run_id, seq, stamp) == (b"PH", 2, 2, RUN, 41, 123)


def test_recorder_writes_every_message_with_its_schema(tmp_path) -> None:
    from mcap.reader import make_reader

    t_before = time.time_ns()
    svc, sent = _record(tmp_path, MemoryNetwork())
    path = tmp_path / "bus.mcap"
    assert svc.path == path and path.is_file()
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finished: indexed, with statistics
        # one channel per key and zenoh encoding (the raw puts of garbage have none: zenoh's
        # default); every one has a schema describing the wire layout
        streams = {(c.topic, c.metadata["zenoh_encoding"]) for c in summary.channels.values()}
        assert streams == {
            *((f"polyhop/archer/{k}", encoding_for(k)) for k in sent),
            ("polyhop/archer/state", DEFAULT_ENCODING),
            ("polyhop/archer/mystery/x", DEFAULT_ENCODING),
        }
        channels = {
            c.topic: c
            for c in summary.channels.values()
            if c.metadata["zenoh_encoding"] != DEFAULT_ENCODING or c.topic.endswith("/x")
        }
        for c in summary.channels.values():
            assert c.schema_id != 0 and c.message_encoding == MESSAGE_ENCODING
            sch = summary.schemas[c.schema_id]
            assert sch.encoding == SCHEMA_ENCODING
            doc = json.loads(sch.data)
            assert sch.name == f"polyhop.{doc['type']}"
        state = json.loads(summary.schemas[channels["polyhop/archer/state"].schema_id].data)
        assert state["kind"] == "state" and state["code"] == 2
        assert {"name": "reduced", "codec": "array", "dtype": "<f8", "shape": [4]}.items() <= {
            k: v for f in state["fields"] if f["name"] == "reduced" for k, v in f.items()
        }.items()
        assert summary.schemas[channels["polyhop/archer/mystery/x"].schema_id].name == (
            "polyhop.Unknown"
        )
        counts = summary.statistics.channel_message_counts
        assert counts[channels["polyhop/archer/state"].id] == len(sent["state"])
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["polyhop"]["robot"] == "archer"
        assert meta["polyhop"]["key_expr"] == "polyhop/archer/**"
        assert meta["polyhop"]["run_id"] == f"{RUN:016x}"
        st = meta["polyhop.stats"]
        assert st["gaps"] == "0" and st["dropped_queue_full"] == "0"
        assert int(st["recorded"]) == sum(map(len, sent.values())) + 2
        # the bytes as they travelled; log time = receipt, publish time = the header's stamp
        got: dict[str, list[bytes]] = {}
        for _, ch, msg in reader.iter_messages(log_time_order=True):
            got.setdefault(ch.topic.split("/")[2], []).append(msg.data)
            assert t_before <= msg.log_time <= time.time_ns()
            if msg.data[:2] == b"PH":
                h = decode(ch.metadata["kind"], msg.data).header
                assert msg.publish_time == h.stamp_ns and msg.sequence == h.seq
    for kind, payloads in sent.items():
        extra = [b"garbage"] if kind == "state" else []
        assert got[kind] == payloads + extra, kind
    assert svc.counters["recorded"] == int(st["recorded"])


def test_player_puts_the_same_bytes_back(tmp_path) -> None:
    _, sent = _record(tmp_path, MemoryNetwork())
    path = tmp_path / "bus.mcap"
    net = MemoryNetwork()
    listener = net.bus("planner")
    recs = {k: listener.record(k) for k in ("state", "obstacles", "goal", "graph_path")}
    res = play(path, net.bus(), kinds=("obstacles", "state", "goal"), speed=math.inf)
    assert res.counts == {"obstacles": 1, "state": len(sent["state"]) + 1, "goal": 1}
    assert [p for _, p in recs["state"].samples] == sent["state"] + [b"garbage"]
    # each put with the encoding it was recorded with (the garbage had none)
    assert recs["state"].encodings == [encoding_for("state")] * len(sent["state"]) + [
        DEFAULT_ENCODING
    ]
    assert [p for _, p in recs["obstacles"].samples] == sent["obstacles"]
    assert recs["graph_path"].samples == []  # not selected
    # decoded: equal to what was sent, empty shapes and +inf included
    for rec in iter_records(path, ["graph_path", "reference"]):
        msg = decode_record(rec)
        assert encode(msg) == rec.payload
    ref = decode("reference", sent["reference"][0])
    assert ref.expires_s == math.inf
    assert decode("graph_path", sent["graph_path"][0]).control_points_m.shape == (0, 4, 2)


def test_player_restamps_the_run_and_the_namespace(tmp_path) -> None:
    _record(tmp_path, MemoryNetwork(), n_states=20)
    net = MemoryNetwork()
    rec = net.bus(robot="other").record("state")
    play(tmp_path / "bus.mcap", net.bus(), kinds=["state"], speed=math.inf, robot="other", run_id=5)
    got = [p for _, p in rec.samples if p[:2] == b"PH"]
    assert len(got) == 20
    for i, p in enumerate(got):
        m = decode("state", p)
        assert m.header.run_id == 5 and m.header.seq == i
        assert m.reduced[0] == pytest.approx(0.1 * i, abs=0)
    assert rec.samples[-1][1] == b"garbage"  # no header: passed on as it was
    # a service with its own run id accepts the restamped messages, not the recorded ones
    inbox_net = MemoryNetwork()
    bus = inbox_net.bus("planner", run_id=5)
    inbox = bus.inbox("planner")
    bus.subscribe(inbox, "state", State)
    play(tmp_path / "bus.mcap", inbox_net.bus(), kinds=["state"], speed=math.inf)
    assert inbox.get("state").msg is None
    play(tmp_path / "bus.mcap", inbox_net.bus(), kinds=["state"], speed=math.inf, run_id=5)
    assert inbox.get("state").msg.header.seq == 19


def test_player_keeps_the_recorded_pace(tmp_path) -> None:
    path = tmp_path / "paced.mcap"
    w = BusMcapWriter(path, robot="archer", key_expr="polyhop/archer/**")
    t0 = time.time_ns()
    for i in range(5):  # 0.1 s apart
        w.write("polyhop/archer/state", t0 + i * 100_000_000, encode(_state(i)))
    w.close()
    net = MemoryNetwork()
    times: list[float] = []
    for speed, span in ((1.0, 0.4), (4.0, 0.1)):
        times.clear()
        res = play(path, net.bus(), speed=speed, on_put=lambda *_: times.append(time.monotonic()))
        assert res.total == 5 and res.recorded_s == pytest.approx(0.4)
        assert times[-1] - times[0] >= 0.95 * span  # never early (late on a loaded machine)
    stop = threading.Event()
    stop.set()
    assert play(path, net.bus(), stop=stop).interrupted


def test_a_killed_recorders_file_is_still_read(tmp_path) -> None:
    """No footer, no summary (SIGKILL): what reached the disk is read front to back."""
    path = tmp_path / "cut.mcap"
    w = BusMcapWriter(path, robot="archer", key_expr="polyhop/archer/**", chunk_bytes=4096)
    for i in range(200):
        w.write("polyhop/archer/state", time.time_ns(), encode(_state(i)))
    w.flush()  # ... and never closed
    info = open_recording(path)
    assert info.counts is None and info.channels == {"polyhop/archer/state": "state"}
    n = sum(1 for _ in iter_records(path))
    assert 0 < n < 200  # whole chunks only
    assert play(path, MemoryNetwork().bus(), speed=math.inf).total == n


def test_what_is_not_a_recording(tmp_path) -> None:
    from mcap.writer import Writer

    with pytest.raises(RecordingError, match="no such file"):
        open_recording(tmp_path / "none.mcap")
    (tmp_path / "text.mcap").write_text("hello\n")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        open_recording(tmp_path / "text.mcap")
    (tmp_path / "broken.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\xff" * 40)
    with pytest.raises(RecordingError, match="not a readable MCAP file"):
        open_recording(tmp_path / "broken.mcap")
    with open(tmp_path / "json.mcap", "wb") as f:  # a valid MCAP file of someone else's
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/pose", "json", sid)
        w.add_message(cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    with pytest.raises(RecordingError, match="not a polyhop bus recording"):
        open_recording(tmp_path / "json.mcap")


def test_kinds() -> None:
    assert parse_kinds(None) == DEFAULT_KINDS and "status" not in DEFAULT_KINDS
    assert parse_kinds("obstacles, state,goal") == ("obstacles", "state", "goal")
    with pytest.raises(ValueError, match="unknown message kind 'pose'; known: obstacles"):
        parse_kinds("state,pose")
    with pytest.raises(ValueError, match="at least one"):
        parse_kinds(",")


def test_recorder_needs_a_run_dir() -> None:
    from polyhop.config import ConfigError

    svc = RecordService(
        RecordServiceConfig(), ServiceContext(name="record", bus=MemoryNetwork().bus("record"))
    )
    with pytest.raises(ConfigError, match="--run-dir"):
        svc.configure()
    svc.shutdown()  # nothing opened: nothing to close


def test_sigterm_leaves_a_valid_file(tmp_path, make_profile) -> None:
    """``polyhop service record`` over zenoh: a publisher's messages, then SIGTERM: the file has
    its summary and footer (the mcap reader opens it indexed) and every message."""
    from polyhop.deploy.bus import Bus

    profile = make_profile(["record", "control"])
    path = profile.save(tmp_path / "zenoh.json5")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "polyhop.cli",
            "service",
            "record",
            "--run-dir",
            str(tmp_path / "run"),
            "--zenoh",
            str(path),
        ],
        cwd=REPO_ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        with Bus(profile, "control") as bus:
            pub = bus.publisher(State)
            deadline = time.monotonic() + 60
            while not pub.matched:  # the recorder's subscription reached us
                assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()
                time.sleep(0.05)
            for i in range(500):
                pub.put(State(header=pub.header(), t_s=i * 0.001, reduced=np.zeros(4)))
                time.sleep(0.001)
            time.sleep(0.5)  # the last ones delivered
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    info = open_recording(tmp_path / "run" / "bus.mcap")
    assert info.counts is not None, "no summary: the file was not finished"
    assert info.counts["polyhop/archer/state"] == 500
    assert info.stats["gaps"] == "0"
    assert "polyhop/archer/status/record" in info.channels  # its own heartbeats too
    assert ("polyhop/archer/state", "state", encoding_for("state")) in info.streams
    metrics = json.loads((tmp_path / "run" / "metrics" / "record.json").read_text())
    assert metrics["exit_code"] == 0 and metrics["counters"]["recorded"] >= 500
    seqs = [
        struct.unpack_from("<q", r.payload, 12)[0]
        for r in iter_records(tmp_path / "run" / "bus.mcap", ["state"])
    ]
    assert seqs == list(range(500))
