"""The binary robot-link protocol v2: sizes, round trips, the MAC, the acceptance rule, keys."""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polyhop.control.protocol import (
    COMMAND_SIZE,
    MAC_BYTES,
    MAGIC,
    STATE_SIZE,
    KeyFileError,
    PacketError,
    PacketMeta,
    SessionGuard,
    decode_command,
    decode_state,
    encode_command,
    encode_state,
    load_key,
    write_key,
)
from polyhop.control.state import Mode, RobotCommand, RobotState, StateFlag

KEY = bytes(range(32))
ROBOT, CONTROLLER = 0x1111_2222_3333_4444, 0x5555_6666_7777_8888


def _state(**kw) -> RobotState:
    base = dict(
        seq=7,
        stamp_s=12.345,
        pos_m=[1.0, -2.0, 0.45],
        quat_wxyz=[0.99, 0.1, -0.05, 0.0],
        vel_mps=[0.3, -0.1, 1.2],
        omega_radps=[0.5, -0.6, 0.1],
        wheel_speed_radps=[100.0, -50.0, 3.0],
        wheel_torque_nm=[2.1, -1.0, 0.0],
        foot_compression_m=0.012,
        foot_velocity_mps=-0.3,
        contact=True,
        flags=int(StateFlag.CLIPPED),
        last_command_seq=41,
    )
    base.update(kw)
    return RobotState(**base)


def _remac(b: bytearray, key: bytes = KEY) -> bytes:
    """Re-sign a modified packet (what only a key holder can do)."""
    b[-MAC_BYTES:] = hmac.new(key, bytes(b[:-MAC_BYTES]), hashlib.sha256).digest()[:MAC_BYTES]
    return bytes(b)


def test_sizes_and_the_mac_is_truncated_hmac_sha256():
    assert STATE_SIZE == 140 and COMMAND_SIZE == 68
    b = encode_command(RobotCommand(), KEY, CONTROLLER, ROBOT)
    assert len(b) == 68 and len(encode_state(_state(), KEY, ROBOT, CONTROLLER)) == 140
    assert b[-16:] == hmac.new(KEY, b[:-16], hashlib.sha256).digest()[:16]


# the documented test vectors (docs/robot-link.md): key 00 01 .. 1f, sessions as above
VECTOR_COMMAND = dict(
    seq=1, stamp_s=0.5, wheel_torque_nm=[0.25, -0.5, 0.0], foot_force_n=120.0, mode=Mode.RUN
)
VECTOR_STATE = dict(
    seq=1,
    stamp_s=0.5,
    pos_m=[1.0, 2.0, 0.5],
    quat_wxyz=[1.0, 0.0, 0.0, 0.0],
    contact=True,
    flags=int(StateFlag.WAITING),
    last_command_seq=0,
)


def test_vectors_of_the_docs():
    doc = (__import__("pathlib").Path(__file__).parents[2] / "docs" / "robot-link.md").read_text()
    cmd = encode_command(RobotCommand(**VECTOR_COMMAND), KEY, CONTROLLER, ROBOT).hex()
    state = encode_state(RobotState(**VECTOR_STATE), KEY, ROBOT, 0).hex()
    flat = "".join(doc.split())
    assert cmd in flat and state in flat, (cmd, state)


def test_state_round_trip_within_float32():
    s = _state()
    d, meta = decode_state(encode_state(s, KEY, ROBOT, CONTROLLER), KEY)
    assert meta == PacketMeta(7, ROBOT, CONTROLLER)
    assert d.seq == 7 and d.last_command_seq == 41 and d.contact and d.flags == 4
    assert d.stamp_s == pytest.approx(12.345, abs=1e-9)
    for name in (
        "pos_m",
        "quat_wxyz",
        "vel_mps",
        "omega_radps",
        "wheel_speed_radps",
        "wheel_torque_nm",
    ):
        np.testing.assert_allclose(getattr(d, name), getattr(s, name), rtol=1e-6, atol=1e-6)
    assert d.foot_compression_m == pytest.approx(0.012, rel=1e-6)


def test_command_round_trip_and_layout():
    c = RobotCommand(
        seq=0xFFFFFFFF,
        stamp_s=3.0,
        wheel_torque_nm=[0.5, -2.0, 1.0],
        foot_force_n=150.0,
        mode=Mode.RUN,
    )
    b = encode_command(c, KEY, CONTROLLER, ROBOT)
    assert struct.unpack_from("<HBBIQQQ", b, 0) == (
        MAGIC,
        2,
        2,
        0xFFFFFFFF,
        3_000_000_000,
        CONTROLLER,
        ROBOT,
    )
    assert b[:2] == b"PH"  # 0x4850 little-endian: bytes 50 48
    assert struct.unpack_from("<4f", b, 32) == (0.5, -2.0, 1.0, 150.0)
    assert b[48] == 1
    d, meta = decode_command(b, KEY)
    assert d.mode is Mode.RUN and d.seq == 0xFFFFFFFF and meta.peer_session == ROBOT
    np.testing.assert_allclose(d.wheel_torque_nm, [0.5, -2.0, 1.0])
    # the sender's own packet counter replaces the command's seq when given
    assert decode_command(encode_command(c, KEY, CONTROLLER, ROBOT, seq=5), KEY)[1].seq == 5


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda b: b[:-1], "length"),
        (lambda b: b + b"\0", "length"),
        (lambda b: bytes([b[0] ^ 0xFF]) + b[1:], "mac"),
        (lambda b: b[:50] + bytes([b[50] ^ 0x01]) + b[51:], "mac"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 0x01]), "mac"),
        (lambda b: _remac(bytearray(b"XX" + b[2:])), "magic"),
        (lambda b: _remac(bytearray(b[:2] + b"\x01" + b[3:])), "version"),
        (lambda b: _remac(bytearray(b[:3] + b"\x02" + b[4:])), "kind"),
        (lambda b: _remac(bytearray(b[:16] + bytes(8) + b[24:])), "session"),
        (lambda b: _remac(bytearray(b), key=bytes(32)), "mac"),  # signed with another key
    ],
)
def test_corrupted_or_forged_state_rejected(mutate, reason):
    with pytest.raises(PacketError) as e:
        decode_state(mutate(encode_state(_state(), KEY, ROBOT, CONTROLLER)), KEY)
    assert e.value.reason == reason


def test_command_with_unknown_mode_rejected():
    b = bytearray(encode_command(RobotCommand(mode=Mode.RUN), KEY, CONTROLLER, ROBOT))
    b[48] = 9
    with pytest.raises(PacketError) as e:
        decode_command(_remac(b), KEY)
    assert e.value.reason == "mode"
    with pytest.raises(PacketError):
        decode_command(encode_state(_state(), KEY, ROBOT, 0), KEY)  # a state is no command


def test_nan_and_huge_values_survive_the_codec():
    # semantic checks are the receiver's; the codec must neither raise nor hide them
    s = _state(pos_m=[math.nan, 0.0, 1e40])
    d, _ = decode_state(encode_state(s, KEY, ROBOT, 0), KEY)
    assert math.isnan(d.pos_m[0]) and math.isinf(d.pos_m[2])
    c, _ = decode_command(
        encode_command(RobotCommand(foot_force_n=math.inf), KEY, CONTROLLER, ROBOT), KEY
    )
    assert math.isinf(c.foot_force_n)


@settings(max_examples=200)
@given(st.binary(min_size=0, max_size=160))
def test_random_bytes_only_raise_packet_error(data):
    for decode in (decode_state, decode_command):
        try:
            decode(data, KEY)
        except PacketError:
            pass


# ------------------------------------------------------------------------- SessionGuard
class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _guard():
    clock = Clock()
    g = SessionGuard(0.02, window=1000, clock=clock)
    return g, clock


def test_guard_handshake_then_forward_only():
    g, clock = _guard()
    # the robot streams before it knows this controller: a handshake, answered
    assert g.check(PacketMeta(1, ROBOT, 0)) == "handshake" and g.peer == ROBOT
    assert g.check(PacketMeta(2, ROBOT, g.session)) is None  # answers us: followed
    assert g.check(PacketMeta(2, ROBOT, g.session)) == "replay"  # the same packet again
    assert g.check(PacketMeta(1, ROBOT, g.session)) == "replay"  # an older one
    assert g.check(PacketMeta(3, ROBOT, g.session)) is None
    assert g.check(PacketMeta(3 + 1001, ROBOT, g.session)) == "seq_jump"  # hijack attempt
    assert g.check(PacketMeta(3 + 1000, ROBOT, g.session)) is None
    # another session while ours is live: refused, and not answered
    assert g.check(PacketMeta(5, 99, g.session)) == "wrong_session"
    assert g.check(PacketMeta(5, 99, 0)) == "handshake" and g.peer == ROBOT
    clock.t += 0.5  # a gap: the session lapses ...
    assert g.check(PacketMeta(3, ROBOT, g.session)) == "replay"  # ... still never backward
    assert g.check(PacketMeta(10**6, ROBOT, g.session)) is None  # forward after a lapse: taken


def test_guard_follows_a_restarted_peer_after_a_lapse_only():
    g, clock = _guard()
    g.check(PacketMeta(1, ROBOT, 0))
    assert g.check(PacketMeta(2, ROBOT, g.session)) is None
    new_robot = 0xABCDEF
    assert g.check(PacketMeta(1, new_robot, 0)) == "handshake" and g.peer == ROBOT  # live
    clock.t += 0.03
    assert g.check(PacketMeta(2, new_robot, 0)) == "handshake" and g.peer == new_robot
    assert g.check(PacketMeta(3, new_robot, g.session)) is None
    assert g.check(PacketMeta(9, ROBOT, g.session)) == "retired_session"  # the old one is gone


def test_packets_of_an_older_session_of_ours_are_never_acted_on():
    old, _ = _guard()
    g, clock = _guard()  # this end restarted: a new session
    clock.t += 1.0
    assert g.check(PacketMeta(50, ROBOT, old.session)) == "handshake"


@settings(max_examples=100)
@given(st.lists(st.tuples(st.integers(0, 3000), st.floats(0.0, 0.05)), min_size=1, max_size=60))
def test_no_packet_is_acted_on_twice(packets):
    """Whatever order and timing packets of one session arrive in (replays included), each
    (session, seq) is acted on at most once and accepted seqs only move forward."""
    g, clock = _guard()
    g.check(PacketMeta(0, ROBOT, 0))
    accepted = []
    for seq, dt in packets:
        clock.t += dt
        if g.check(PacketMeta(seq, ROBOT, g.session)) is None:
            accepted.append(seq)
    assert accepted == sorted(set(accepted))


def test_seq_never_wraps_within_a_session():
    from polyhop.control.protocol import MAX_SEQ

    g, clock = _guard()
    g.check(PacketMeta(1, ROBOT, 0))
    assert g.check(PacketMeta(0, ROBOT, g.session)) == "seq_range"
    assert g.check(PacketMeta(MAX_SEQ + 1, ROBOT, g.session)) == "seq_range"
    assert g.check(PacketMeta(MAX_SEQ - 5, ROBOT, g.session)) is None
    clock.t += 1.0
    # a recording from the session's start can never look new again (no wrap-around)
    assert g.check(PacketMeta(3, ROBOT, g.session)) == "replay"
    # this end numbers its packets 1 .. MAX_SEQ, then starts a new session
    g._tx_seq = MAX_SEQ - 1
    first = g.session
    assert g.next_seq() == MAX_SEQ and g.session == first
    assert g.next_seq() == 1 and g.session not in (first, 0)


class _End:
    """One end of the link at the protocol level: its guard and what it accepted."""

    def __init__(self, clock) -> None:
        self.guard = SessionGuard(0.02, window=1000, clock=clock)
        self.accepted: list[tuple[int, int]] = []

    def packet(self) -> PacketMeta:
        seq = self.guard.next_seq()
        return PacketMeta(seq, self.guard.session, self.guard.peer)

    def receive(self, meta: PacketMeta) -> None:
        if self.guard.check(meta) is None:
            self.accepted.append((meta.session, meta.seq))


def _exchange(robot: _End, ctrl: _End, clock, ticks: int, attack=()) -> list[bool]:
    """1 kHz: the robot's state, then the controller's command; ``attack`` packets (to the
    robot, to the controller) arrive before each. Returns per tick whether both ends are
    live."""
    out = []
    for _ in range(ticks):
        clock.t += 0.001
        for to_robot, to_ctrl in attack:
            robot.receive(to_robot)
            ctrl.receive(to_ctrl)
        ctrl.receive(robot.packet())
        robot.receive(ctrl.packet())
        out.append(robot.guard.live and ctrl.guard.live)
    return out


def test_a_session_renewal_is_picked_up_like_a_restart():
    from polyhop.control.protocol import MAX_SEQ

    clock = Clock()
    robot, ctrl = _End(clock), _End(clock)
    ctrl.guard._tx_seq = MAX_SEQ - 100  # 24.8 days after the controller's start
    first = ctrl.guard.session
    live = _exchange(robot, ctrl, clock, 300)
    assert ctrl.guard.session != first and all(live[-100:])
    sessions = [sess for sess, _ in robot.accepted]
    old = max(i for i, sess in enumerate(sessions) if sess == first)
    new = min(i for i, sess in enumerate(sessions) if sess == ctrl.guard.session)
    assert new == old + 1  # the new session is followed next ...
    # ... within one watchdog period (20 packets) of commands the robot could not take
    assert len(robot.accepted) >= 300 - 5 - 21
    for end in (robot, ctrl):
        assert len(end.accepted) == len(set(end.accepted))  # nothing acted on twice


def test_replayed_handshakes_do_not_keep_the_ends_apart():
    """A keyless attacker replays, ten per tick, packets recorded from earlier sessions of both
    ends (which answer sessions that no longer exist) while a fresh pair shakes hands: each end
    may answer them while it is not live, but the pair still goes live at once and stays."""
    clock = Clock()
    robot, ctrl = _End(clock), _End(clock)
    old = [
        (PacketMeta(7 + i, 0x0DDC, 0x01D0), PacketMeta(9 + i, 0x01D0, 0x0DDC)) for i in range(10)
    ]
    live = _exchange(robot, ctrl, clock, 300, attack=old)
    assert all(live[5:])
    assert {s for s, _ in robot.accepted} == {ctrl.guard.session}
    assert {s for s, _ in ctrl.accepted} == {robot.guard.session}


# ------------------------------------------------------------------------------ key files
def test_key_files(tmp_path):
    p = tmp_path / "k"
    key = write_key(p)
    assert os.stat(p).st_mode & 0o777 == 0o600 and load_key(p) == key
    with pytest.raises(FileExistsError):
        write_key(p)  # never overwritten
    cases = {
        "missing": (tmp_path / "none", "make one with `polyhop link keygen"),
        "dir": (tmp_path, "not a regular file"),
    }
    for path, match in cases.values():
        with pytest.raises(KeyFileError, match=match):
            load_key(path)
    for name, text, match in (
        ("short", "00" * 16, "16 bytes, expected 32"),
        ("nothex", "zz" * 32, "expected 64 hex digits"),
        ("big", "0" * 2000, "2000 bytes"),
    ):
        f = tmp_path / name
        f.write_text(text)
        f.chmod(0o600)
        with pytest.raises(KeyFileError, match=match):
            load_key(f)
    p.chmod(0o644)
    with pytest.raises(KeyFileError, match="readable or writable by others.*chmod 600"):
        load_key(p)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo, 0o600)
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_key(fifo)  # opened non-blocking and refused (a FIFO would hang the reader)
    p.chmod(0o600)
    link = tmp_path / "link"
    link.symlink_to(p)
    with pytest.raises(KeyFileError, match="a symbolic link"):
        load_key(link)  # someone who can write the folder must not point it at their key


def test_a_recording_of_a_peer_session_followed_before_is_never_acted_on():
    """The controller restarted (session A, then B): A's recorded commands still answer this
    end's session, but A was retired when B was followed, also after any later lapse."""
    g, clock = _guard()
    a, b = 0xA, 0xB
    assert g.check(PacketMeta(1, a, g.session)) is None
    clock.t += 0.05
    assert g.check(PacketMeta(1, b, g.session)) is None  # the peer restarted: B followed
    clock.t += 0.05  # B lapses (a blip): a replay of A's stream must not take over
    for seq in (2, 3, 4):
        assert g.check(PacketMeta(seq, a, g.session)) == "retired_session"
    assert g.check(PacketMeta(2, b, g.session)) is None
