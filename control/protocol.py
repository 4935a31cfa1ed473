"""Binary robot-link protocol v1 (``docs/robot-link.md``): encode and decode the two packets.

Little-endian, fixed size, no padding, CRC-32 (IEEE 802.3 / zlib) over every byte before it::

    header  16 B: magic u16 = 0x4850 ("PH"), version u8 = 1, kind u8 (1 state, 2 command),
                  seq u32, stamp_ns u64 (sender's monotonic clock)
    state   92 B: pos f32x3, quat_wxyz f32x4, vel f32x3, omega f32x3, wheel_speed f32x3,
                  wheel_torque f32x3, foot_compression f32, foot_velocity f32,
                  contact u8, flags u8, reserved u16, last_command_seq u32
    command 20 B: wheel_torque f32x3, foot_force f32, mode u8, reserved u8x3
    crc      4 B: u32

Total: state 112 bytes, command 40 bytes. :func:`decode_state` / :func:`decode_command` raise
:class:`PacketError` with a short ``reason`` (used as a counter key) for anything malformed;
semantic checks (NaN, impossible quaternion, limits) are the receiver's, not the codec's.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

from polyhop.control.state import Mode, RobotCommand, RobotState

__all__ = ["MAGIC", "VERSION", "KIND_STATE", "KIND_COMMAND", "STATE_SIZE", "COMMAND_SIZE",
           "PacketError", "encode_state", "decode_state", "encode_command", "decode_command",
           "peek_kind"]

MAGIC = 0x4850
VERSION = 1
KIND_STATE = 1
KIND_COMMAND = 2

_HEADER = struct.Struct("<HBBIQ")
_STATE_TAIL = struct.Struct("<BBHI")  # after the 21 float32
_COMMAND_TAIL = struct.Struct("<B3x")  # after the 4 float32
_CRC = struct.Struct("<I")
_F32 = np.dtype("<f4")
_STATE_FLOATS = struct.Struct("<21f")
_COMMAND_FLOATS = struct.Struct("<4f")

STATE_SIZE = _HEADER.size + 21 * 4 + _STATE_TAIL.size + _CRC.size
COMMAND_SIZE = _HEADER.size + 4 * 4 + _COMMAND_TAIL.size + _CRC.size
_MODES = frozenset(int(m) for m in Mode)


class PacketError(ValueError):
    """A packet that cannot be decoded. ``reason`` is one of ``length``, ``magic``,
    ``version``, ``kind``, ``checksum``, ``mode``."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def _stamp_ns(stamp_s: float) -> int:
    ns = int(round(stamp_s * 1e9)) if np.isfinite(stamp_s) else 0
    return min(max(ns, 0), 2**64 - 1)


def _pack_f32(fmt: struct.Struct, values: list) -> bytes:
    try:
        return fmt.pack(*values)
    except OverflowError:  # a finite value beyond float32: numpy makes it inf, like C would
        with np.errstate(over="ignore", invalid="ignore"):
            return np.array(values, dtype=float).astype(_F32).tobytes()


def _finish(head_and_body: bytes) -> bytes:
    return head_and_body + _CRC.pack(zlib.crc32(head_and_body))


def encode_state(s: RobotState) -> bytes:
    """State → 112-byte packet (floats rounded to float32)."""
    head = _HEADER.pack(MAGIC, VERSION, KIND_STATE, s.seq & 0xFFFFFFFF, _stamp_ns(s.stamp_s))
    floats = (s.pos_m.tolist() + s.quat_wxyz.tolist() + s.vel_mps.tolist()
              + s.omega_radps.tolist() + s.wheel_speed_radps.tolist()
              + s.wheel_torque_nm.tolist() + [s.foot_compression_m, s.foot_velocity_mps])
    body = _pack_f32(_STATE_FLOATS, floats)
    tail = _STATE_TAIL.pack(1 if s.contact else 0, s.flags & 0xFF, 0,
                            s.last_command_seq & 0xFFFFFFFF)
    return _finish(head + body + tail)


def encode_command(c: RobotCommand) -> bytes:
    """Command → 40-byte packet."""
    head = _HEADER.pack(MAGIC, VERSION, KIND_COMMAND, c.seq & 0xFFFFFFFF, _stamp_ns(c.stamp_s))
    body = _pack_f32(_COMMAND_FLOATS, c.wheel_torque_nm.tolist() + [c.foot_force_n])
    return _finish(head + body + _COMMAND_TAIL.pack(int(c.mode)))


def _check(data: bytes, size: int, kind: int) -> tuple[int, int]:
    if len(data) != size:
        raise PacketError("length", f"{len(data)} bytes, expected {size}")
    (crc,) = _CRC.unpack_from(data, size - 4)
    if zlib.crc32(data[: size - 4]) != crc:
        raise PacketError("checksum")
    magic, version, k, seq, stamp = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise PacketError("magic", hex(magic))
    if version != VERSION:
        raise PacketError("version", str(version))
    if k != kind:
        raise PacketError("kind", str(k))
    return seq, stamp


def peek_kind(data: bytes) -> int | None:
    """The kind byte of a packet, or ``None`` when it is too short to have one."""
    return data[3] if len(data) >= 4 else None


def decode_state(data: bytes) -> RobotState:
    """112-byte packet → state. Raises :class:`PacketError`."""
    seq, stamp = _check(data, STATE_SIZE, KIND_STATE)
    f = _STATE_FLOATS.unpack_from(data, _HEADER.size)
    contact, flags, _, last = _STATE_TAIL.unpack_from(data, _HEADER.size + 84)
    arr = np.array
    return RobotState(seq=seq, stamp_s=stamp * 1e-9, pos_m=arr(f[0:3]), quat_wxyz=arr(f[3:7]),
                      vel_mps=arr(f[7:10]), omega_radps=arr(f[10:13]),
                      wheel_speed_radps=arr(f[13:16]), wheel_torque_nm=arr(f[16:19]),
                      foot_compression_m=f[19], foot_velocity_mps=f[20], contact=bool(contact),
                      flags=flags, last_command_seq=last)


def decode_command(data: bytes) -> RobotCommand:
    """40-byte packet → command. Raises :class:`PacketError`."""
    seq, stamp = _check(data, COMMAND_SIZE, KIND_COMMAND)
    f = np.frombuffer(data, dtype=_F32, count=4, offset=_HEADER.size).astype(float)
    (mode,) = _COMMAND_TAIL.unpack_from(data, _HEADER.size + 16)
    if mode not in _MODES:
        raise PacketError("mode", str(mode))
    return RobotCommand(seq=seq, stamp_s=stamp * 1e-9, wheel_torque_nm=f[0:3],
                        foot_force_n=float(f[3]), mode=Mode(mode))
