"""``polyhop service record``: every message on the robot's key space, to ``<run-dir>/bus.mcap``.

Off unless asked for (``polyhop up --record-bus``; graph entry ``optional: true``). It
subscribes to ``polyhop/<robot>/**`` with one raw zenoh subscriber (no inbox: no rate limit, no
run filter, nothing decoded) and writes each message, as the bytes it travelled as, to an MCAP
file (:mod:`polyhop.deploy.bus_mcap`: channels, schemas and times, and why raw bytes rather than
JSON). ``polyhop replay --bus`` plays it back; Foxglove and the ``mcap`` CLI open it.

Threads: zenoh's callback only stamps the receive time and appends ``(time, key, bytes,
encoding)`` to a queue (a deque: no lock, no allocation beyond the sample's bytes); the loop
(``rate_hz``) writes the queue to the file and hands completed chunks to the OS. A queue longer than
``max_queue`` (the loop starved for seconds) drops the newest messages, counted
(``dropped.queue_full``); a sender's message the recorder never received shows as a gap in that
sender's ``seq`` (counted ``gaps``; a sender that restarted, counted ``senders_restarted``,
starts again at 0 and is no gap). On SIGINT / SIGTERM the runner stops the loop and
:meth:`RecordService.shutdown` writes what is queued, the ``polyhop.stats`` metadata, the
summary and the footer: a stopped run leaves a valid, indexed file. A killed recorder leaves a
file without summary that loses at most its last ``chunk_bytes`` (``mcap recover`` rebuilds the
index; ``polyhop replay --bus`` reads it as it is).

Counters (status and ``metrics/record.json``): ``recorded``, ``bytes``, ``gaps``,
``dropped.queue_full``, ``senders_restarted``; metrics ``queue_max`` (deepest queue seen),
``write_ms_p99`` (one drain).
"""

from __future__ import annotations

import collections
import logging
import struct
import time
from dataclasses import dataclass
from typing import Literal, Optional

from polyhop.config import ConfigError
from polyhop.deploy.bus_mcap import BusMcapWriter
from polyhop.deploy.service import Service, ServiceContext, percentiles

__all__ = ["RecordServiceConfig", "RecordService"]

log = logging.getLogger(__name__)

_SEQ = struct.Struct("<q")
_SEQ_AT = 12  # offset of Header.seq in the wire preamble (polyhop.deploy.messages)


@dataclass(frozen=True, kw_only=True)
class RecordServiceConfig:
    rate_hz: float = 20.0  # how often the queue is written to the file
    file: str = "bus.mcap"  # in the run directory (a restarted recorder: bus.1.mcap, ...)
    key_expr: str = "**"  # what is recorded, below polyhop/<robot>/ (zenoh key expression)
    # MCAP chunk size: the unit of compression and what a killed recorder loses at most
    chunk_bytes: int = 262144
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    max_queue: int = 200000  # messages waiting for the file; beyond, new ones are dropped

    def __post_init__(self) -> None:
        if not self.rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {self.rate_hz!r}")
        if not self.file or "/" in self.file or not self.file.endswith(".mcap"):
            raise ValueError(f"file must be a file name ending in .mcap, got {self.file!r}")
        if not self.key_expr or self.key_expr.startswith("/"):
            raise ValueError(f"key_expr must be a relative key expression, got {self.key_expr!r}")
        if not 4096 <= self.chunk_bytes <= 64 << 20:
            raise ValueError(f"chunk_bytes must be 4096 .. 64 MiB, got {self.chunk_bytes!r}")
        if self.max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {self.max_queue!r}")


class RecordService(Service):
    NAME = "record"
    CONFIG = RecordServiceConfig

    def __init__(self, config: RecordServiceConfig, ctx: ServiceContext) -> None:
        super().__init__(config, ctx)
        self.writer: Optional[BusMcapWriter] = None
        self._queue: collections.deque = collections.deque()
        self._sub = None
        self._last_seq: dict[str, int] = {}
        self._write_ms: collections.deque = collections.deque(maxlen=2000)
        self._dropped = 0  # zenoh thread
        self.path = None

    @property
    def key_expr(self) -> str:
        return f"polyhop/{self.ctx.bus.robot}/{self.config.key_expr}"

    def configure(self) -> None:
        if self.ctx.run_dir is None:
            raise ConfigError(
                "the record service writes <run-dir>/bus.mcap: give it --run-dir",
                source="polyhop service record",
            )
        self.path = self.ctx.output_path(self.config.file)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = BusMcapWriter(
            self.path,
            robot=self.ctx.bus.robot,
            key_expr=self.key_expr,
            run_id=self.ctx.bus.run_id,
            chunk_bytes=self.config.chunk_bytes,
            compression=self.config.compression,
            extra_metadata={"mode": self.ctx.mode},
        )
        self._sub = self.ctx.bus.session.declare_subscriber(self.key_expr, self._on_sample)
        log.info("record: %s -> %s", self.key_expr, self.path)

    def _on_sample(self, sample) -> None:
        """Zenoh thread: stamp and queue (nothing else)."""
        t = time.time_ns()
        if len(self._queue) >= self.config.max_queue:
            self._dropped += 1
            return
        enc = sample.encoding
        self._queue.append(
            (t, str(sample.key_expr), sample.payload.to_bytes(), str(enc) if enc else "")
        )

    def step(self, now_s: float) -> None:
        self._drain()

    def _drain(self) -> None:
        w = self.writer
        if w is None:
            return
        t0 = time.perf_counter()
        q = self._queue
        self.metrics["queue_max"] = max(self.metrics.get("queue_max", 0.0), float(len(q)))
        n = nbytes = 0
        last = self._last_seq
        while q:
            t, key, payload, encoding = q.popleft()
            w.write(key, t, payload, encoding)
            n += 1
            nbytes += len(payload)
            if len(payload) >= _SEQ_AT + 8 and payload[:2] == b"PH":
                seq = _SEQ.unpack_from(payload, _SEQ_AT)[0]
                prev = last.get(key)
                if prev is not None:
                    if seq > prev + 1:
                        self.counters["gaps"] += seq - prev - 1
                    elif seq <= prev:
                        self.counters["senders_restarted"] += 1
                last[key] = seq
        w.flush()
        self.counters["recorded"] += n
        self.counters["bytes"] += nbytes
        if self._dropped:
            self.counters["dropped.queue_full"] = self._dropped
        if n:
            self._write_ms.append(1e3 * (time.perf_counter() - t0))
            if len(self._write_ms) % 20 == 0:
                self.metrics["write_ms_p99"] = percentiles(list(self._write_ms), (99,))["p99"]

    def stats(self) -> dict[str, str]:
        """The ``polyhop.stats`` metadata of the file (strings, as MCAP wants)."""
        c = self.counters
        return {
            "recorded": str(c["recorded"]),
            "bytes": str(c["bytes"]),
            "gaps": str(c["gaps"]),
            "dropped_queue_full": str(self._dropped),
            "senders_restarted": str(c["senders_restarted"]),
            "keys": str(len(self._last_seq)),
            "ended_ns": str(time.time_ns()),
        }

    def shutdown(self) -> None:
        if self._sub is not None:
            try:
                self._sub.undeclare()
            except Exception:  # the session is closed already
                pass
            self._sub = None
        if self.writer is not None:
            try:
                self._drain()
            finally:
                self.writer.close(self.stats())
                log.info(
                    "record: %d messages (%d bytes, %d gaps) in %s",
                    self.counters["recorded"],
                    self.counters["bytes"],
                    self.counters["gaps"],
                    self.path,
                )
        super().shutdown()

    def report(self) -> dict:
        return {
            "file": str(self.path) if self.path is not None else None,
            "write_ms": percentiles(list(self._write_ms)),
            "queue_max": int(self.metrics.get("queue_max", 0)),
        }
