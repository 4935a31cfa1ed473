"""Bus: profiles, key names, the inbox's drop/staleness rules, and a live loopback round trip."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import pytest
import zenoh

from polyhop.deploy.bus import Bus, BusError, Inbox, key_for, load_profile
from polyhop.deploy.messages import Goal, MessageError, State, Status, encode


def test_builtin_profiles_load_and_stay_on_loopback() -> None:
    local = load_profile("local")
    assert set(local.listen) >= {"planner", "mpc", "control", "sim", "viz"}
    assert all(e.startswith("tcp/127.0.0.1:") for e in local.endpoints())
    cfg = local.config_for("planner", "archer")
    scouting = json.loads(cfg.get_json("scouting"))
    assert scouting["multicast"]["enabled"] is False and scouting["gossip"]["enabled"] is False
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7451"]
    connect = json.loads(cfg.get_json("connect/endpoints"))
    assert "tcp/127.0.0.1:7451" not in connect and "tcp/127.0.0.1:7453" in connect
    tool = local.config_for(None, "archer")
    assert json.loads(tool.get_json("listen/endpoints")) == []
    multi = load_profile("multihost")
    assert len({e.split("/")[1].rsplit(":", 1)[0] for e in multi.endpoints()}) == 3


def test_profile_errors(tmp_path) -> None:
    with pytest.raises(BusError, match="not found.*built-in"):
        load_profile("nope")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: 'peer', bogus: 1 }")
    with pytest.raises(BusError, match="not a valid zenoh config.*bogus"):
        load_profile(bad)
    bad.write_text("{ mode: 'peer' }")
    with pytest.raises(BusError, match="metadata.polyhop.listen"):
        load_profile(bad)


def test_profile_save_round_trip(tmp_path, make_profile) -> None:
    p = make_profile(["x", "y"])
    back = load_profile(p.save(tmp_path / "p.json5"))
    assert back.listen == p.listen


def test_keys() -> None:
    assert key_for("archer", "state") == "polyhop/archer/state"
    assert key_for("r2", "status", "planner") == "polyhop/r2/status/planner"
    assert key_for("r2", "status", "*") == "polyhop/r2/status/*"
    with pytest.raises(ValueError, match="robot name"):
        key_for("a/b", "state")


def test_inbox_latest_staleness_and_new_flag() -> None:
    inbox = Inbox("t")
    inbox.declare("goal", "goal", timeout_s=0.05)
    assert inbox.get("goal").msg is None and not inbox.get("goal").fresh
    inbox.feed("goal", encode(Goal(pos_m=[1.0, 2.0])))
    inbox.feed("goal", encode(Goal(pos_m=[3.0, 4.0])))
    g = inbox.get("goal")
    assert g.fresh and g.new and g.count == 2
    np.testing.assert_array_equal(g.msg.pos_m, [3.0, 4.0])
    assert not inbox.get("goal").new  # marked as seen
    time.sleep(0.06)
    assert not inbox.get("goal").fresh


def test_inbox_drops_counts_and_logs_once(caplog) -> None:
    inbox = Inbox("t")
    inbox.declare("state", "state", timeout_s=1.0)
    good = encode(State(t_s=0.0, reduced=np.zeros(4)))
    with caplog.at_level(logging.WARNING):
        for bad in (b"", b"junk", good[:-1], encode(Goal(pos_m=[0.0, 0.0]))):
            assert inbox.feed("state", bad) is None
    assert inbox.feed("state", good) is not None
    assert inbox.counters() == {"received.state": 1, "dropped.state": 4}
    assert sum("dropped a bad state message" in r.message for r in caplog.records) == 1


def test_wildcard_inputs_keep_one_slot_per_subkey() -> None:
    inbox = Inbox("t")
    inbox.declare("status", "status", timeout_s=1.0)
    inbox.feed("status", encode(Status(service="a", health="ok")), "a")
    inbox.feed("status", encode(Status(service="b", health="ok")), "b")
    assert sorted(inbox.all("status")) == ["a", "b"]


def test_closed_bus_is_a_clear_error() -> None:
    bus = Bus(load_profile("local"), "planner")
    with pytest.raises(BusError, match="not open. Call .open"):
        bus.publisher("state")
    bus.close()
    bus.close()  # idempotent


def test_live_round_trip_over_loopback(make_profile) -> None:
    profile = make_profile(["a", "b"])
    with Bus(profile, "a") as a, Bus(profile, "b") as b:
        inbox = Inbox("b")
        b.subscribe(inbox, "state", "state", timeout_s=1.0)
        b.subscribe(inbox, "status", "status", sub="*", timeout_s=1.0)
        pub = a.publisher("state", realtime=True)
        spub = a.publisher("status", "a")
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and inbox.get("state", mark=False).count < 5:
            pub.put(State(header=pub.header(), t_s=1.0, reduced=[1, 2, 3, 4]))
            spub.put(Status(header=spub.header(), service="a", health="ok"))
            time.sleep(0.02)
        got = inbox.get("state")
        assert got.count >= 5 and got.msg.header.seq >= 4
        np.testing.assert_array_equal(got.msg.reduced, [1, 2, 3, 4])
        assert list(inbox.all("status")) == ["a"]
        with pytest.raises(TypeError, match="publishes State"):
            pub.put(Goal(pos_m=[0.0, 0.0]))


@pytest.fixture
def counted_decodes(monkeypatch):
    """``(clock, decoded)``: the bus module's monotonic clock set from ``clock[0]``, and one
    entry in ``decoded`` per message the inbox decodes."""
    import polyhop.deploy.bus as bus_mod

    clock = [100.0]
    monkeypatch.setattr(bus_mod.time, "monotonic", lambda: clock[0])
    decoded: list[int] = []
    real = bus_mod.decode
    monkeypatch.setattr(bus_mod, "decode", lambda k, p: decoded.append(1) or real(k, p))
    return clock, decoded


def test_a_flood_of_one_input_is_dropped_before_decoding(counted_decodes) -> None:
    """A token bucket per input (MAX_RATE_HZ, a burst of RATE_BURST): a flood far above any
    producer's rate is dropped before it is decoded, counted, and the latest admitted message
    is kept; the input recovers once the flood stops. Other inputs are not affected."""
    import polyhop.deploy.bus as bus_mod

    clock, decoded = counted_decodes
    inbox = Inbox("t")
    inbox.declare("goal", "goal", timeout_s=10.0)
    inbox.declare("state", "state", timeout_s=10.0)
    flood = encode(Goal(pos_m=[9.0, 9.0]))
    for _ in range(10_000):  # 10,000 messages within 1 s: a 10 kHz flood
        clock[0] += 1e-4
        inbox.feed("goal", flood)
    admitted = bus_mod.RATE_BURST + bus_mod.MAX_RATE_HZ * 1.0
    assert len(decoded) == pytest.approx(admitted, abs=2)
    assert inbox.counters()["dropped.rate.goal"] == pytest.approx(10_000 - admitted, abs=2)
    assert inbox.feed("state", encode(State(t_s=1.0, reduced=[0.0, 0.0, 0.0, 0.0]))) is not None
    clock[0] += 1.0  # the flood stopped: admitted again
    assert inbox.feed("goal", encode(Goal(pos_m=[1.0, 1.0]))) is not None
    np.testing.assert_array_equal(inbox.get("goal").msg.pos_m, [1.0, 1.0])


def test_a_sampled_input_decodes_one_message_per_period(counted_decodes, caplog) -> None:
    """``sample_hz``: at most one message per ``1 / sample_hz`` is decoded, the others are
    skipped before decoding and counted as ``sampled_out`` (no flood warning: asked for)."""
    clock, decoded = counted_decodes
    inbox = Inbox("t")
    inbox.declare("state", "state", timeout_s=10.0, sample_hz=32.0)
    dt = 1 / 256  # 1 s of a 256 Hz producer (binary fractions: exact sums)
    for k in range(256):
        clock[0] += dt
        inbox.feed("state", encode(State(t_s=dt * k, reduced=[0.0, 0.0, 0.0, 0.0])))
    assert len(decoded) == 32 and inbox.counters()["sampled_out.state"] == 224
    assert inbox.get("state").msg.t_s == dt * 248  # the newest admitted: one every 8th
    assert "dropped" not in caplog.text and "dropped.rate.state" not in inbox.counters()
    with pytest.raises(ValueError, match="sample_hz of input goal must be > 0"):
        inbox.declare("goal", "goal", timeout_s=1.0, sample_hz=0.0)


def test_profiles_bound_the_message_size() -> None:
    """max_message_size fits the largest legal message (a full camera frame; 2,000 obstacles of
    64 vertices) and not much more: zenoh's default would let a peer send 1 GiB."""
    from polyhop.deploy.messages import MAX_CAMERA_BYTES, Camera, Obstacles
    from polyhop.planning.polygon import MAX_OBSTACLES, MAX_VERTICES

    side = int(round((MAX_CAMERA_BYTES / 3) ** 0.5))
    frame = encode(Camera(format="rgb8", width=side, height=side, data=bytes(MAX_CAMERA_BYTES)))
    t = np.linspace(0, 2 * np.pi, MAX_VERTICES, endpoint=False)
    ring = np.c_[np.cos(t), np.sin(t)]
    obstacles = encode(
        Obstacles.from_polygons([ring + 3 * i for i in range(MAX_OBSTACLES)], source="test")
    )
    largest = max(len(frame), len(obstacles))
    with pytest.raises(MessageError):  # one row more is not a legal frame
        encode(
            Camera(format="rgb8", width=side, height=side + 1, data=bytes(side * (side + 1) * 3))
        )
    for name in ("local", "multihost"):
        cfg = zenoh.Config.from_json5(load_profile(name).text)
        bound = json.loads(cfg.get_json("transport/link/rx/max_message_size"))
        assert largest < bound <= 1.5 * largest, (name, bound, largest)


def test_a_message_over_the_bound_is_dropped_and_the_link_lives_on(make_profile) -> None:
    """Live over loopback: a peer's 17 MiB and 20 MiB puts never reach a subscriber, the
    messages before and after them do (zenoh drops the oversized one, the link stays up)."""
    profile = make_profile(["a", "b"])
    got: list[int] = []
    with Bus(profile, "a") as a, Bus(profile, "b") as b:
        b.session.declare_subscriber(
            "polyhop/archer/camera", lambda s: got.append(len(s.payload.to_bytes()))
        )
        deadline = time.monotonic() + 10.0
        while not got and time.monotonic() < deadline:  # the link is up
            a.session.put("polyhop/archer/camera", bytes(10))
            time.sleep(0.05)
        got.clear()
        for n in (1 << 20, 17 << 20, 1000, 20 << 20, 2000):
            a.session.put("polyhop/archer/camera", bytes(n))
            time.sleep(0.3)
        deadline = time.monotonic() + 5.0
        while 2000 not in got and time.monotonic() < deadline:
            time.sleep(0.05)
    assert got == [1 << 20, 1000, 2000]
