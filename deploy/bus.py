"""The zenoh bus: sessions from profiles, namespaced keys, typed publishers and the inbox.

* **Profiles** (``configs/zenoh/<name>.json5``) are plain zenoh configs plus one table,
  ``metadata.polyhop.listen``: process name → endpoints it listens on. A process listens on its
  entry and connects to every other entry (full mesh, no router); a process not in the table
  (the CLI tools) only connects. See ``configs/zenoh/local.json5`` and ``docs/deploy.md``.
  An optional ``metadata.polyhop.tls.dir`` makes every link mutual TLS with the certificates of
  that folder and gives each process access control over who may publish which key
  (:mod:`polyhop.deploy.bus_access`; the ``multihost`` profile does).
* **Keys**: ``polyhop/<robot>/<kind>`` and ``polyhop/<robot>/status/<service>``.
* **Publishing**: :class:`TypedPublisher` numbers its messages (``Header.seq``), encodes them and
  puts with congestion control *drop*, so a slow subscriber can never block a loop.
* **Encodings**: every put carries an explicit zenoh encoding that names the message kind and
  its schema version, ``application/octet-stream;polyhop/<kind>/v<VERSION>``
  (:func:`encoding_for`: zenoh's predefined ``application/octet-stream`` with the schema
  ``polyhop/state/v2``, so what is on the wire is one id and a short string). It says before
  any byte is parsed what the payload is, to a receiver and to anything that only looks at the
  bus (a recorder, ``z_sub``, a zenoh storage). The payload's own header says the same
  (``CODE``, ``VERSION``; :mod:`polyhop.deploy.messages`) and stays the authority: the
  encoding is checked before the payload is parsed, the header while it is, and a message
  has to pass both. :meth:`Inbox.feed` drops a message whose encoding names another kind, a
  version this build does not read, or is not a polyhop encoding at all (counted in
  ``dropped.<kind>`` and, by reason, ``drop_reason.<kind>.encoding_kind`` /
  ``.encoding_version`` / ``.encoding``; logged once per kind and reason). A put with no
  encoding (zenoh's default ``zenoh/bytes``: a raw ``session.put``) is checked by its header
  alone and counted ``unlabelled.<kind>``.
* **Receiving**: :class:`Inbox` decodes on zenoh's thread and keeps the latest value of each
  input with its receive time. A service reads it at its own rate and never waits. A bad
  payload is dropped, counted (``dropped.<kind>``) and logged once per kind.
* **Runs**: every message carries the ``run_id`` of the :class:`Bus` that sent it
  (``Header.run_id``, chosen by ``polyhop up``); an inbox with a run id drops messages of any
  other run (counted ``dropped.foreign_run``), so two stacks that meet on a network (or a tool
  talking to the wrong one) never mix. Tools open their bus with the run id they learnt from the
  stack's heartbeats or its run directory.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Union

from polyhop.deploy.messages import Header, Message, MessageError, decode, encode, kind_of
from polyhop.resources import shipped_config

__all__ = [
    "BusError",
    "BusProfile",
    "load_profile",
    "load_profile_text",
    "key_for",
    "encoding_for",
    "check_encoding",
    "DEFAULT_ENCODING",
    "Bus",
    "TypedPublisher",
    "Inbox",
    "Latest",
    "DropLog",
    "PROFILE_DIR",
]

log = logging.getLogger(__name__)

PROFILE_DIR = shipped_config("zenoh")  # the built-in profiles (package data)
_NAME = re.compile(r"^[A-Za-z0-9_-]+$")


class BusError(RuntimeError):
    """A profile that cannot be used, or a session that cannot be opened."""


@dataclass(frozen=True)
class BusProfile:
    """A zenoh profile: the config text and its process → listen-endpoints table.

    Attributes:
        name: profile name or file path it came from.
        text: the json5 text (a valid zenoh config).
        listen: process name → endpoints (``"tcp/127.0.0.1:7451"``) it listens on.
        tls_dir: the folder of the bus's certificates (``None``: links are not authenticated,
            as on the loopback-only ``local`` profile).
    """

    name: str
    text: str
    listen: dict[str, tuple[str, ...]]
    tls_dir: Optional[Path] = None

    def config_for(
        self, process: Optional[str], robot: str, owners: Optional[dict[str, set[str]]] = None
    ):
        """The zenoh config for one process (``None``: a tool that only connects).

        Args:
            owners: identity -> the keys it may publish (:func:`~polyhop.deploy.bus_access.
                key_owners`); needed when the profile has a TLS folder.

        Raises:
            BusError: the TLS folder lacks this process's files, or ``owners`` is missing.
        """
        import zenoh

        from polyhop.deploy import bus_access

        cfg = zenoh.Config.from_json5(self.text)
        own = list(self.listen.get(process, ())) if process else []
        others = [e for p, eps in self.listen.items() if p != process for e in eps]
        cfg.insert_json5("listen/endpoints", json.dumps(own))
        cfg.insert_json5("connect/endpoints", json.dumps(others))
        cfg.insert_json5(
            "metadata", json.dumps({"polyhop": {"process": process or "tool", "robot": robot}})
        )
        if self.tls_dir is not None:
            if owners is None:
                raise BusError(
                    f"profile {self.name!r} authenticates the bus: the key owners "
                    f"are needed to open it"
                )
            try:
                tls = bus_access.tls_settings(self.tls_dir, bus_access.identity_of(process))
            except bus_access.BusAccessError as e:
                raise BusError(str(e)) from None
            cfg.insert_json5("transport/link/tls", json.dumps(tls))
            cfg.insert_json5("access_control", json.dumps(bus_access.access_control(owners, robot)))
        return cfg

    def check_identity(self, process: Optional[str]) -> None:
        """On a profile with a TLS folder, that it holds this process's certificate and private
        key (tools: ``operator``'s): a configuration problem found before the bus opens.

        Raises:
            BusError: saying which file is missing or unsafe and how to make it.
        """
        if self.tls_dir is None:
            return
        from polyhop.deploy import bus_access

        try:
            bus_access.check_dir(self.tls_dir, bus_access.identity_of(process))
        except bus_access.BusAccessError as e:
            raise BusError(str(e)) from None

    def with_listen(self, listen: dict[str, list[str]]) -> "BusProfile":
        """The same zenoh settings with another listen table (e.g. free ports for a test)."""
        import zenoh

        cfg = zenoh.Config.from_json5(self.text)
        meta: dict = {"listen": listen}
        if self.tls_dir is not None:
            meta["tls"] = {"dir": str(self.tls_dir)}
        cfg.insert_json5("metadata", json.dumps({"polyhop": meta}))
        return load_profile_text(str(cfg), f"{self.name}+custom")

    def save(self, path: Union[str, Path]) -> Path:
        """Write the profile as a file :func:`load_profile` reads back."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = self.text
        if self.listen != load_profile_text(text, self.name).listen:
            text = self.with_listen({k: list(v) for k, v in self.listen.items()}).text
        path.write_text(text)
        return path

    def endpoints(self) -> list[str]:
        return [e for eps in self.listen.values() for e in eps]


def load_profile(name_or_path: Union[str, Path] = "local") -> BusProfile:
    """Load ``configs/zenoh/<name>.json5`` or a json5 file path.

    Raises:
        BusError: missing file, zenoh rejects the config, or a bad ``metadata.polyhop.listen``.
    """
    p = Path(name_or_path)
    if p.suffix != ".json5" and "/" not in str(name_or_path):
        p = PROFILE_DIR / f"{name_or_path}.json5"
    if not p.is_file():
        known = sorted(x.stem for x in PROFILE_DIR.glob("*.json5"))
        raise BusError(f"zenoh profile {str(name_or_path)!r} not found ({p}); built-in: {known}")
    return load_profile_text(p.read_text(), str(name_or_path), where=str(p))


def load_profile_text(text: str, name: str, where: str = "<text>") -> BusProfile:
    """Parse a profile from json5 text (see :func:`load_profile`)."""
    import zenoh

    p = where
    try:
        cfg = zenoh.Config.from_json5(text)
        meta = json.loads(cfg.get_json("metadata") or "null")
    except Exception as e:  # zenoh raises its own ZError with a precise message
        raise BusError(f"{p}: not a valid zenoh config: {e}") from None
    table = (meta or {}).get("polyhop", {}).get("listen") if isinstance(meta, dict) else None
    if not isinstance(table, dict) or not table:
        raise BusError(f"{p}: metadata.polyhop.listen must map process names to endpoint lists")
    listen: dict[str, tuple[str, ...]] = {}
    for proc, eps in table.items():
        if (
            not _NAME.match(proc)
            or not isinstance(eps, list)
            or not all(isinstance(e, str) and "/" in e for e in eps)
        ):
            raise BusError(
                f"{p}: metadata.polyhop.listen.{proc} must be a list of endpoints "
                f'like "tcp/127.0.0.1:7451", got {eps!r}'
            )
        listen[proc] = tuple(eps)
    tls = meta.get("polyhop", {}).get("tls")
    tls_dir = None
    if tls is not None:
        d = tls.get("dir") if isinstance(tls, dict) else None
        if not isinstance(d, str) or not Path(d).expanduser().is_absolute() or set(tls) - {"dir"}:
            raise BusError(
                f'{p}: metadata.polyhop.tls must be {{dir: "/absolute/folder"}} '
                f"(the folder `polyhop bus keygen` wrote), got {tls!r}"
            )
        tls_dir = Path(d).expanduser()
        plain = [e for eps in listen.values() for e in eps if not e.startswith("tls/")]
        if plain:
            raise BusError(
                f"{p}: with metadata.polyhop.tls every endpoint must be tls/..., "
                f"got {plain[0]!r} (a plain link would bypass the authentication)"
            )
    return BusProfile(name=name, text=text, listen=listen, tls_dir=tls_dir)


#: The zenoh encoding every polyhop message is put with: zenoh's predefined
#: ``application/octet-stream`` and, as its schema, ``polyhop/<kind>/v<VERSION>``.
ENCODING_MIME = "application/octet-stream"
SCHEMA_PREFIX = "polyhop/"
#: What zenoh reports for a put that gave no encoding (``str(zenoh.Encoding.ZENOH_BYTES)``).
DEFAULT_ENCODING = "zenoh/bytes"


@functools.cache
def encoding_for(kind: Union[str, type[Message]]) -> str:
    """The encoding of ``kind``'s messages on the bus, e.g.
    ``application/octet-stream;polyhop/state/v2`` (``zenoh.Encoding(text)`` of it is
    ``Encoding.APPLICATION_OCTET_STREAM.with_schema("polyhop/state/v2")``)."""
    cls = kind_of(kind)
    return f"{ENCODING_MIME};{SCHEMA_PREFIX}{cls.KIND}/v{cls.VERSION}"


def check_encoding(kind: Union[str, type[Message]], encoding: str) -> Optional[MessageError]:
    """Whether a sample's encoding (its text, ``str(sample.encoding)``) may carry a ``kind``
    message: ``None`` if it is ``kind``'s (or the encoding-less default), else the
    :class:`~polyhop.deploy.messages.MessageError` to drop it with (``reason``
    ``encoding_kind``: it names another kind; ``encoding_version``: a schema version this
    build does not read; ``encoding``: not a polyhop encoding)."""
    cls = kind_of(kind)
    if encoding == DEFAULT_ENCODING or encoding == encoding_for(cls):
        return None
    mime, _, schema = encoding.partition(";")
    if mime != ENCODING_MIME or not schema.startswith(SCHEMA_PREFIX):
        return MessageError(
            cls.KIND,
            "encoding",
            f"encoding {encoding!r} is not a polyhop message's ({encoding_for(cls)!r})",
            "encoding",
        )
    named, _, version = schema[len(SCHEMA_PREFIX) :].partition("/v")
    if named != cls.KIND:
        return MessageError(
            cls.KIND,
            "encoding_kind",
            f"encoding {encoding!r} says it is a {named!r} message, not {cls.KIND!r}",
            "encoding",
        )
    return MessageError(
        cls.KIND,
        "encoding_version",
        f"encoding {encoding!r}: schema version {version!r}, this build reads {cls.VERSION}",
        "encoding",
    )


def key_for(robot: str, kind: str, sub: Optional[str] = None) -> str:
    """``polyhop/<robot>/<kind>[/<sub>]``; ``sub`` may be ``*`` for a subscription."""
    for what, v in (("robot", robot), ("kind", kind)):
        if not _NAME.match(v):
            raise ValueError(f"{what} name {v!r} must match [A-Za-z0-9_-]+")
    if sub is not None and sub != "*" and not _NAME.match(sub):
        raise ValueError(f"key part {sub!r} must match [A-Za-z0-9_-]+")
    return f"polyhop/{robot}/{kind}" + (f"/{sub}" if sub else "")


class DropLog:
    """Counts dropped messages per kind and logs the first of each kind (then only counts).

    A drop given a ``reason`` (the encoding checks) is also counted per reason
    (``drop_reason.<kind>.<reason>``, outside ``dropped.*`` so that a sum of those stays the
    number of messages) and logged once per kind and reason.
    """

    def __init__(self, owner: str) -> None:
        self.owner = owner
        self.counts: dict[str, int] = {}
        self.reasons: dict[tuple[str, str], int] = {}
        self._logged: set[tuple[str, Optional[str]]] = set()
        self._lock = threading.Lock()

    def drop(self, kind: str, err: Exception, reason: Optional[str] = None) -> None:
        with self._lock:
            self.counts[kind] = self.counts.get(kind, 0) + 1
            if reason is not None:
                self.reasons[(kind, reason)] = self.reasons.get((kind, reason), 0) + 1
            first = (kind, reason) not in self._logged
            self._logged.add((kind, reason))
        if first:
            log.warning(
                "%s: dropped a bad %s message (%s); further ones are only counted "
                "(status counter dropped.%s%s)",
                self.owner,
                kind,
                err,
                kind,
                f", drop_reason.{kind}.{reason}" if reason is not None else "",
            )

    def counters(self) -> dict[str, int]:
        with self._lock:
            out = {f"dropped.{k}": v for k, v in self.counts.items()}
            out.update({f"drop_reason.{k}.{r}": v for (k, r), v in self.reasons.items()})
            return out


class TypedPublisher:
    """Publishes one message kind on one key; assigns ``Header.seq``, ``stamp_ns`` and
    ``run_id``."""

    def __init__(
        self, publisher, key: str, kind: type[Message], run_id: int = 0, encoding=None
    ) -> None:
        self._pub = publisher
        self.key = key
        self.kind = kind
        self.run_id = int(run_id)
        self.seq = 0
        self.sent = 0
        #: what every put carries (a ``zenoh.Encoding``; its text is :func:`encoding_for`)
        self.encoding = encoding if encoding is not None else encoding_for(kind)

    def header(self) -> Header:
        """The header for the next message (call once per message)."""
        h = Header(seq=self.seq, stamp_ns=time.time_ns(), run_id=self.run_id)
        self.seq += 1
        return h

    @property
    def matched(self) -> bool:
        """Whether zenoh knows a subscriber for this key (used by one-shot tools)."""
        try:
            return bool(self._pub.matching_status.matching)
        except Exception:
            return False

    def put(self, msg: Message) -> None:
        if not isinstance(msg, self.kind):
            raise TypeError(f"{self.key} publishes {self.kind.__name__}, got {type(msg).__name__}")
        self._pub.put(encode(msg), encoding=self.encoding)
        self.sent += 1

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # already closed with the session
            pass


@dataclass(frozen=True)
class Latest:
    """What an inbox holds for one input.

    Attributes:
        msg: the newest valid message (``None`` before the first).
        received_s: ``time.monotonic()`` at receipt (``-inf`` before the first).
        received_ns: wall clock at receipt, ns (for cross-process latency figures).
        age_s: seconds since receipt when read.
        fresh: a message exists and ``age_s <= timeout_s``.
        new: it arrived after the previous :meth:`Inbox.get` with ``mark=True``.
        count: valid messages received on this input so far.
    """

    msg: Optional[Message]
    received_s: float
    received_ns: int
    age_s: float
    fresh: bool
    new: bool
    count: int


#: Most messages per second one input takes in (a token bucket of ``RATE_BURST`` messages):
#: above what any producer of the stack sends (200 Hz), below a flood. What exceeds it is dropped
#: before it is decoded and counted (``dropped.rate.<input>``): a 10 kHz flood of one key made
#: the planner report stale inputs for 2 s.
MAX_RATE_HZ = 1000.0
RATE_BURST = 100.0


class _Slot:
    __slots__ = ("msg", "t", "t_ns", "count", "seen")

    def __init__(self) -> None:
        self.msg = None
        self.t = float("-inf")
        self.t_ns = 0
        self.count = 0
        self.seen = 0


class Inbox:
    """Latest-value inputs of one service, filled on zenoh's threads, read without blocking.

    Args:
        owner: service name (for logs).
        drops: shared :class:`DropLog` (the service's status counters).
        run_id: accept only messages of this run (``None``: every run, for tools that look).
    """

    def __init__(
        self, owner: str, drops: Optional[DropLog] = None, run_id: Optional[int] = None
    ) -> None:
        self.owner = owner
        self.drops = drops or DropLog(owner)
        self.run_id = run_id
        self._lock = threading.Lock()
        self._slots: dict[str, dict[str, _Slot]] = {}
        self._timeout: dict[str, float] = {}
        self._kind: dict[str, type[Message]] = {}
        self._hooks: dict[str, Callable[[Message, int], None]] = {}
        self._bucket: dict[str, list[float]] = {}  # input -> [tokens, last refill (monotonic)]
        self._rate: dict[str, float] = {}
        self.rate_dropped: dict[str, int] = {}
        self.unlabelled: dict[str, int] = {}  # input -> messages put without an encoding
        # inputs a service samples on purpose (declare's sample_hz): input -> [period, last]
        self._sample: dict[str, list[float]] = {}
        self.sampled_out: dict[str, int] = {}  # input -> messages skipped by that sampling

    def _admit(self, name: str, now: float) -> bool:
        """Whether one more message of an input may be decoded now: its sampling (at most one
        per ``1 / sample_hz``, the rest skipped undecoded and counted, no warning: the service
        asked for it), then the flood guard (a token bucket)."""
        sample = self._sample.get(name)
        if sample is not None:
            if now - sample[1] < sample[0]:
                self.sampled_out[name] = self.sampled_out.get(name, 0) + 1
                return False
            sample[1] = now
        b = self._bucket[name]
        rate = self._rate[name]
        b[0] = min(RATE_BURST, b[0] + (now - b[1]) * rate)
        b[1] = now
        if b[0] >= 1.0:
            b[0] -= 1.0
            return True
        self.rate_dropped[name] = self.rate_dropped.get(name, 0) + 1
        if self.rate_dropped[name] == 1:
            log.warning(
                "%s: input %s above %.0f messages/s: the excess is dropped (counted as "
                "dropped.rate.%s)",
                self.owner,
                name,
                rate,
                name,
            )
        return False

    def declare(
        self,
        name: str,
        kind: Union[str, type[Message]],
        timeout_s: float,
        on_message: Optional[Callable[[Message, int], None]] = None,
        sample_hz: Optional[float] = None,
    ) -> None:
        """Register an input (before subscribing it with :meth:`Bus.subscribe`).

        Args:
            sample_hz: decode at most this many messages per second, skipping the others
                before they are decoded (counted as ``sampled_out.<input>``): for a consumer
                that needs less than the producer sends (the visualiser). ``None``: every one.
        """
        if sample_hz is not None:
            if not (math.isfinite(sample_hz) and sample_hz > 0):
                raise ValueError(f"sample_hz of input {name} must be > 0, got {sample_hz!r}")
            self._sample[name] = [1.0 / sample_hz, -math.inf]
        self._kind[name] = kind_of(kind)
        self._timeout[name] = float(timeout_s)
        self._slots[name] = {}
        self._rate[name] = MAX_RATE_HZ
        self._bucket[name] = [RATE_BURST, time.monotonic()]
        if on_message is not None:
            self._hooks[name] = on_message

    def feed(
        self, name: str, payload: bytes, subkey: str = "", encoding: Optional[str] = None
    ) -> Optional[Message]:
        """Decode and store one payload (the zenoh callback; also used by tests).

        Args:
            encoding: the sample's zenoh encoding as text (``str(sample.encoding)``), checked
                with :func:`check_encoding` before the payload is decoded; ``None``: not
                checked (a payload handed over directly, not from the bus).

        Returns:
            The message, or ``None`` if it was dropped. Never raises for bad bytes.
        """
        kind = self._kind[name]
        with self._lock:
            admitted = self._admit(name, time.monotonic())
            if admitted and encoding == DEFAULT_ENCODING:
                self.unlabelled[name] = self.unlabelled.get(name, 0) + 1
        if not admitted:
            return None
        if encoding is not None:
            bad = check_encoding(kind, encoding)
            if bad is not None:
                self.drops.drop(kind.KIND, bad, bad.reason)
                return None
        try:
            msg = decode(kind, payload)
        except MessageError as e:
            self.drops.drop(kind.KIND, e)
            return None
        if self.run_id is not None and msg.header.run_id != self.run_id:
            self.drops.drop(
                "foreign_run",
                MessageError(
                    kind.KIND,
                    "run",
                    f"run {msg.header.run_id:016x} is not this run ({self.run_id:016x})",
                    "header.run_id",
                ),
            )
            return None
        now, now_ns = time.monotonic(), time.time_ns()
        with self._lock:
            slot = self._slots[name].get(subkey)
            if slot is None:
                slot = self._slots[name][subkey] = _Slot()
            slot.msg, slot.t, slot.t_ns = msg, now, now_ns
            slot.count += 1
        hook = self._hooks.get(name)
        if hook is not None:
            try:
                hook(msg, now_ns)
            except Exception:  # a hook must not kill zenoh's thread
                log.exception("%s: on_message hook for %s failed", self.owner, name)
        return msg

    def get(self, name: str, subkey: str = "", *, mark: bool = True) -> Latest:
        """The latest message of an input, its age and whether it is new (never blocks)."""
        now = time.monotonic()
        with self._lock:
            slot = self._slots[name].get(subkey)
            if slot is None:
                return Latest(None, float("-inf"), 0, float("inf"), False, False, 0)
            new = slot.count > slot.seen
            if mark:
                slot.seen = slot.count
            age = now - slot.t
            return Latest(
                slot.msg, slot.t, slot.t_ns, age, age <= self._timeout[name], new, slot.count
            )

    def all(self, name: str, *, mark: bool = True) -> dict[str, Latest]:
        """Every sub-key of a wildcard input (e.g. each service's status)."""
        with self._lock:
            keys = list(self._slots[name])
        return {k: self.get(name, k, mark=mark) for k in keys}

    def counters(self) -> dict[str, int]:
        with self._lock:
            out = {
                f"received.{n}": sum(s.count for s in slots.values())
                for n, slots in self._slots.items()
            }
        out.update(self.drops.counters())
        out.update({f"dropped.rate.{n}": c for n, c in self.rate_dropped.items()})
        out.update({f"sampled_out.{n}": c for n, c in self.sampled_out.items()})
        out.update({f"unlabelled.{n}": c for n, c in self.unlabelled.items()})
        return out


class Bus:
    """One process's zenoh session.

    The constructor only records the arguments; :meth:`open` connects. ``close()`` is
    idempotent; both work as a context manager.

    Args:
        profile: a loaded :class:`BusProfile`.
        process: this process's name in the profile's listen table (``None``: connect only).
        robot: robot namespace of every key.
        run_id: stamped on every message published (``Header.run_id``); inboxes made with
            :meth:`inbox` accept only this run's messages.
        mode, graph: on a profile with a TLS folder, whose keys this session accepts from whom
            (:func:`~polyhop.deploy.bus_access.key_owners` of that process graph, default
            ``deploy/graph.yaml``, in that mode; ``None``: any mode).
    """

    def __init__(
        self,
        profile: BusProfile,
        process: Optional[str],
        robot: str = "archer",
        run_id: int = 0,
        *,
        mode: Optional[str] = None,
        graph: Optional[Path] = None,
    ) -> None:
        key_for(robot, "x")  # validates the name
        if not 0 <= int(run_id) < 1 << 64:
            raise ValueError(f"run_id must be a 64-bit unsigned integer, got {run_id!r}")
        self.profile = profile
        self.process = process
        self.robot = robot
        self.run_id = int(run_id)
        self.mode = mode
        self.graph = graph
        self._session = None
        self._subs: list = []
        self._pubs: list[TypedPublisher] = []

    # -- lifecycle ---------------------------------------------------------------------------
    def open(self) -> "Bus":
        import zenoh

        if self._session is not None:
            return self
        owners = None
        if self.profile.tls_dir is not None:
            from polyhop.deploy.bus_access import key_owners
            from polyhop.deploy.graph import GRAPH_PATH, GraphError, load_graph

            try:
                owners = key_owners(load_graph(self.graph or GRAPH_PATH), self.mode)
            except GraphError as e:
                raise BusError(f"the bus's access rules come from the process graph: {e}") from None
        config = self.profile.config_for(self.process, self.robot, owners)
        try:
            self._session = zenoh.open(config)
        except Exception as e:
            raise BusError(
                f"cannot open zenoh session for {self.process or 'tool'} with "
                f"profile {self.profile.name!r}: {e}"
            ) from None
        return self

    def close(self) -> None:
        s, self._session = self._session, None
        if s is None:
            return
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:
                pass
        for p in self._pubs:
            p.close()
        self._subs.clear()
        self._pubs.clear()
        try:
            s.close()
        except Exception:  # closing twice or during interpreter shutdown
            pass

    def __enter__(self) -> "Bus":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def session(self):
        if self._session is None:
            raise BusError("Bus is not open. Call .open() first.")
        return self._session

    # -- endpoints ---------------------------------------------------------------------------
    def key(self, kind: str, sub: Optional[str] = None) -> str:
        return key_for(self.robot, kind, sub)

    def publisher(
        self, kind: Union[str, type[Message]], sub: Optional[str] = None, *, realtime: bool = False
    ) -> TypedPublisher:
        """A publisher for ``kind`` (``sub``: e.g. the service name of a status key)."""
        import zenoh

        cls = kind_of(kind)
        key = self.key(cls.KIND, sub)
        pub = self.session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME if realtime else zenoh.Priority.DATA,
            express=realtime,
        )
        tp = TypedPublisher(pub, key, cls, self.run_id, zenoh.Encoding(encoding_for(cls)))
        self._pubs.append(tp)
        return tp

    def inbox(self, owner: str, drops: Optional[DropLog] = None) -> Inbox:
        """An inbox that accepts only this bus's run (any run for a bus with run id 0)."""
        return Inbox(owner, drops, self.run_id if self.run_id else None)

    def subscribe(
        self,
        inbox: Inbox,
        name: str,
        kind: Union[str, type[Message]],
        sub: Optional[str] = None,
        *,
        timeout_s: float = 1.0,
        on_message: Optional[Callable[[Message, int], None]] = None,
        sample_hz: Optional[float] = None,
    ) -> None:
        """Deliver ``kind`` (optionally ``kind/sub``, ``sub="*"``) into ``inbox[name]``;
        ``sample_hz``: see :meth:`Inbox.declare`."""
        cls = kind_of(kind)
        inbox.declare(name, cls, timeout_s, on_message, sample_hz)
        key = self.key(cls.KIND, sub)
        prefix = self.key(cls.KIND) + "/"

        def callback(sample) -> None:
            k = str(sample.key_expr)
            subkey = k[len(prefix) :] if sub == "*" and k.startswith(prefix) else ""
            try:
                payload = sample.payload.to_bytes()
                encoding = str(sample.encoding)
            except Exception as e:  # pragma: no cover - zenoh always gives both
                inbox.drops.drop(cls.KIND, e)
                return
            inbox.feed(name, payload, subkey, encoding)

        self._subs.append(self.session.declare_subscriber(key, callback))
