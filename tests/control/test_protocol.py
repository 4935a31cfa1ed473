"""The binary robot-link protocol: sizes, round trips, rejection of malformed packets."""

from __future__ import annotations

import math
import struct
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.control.protocol import (COMMAND_SIZE, MAGIC, STATE_SIZE, PacketError,
                                      decode_command, decode_state, encode_command,
                                      encode_state)
from polyhop.control.state import Mode, RobotCommand, RobotState, StateFlag


def _state(**kw) -> RobotState:
    base = dict(seq=7, stamp_s=12.345, pos_m=[1.0, -2.0, 0.45],
                quat_wxyz=[0.99, 0.1, -0.05, 0.0], vel_mps=[0.3, -0.1, 1.2],
                omega_radps=[0.5, -0.6, 0.1], wheel_speed_radps=[100.0, -50.0, 3.0],
                wheel_torque_nm=[2.1, -1.0, 0.0], foot_compression_m=0.012,
                foot_velocity_mps=-0.3, contact=True, flags=int(StateFlag.CLIPPED),
                last_command_seq=41)
    base.update(kw)
    return RobotState(**base)


def test_sizes_and_crc_check_value():
    assert STATE_SIZE == 112 and COMMAND_SIZE == 40
    assert len(encode_state(_state())) == 112
    assert len(encode_command(RobotCommand())) == 40
    assert zlib.crc32(b"123456789") == 0xCBF43926  # the documented check value


def test_state_round_trip_within_float32():
    s = _state()
    d = decode_state(encode_state(s))
    assert d.seq == 7 and d.last_command_seq == 41 and d.contact and d.flags == 4
    assert d.stamp_s == pytest.approx(12.345, abs=1e-9)
    for name in ("pos_m", "quat_wxyz", "vel_mps", "omega_radps", "wheel_speed_radps",
                 "wheel_torque_nm"):
        np.testing.assert_allclose(getattr(d, name), getattr(s, name), rtol=1e-6, atol=1e-6)
    assert d.foot_compression_m == pytest.approx(0.012, rel=1e-6)


def test_command_round_trip_and_layout():
    c = RobotCommand(seq=0xFFFFFFFF, stamp_s=3.0, wheel_torque_nm=[0.5, -2.0, 1.0],
                     foot_force_n=150.0, mode=Mode.RUN)
    b = encode_command(c)
    magic, version, kind, seq = struct.unpack_from("<HBBI", b, 0)
    assert (magic, version, kind, seq) == (MAGIC, 1, 2, 0xFFFFFFFF)
    assert b[:2] == b"PH"  # 0x4850 little-endian: bytes 50 48
    assert struct.unpack_from("<4f", b, 16) == (0.5, -2.0, 1.0, 150.0)
    assert b[32] == 1
    d = decode_command(b)
    assert d.mode is Mode.RUN and d.seq == 0xFFFFFFFF
    np.testing.assert_allclose(d.wheel_torque_nm, [0.5, -2.0, 1.0])


def _recrc(b: bytearray) -> bytes:
    struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
    return bytes(b)


@pytest.mark.parametrize("mutate, reason", [
    (lambda b: b[:-1], "length"),
    (lambda b: b + b"\0", "length"),
    (lambda b: bytes([b[0] ^ 0xFF]) + b[1:], "checksum"),
    (lambda b: b[:50] + bytes([b[50] ^ 0x01]) + b[51:], "checksum"),
    (lambda b: _recrc(bytearray(b"XX" + b[2:])), "magic"),
    (lambda b: _recrc(bytearray(b[:2] + b"\x02" + b[3:])), "version"),
    (lambda b: _recrc(bytearray(b[:3] + b"\x02" + b[4:])), "kind"),
])
def test_corrupted_state_rejected(mutate, reason):
    with pytest.raises(PacketError) as e:
        decode_state(mutate(encode_state(_state())))
    assert e.value.reason == reason


def test_command_with_unknown_mode_rejected():
    b = bytearray(encode_command(RobotCommand(mode=Mode.RUN)))
    b[32] = 9
    with pytest.raises(PacketError) as e:
        decode_command(_recrc(b))
    assert e.value.reason == "mode"
    with pytest.raises(PacketError):
        decode_command(encode_state(_state()))  # a state is not a command


def test_nan_and_huge_values_survive_the_codec():
    # semantic checks are the receiver's; the codec must neither raise nor hide them
    s = _state(pos_m=[math.nan, 0.0, 1e40])
    d = decode_state(encode_state(s))
    assert math.isnan(d.pos_m[0]) and math.isinf(d.pos_m[2])
    c = decode_command(encode_command(RobotCommand(foot_force_n=math.inf)))
    assert math.isinf(c.foot_force_n)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=160))
def test_random_bytes_only_raise_packet_error(data):
    for decode in (decode_state, decode_command):
        try:
            decode(data)
        except PacketError:
            pass
