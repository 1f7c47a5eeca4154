"""Session wire codec: exact bytes, round trips, every rejection, fuzzing (no network)."""

from __future__ import annotations

import hashlib
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloudstudio.editor.session import codec
from cloudstudio.editor.session.codec import (
    CHUNK_BYTES, MAX_MESSAGE_BYTES, Bye, Welcome, CodecError, ControlState, GrantControl, Hello, Ping,
    Pong, Pose, ReleaseControl, RequestControl, Role, SceneAck, SceneChunk, SceneHave,
    SceneOffer, decode, encode)

SHA = hashlib.sha256(b"scene").digest()
CID = bytes([0x11]) * 16  # a client id
HELLO_HEAD = "c5 02 01 0200 02" + "11" * 16  # a viewer's Hello up to its name


def pose(**kw) -> Pose:
    base = dict(seq=1, t_ms=2, epoch=3, position=(1.0, -2.0, 0.5), quaternion=(1.0, 0.0, 0.0, 0.0),
                fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    base.update(kw)
    return Pose(**base)


EXAMPLES = [
    Hello(2, "ana", Role.VIEWER, CID), Welcome("ana (2)"), pose(), RequestControl(7), GrantControl(2, "bo"),
    ReleaseControl(9), ControlState(4, "host"), SceneOffer(SHA, 40000, 3, "living room"),
    SceneChunk(2, b"\x00\xff"), SceneAck(SHA, 1), SceneHave(SHA), Ping(5, 6), Pong(5, 6, 7),
    Bye("done"),
]


# ------------------------------------------------------------------ exact bytes
def test_hello_exact_bytes():
    # c5 magic, 02 version, 01 tag; protocol_version u16 LE 0200; role VIEWER=2 -> 02;
    # client id: 16 raw bytes 11..11; name: u8 length 03 + b"ana" = 61 6e 61
    assert encode(Hello(2, "ana", Role.VIEWER, CID)) == bytes.fromhex(HELLO_HEAD + "03 616e61")


def test_welcome_exact_bytes():
    # tag 0x0e; name: u8 length 07 + b"ana (2)"
    assert encode(Welcome("ana (2)")) == bytes.fromhex("c5 02 0e 07 616e61202832 29")


def test_ping_exact_bytes():
    # tag 0x0b; nonce u64 LE of 0x0102030405060708 -> 08..01; t_ms 1000 = 0x3e8 -> e803 + 6 zeros
    assert encode(Ping(0x0102030405060708, 1000)) == bytes.fromhex(
        "c5 02 0b 0807060504030201 e803000000000000")


def test_scene_chunk_exact_bytes():
    # tag 08; index u32 2 -> 02000000; data length u16 2 -> 0200; data 00 ff
    assert encode(SceneChunk(2, b"\x00\xff")) == bytes.fromhex("c5 02 08 02000000 0200 00ff")


def test_pose_exact_bytes():
    # float32 LE: 1.0=0x3f800000 -> 0000803f, -2.0=0xc0000000 -> 000000c0, 0.5=0x3f000000 ->
    # 0000003f, 500=0x43fa0000 -> 0000fa43, 320=0x43a00000 -> 0000a043, 240=0x43700000 ->
    # 00007043; u16 640=0x0280 -> 8002, 480=0x01e0 -> e001. 3 + 4+8+4 + 12+16+16 + 4 = 67 bytes.
    expected = bytes.fromhex(
        "c5 02 02" "01000000" "0200000000000000" "03000000"
        "0000803f 000000c0 0000003f" "0000803f 00000000 00000000 00000000"
        "0000fa43 0000fa43 0000a043 00007043" "8002 e001")
    assert encode(pose()) == expected and len(expected) == 67


def test_control_state_exact_bytes():
    # tag 06; epoch 4 -> 04000000; "host" -> 04 686f7374
    assert encode(ControlState(4, "host")) == bytes.fromhex("c5 02 06 04000000 04 686f7374")


# ------------------------------------------------------------------ round trips
@pytest.mark.parametrize("msg", EXAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_every_message(msg):
    assert decode(encode(msg)) == msg
    assert type(decode(encode(msg))) is type(msg)


def test_every_message_type_has_an_example():
    assert {type(m) for m in EXAMPLES} == set(codec.MESSAGE_TYPES)


def test_floats_are_rounded_to_float32_on_construction():
    p = pose(cx=0.1)
    assert p.cx == struct.unpack("<f", struct.pack("<f", 0.1))[0] != 0.1
    assert decode(encode(p)) == p  # exact equality after the wire


def test_pose_quaternion_matches_io_cameras_convention():
    from cloudstudio.io.cameras import qvec_to_rotmat, rotmat_to_qvec
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [10, -35, 120], degrees=True).as_matrix()
    p = pose(quaternion=tuple(rotmat_to_qvec(R)), position=(0.25, 1.5, -3.0))
    back = decode(encode(p))
    np.testing.assert_allclose(qvec_to_rotmat(np.array(back.quaternion)), R, atol=1e-6)


def test_largest_chunk_fits_the_message_limit():
    frame = encode(SceneChunk(0, b"x" * CHUNK_BYTES))
    assert len(frame) == MAX_MESSAGE_BYTES == 3 + 4 + 2 + CHUNK_BYTES


def test_digest_accepts_hex_and_bytes_equally():
    assert SceneHave(SHA.hex()) == SceneHave(SHA)


# ------------------------------------------------------------------ rejections (decode)
def reject(data: bytes, match: str) -> None:
    with pytest.raises(CodecError, match=match):
        decode(data)


def test_rejects_unknown_tag():
    reject(bytes.fromhex("c502ff"), "unknown message tag 255")
    reject(bytes.fromhex("c50200"), "unknown message tag 0")


def test_rejects_wrong_magic_and_version():
    good = encode(RequestControl(7))
    reject(b"\xc4" + good[1:], "wrong magic")
    reject(good[:1] + b"\x01" + good[2:], "unsupported codec version 1")


def test_rejects_truncated_and_trailing():
    good = encode(pose())
    for n in range(len(good)):
        with pytest.raises(CodecError):
            decode(good[:n])
    reject(good + b"\x00", "1 trailing bytes")


def test_rejects_oversize_frame_before_parsing():
    reject(encode(SceneChunk(0, b"x" * CHUNK_BYTES)) + b"\x00", "over the limit")


def test_rejects_chunk_length_over_cap():
    # a length prefix of CHUNK_BYTES + 1 inside a frame that is itself small
    data = bytes.fromhex("c502 08 00000000") + struct.pack("<H", CHUNK_BYTES + 1) + b"x" * 10
    reject(data, "exceeds its cap")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_floats_on_the_wire(bad):
    good = encode(pose())
    fx_at = 3 + 4 + 8 + 4 + 12 + 16  # header, seq, t_ms, epoch, position, quaternion
    data = good[:fx_at] + struct.pack("<f", bad) + good[fx_at + 4:]
    reject(data, "not finite")


def test_rejects_invalid_utf8_and_control_characters():
    reject(bytes.fromhex(HELLO_HEAD + "02 c328"), "not valid UTF-8")
    reject(bytes.fromhex(HELLO_HEAD + "03 61 0a 62"), "control characters")
    reject(bytes.fromhex("c5 02 0d 02 edb080"), "UTF-8")  # encoded lone surrogate U+DC00


def test_rejects_out_of_range_enum():
    reject(bytes.fromhex("c5 02 01 0200 03" + "11" * 16 + "01 61"), "not a Role")
    reject(bytes.fromhex("c5 02 01 0200 00" + "11" * 16 + "01 61"), "not a Role")


def test_rejects_non_rotation_quaternion():
    good = encode(pose())
    q_at = 3 + 4 + 8 + 4 + 12
    data = good[:q_at] + struct.pack("<4f", 1.0, 1.0, 0.0, 0.0) + good[q_at + 16:]
    reject(data, "not a rotation")


def test_rejects_inconsistent_scene_offer():
    good = encode(SceneOffer(SHA, 40000, 3, "x"))
    n_at = 3 + 32 + 8
    reject(good[:n_at] + struct.pack("<I", 4) + good[n_at + 4:], "need 3 chunks, not 4")


def test_rejects_empty_peer_name_and_zero_size_image():
    reject(bytes.fromhex(HELLO_HEAD + "00"), "allowed 1..64")
    good = encode(pose())
    reject(good[:-4] + struct.pack("<HH", 0, 480), r"outside \[1, 65535\]")


def test_decode_rejects_non_bytes():
    with pytest.raises(CodecError):
        decode("c50201")  # type: ignore[arg-type]


# ------------------------------------------------------------------ rejections (construct/encode)
@pytest.mark.parametrize("make", [
    lambda: pose(fx=math.nan), lambda: pose(position=(0.0, math.inf, 0.0)),
    lambda: pose(cx=1e39),  # overflows float32
    lambda: pose(quaternion=(0.9, 0.0, 0.0, 0.0)), lambda: pose(fy=-1.0),
    lambda: pose(position=(0.0, 0.0)), lambda: pose(seq=-1), lambda: pose(seq=1 << 32),
    lambda: pose(width=True), lambda: Hello(2, "x" * 65, Role.VIEWER, CID),
    lambda: Hello(2, "a\x1b[2J", Role.VIEWER, CID), lambda: Hello(2, "\ud800", Role.VIEWER, CID),
    lambda: Hello(2, "a", 3, CID), lambda: Hello(2, "a", Role.VIEWER, b"short"),
    lambda: Hello(2, "a", Role.VIEWER, "zz" * 16), lambda: Welcome(""), lambda: SceneChunk(0, b""),
    lambda: SceneChunk(0, b"x" * (CHUNK_BYTES + 1)),
    lambda: SceneOffer(b"short", 1, 1, "x"), lambda: SceneOffer(SHA, 0, 0, "x"),
    lambda: Bye("é" * 101), lambda: Ping(1.5, 0),
])
def test_invalid_messages_cannot_be_built(make):
    with pytest.raises(CodecError):
        make()


def test_encode_rejects_foreign_objects():
    with pytest.raises(CodecError, match="not a session message"):
        encode(object())  # type: ignore[arg-type]


# ------------------------------------------------------------------ property tests
names = st.text(st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=16)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
f32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)
unit_q = st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4).filter(
    lambda q: sum(x * x for x in q) > 1e-3).map(
    lambda q: tuple(x / math.sqrt(sum(y * y for y in q)) for x in q))
sizes = st.integers(1, 10**9)
messages = st.one_of(
    st.builds(Hello, st.integers(0, 65535), names, st.sampled_from(Role),
              st.binary(min_size=16, max_size=16)),
    st.builds(Welcome, names),
    st.builds(Pose, u32, u64, u32, st.tuples(f32, f32, f32), unit_q,
              st.floats(0.5, 1e5, width=32), st.floats(0.5, 1e5, width=32), f32, f32,
              st.integers(1, 65535), st.integers(1, 65535)),
    st.builds(RequestControl, u32), st.builds(ReleaseControl, u32),
    st.builds(GrantControl, u32, names), st.builds(ControlState, u32, names),
    sizes.flatmap(lambda n: st.builds(SceneOffer, st.binary(min_size=32, max_size=32),
                                      st.just(n), st.just(codec.chunk_count(n)), names)),
    st.builds(SceneChunk, st.integers(0, 1000), st.binary(min_size=1, max_size=64)),
    st.builds(SceneAck, st.binary(min_size=32, max_size=32), u32),
    st.builds(SceneHave, st.binary(min_size=32, max_size=32)),
    st.builds(Ping, u64, u64), st.builds(Pong, u64, u64, u64), st.builds(Bye, names),
)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_round_trip_property(msg):
    frame = encode(msg)
    assert len(frame) <= MAX_MESSAGE_BYTES
    assert decode(frame) == msg
    assert encode(decode(frame)) == frame  # canonical: one message, one encoding


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_fuzz_random_bytes_only_raise_codec_error(data):
    try:
        msg = decode(data)
    except CodecError:
        return
    assert encode(msg) == data  # anything accepted is canonical


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(messages, st.lists(st.tuples(st.integers(0, 400), st.integers(0, 255)), min_size=1,
                          max_size=4), st.integers(-3, 3))
def test_fuzz_mutated_valid_frames(msg, flips, resize):
    frame = bytearray(encode(msg))
    for pos, value in flips:
        frame[pos % len(frame)] = value
    if resize > 0:
        frame += bytes(resize)
    elif resize < 0:
        del frame[resize:]
    try:
        out = decode(bytes(frame))
    except CodecError:
        return
    assert encode(out) == bytes(frame)
