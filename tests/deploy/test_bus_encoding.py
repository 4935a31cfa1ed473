"""Every put on the bus carries a zenoh encoding naming the kind and schema version, and a
receiver checks it before it decodes: one scenario over a zenoh loopback session and over the
in-memory bus, which must observe the same."""

from __future__ import annotations

import logging
import threading
import time

import pytest
import zenoh

from polyhop.deploy.bus import (
    DEFAULT_ENCODING,
    Bus,
    check_encoding,
    encoding_for,
)
from polyhop.deploy.memory_bus import MemoryNetwork
from polyhop.deploy.messages import MESSAGE_TYPES, Goal, State, encode

RUN = 0x5EED


def _until(cond, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    wake = threading.Event()
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        wake.wait(0.005)


def test_the_encoding_is_zenohs_octet_stream_with_the_kind_and_version_as_schema() -> None:
    for kind, cls in MESSAGE_TYPES.items():
        text = encoding_for(cls)
        assert text == f"application/octet-stream;polyhop/{kind}/v{cls.VERSION}"
        assert text == str(
            zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema(f"polyhop/{kind}/v{cls.VERSION}")
        )
        assert check_encoding(cls, text) is None
    assert str(zenoh.Encoding.ZENOH_BYTES) == DEFAULT_ENCODING  # a put without one
    assert check_encoding(State, DEFAULT_ENCODING) is None  # then the header alone decides
    for text, reason in (
        (encoding_for(Goal), "encoding_kind"),
        ("application/octet-stream;polyhop/state/v3", "encoding_version"),
        ("application/octet-stream;polyhop/state", "encoding_version"),
        ("application/json", "encoding"),
        ("application/octet-stream;ros2/state/v2", "encoding"),
        ("application/cdr;polyhop/state/v2", "encoding"),
    ):
        err = check_encoding(State, text)
        assert err is not None and err.reason == reason and err.kind == "state", text


def _scenario(a: Bus, b: Bus) -> dict:
    """``a`` publishes, ``b`` receives; a raw subscriber records every sample's encoding."""
    seen: list[tuple[str, str]] = []
    b.session.declare_subscriber(
        b.key("state"), lambda s: seen.append((str(s.key_expr), str(s.encoding)))
    )
    inbox = b.inbox("b")
    b.subscribe(inbox, "state", State, timeout_s=10.0)
    pub = a.publisher(State)
    key = a.key("state")
    _until(lambda: pub.matched, "a subscriber")
    deadline = time.monotonic() + 10.0
    while inbox.get("state", mark=False).count == 0:  # zenoh: the peers connect in a moment
        pub.put(State(header=pub.header(), t_s=0.0, reduced=[0, 0, 0, 0]))
        time.sleep(0.02)
        assert time.monotonic() < deadline, "no state ever arrived"
    n0 = inbox.get("state", mark=False).count
    good = encode(State(header=pub.header(), t_s=1.0, reduced=[1, 0, 0, 0]))
    other = encode(State(header=pub.header(), t_s=2.0, reduced=[2, 0, 0, 0]))
    puts = (
        (good, zenoh.Encoding(encoding_for(Goal))),  # a valid state labelled as a goal
        (good, zenoh.Encoding("application/octet-stream;polyhop/state/v9")),
        (good, zenoh.Encoding.APPLICATION_JSON),
        (encode(Goal(pos_m=[0.0, 0.0])), zenoh.Encoding(encoding_for(State))),  # label lies
        (other, None),  # no encoding: the header decides, counted as unlabelled
    )
    for payload, enc in puts:
        if enc is None:
            a.session.put(key, payload)
        else:
            a.session.put(key, payload, encoding=enc)
    pub.put(State(header=pub.header(), t_s=3.0, reduced=[3, 0, 0, 0]))
    _until(lambda: inbox.get("state", mark=False).count == n0 + 2, "the unlabelled and last")
    _until(lambda: len(seen) >= n0 + 6, "every sample at the raw subscriber")
    counters = inbox.counters()
    return {  # the last six samples are those above, everything before the publisher's
        "published_with": sorted({e for _, e in seen[:-6]} | {seen[-1][1]}),
        "raw_encodings": [e for _, e in seen[-6:]],
        "dropped": counters.get("dropped.state", 0),
        "reasons": {k: v for k, v in counters.items() if k.startswith("drop_reason.")},
        "unlabelled": counters.get("unlabelled.state", 0),
        "last_t": inbox.get("state").msg.t_s,
    }


EXPECTED = {
    "published_with": ["application/octet-stream;polyhop/state/v2"],
    "raw_encodings": [
        "application/octet-stream;polyhop/goal/v2",
        "application/octet-stream;polyhop/state/v9",
        "application/json",
        "application/octet-stream;polyhop/state/v2",
        "zenoh/bytes",
        "application/octet-stream;polyhop/state/v2",
    ],
    "dropped": 4,  # three by their encoding, one by its header (the label lied)
    "reasons": {
        "drop_reason.state.encoding_kind": 1,
        "drop_reason.state.encoding_version": 1,
        "drop_reason.state.encoding": 1,
    },
    "unlabelled": 1,
    "last_t": 3.0,
}


def test_receivers_check_the_encoding_over_zenoh_and_the_memory_bus(make_profile, caplog) -> None:
    profile = make_profile(["a", "b"])
    with caplog.at_level(logging.WARNING):
        with Bus(profile, "a", run_id=RUN) as a, Bus(profile, "b", run_id=RUN) as b:
            real = _scenario(a, b)
    net = MemoryNetwork()
    with net.bus("a", run_id=RUN) as a, net.bus("b", run_id=RUN) as b:
        fake = _scenario(a, b)
    assert real == EXPECTED
    assert fake == real
    # one clear line per reason (and the header's own) and transport, naming its counter
    lines = [r.getMessage() for r in caplog.records if "dropped a bad state" in r.getMessage()]
    assert len(lines) == 2 * 4, lines
    assert any("says it is a 'goal' message" in x and "encoding_kind" in x for x in lines)
    assert any("schema version '9', this build reads 2" in x for x in lines)


def test_the_memory_bus_carries_the_encoding_of_every_put() -> None:
    net = MemoryNetwork()
    bus = net.bus("a")
    rec = bus.record(Goal)
    pub = bus.publisher(Goal)
    pub.put(Goal(header=pub.header(), pos_m=[1.0, 2.0]))
    bus.session.put(bus.key("goal"), encode(Goal(pos_m=[0.0, 0.0])))
    bus.session.put(bus.key("goal"), b"x", encoding="text/plain")
    assert rec.encodings == [encoding_for(Goal), DEFAULT_ENCODING, "text/plain"]
    queued = MemoryNetwork(immediate=False)
    qb = queued.bus("q")
    qrec = qb.record(Goal)
    qpub = qb.publisher(Goal)
    qpub.put(Goal(header=qpub.header(), pos_m=[1.0, 2.0]))
    assert queued.flush() == 1 and qrec.encodings == [encoding_for(Goal)]


@pytest.mark.parametrize("kind", sorted(MESSAGE_TYPES))
def test_every_publisher_puts_its_kinds_encoding(kind) -> None:
    bus = MemoryNetwork().bus("a")
    pub = bus.publisher(kind)
    assert str(pub.encoding) == encoding_for(kind)
