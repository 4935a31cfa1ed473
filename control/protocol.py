"""Binary robot-link protocol v2 (``docs/robot-link.md``): authenticated packets and the one
rule both ends use to accept them.

Little-endian, fixed size, no padding. Every packet ends with a MAC: the first 16 bytes of
HMAC-SHA256 under the link key (32 bytes, from a key file both ends hold) over every byte
before it::

    header  32 B: magic u16 = 0x4850 ("PH"), version u8 = 2, kind u8 (1 state, 2 command),
                  seq u32, stamp_ns u64 (sender's clock),
                  session u64 (the sender's, random and non-zero, new at every start),
                  peer_session u64 (the receiver's session this packet answers; 0: none yet)
    state   92 B: pos f32x3, quat_wxyz f32x4, vel f32x3, omega f32x3, wheel_speed f32x3,
                  wheel_torque f32x3, foot_compression f32, foot_velocity f32,
                  contact u8, flags u8, reserved u16, last_command_seq u32
    command 20 B: wheel_torque f32x3, foot_force f32, mode u8, reserved u8x3
    mac     16 B

Total: state 140 bytes, command 68 bytes. The MAC is what makes a packet the peer's: without
the key nobody can make one, and a changed byte fails it. The sessions bind each packet to the
two processes talking now: :class:`SessionGuard` (the acceptance rule, one implementation for
the controller and the robot end) acts only on packets that answer its own session, with a
sequence number that moves forward, so a packet recorded earlier — in this session or an
older one — is never acted on again.

:func:`decode_state` / :func:`decode_command` raise :class:`PacketError` with a short ``reason``
(a counter key) for anything malformed or unauthenticated; semantic checks (NaN, impossible
quaternion, limits) are the receiver's, not the codec's.

Why the standard library and not a security library: HMAC-SHA256 (``hmac``, ``hashlib``) is all
the protocol needs, firmware can implement it from any crypto library or from FIPS 198-1 itself,
and it adds no dependency to the 1 kHz path (one MAC costs ~2 µs here). Confidentiality is not a
goal: the packets carry no secret, only commands that must not be forged.
"""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import math
import os
import secrets
import struct
import time
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from polyhop.control.state import Mode, RobotCommand, RobotState
from polyhop.secret_file import SecretFileError, read_secret, write_secret

__all__ = [
    "MAGIC",
    "VERSION",
    "KIND_STATE",
    "KIND_COMMAND",
    "STATE_SIZE",
    "COMMAND_SIZE",
    "KEY_BYTES",
    "MAC_BYTES",
    "PacketError",
    "KeyFileError",
    "PacketMeta",
    "SessionGuard",
    "encode_state",
    "decode_state",
    "encode_command",
    "decode_command",
    "peek_kind",
    "load_key",
    "write_key",
    "new_session",
    "MAX_SEQ",
    "UNAUTHENTICATED",
]

MAGIC = 0x4850
UNAUTHENTICATED = frozenset({"source", "length", "mac"})
"""Rejection reasons of packets that did not pass the MAC: anyone on the network can cause them,
so they are counted but never raise the robot's REJECTED flag (which says the controller's own
commands are refused)."""
MAX_SEQ = 2**31 - 1
"""The last packet number of a session (then the sender starts a new one)."""
VERSION = 2
KIND_STATE = 1
KIND_COMMAND = 2
KEY_BYTES = 32
MAC_BYTES = 16

_HEADER = struct.Struct("<HBBIQQQ")
_STATE_TAIL = struct.Struct("<BBHI")  # after the 21 float32
_COMMAND_TAIL = struct.Struct("<B3x")  # after the 4 float32
_F32 = np.dtype("<f4")
_STATE_FLOATS = struct.Struct("<21f")
_COMMAND_FLOATS = struct.Struct("<4f")

STATE_SIZE = _HEADER.size + 21 * 4 + _STATE_TAIL.size + MAC_BYTES
COMMAND_SIZE = _HEADER.size + 4 * 4 + _COMMAND_TAIL.size + MAC_BYTES
_MODES = frozenset(int(m) for m in Mode)
_U64 = 2**64 - 1


class PacketError(ValueError):
    """A packet that cannot be decoded. ``reason`` is one of ``length``, ``magic``,
    ``version``, ``kind``, ``mac``, ``session``, ``mode``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


class KeyFileError(SecretFileError):
    """The link key file is missing, unreadable, malformed or readable by others."""


@dataclasses.dataclass(frozen=True, slots=True)
class PacketMeta:
    """The header fields the acceptance rule looks at.

    Attributes:
        seq: the sender's packet counter (+1 per packet, modulo 2³²).
        session: the sender's session (non-zero).
        peer_session: the receiver's session the sender answers (0: none yet).
    """

    seq: int
    session: int
    peer_session: int


# ------------------------------------------------------------------------------- the key
def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte link key from ``path``: 64 hex digits (whitespace around them allowed).

    Read with :func:`polyhop.secret_file.read_secret` (opened once without following a symbolic
    link, checked on that open file).

    Raises:
        KeyFileError: missing, a symbolic link, not a regular file, not owned by this user,
            readable or writable by group or others (``chmod 600 FILE``), larger than 1 KiB, or
            not 64 hex digits.
    """
    p = Path(path)
    try:
        data = read_secret(
            p,
            "link key file",
            max_bytes=1024,
            missing_hint=f"make one with `polyhop link keygen {p}` and give both "
            f"ends the same file",
        )
    except SecretFileError as e:
        raise KeyFileError(str(e)) from None
    try:
        key = bytes.fromhex(data.decode("ascii").strip())
    except (UnicodeDecodeError, ValueError):
        raise KeyFileError(f"link key file {p}: expected 64 hex digits (32 bytes)") from None
    if len(key) != KEY_BYTES:
        raise KeyFileError(
            f"link key file {p}: {len(key)} bytes, expected {KEY_BYTES} (64 hex digits)"
        )
    return key


def write_key(path: str | os.PathLike[str], key: Optional[bytes] = None) -> bytes:
    """Write a new random key (or ``key``) to ``path``, created with mode 0600; an existing file
    is never overwritten. Returns the key.

    Raises:
        FileExistsError: ``path`` exists.
    """
    key = secrets.token_bytes(KEY_BYTES) if key is None else bytes(key)
    if len(key) != KEY_BYTES:
        raise ValueError(f"a link key is {KEY_BYTES} bytes, got {len(key)}")
    write_secret(path, key.hex() + "\n")
    return key


def new_session() -> int:
    """A random non-zero 64-bit session number."""
    while True:
        s = secrets.randbits(64)
        if s:
            return s


# ------------------------------------------------------------------------------- packets
def _stamp_ns(stamp_s: float) -> int:
    ns = int(round(stamp_s * 1e9)) if math.isfinite(stamp_s) else 0
    return min(max(ns, 0), _U64)


def _pack_f32(fmt: struct.Struct, values: list[float]) -> bytes:
    try:
        return fmt.pack(*values)
    except OverflowError:  # a finite value beyond float32: numpy makes it inf, like C would
        with np.errstate(over="ignore", invalid="ignore"):
            return np.array(values, dtype=float).astype(_F32).tobytes()


def _mac(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:MAC_BYTES]


def _header(kind: int, seq: int, stamp_s: float, session: int, peer_session: int) -> bytes:
    if not 0 < session <= _U64 or not 0 <= peer_session <= _U64:
        raise ValueError(
            f"session must be a non-zero u64 and peer_session a u64, got "
            f"{session!r}, {peer_session!r}"
        )
    return _HEADER.pack(
        MAGIC, VERSION, kind, seq & 0xFFFFFFFF, _stamp_ns(stamp_s), session, peer_session
    )


def encode_state(
    s: RobotState, key: bytes, session: int, peer_session: int, seq: Optional[int] = None
) -> bytes:
    """State → 140-byte packet (floats rounded to float32), MAC under ``key``; the header's
    ``seq`` is ``seq`` when given (the sender's packet counter), else ``s.seq``."""
    floats = (
        s.pos_m.tolist()
        + s.quat_wxyz.tolist()
        + s.vel_mps.tolist()
        + s.omega_radps.tolist()
        + s.wheel_speed_radps.tolist()
        + s.wheel_torque_nm.tolist()
        + [s.foot_compression_m, s.foot_velocity_mps]
    )
    data = (
        _header(KIND_STATE, s.seq if seq is None else seq, s.stamp_s, session, peer_session)
        + _pack_f32(_STATE_FLOATS, floats)
        + _STATE_TAIL.pack(
            1 if s.contact else 0, s.flags & 0xFF, 0, s.last_command_seq & 0xFFFFFFFF
        )
    )
    return data + _mac(key, data)


def encode_command(
    c: RobotCommand, key: bytes, session: int, peer_session: int, seq: Optional[int] = None
) -> bytes:
    """Command → 68-byte packet, MAC under ``key``; ``seq`` as in :func:`encode_state`."""
    data = (
        _header(KIND_COMMAND, c.seq if seq is None else seq, c.stamp_s, session, peer_session)
        + _pack_f32(_COMMAND_FLOATS, c.wheel_torque_nm.tolist() + [c.foot_force_n])
        + _COMMAND_TAIL.pack(int(c.mode))
    )
    return data + _mac(key, data)


def _check(data: bytes, size: int, kind: int, key: bytes) -> tuple[int, int, PacketMeta]:
    if len(data) != size:
        raise PacketError("length", f"{len(data)} bytes, expected {size}")
    if not hmac.compare_digest(_mac(key, data[:-MAC_BYTES]), data[-MAC_BYTES:]):
        raise PacketError("mac")  # forged, corrupted, or made with another key
    magic, version, k, seq, stamp, session, peer = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise PacketError("magic", hex(magic))
    if version != VERSION:
        raise PacketError("version", str(version))
    if k != kind:
        raise PacketError("kind", str(k))
    if session == 0:
        raise PacketError("session", "session 0")
    return seq, stamp, PacketMeta(seq, session, peer)


def peek_kind(data: bytes) -> int | None:
    """The kind byte of a packet, or ``None`` when it is too short to have one."""
    return data[3] if len(data) >= 4 else None


def decode_state(data: bytes, key: bytes) -> tuple[RobotState, PacketMeta]:
    """140-byte packet → state and its header. Raises :class:`PacketError`."""
    seq, stamp, meta = _check(data, STATE_SIZE, KIND_STATE, key)
    f = _STATE_FLOATS.unpack_from(data, _HEADER.size)
    contact, flags, _, last = _STATE_TAIL.unpack_from(data, _HEADER.size + 84)
    arr = np.array
    return RobotState(
        seq=seq,
        stamp_s=stamp * 1e-9,
        pos_m=arr(f[0:3]),
        quat_wxyz=arr(f[3:7]),
        vel_mps=arr(f[7:10]),
        omega_radps=arr(f[10:13]),
        wheel_speed_radps=arr(f[13:16]),
        wheel_torque_nm=arr(f[16:19]),
        foot_compression_m=f[19],
        foot_velocity_mps=f[20],
        contact=bool(contact),
        flags=flags,
        last_command_seq=last,
    ), meta


def decode_command(data: bytes, key: bytes) -> tuple[RobotCommand, PacketMeta]:
    """68-byte packet → command and its header. Raises :class:`PacketError`."""
    seq, stamp, meta = _check(data, COMMAND_SIZE, KIND_COMMAND, key)
    f = np.frombuffer(data, dtype=_F32, count=4, offset=_HEADER.size).astype(float)
    (mode,) = _COMMAND_TAIL.unpack_from(data, _HEADER.size + 16)
    if mode not in _MODES:
        raise PacketError("mode", str(mode))
    return RobotCommand(
        seq=seq,
        stamp_s=stamp * 1e-9,
        wheel_torque_nm=f[0:3],
        foot_force_n=float(f[3]),
        mode=Mode(mode),
    ), meta


# ------------------------------------------------------------------------ the acceptance rule
class SessionGuard:
    """Which authenticated packets from the peer one end acts on; both ends use this one rule.

    A packet is acted on when it answers this end's session (its ``peer_session`` is
    :attr:`session`) and

    * it comes from the peer session being followed with a ``seq`` that moves forward
      (``seq - last`` in ``1 … window`` while the session is live, any forward step after a
      lapse: never backward, so no packet of this session is acted on twice), or
    * it starts a new peer session while the followed one has lapsed (nothing accepted for
      ``lapse_s``: the peer restarted).

    A packet that does not answer this end's session is a *handshake* (the peer does not know
    this session yet, or it is a recording of an older one): never acted on, but while no peer
    session is live, this end answers it — :attr:`peer` (echoed in every packet sent) becomes
    its session, and the peer's next packets answer this one. Rejections return their reason:
    ``handshake``, ``wrong_session`` (another session while one is live), ``retired_session``
    (a peer session followed before: a recording from before the peer restarted), ``replay``
    (``seq`` not forward), ``seq_jump`` (forward by more than ``window`` while live),
    ``seq_range`` (``seq`` 0 or beyond :data:`MAX_SEQ`).

    ``seq`` never wraps within a session (so a packet recorded at its start can never look new
    again): :meth:`next_seq` numbers this end's packets ``1 … MAX_SEQ`` and then renews
    :attr:`session`, which the peer picks up like a restart (24.8 days at 1 kHz).

    Args:
        lapse_s: how long after the last accepted packet a peer session counts as lapsed (the
            link's watchdog).
        window: the largest forward step of ``seq`` accepted while live (1 s of packets at
            1 kHz by default: more than any loss the watchdog lets pass).
        clock: monotonic seconds (tests pass a fake).
    """

    def __init__(
        self, lapse_s: float, window: int = 1000, clock: Callable[[], float] = time.monotonic
    ) -> None:
        if not (lapse_s > 0 and 1 <= window < 2**31):
            raise ValueError(
                f"lapse_s must be > 0 and window in 1 .. 2^31 - 1, got {lapse_s!r}, {window!r}"
            )
        self.lapse_s = float(lapse_s)
        self.window = int(window)
        self.clock = clock
        self.session = new_session()  # this end's, in every packet it sends
        self.peer = 0  # the peer session this end answers (in every packet it sends)
        self._followed = 0  # the peer session whose packets are acted on
        # peer sessions followed before (a peer that restarted never reuses one): packets of
        # these answer this end's session too, and must never be acted on again
        self._retired: set[int] = set()
        self._last_seq = 0
        self._last_s = -math.inf
        self._tx_seq = 0  # this end's last packet number in its session

    def next_seq(self) -> int:
        """The ``seq`` of this end's next packet (``1 … MAX_SEQ``); past the last one a new
        :attr:`session` begins, numbered from 1 again."""
        if self._tx_seq >= MAX_SEQ:
            self.session = new_session()
            self._tx_seq = 0
        self._tx_seq += 1
        return self._tx_seq

    @property
    def live(self) -> bool:
        """A packet of the followed peer session was accepted within ``lapse_s``."""
        return self.clock() - self._last_s <= self.lapse_s

    def check(self, meta: PacketMeta) -> Optional[str]:
        """``None`` to act on the packet (and follow its session), else the reason not to."""
        live = self.live
        if meta.peer_session != self.session:
            if not live:
                self.peer = meta.session  # answer it: the peer's next packets answer us
            return "handshake"
        if meta.session in self._retired:
            return "retired_session"
        if not 1 <= meta.seq <= MAX_SEQ:
            return "seq_range"
        if meta.session == self._followed:
            d = meta.seq - self._last_seq
            if d <= 0:
                return "replay"
            if live and d > self.window:
                return "seq_jump"
        elif live:
            return "wrong_session"
        if self._followed and meta.session != self._followed:
            if len(self._retired) >= 4096:  # bounded: the oldest are no longer a live risk
                self._retired.clear()
            self._retired.add(self._followed)
        self._followed = self.peer = meta.session
        self._last_seq = meta.seq
        self._last_s = self.clock()
        return None
