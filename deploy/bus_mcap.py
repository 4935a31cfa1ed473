"""Bus recordings in MCAP: every message of ``polyhop/<robot>/**`` in one file, and back.

:class:`BusMcapWriter` writes what the ``record`` service (:mod:`polyhop.deploy.record_service`)
receives; :func:`open_recording` checks a file and says what it holds; :func:`play` puts its
messages back on a bus (``polyhop replay --bus FILE``).

**What is stored, and why.** Each message is stored as the **polyhop wire bytes it travelled
as** (message encoding ``polyhop-wire``), not re-encoded:

* a replay puts the very same bytes back on the bus: header (run id, ``seq``, stamp), array
  dtypes and shapes (also of empty arrays), ``inf`` in ``Reference.expires_s``, a payload no
  service could decode (recorded as it came, for debugging): nothing to get wrong in a
  conversion and back, and a service cannot tell a replay from the run;
* the recorder never decodes: per message it reads the 30-byte preamble (for the times and the
  sequence number) and appends the bytes. Decoding a 1 kHz state and writing it as JSON costs
  ~2x a decode in Python (measured 0.57 ms a message on the loaded 2-core machine, more than a
  core at 1 kHz); the raw bytes cost a few microseconds.

The price: Foxglove and the ``mcap`` CLI open the file, list every channel with its schema,
message counts and times, but do not decode ``polyhop-wire`` by themselves. Each channel's
**schema** (encoding ``polyhop-wire-schema``: a UTF-8 JSON document, one per message kind,
named ``polyhop.<Type>``, e.g. ``polyhop.State``) describes the bytes completely: the preamble,
every field in wire order with its codec, dtype, shape and bounds, the byte layout of each codec
(:mod:`polyhop.deploy.wire`) and the type's documentation, so any tool can decode a message from
the file alone (:func:`decode_record` does it with polyhop's own decoder).

**Channels**: one per key that carried traffic (``polyhop/archer/state``,
``polyhop/archer/status/planner``, ...), its topic the key, metadata ``kind``, ``sub`` and
``zenoh_encoding`` (the encoding the messages were put with, e.g.
``application/octet-stream;polyhop/state/v2``: :func:`polyhop.deploy.bus.encoding_for`; a key
that also carried puts of another encoding gets a second channel of the same topic), so a
replay puts each message with its own encoding too. A key whose kind this build does not know
gets the schema ``polyhop.Unknown`` (opaque bytes): every channel has a schema. **Times** (ns since the Unix epoch): ``log_time`` when the recorder
received the message (its wall clock), ``publish_time`` the sender's ``Header.stamp_ns``
(``log_time`` for a payload without a readable header), ``sequence`` the sender's
``Header.seq`` (modulo 2^32, MCAP's width). A ``polyhop`` metadata record names the robot,
the key expression, the recorder's run id and the polyhop version; a ``polyhop.stats`` one,
written at the end, what was received, missed (gaps in a sender's ``seq``) and dropped.
"""

from __future__ import annotations

import inspect
import json
import logging
import math
import struct
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Iterator, Optional

from polyhop.deploy.messages import MESSAGE_TYPES, Message, decode
from polyhop.deploy.messages import _codec_fields as codec_fields

__all__ = [
    "MESSAGE_ENCODING",
    "SCHEMA_ENCODING",
    "RecordingError",
    "BusMcapWriter",
    "RecordingInfo",
    "open_recording",
    "iter_records",
    "decode_record",
    "wire_schema",
    "play",
    "PlayResult",
    "parse_kinds",
    "DEFAULT_KINDS",
]

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "polyhop-wire"
"""The channels' message encoding: the bytes of :func:`polyhop.deploy.messages.encode`."""
SCHEMA_ENCODING = "polyhop-wire-schema"
"""The schemas' encoding: a JSON document describing the wire layout (:func:`wire_schema`)."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
#: The wire preamble (polyhop.deploy.messages: ``b"PH"``, kind code, version, run_id, seq,
#: stamp_ns); tests/deploy/test_bus_mcap.py checks it against ``encode``.
_PRE = struct.Struct("<2sBBQqq")
_RUN_ID = struct.Struct("<Q")
_RUN_ID_AT = 4  # offset of run_id in the preamble

DEFAULT_KINDS = tuple(k for k in MESSAGE_TYPES if k != "status")
"""What :func:`play` replays by default: every kind but ``status`` (the recorded processes'
heartbeats would look like live services to a launcher and to ``polyhop status``)."""

_CODEC_LAYOUT = {
    "f64": "<d",
    "i64": "<q",
    "bool": "<B (0 or 1)",
    "str": "<I length, then that many bytes of UTF-8",
    "bytes": "<I length, then that many raw bytes",
    "array": "<B dtype code (index into dtypes), <B ndim, <I x ndim shape, raw C-order "
    "little-endian bytes",
    "map_f64": "<H count, then count x (str key, f64 value)",
    "map_i64": "<H count, then count x (str key, i64 value)",
}


class RecordingError(ValueError):
    """A file that is not a polyhop bus recording (missing, not MCAP, unreadable)."""


def wire_schema(cls: Optional[type[Message]]) -> dict:
    """The schema document of one message kind (``None``: a key of no known kind)."""
    from polyhop.deploy.wire import DTYPES

    preamble = [
        {"name": "magic", "struct": "<2s", "value": "PH"},
        {"name": "code", "struct": "<B", "doc": "the kind's code"},
        {"name": "version", "struct": "<B", "doc": "the kind's schema version"},
        {"name": "run_id", "struct": "<Q"},
        {"name": "seq", "struct": "<q"},
        {"name": "stamp_ns", "struct": "<q", "doc": "sender's wall clock, ns since the epoch"},
    ]
    if cls is None:
        return {
            "type": "Unknown",
            "message_encoding": MESSAGE_ENCODING,
            "doc": "a key of no message kind this build knows: the payload as received",
            "preamble": preamble,
            "fields": [],
        }
    fields = []
    for f in codec_fields(cls):
        c = f.metadata["codec"]
        d: dict = {"name": f.name, "codec": c.kind}
        if c.kind == "array":
            d["dtype"] = c.dtype
            d["shape"] = list(c.shape) if c.shape is not None else None  # null: a free axis
        d["max_len"] = c.max_len
        if c.kind in ("f64", "array", "map_f64"):
            d["finite"] = c.finite
        fields.append(d)
    return {
        "type": cls.__name__,
        "kind": cls.KIND,
        "code": cls.CODE,
        "version": cls.VERSION,
        "message_encoding": MESSAGE_ENCODING,
        "layout": "little-endian: the preamble, then every field in this order, no padding",
        "preamble": preamble,
        "fields": fields,
        "codecs": _CODEC_LAYOUT,
        "dtypes": list(DTYPES),
        "doc": inspect.getdoc(cls) or "",
    }


def _key_parts(key: str) -> tuple[str, str, str]:
    """``(robot, kind, sub)`` of ``polyhop/<robot>/<kind>[/<sub>]`` (empty parts if not)."""
    parts = key.split("/")
    robot = parts[1] if len(parts) > 1 else ""
    kind = parts[2] if len(parts) > 2 else ""
    return robot, kind, "/".join(parts[3:])


# ---------------------------------------------------------------------------------- writing
class BusMcapWriter:
    """Writes raw bus samples to an MCAP file (one thread: the caller's; not thread-safe).

    Args:
        path: the file (truncated).
        robot: the recorded namespace (metadata).
        key_expr: what was subscribed (metadata).
        run_id: the recorder's run (metadata; 0: none).
        chunk_bytes: MCAP chunk size: what a crash may lose at most (a finished file loses
            nothing); also the unit of compression.
        compression: ``zstd``, ``lz4`` or ``none``.
    """

    def __init__(
        self,
        path: Path,
        *,
        robot: str,
        key_expr: str,
        run_id: int = 0,
        chunk_bytes: int = 256 * 1024,
        compression: str = "zstd",
        extra_metadata: Optional[dict[str, str]] = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        import polyhop

        self.path = Path(path)
        self._file: IO[bytes] = open(self.path, "wb")
        self._writer = Writer(
            self._file,
            chunk_size=int(chunk_bytes),
            compression=CompressionType[compression.upper()],
        )
        self._writer.start(profile="", library=f"polyhop {polyhop.__version__}")
        meta = {
            "robot": robot,
            "key_expr": key_expr,
            "run_id": f"{int(run_id):016x}",
            "polyhop_version": polyhop.__version__,
            "message_encoding": MESSAGE_ENCODING,
            "started_ns": str(time.time_ns()),
        }
        meta.update(extra_metadata or {})
        self._writer.add_metadata("polyhop", meta)
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self.messages = 0
        self.bytes = 0
        self.closed = False

    def _schema(self, kind: str) -> int:
        cls = MESSAGE_TYPES.get(kind)
        name = f"polyhop.{cls.__name__}" if cls is not None else "polyhop.Unknown"
        sid = self._schemas.get(name)
        if sid is None:
            doc = json.dumps(wire_schema(cls), indent=1).encode("utf-8")
            sid = self._schemas[name] = self._writer.register_schema(name, SCHEMA_ENCODING, doc)
        return sid

    def _channel(self, key: str, encoding: str) -> int:
        robot, kind, sub = _key_parts(key)
        meta = {"kind": kind, "sub": sub, "robot": robot, "zenoh_encoding": encoding}
        cid = self._writer.register_channel(key, MESSAGE_ENCODING, self._schema(kind), meta)
        self._channels[(key, encoding)] = cid
        return cid

    def write(self, key: str, log_time_ns: int, payload: bytes, encoding: str = "") -> None:
        """One message as received on ``key`` at ``log_time_ns`` (wall clock), with the zenoh
        encoding it was put with (its text; ``""``: unknown)."""
        cid = self._channels.get((key, encoding))
        if cid is None:
            cid = self._channel(key, encoding)
        stamp, seq = log_time_ns, 0
        if len(payload) >= _PRE.size and payload[:2] == b"PH":
            _, _, _, _, seq, stamp = _PRE.unpack_from(payload)
            if stamp < 0:
                stamp = log_time_ns
        self._writer.add_message(
            cid, log_time=log_time_ns, data=payload, publish_time=stamp, sequence=seq & 0xFFFFFFFF
        )
        self.messages += 1
        self.bytes += len(payload)

    def flush(self) -> None:
        """Hand what the writer has completed (whole chunks) to the OS."""
        self._file.flush()

    def close(self, stats: Optional[dict[str, str]] = None) -> None:
        """Write ``stats`` as the ``polyhop.stats`` metadata, the summary and the footer, and
        close the file (idempotent): a valid, indexed MCAP file."""
        if self.closed:
            return
        self.closed = True
        try:
            if stats is not None:
                self._writer.add_metadata("polyhop.stats", stats)
            self._writer.finish()
        finally:
            self._file.close()


# ---------------------------------------------------------------------------------- reading
@dataclass
class RecordingInfo:
    """What :func:`open_recording` found.

    Attributes:
        path: the file.
        channels: topic (key) → kind (``""``: not a polyhop key).
        streams: ``(topic, kind, zenoh encoding)`` of every channel (a key put with two
            encodings has two channels).
        counts: topic → messages (``None`` when the file has no summary: a recorder that was
            killed; :func:`play` still reads it, front to back).
        start_ns, end_ns: first and last log time (0 when unknown).
        metadata: the ``polyhop`` metadata record.
        stats: the ``polyhop.stats`` record (empty when the recorder did not finish).
    """

    path: Path
    channels: dict[str, str]
    counts: Optional[dict[str, int]]
    start_ns: int = 0
    end_ns: int = 0
    metadata: dict[str, str] = field(default_factory=dict)
    stats: dict[str, str] = field(default_factory=dict)
    streams: list[tuple[str, str, str]] = field(default_factory=list)

    @property
    def kinds(self) -> set[str]:
        return set(self.channels.values())

    @property
    def duration_s(self) -> float:
        return max(0.0, (self.end_ns - self.start_ns) / 1e9)


def _finished(f: IO[bytes]) -> bool:
    """Whether the file ends with MCAP's closing magic (a writer that finished it)."""
    f.seek(0, 2)
    size = f.tell()
    if size < 2 * len(MCAP_MAGIC):
        return False
    f.seek(size - len(MCAP_MAGIC))
    ok = f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
    f.seek(0)
    return ok


def _tolerant(items: Iterator, path: Path) -> Iterator:
    """``items`` up to the first record a killed writer left unfinished."""
    while True:
        try:
            item = next(items)
        except StopIteration:
            return
        except Exception as e:  # a truncated chunk or record at the end
            log.warning("%s: unfinished file, read up to a cut record (%s)", path, e)
            return
        yield item


def _scan(path: Path) -> Iterator:
    """``(schema, channel, message)`` of an unfinished file, front to back (write order)."""
    from mcap.reader import NonSeekingReader

    with open(path, "rb") as f:
        yield from _tolerant(NonSeekingReader(f).iter_messages(log_time_order=False), path)


def open_recording(path: Path) -> RecordingInfo:
    """Check that ``path`` is a polyhop bus recording and summarise it.

    Raises:
        RecordingError: missing, a folder, not an MCAP file, unreadable, or channels that are
            not ``polyhop-wire``.
    """
    from mcap.reader import NonSeekingReader, make_reader

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"{path}: no such file")
    try:
        with open(path, "rb") as f:
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise RecordingError(
                    f"{path}: not an MCAP file (it does not start with MCAP's magic)"
                )
            f.seek(0)
            NonSeekingReader(f).get_header()  # the first record: raises if it is none
            finished = _finished(f)
            summary = make_reader(f).get_summary() if finished else None
            f.seek(0)
            meta = {
                m.name: dict(m.metadata)
                for m in _tolerant(iter(NonSeekingReader(f).iter_metadata()), path)
            }
        if summary is not None:
            every = list(summary.channels.values())
            stats = summary.statistics
            counts: Optional[dict[str, int]] = None
            if stats is not None:
                counts = {}
                for cid, n in stats.channel_message_counts.items():
                    t = summary.channels[cid].topic
                    counts[t] = counts.get(t, 0) + n
            start, end = (stats.message_start_time, stats.message_end_time) if stats else (0, 0)
        else:  # no summary (the recorder was killed): the channels from a scan
            seen: dict[int, Any] = {}
            start, end = 0, 0
            for _, ch, msg in _scan(path):
                seen.setdefault(ch.id, ch)
                start = msg.log_time if not start else min(start, msg.log_time)
                end = max(end, msg.log_time)
            every, counts = list(seen.values()), None
        channels = {c.topic: c for c in every}
    except RecordingError:
        raise
    except Exception as e:  # McapError, a bad record or chunk: not readable
        raise RecordingError(
            f"{path}: not a readable MCAP file ({type(e).__name__}: {e})"
        ) from None
    bad = sorted(t for t, c in channels.items() if c.message_encoding != MESSAGE_ENCODING)
    if bad:
        raise RecordingError(
            f"{path}: not a polyhop bus recording: channel {bad[0]} is "
            f"{channels[bad[0]].message_encoding!r}, not {MESSAGE_ENCODING!r}"
        )
    if not channels and "polyhop" not in meta:
        raise RecordingError(f"{path}: not a polyhop bus recording (no polyhop metadata)")
    return RecordingInfo(
        path,
        {t: _kind_of(c) for t, c in channels.items()},
        counts,
        start,
        end,
        meta.get("polyhop", {}),
        meta.get("polyhop.stats", {}),
        [(c.topic, _kind_of(c), c.metadata.get("zenoh_encoding", "")) for c in every],
    )


def _kind_of(channel) -> str:
    return channel.metadata.get("kind") or _key_parts(channel.topic)[1]


@dataclass(frozen=True)
class Record:
    """One recorded message: its key, the two times (ns), the wire bytes and the zenoh
    encoding it was put with (``""``: not recorded)."""

    key: str
    kind: str
    log_time_ns: int
    publish_time_ns: int
    payload: bytes
    encoding: str = ""


def iter_records(path: Path, kinds: Optional[Iterable[str]] = None) -> Iterator[Record]:
    """The messages of a recording in log-time order (``kinds``: only those)."""
    from mcap.reader import make_reader

    want = None if kinds is None else set(kinds)
    with open(path, "rb") as f:
        if _finished(f):
            items = make_reader(f).iter_messages(log_time_order=True)
        else:  # a killed recorder's file: in the order written (receipt order)
            items = _scan(path)
        for _, ch, msg in items:
            kind = _kind_of(ch)
            if want is not None and kind not in want:
                continue
            yield Record(
                ch.topic,
                kind,
                msg.log_time,
                msg.publish_time,
                bytes(msg.data),
                ch.metadata.get("zenoh_encoding", ""),
            )


def decode_record(rec: Record) -> Message:
    """The message of a record (:func:`polyhop.deploy.messages.decode`; raises its
    ``MessageError`` for a payload that is not a valid message of the key's kind, and
    ``ValueError`` for a kind this build does not know)."""
    return decode(rec.kind, rec.payload)


def parse_kinds(text: Optional[str]) -> tuple[str, ...]:
    """``"obstacles,state,goal"`` → the kinds (``None``: :data:`DEFAULT_KINDS`).

    Raises:
        ValueError: an unknown kind (the message lists the known ones).
    """
    if text is None:
        return DEFAULT_KINDS
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    if not kinds:
        raise ValueError("--kinds: give at least one kind, e.g. obstacles,state,goal")
    unknown = [k for k in kinds if k not in MESSAGE_TYPES]
    if unknown:
        raise ValueError(
            f"--kinds: unknown message kind {unknown[0]!r}; known: {', '.join(MESSAGE_TYPES)}"
        )
    return kinds


# ---------------------------------------------------------------------------------- playing
@dataclass
class PlayResult:
    """What :func:`play` sent: messages per kind, the recording's span and the wall time."""

    counts: dict[str, int]
    recorded_s: float
    wall_s: float
    interrupted: bool = False

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def _qos() -> dict:
    """A replay must not lose what it was asked to put: zenoh's congestion control *block*
    (the stack's own publishers drop: a slow subscriber must never block a loop)."""
    try:
        import zenoh
    except ImportError:  # pragma: no cover - the memory bus needs none
        return {}
    return {"congestion_control": zenoh.CongestionControl.BLOCK}


def play(
    path: Path,
    bus,
    *,
    kinds: Iterable[str] = DEFAULT_KINDS,
    speed: float = 1.0,
    robot: Optional[str] = None,
    run_id: Optional[int] = None,
    wait_subscriber_s: float = 0.0,
    stop: Optional[threading.Event] = None,
    on_put: Optional[Callable[[Record, str, bytes], None]] = None,
) -> PlayResult:
    """Put a recording's messages back on ``bus``, in log-time order.

    Args:
        path: the recording (checked with :func:`open_recording` first).
        bus: an open :class:`~polyhop.deploy.bus.Bus` (or memory bus); raw publishers are
            declared on its session, one per key and recorded zenoh encoding (each message is
            put with the encoding it was recorded with).
        kinds: which message kinds.
        speed: pace: message *i* goes out ``(log_time_i - log_time_0) / speed`` after the
            first; ``math.inf``: back to back.
        robot: put on ``polyhop/<robot>/...`` instead of the recorded namespace.
        run_id: stamp this run id on every message (so that a stack with its own run id
            accepts them); ``None``: the recorded bytes unchanged.
        wait_subscriber_s: first wait up to this long until every key to be replayed has a
            subscriber (zenoh's matching status), e.g. a service still building its graph.
        stop: set it to end the replay early.
        on_put: called with each record, the key and the bytes put (tests, progress).

    Returns:
        The :class:`PlayResult`.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed!r}")
    info = open_recording(path)
    kinds = tuple(kinds)
    streams = sorted({(t, e) for t, k, e in info.streams if k in kinds})
    session = bus.session
    pubs: dict[tuple[str, str], Any] = {}
    qos = _qos()

    def publisher(key: str, encoding: str):
        extra = {"encoding": encoding} if encoding else {}
        pub = pubs[(key, encoding)] = session.declare_publisher(target(key), **qos, **extra)
        return pub

    def target(key: str) -> str:
        if robot is None:
            return key
        parts = key.split("/")
        return "/".join(parts[:1] + [robot] + parts[2:]) if len(parts) > 2 else key

    for k, e in streams:
        publisher(k, e)
    stop = stop or threading.Event()
    if wait_subscriber_s > 0 and pubs:
        deadline = time.monotonic() + wait_subscriber_s
        while not stop.is_set() and time.monotonic() < deadline:
            if all(_matched(p) for p in pubs.values()):
                break
            stop.wait(0.05)
        missing = sorted({target(k) for (k, _), p in pubs.items() if not _matched(p)})
        if missing:
            log.warning("replay: no subscriber for %s yet; replaying anyway", ", ".join(missing))
    rid = None if run_id is None else _RUN_ID.pack(int(run_id))
    counts = {k: 0 for k in kinds}
    t0_wall = time.monotonic()
    t0_log: Optional[int] = None
    first = last = 0
    interrupted = False
    try:
        for rec in iter_records(path, kinds):
            if stop.is_set():
                interrupted = True
                break
            if t0_log is None:
                t0_log = first = rec.log_time_ns
            last = rec.log_time_ns
            if math.isfinite(speed):
                due = t0_wall + (rec.log_time_ns - t0_log) / 1e9 / speed
                wait = due - time.monotonic()
                if wait > 0 and stop.wait(wait):
                    interrupted = True
                    break
            data = rec.payload
            if rid is not None and len(data) >= _PRE.size and data[:2] == b"PH":
                data = data[:_RUN_ID_AT] + rid + data[_RUN_ID_AT + _RUN_ID.size :]
            pub = pubs.get((rec.key, rec.encoding))
            if pub is None:  # a key only a scan of an unindexed file finds late
                pub = publisher(rec.key, rec.encoding)
            pub.put(data)
            counts[rec.kind] = counts.get(rec.kind, 0) + 1
            if on_put is not None:
                on_put(rec, target(rec.key), data)
    finally:
        for p in pubs.values():
            try:
                p.undeclare()
            except Exception:  # closed with the session already
                pass
    return PlayResult(counts, (last - first) / 1e9, time.monotonic() - t0_wall, interrupted)


def _matched(pub) -> bool:
    try:
        return bool(pub.matching_status.matching)
    except Exception:
        return False
