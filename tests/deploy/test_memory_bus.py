"""The in-memory bus (deploy/memory_bus.py) against the zenoh bus: one scenario, both transports.

The scenario is what the services rely on: typed publishers that number and stamp messages with
their run, latest-value inputs with a count and a ``new`` flag, one slot per sub-key of a
wildcard input, a malformed payload or a message of another run dropped and counted (never
raised), ``matched`` once a subscriber exists. Run over a zenoh loopback session (the ``local``
profile on free ports, as the other bus tests) and over a :class:`MemoryNetwork`, it must give
the same observations, so the fake the service contract tests use cannot drift from the real
bus.
"""

from __future__ import annotations

import inspect
import math
import threading
import time

import numpy as np
import pytest

from polyhop.deploy.bus import Bus, BusError, Inbox
from polyhop.deploy.memory_bus import MemoryBus, MemoryNetwork, key_matches
from polyhop.deploy.messages import Goal, Header, MessageError, State, Status, encode

RUN = 0x1234_5678_9ABC_DEF0
OTHER_RUN = 0x0BAD


def _poll(cond, timeout_s: float) -> bool:
    """Whether ``cond`` holds within ``timeout_s`` (zenoh delivers on its own threads; the
    memory bus before ``put`` returns)."""
    deadline = time.monotonic() + timeout_s
    wake = threading.Event()
    while not cond():
        if time.monotonic() > deadline:
            return False
        wake.wait(0.005)
    return True


def _until(cond, what: str, timeout_s: float = 10.0) -> None:
    if not _poll(cond, timeout_s):
        raise AssertionError(f"timed out waiting for {what}")


def _scenario(a: Bus, b: Bus) -> dict:
    """Publish from ``a``, receive on ``b``; returns what ``b`` observed (compared by the test)."""
    inbox = b.inbox("b")
    hooked: list = []
    b.subscribe(inbox, "state", State, timeout_s=1.0)
    b.subscribe(
        inbox, "goal", "goal", timeout_s=math.inf, on_message=lambda m, ns: hooked.append(m)
    )
    b.subscribe(inbox, "status", Status, sub="*", timeout_s=1.0)
    goal = a.publisher(Goal)
    state = a.publisher(State, realtime=True)
    st_x, st_y = a.publisher(Status, "x"), a.publisher(Status, "y")

    # zenoh: the peers may take a moment to connect; a goal repeated until one arrives
    _until(lambda: goal.matched, "a subscriber to match the goal publisher")
    deadline = time.monotonic() + 10.0
    while True:
        goal.put(Goal(header=goal.header(), pos_m=[1.0, 2.0], goal_id=1))
        if _poll(lambda: inbox.get("goal", mark=False).count > 0, 0.05):
            break
        assert time.monotonic() < deadline, "no goal ever arrived"

    for i in range(3):  # latest-value: only the third is kept
        state.put(State(header=state.header(), t_s=float(i), reduced=[i, 2 * i, 0, 0]))
    _until(lambda: inbox.get("state", mark=False).count == 3, "three states")
    first = inbox.get("state")
    second = inbox.get("state")  # read again: nothing new

    st_x.put(Status(header=st_x.header(), service="x", health="ok"))
    st_y.put(Status(header=st_y.header(), service="y", health="degraded"))
    _until(lambda: len(inbox.all("status", mark=False)) == 2, "statuses of x and y")

    # what a broken or foreign sender puts on the state key: raw bytes through the session
    key = a.key("state")
    good_other_run = encode(State(header=Header(run_id=OTHER_RUN), t_s=9.0, reduced=[9, 9, 9, 9]))
    for payload in (b"junk", encode(Goal(pos_m=[0.0, 0.0])), good_other_run):
        a.session.put(key, payload)
    # and one good message after them, so that "all three were handled" is observable
    state.put(State(header=state.header(), t_s=4.0, reduced=[4, 8, 0, 0]))
    _until(lambda: inbox.get("state", mark=False).count == 4, "the state after the bad ones")
    counters = inbox.counters()
    _until(lambda: len(hooked) == inbox.get("goal", mark=False).count, "the goal hook")
    last = inbox.get("state")
    return {
        "matched": goal.matched and state.matched,
        "first": (first.count, first.new, first.fresh, first.msg.header.seq, first.msg.t_s),
        "first_run": first.msg.header.run_id,
        "first_reduced": first.msg.reduced.tolist(),
        "second_new": second.new,
        "statuses": {k: v.msg.health for k, v in inbox.all("status").items()},
        "dropped_state": counters.get("dropped.state", 0),
        "dropped_foreign": counters.get("dropped.foreign_run", 0),
        "received_state": counters["received.state"],
        "last": (last.msg.header.seq, last.msg.t_s, last.new),
        "hook_kind": {type(m).__name__ for m in hooked},
        "state_sent": state.sent,
    }


EXPECTED = {
    "matched": True,
    "first": (3, True, True, 2, 2.0),
    "first_run": RUN,
    "first_reduced": [2.0, 4.0, 0.0, 0.0],
    "second_new": False,
    "statuses": {"x": "ok", "y": "degraded"},
    "dropped_state": 2,  # junk, and a goal on the state key
    "dropped_foreign": 1,
    "received_state": 4,
    "last": (3, 4.0, True),
    "hook_kind": {"Goal"},
    "state_sent": 4,
}


def test_memory_bus_honours_the_zenoh_bus_contract(make_profile) -> None:
    """The same scenario over zenoh (loopback) and over the memory network: same results."""
    profile = make_profile(["a", "b"])
    with Bus(profile, "a", run_id=RUN) as a, Bus(profile, "b", run_id=RUN) as b:
        real = _scenario(a, b)
    net = MemoryNetwork()
    with net.bus("a", run_id=RUN) as a, net.bus("b", run_id=RUN) as b:
        fake = _scenario(a, b)
    assert real == EXPECTED
    assert fake == real


def test_memory_bus_is_the_real_bus_code() -> None:
    """Publishing, subscribing and the inbox are Bus's own methods (only ``open`` differs), so
    the wire format, the inbox's admission and the sub-key logic cannot differ."""
    assert issubclass(MemoryBus, Bus)
    for name in ("publisher", "subscribe", "inbox", "key", "close", "session"):
        assert getattr(MemoryBus, name) is getattr(Bus, name), name
    assert inspect.signature(MemoryBus.open).parameters.keys() == {"self"}


def test_memory_bus_delivers_encoded_bytes_and_keeps_runs_apart() -> None:
    net = MemoryNetwork()
    tool = net.bus("tool", run_id=RUN)
    rec = tool.record(State)
    svc = net.bus("svc", run_id=RUN)
    inbox = svc.inbox("svc")
    svc.subscribe(inbox, "state", State, timeout_s=1.0)
    other = net.bus("other", run_id=OTHER_RUN)
    pub, opub = tool.publisher(State), other.publisher(State)
    pub.put(State(header=pub.header(), t_s=1.0, reduced=[1, 2, 3, 4]))
    opub.put(State(header=opub.header(), t_s=2.0, reduced=[5, 6, 7, 8]))
    got = inbox.get("state")
    assert got.count == 1 and got.msg.t_s == 1.0
    assert inbox.counters()["dropped.foreign_run"] == 1
    # the recorder sees the bytes on the wire (both runs), decodable as what was sent
    assert [m.header.run_id for m in rec.messages(State)] == [RUN, OTHER_RUN]
    assert rec.samples[0][1] == encode(rec.messages(State)[0])
    # a decoded message owns nothing of the sender's: mutation of the sent array is not seen
    assert not got.msg.reduced.flags.writeable


def test_memory_bus_queued_delivery_and_close() -> None:
    net = MemoryNetwork(immediate=False)
    a, b = net.bus("a"), net.bus("b")
    inbox = b.inbox("b")
    b.subscribe(inbox, "goal", Goal, timeout_s=math.inf)
    pub = a.publisher(Goal)
    pub.put(Goal(header=pub.header(), pos_m=[1.0, 1.0]))
    assert inbox.get("goal").count == 0 and net.pending == 1  # not yet: queued
    assert net.flush() == 1 and inbox.get("goal").count == 1
    b.close()
    b.close()  # idempotent, as Bus.close
    pub.put(Goal(header=pub.header(), pos_m=[2.0, 2.0]))
    net.flush()
    assert inbox.get("goal", mark=False).count == 1  # a closed bus hears nothing more
    assert not pub.matched
    with pytest.raises(BusError, match="not open"):
        b.publisher(Goal)
    a.close()
    with pytest.raises(BusError):
        pub.put(Goal(header=pub.header(), pos_m=[3.0, 3.0]))


def test_memory_bus_callback_errors_never_reach_the_publisher(caplog) -> None:
    net = MemoryNetwork()
    bus = net.bus("x")
    inbox = Inbox("x")
    bus.subscribe(inbox, "goal", Goal, timeout_s=1.0)
    bus.session.declare_subscriber(bus.key("goal"), lambda sample: 1 / 0)
    pub = bus.publisher(Goal)
    pub.put(Goal(header=pub.header(), pos_m=[0.0, 0.0]))
    assert net.callback_errors == 1 and inbox.get("goal").count == 1
    assert "callback for polyhop/archer/goal failed" in caplog.text


@pytest.mark.parametrize(
    "expr, key, hit",
    [
        ("polyhop/archer/state", "polyhop/archer/state", True),
        ("polyhop/archer/status/*", "polyhop/archer/status/planner", True),
        ("polyhop/archer/status/*", "polyhop/archer/status", False),
        ("polyhop/archer/status/*", "polyhop/archer/status/a/b", False),
        ("polyhop/**", "polyhop/archer/status/a", True),
        ("polyhop/archer/**", "polyhop/archer", True),
        ("polyhop/archer/state", "polyhop/archer/stat", False),
    ],
)
def test_key_expressions(expr, key, hit) -> None:
    assert key_matches(expr, key) is hit


def test_a_bad_payload_is_a_message_error_for_a_recorder() -> None:
    bus = MemoryNetwork().bus("x")
    rec = bus.record(State)
    bus.session.put(bus.key("state"), b"PH\x02junk")
    with pytest.raises(MessageError):
        rec.messages(State)
    np.testing.assert_array_equal(len(rec), 1)
