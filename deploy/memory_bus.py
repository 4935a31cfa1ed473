"""An in-process bus: the real :class:`~polyhop.deploy.bus.Bus` over an in-memory transport.

Services get their bus from :class:`~polyhop.deploy.service.ServiceContext` and only ever call
``publisher``, ``subscribe``, ``inbox`` and ``key`` on it. :class:`MemoryBus` *is* a
:class:`~polyhop.deploy.bus.Bus` (a subclass): those methods, the :class:`TypedPublisher`
that numbers, stamps and encodes every message, the :class:`Inbox` that decodes, admits
(rate limit), validates, filters by run and keeps the latest value, the wildcard sub-key logic
of ``subscribe`` and ``close`` are the real bus's own code, unchanged. Only :meth:`Bus.open`
differs: instead of a zenoh session it attaches a :class:`MemorySession` of a
:class:`MemoryNetwork`, which carries the encoded bytes and the zenoh encoding of every ``put``
(its text, e.g. ``application/octet-stream;polyhop/state/v2``; ``zenoh/bytes`` for a put
without one, as zenoh reports it) to every subscriber whose key expression matches (zenoh's
``*`` and ``**`` chunk wildcards), like a zenoh network of peers with nothing on the wire. A
subscriber's sample has ``key_expr``, ``payload`` and ``encoding``, so the inbox's encoding
check runs on the memory bus as on zenoh.

Why it lives in ``deploy/`` and not among the tests: it is the second transport of one
interface, not a stub. It is small, has no test-only dependency, uses the bus's one private
field (``Bus._session``, set by ``open``) from the bus's own package, and a test runs the same
scenario through it and through a zenoh loopback session
(``tests/deploy/test_contracts.py::test_memory_bus_honours_the_zenoh_bus_contract``), so the two
cannot drift apart. Uses: contract tests of the services (messages in, messages out, no
sockets, deterministic), and running services in one process (tools, benchmarks).

Differences from zenoh, on purpose:

* **Delivery** is synchronous by default: ``put`` returns after every matching subscriber's
  callback has run, on the caller's thread (zenoh runs them on its own threads, a moment
  later). ``MemoryNetwork(immediate=False)`` queues puts instead until :meth:`MemoryNetwork.flush`
  (a message that arrives "during" a step, at a moment the test chooses). A callback that
  raises is logged and counted (:attr:`MemoryNetwork.callback_errors`); the publisher never
  sees it, as with zenoh.
* **Nothing is lost** (no congestion, no link), and there is no access control (the ``multihost``
  profile's TLS rules are zenoh's; see :mod:`polyhop.deploy.bus_access`).
* A session receives its own puts, as a zenoh session does by default.
"""

from __future__ import annotations

import collections
import logging
import threading
from typing import Callable, Optional, Union

from polyhop.deploy.bus import DEFAULT_ENCODING, Bus, BusError, BusProfile
from polyhop.deploy.messages import Message, decode, kind_of

__all__ = ["MemoryNetwork", "MemorySession", "MemoryBus", "Recorder", "key_matches"]

log = logging.getLogger(__name__)

#: The profile a memory bus reports (``Bus.profile``): no zenoh config, no listen table.
MEMORY_PROFILE = BusProfile(name="memory", text="{}", listen={})


def key_matches(expr: str, key: str) -> bool:
    """Whether the key expression ``expr`` (chunks separated by ``/``; ``*`` one chunk,
    ``**`` any number of chunks, zenoh's rules) matches the concrete ``key``."""
    return _match(expr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[i:]) for i in range(len(k) + 1))
    if not k:
        return False
    if e[0] == "*" or e[0] == k[0]:
        return _match(e[1:], k[1:])
    return False


class _Payload:
    __slots__ = ("_data",)

    def __init__(self, data: bytes) -> None:
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class _Sample:
    """What a subscriber callback gets (the attributes of a ``zenoh.Sample`` the bus reads;
    ``encoding`` as its text, what ``str(sample.encoding)`` gives on zenoh)."""

    __slots__ = ("key_expr", "payload", "encoding")

    def __init__(self, key: str, data: bytes, encoding: str = DEFAULT_ENCODING) -> None:
        self.key_expr = key
        self.payload = _Payload(data)
        self.encoding = encoding


def _encoding_text(encoding) -> Optional[str]:
    """A ``zenoh.Encoding`` or its text as text (``None`` stays ``None``)."""
    return None if encoding is None else str(encoding)


class _Matching:
    __slots__ = ("matching",)

    def __init__(self, matching: bool) -> None:
        self.matching = matching


class _Subscriber:
    def __init__(self, session: "MemorySession", expr: str, callback: Callable) -> None:
        self.session = session
        self.expr = expr
        self.callback = callback

    def undeclare(self) -> None:
        self.session.network._remove(self)


class _Publisher:
    """A declared publisher: ``put(bytes, encoding=...)``, ``matching_status``,
    ``undeclare()``."""

    def __init__(self, session: "MemorySession", key: str, qos: dict) -> None:
        self.session = session
        self.key = key
        # congestion_control, priority, express (and an encoding) as the bus asked for them
        self.qos = qos
        self.closed = False

    def put(self, payload: bytes, *, encoding=None) -> None:
        """As zenoh's: the put's own encoding, else the publisher's, else ``zenoh/bytes``."""
        if self.closed:
            raise BusError(f"publisher {self.key} is undeclared")
        self.session.put(
            self.key,
            payload,
            encoding=encoding if encoding is not None else self.qos.get("encoding"),
        )

    @property
    def matching_status(self) -> _Matching:
        return _Matching(self.session.network.has_subscriber(self.key))

    def undeclare(self) -> None:
        self.closed = True


class MemorySession:
    """The part of a ``zenoh.Session`` that :class:`~polyhop.deploy.bus.Bus` uses."""

    def __init__(self, network: "MemoryNetwork", process: Optional[str]) -> None:
        self.network = network
        self.process = process
        self.closed = False
        self.publishers: list[_Publisher] = []

    def _require_open(self) -> None:
        if self.closed:
            raise BusError(f"memory session of {self.process or 'tool'} is closed")

    def declare_publisher(self, key: str, **qos) -> _Publisher:
        self._require_open()
        pub = _Publisher(self, key, qos)
        self.publishers.append(pub)
        return pub

    def declare_subscriber(self, key: str, callback: Callable) -> _Subscriber:
        self._require_open()
        sub = _Subscriber(self, key, callback)
        self.network._add(sub)
        return sub

    def put(self, key: str, payload: Union[bytes, bytearray, memoryview], *, encoding=None) -> None:
        """Put raw bytes on ``key`` (also what a misbehaving or foreign sender would do), with
        ``encoding`` (a ``zenoh.Encoding`` or its text; ``None``: zenoh's default
        ``zenoh/bytes``)."""
        self._require_open()
        self.network.deliver(key, bytes(payload), _encoding_text(encoding) or DEFAULT_ENCODING)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.network._drop_session(self)


class MemoryNetwork:
    """The medium that joins memory sessions (one per process, as zenoh peers).

    Args:
        immediate: deliver each put at once, on the putting thread (default); ``False``: queue
            it until :meth:`flush`.
    """

    def __init__(self, *, immediate: bool = True) -> None:
        self.immediate = immediate
        self._lock = threading.RLock()
        self._subs: list[_Subscriber] = []
        self._queue: collections.deque[tuple[str, bytes, str]] = collections.deque()
        self.puts = 0  # payloads put
        self.deliveries = 0  # callbacks run
        self.callback_errors = 0  # callbacks that raised (logged, never seen by the publisher)

    def session(self, process: Optional[str] = None) -> MemorySession:
        return MemorySession(self, process)

    def bus(
        self, process: Optional[str] = None, robot: str = "archer", run_id: int = 0
    ) -> "MemoryBus":
        """An open :class:`MemoryBus` on this network."""
        return MemoryBus(self, process, robot, run_id).open()

    def has_subscriber(self, key: str) -> bool:
        with self._lock:
            return any(key_matches(s.expr, key) for s in self._subs)

    def deliver(self, key: str, payload: bytes, encoding: str = DEFAULT_ENCODING) -> None:
        with self._lock:
            self.puts += 1
            if not self.immediate:
                self._queue.append((key, payload, encoding))
                return
        self._deliver(key, payload, encoding)

    def flush(self) -> int:
        """Deliver every queued put, in order (also those put by the callbacks meanwhile);
        returns how many."""
        n = 0
        while True:
            with self._lock:
                if not self._queue:
                    return n
                key, payload, encoding = self._queue.popleft()
            self._deliver(key, payload, encoding)
            n += 1

    @property
    def pending(self) -> int:
        """Puts queued and not delivered yet (``immediate=False``)."""
        with self._lock:
            return len(self._queue)

    def _deliver(self, key: str, payload: bytes, encoding: str) -> None:
        with self._lock:
            targets = [s for s in self._subs if key_matches(s.expr, key)]
        for s in targets:
            with self._lock:
                if s not in self._subs:  # undeclared by an earlier callback of this put
                    continue
                self.deliveries += 1
            try:
                s.callback(_Sample(key, payload, encoding))
            except Exception:  # zenoh logs a callback's exception; the publisher never sees it
                with self._lock:
                    self.callback_errors += 1
                log.exception("memory bus: subscriber callback for %s failed", key)

    def _add(self, sub: _Subscriber) -> None:
        with self._lock:
            self._subs.append(sub)

    def _remove(self, sub: _Subscriber) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    def _drop_session(self, session: MemorySession) -> None:
        with self._lock:
            self._subs = [s for s in self._subs if s.session is not session]
        for p in session.publishers:
            p.undeclare()


class Recorder:
    """Every payload put on the keys of one expression, in order, as a subscriber saw it.

    Attributes:
        samples: ``(key, payload bytes)`` in delivery order.
        encodings: each sample's encoding (its text), in the same order.
    """

    def __init__(self, expr: str) -> None:
        self.expr = expr
        self.samples: list[tuple[str, bytes]] = []
        self.encodings: list[str] = []
        self._decoded: dict[type[Message], list[Message]] = {}  # kind -> samples decoded so far
        self._lock = threading.Lock()

    def _on_sample(self, sample) -> None:
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))
            self.encodings.append(str(sample.encoding))

    def __len__(self) -> int:
        with self._lock:
            return len(self.samples)

    def messages(self, kind: Union[str, type[Message]]) -> list[Message]:
        """Every payload decoded as ``kind`` (:func:`~polyhop.deploy.messages.decode`: a
        payload that is not a valid ``kind`` message raises its ``MessageError``). Each payload
        is decoded once (messages are immutable); the list returned is the caller's."""
        cls = kind_of(kind)
        with self._lock:
            done = self._decoded.setdefault(cls, [])
            done.extend(decode(cls, p) for _, p in self.samples[len(done) :])
            return list(done)

    def clear(self) -> None:
        with self._lock:
            self.samples.clear()
            self.encodings.clear()
            self._decoded.clear()


class MemoryBus(Bus):
    """A :class:`~polyhop.deploy.bus.Bus` whose session is a :class:`MemorySession`.

    Args:
        network: the network it joins (``None``: a network of its own).
        process, robot, run_id: as for :class:`~polyhop.deploy.bus.Bus`.
    """

    def __init__(
        self,
        network: Optional[MemoryNetwork] = None,
        process: Optional[str] = None,
        robot: str = "archer",
        run_id: int = 0,
    ) -> None:
        super().__init__(MEMORY_PROFILE, process, robot, run_id)
        self.network = network if network is not None else MemoryNetwork()

    def open(self) -> "MemoryBus":
        if self._session is None:
            self._session = self.network.session(self.process)
        return self

    def record(self, kind: Union[str, type[Message]], sub: Optional[str] = None) -> Recorder:
        """Record every payload put on ``kind`` (``sub``: e.g. ``"*"`` for every status) from
        now on, undecoded (no inbox: no rate limit, no run filter, nothing dropped)."""
        expr = self.key(kind_of(kind).KIND, sub)
        rec = Recorder(expr)
        self._subs.append(self.session.declare_subscriber(expr, rec._on_sample))
        return rec
