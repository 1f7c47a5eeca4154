"""Session wire codec: byte-exact, versioned, size-limited messages (DESIGN.md section 8).

Frame layout (every message, little endian)::

    | MAGIC 0xC5 (u8) | VERSION 2 (u8) | tag (u8) | body |

The body is the message's wire fields in the order of its ``WIRE`` table: fixed-width numbers
packed with ``struct`` (``<B <H <I <Q <f``), a SHA-256 (32) or a client id (16) as raw bytes,
text as a u8 byte-length prefix + strict UTF-8, bytes as a u16 length prefix + data. Nothing is
implicit: no padding, no optional fields, no trailing bytes. A frame is at most
``MAX_MESSAGE_BYTES``.

Numbers on the wire are finite by construction: every float field is rounded to float32 when a
message is built and NaN/inf (or values that overflow float32) are refused, so ``decode(encode(m))
== m`` exactly. Text refuses control characters (they would end up in the UI and the logs).

Poses carry position (3) + unit quaternion (4, w x y z, Hamilton) as float32 rather than a 4x4
float64 matrix: 28 bytes instead of 128 at 60 Hz per viewer, and "is it a rotation" reduces to
one norm check (|‖q‖ - 1| <= 1e-4). Convention (io/cameras.py): the rotation and the position of
camera-to-world ``c2w`` with OpenCV camera axes, i.e. ``quaternion = rotmat_to_qvec(c2w[:3, :3])``
and ``position = c2w[:3, 3]`` in capture units; intrinsics in pixels with the pixel-corner origin.
``Pose.t_ms`` is the sender's estimate of the *session clock* (the host's millisecond clock; the
host stamps its own clock, a viewer adds its estimated offset), so every receiver can judge a
pose's age against one clock. ``Pose.epoch`` is the control epoch it was sent under (stale
leaders' poses are dropped by epoch, see machines.PoseFilter).

Every control message carries the control epoch its sender last saw, so the host can ignore
requests, grants and releases made under an earlier leader (see host_machine).

Hand-written rather than JSON / msgpack / protobuf because the format must be byte-exact,
finite-only and capped before anything is allocated, with the standard library only; data from a
peer is never unpickled or evaluated. `decode` raises only :class:`CodecError`.
"""

from __future__ import annotations

import enum
import math
import numbers
import struct
import unicodedata
from dataclasses import dataclass
from typing import Any, ClassVar

MAGIC = 0xC5
VERSION = 2  # 2: Hello carries a client id; Welcome
PROTOCOL_VERSION = 2  # session semantics (Hello); VERSION is the frame format
CLIENT_ID_BYTES = 16
CHUNK_BYTES = 16384  # scene chunk payload; 16 KiB is the interoperable data-channel message size
MAX_SCENE_BYTES = (1 << 32) - 1
MAX_CHUNKS = -(-MAX_SCENE_BYTES // CHUNK_BYTES)
MAX_MESSAGE_BYTES = 3 + 4 + 2 + CHUNK_BYTES  # the largest frame is a full SceneChunk
QUATERNION_NORM_TOL = 1e-4


class CodecError(ValueError):
    """Bytes that are not a valid message, or a message value that cannot be sent."""


class Role(enum.IntEnum):
    HOST = 1
    VIEWER = 2


def _real(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise CodecError(f"{where}: expected a number, got {type(value).__name__}")
    try:
        f32 = struct.unpack("<f", struct.pack("<f", float(value)))[0]
    except (OverflowError, struct.error, ValueError) as exc:
        raise CodecError(f"{where}: {value!r} does not fit a float32") from exc
    if not math.isfinite(f32):
        raise CodecError(f"{where}: {value!r} is not finite")
    return f32


class _Reader:
    """Cursor over the frame; every read is bounds-checked (a short frame is a CodecError)."""

    def __init__(self, data: bytes, pos: int) -> None:
        self.data, self.pos = data, pos

    def take(self, n: int) -> bytes:
        if self.pos + n > len(self.data):
            raise CodecError(f"truncated message: needs {self.pos + n} bytes, has {len(self.data)}")
        out = self.data[self.pos:self.pos + n]
        self.pos += n
        return out


class _Int:
    def __init__(self, fmt: str, lo: int = 0) -> None:
        self.st = struct.Struct("<" + fmt)
        self.lo, self.hi = lo, (1 << (8 * self.st.size)) - 1

    def coerce(self, v: Any, where: str) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise CodecError(f"{where}: expected an integer, got {type(v).__name__}")
        if not self.lo <= v <= self.hi:
            raise CodecError(f"{where}: {v} outside [{self.lo}, {self.hi}]")
        return int(v)

    def pack(self, v: int) -> bytes:
        return self.st.pack(v)

    def unpack(self, r: _Reader) -> int:
        return self.st.unpack(r.take(self.st.size))[0]


class _Enum(_Int):
    def __init__(self, cls: type[enum.IntEnum]) -> None:
        super().__init__("B")
        self.cls = cls

    def coerce(self, v: Any, where: str) -> enum.IntEnum:
        try:
            return self.cls(super().coerce(v, where))
        except ValueError as exc:
            raise CodecError(f"{where}: {v} is not a {self.cls.__name__}") from exc


class _F32:
    def __init__(self, n: int = 1) -> None:
        self.n, self.st = n, struct.Struct(f"<{n}f")

    def coerce(self, v: Any, where: str) -> Any:
        if self.n == 1:
            return _real(v, where)
        if not isinstance(v, (tuple, list)) or len(v) != self.n:
            raise CodecError(f"{where}: expected {self.n} numbers")
        return tuple(_real(x, f"{where}[{i}]") for i, x in enumerate(v))

    def pack(self, v: Any) -> bytes:
        return self.st.pack(*v) if self.n > 1 else self.st.pack(v)

    def unpack(self, r: _Reader) -> Any:
        vals = self.st.unpack(r.take(self.st.size))
        return vals if self.n > 1 else vals[0]


class _Fixed:
    """Exactly `n` raw bytes (a SHA-256, a client id); hex text is accepted when building."""

    def __init__(self, n: int, what: str) -> None:
        self.n, self.what = n, what

    def coerce(self, v: Any, where: str) -> bytes:
        if isinstance(v, str):
            try:
                v = bytes.fromhex(v)
            except ValueError as exc:
                raise CodecError(f"{where}: not hex") from exc
        if not isinstance(v, (bytes, bytearray, memoryview)) or len(v) != self.n:
            raise CodecError(f"{where}: a {self.what} is {self.n} bytes")
        return bytes(v)

    def pack(self, v: bytes) -> bytes:
        return v

    def unpack(self, r: _Reader) -> bytes:
        return r.take(self.n)


class _Text:
    def __init__(self, cap: int, min_len: int = 0) -> None:
        if cap > 255:
            raise ValueError("text fields use a u8 length prefix")
        self.cap, self.min_len = cap, min_len

    def coerce(self, v: Any, where: str) -> str:
        if not isinstance(v, str):
            raise CodecError(f"{where}: expected text, got {type(v).__name__}")
        try:
            n = len(v.encode("utf-8"))
        except UnicodeEncodeError as exc:
            raise CodecError(f"{where}: not encodable as UTF-8") from exc
        if not self.min_len <= n <= self.cap:
            raise CodecError(f"{where}: {n} UTF-8 bytes, allowed {self.min_len}..{self.cap}")
        if any(unicodedata.category(c) == "Cc" for c in v):
            raise CodecError(f"{where}: control characters are not allowed")
        return v

    def pack(self, v: str) -> bytes:
        raw = v.encode("utf-8")
        return bytes([len(raw)]) + raw

    def unpack(self, r: _Reader) -> str:
        raw = r.take(r.take(1)[0])
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise CodecError("text field is not valid UTF-8") from exc


class _Blob:
    def __init__(self, cap: int, min_len: int = 0) -> None:
        self.cap, self.min_len = cap, min_len

    def coerce(self, v: Any, where: str) -> bytes:
        if not isinstance(v, (bytes, bytearray, memoryview)):
            raise CodecError(f"{where}: expected bytes, got {type(v).__name__}")
        if not self.min_len <= len(v) <= self.cap:
            raise CodecError(f"{where}: {len(v)} bytes, allowed {self.min_len}..{self.cap}")
        return bytes(v)

    def pack(self, v: bytes) -> bytes:
        return struct.pack("<H", len(v)) + v

    def unpack(self, r: _Reader) -> bytes:
        (n,) = struct.unpack("<H", r.take(2))
        if n > self.cap:
            raise CodecError(f"bytes field of {n} bytes exceeds its cap of {self.cap}")
        return r.take(n)


U16, U32, U64 = _Int("H"), _Int("I"), _Int("Q")
PEER_NAME = _Text(64, min_len=1)
DIGEST = _Fixed(32, "SHA-256")
CLIENT_ID = _Fixed(CLIENT_ID_BYTES, "client id")


@dataclass(frozen=True)
class Message:
    """Base of all wire messages: fields are validated and canonicalised on construction."""

    TAG: ClassVar[int] = 0
    WIRE: ClassVar[tuple[tuple[str, Any], ...]] = ()

    def __post_init__(self) -> None:
        for name, kind in self.WIRE:
            where = f"{type(self).__name__}.{name}"
            object.__setattr__(self, name, kind.coerce(getattr(self, name), where))
        self._check()

    def _check(self) -> None:
        """Cross-field rules; raise CodecError."""


@dataclass(frozen=True)
class Hello(Message):
    """First message each way. A viewer's `client_id` is random, kept for every rejoin of its
    session and seen only by the host: it, not `peer_name`, says which viewer this is (a name is
    a label; the host cleans it and makes it unique, see names.py). The host sends zeros."""

    protocol_version: int
    peer_name: str
    role: Role
    client_id: bytes
    TAG: ClassVar[int] = 1
    WIRE: ClassVar = (("protocol_version", U16), ("role", _Enum(Role)),
                      ("client_id", CLIENT_ID), ("peer_name", PEER_NAME))


@dataclass(frozen=True)
class Pose(Message):
    """Leader camera. position (3,), quaternion (4,) w x y z of c2w, intrinsics in pixels."""

    seq: int
    t_ms: int
    epoch: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    TAG: ClassVar[int] = 2
    WIRE: ClassVar = (("seq", U32), ("t_ms", U64), ("epoch", U32), ("position", _F32(3)),
                      ("quaternion", _F32(4)), ("fx", _F32()), ("fy", _F32()), ("cx", _F32()),
                      ("cy", _F32()), ("width", _Int("H", lo=1)), ("height", _Int("H", lo=1)))

    def _check(self) -> None:
        norm = math.sqrt(sum(q * q for q in self.quaternion))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise CodecError(f"Pose.quaternion has norm {norm:.6g}: not a rotation")
        if self.fx <= 0 or self.fy <= 0:
            raise CodecError("Pose focal lengths must be positive")


@dataclass(frozen=True)
class RequestControl(Message):
    epoch: int
    TAG: ClassVar[int] = 3
    WIRE: ClassVar = (("epoch", U32),)


@dataclass(frozen=True)
class GrantControl(Message):
    epoch: int
    to_peer: str
    TAG: ClassVar[int] = 4
    WIRE: ClassVar = (("epoch", U32), ("to_peer", PEER_NAME))


@dataclass(frozen=True)
class ReleaseControl(Message):
    epoch: int
    TAG: ClassVar[int] = 5
    WIRE: ClassVar = (("epoch", U32),)


@dataclass(frozen=True)
class ControlState(Message):
    epoch: int
    leader_peer: str
    TAG: ClassVar[int] = 6
    WIRE: ClassVar = (("epoch", U32), ("leader_peer", PEER_NAME))


def chunk_count(size_bytes: int) -> int:
    """Chunks of CHUNK_BYTES (the last one shorter) that carry `size_bytes`."""
    return -(-size_bytes // CHUNK_BYTES)


@dataclass(frozen=True)
class SceneOffer(Message):
    sha256: bytes
    size_bytes: int
    n_chunks: int
    name: str
    TAG: ClassVar[int] = 7
    WIRE: ClassVar = (("sha256", DIGEST), ("size_bytes", U64), ("n_chunks", U32),
                      ("name", _Text(128)))

    def _check(self) -> None:
        if not 1 <= self.size_bytes <= MAX_SCENE_BYTES:
            raise CodecError(f"SceneOffer.size_bytes {self.size_bytes} outside "
                             f"1..{MAX_SCENE_BYTES}")
        if self.n_chunks != chunk_count(self.size_bytes):
            raise CodecError(f"SceneOffer: {self.size_bytes} bytes need "
                             f"{chunk_count(self.size_bytes)} chunks, not {self.n_chunks}")


@dataclass(frozen=True)
class SceneChunk(Message):
    index: int
    data: bytes
    TAG: ClassVar[int] = 8
    WIRE: ClassVar = (("index", _Int("I")), ("data", _Blob(CHUNK_BYTES, min_len=1)))

    def _check(self) -> None:
        if self.index >= MAX_CHUNKS:
            raise CodecError(f"SceneChunk.index {self.index} beyond the largest scene")


@dataclass(frozen=True)
class SceneAck(Message):
    """Viewer: 'I hold chunks [0, next_index); send from there' (also asks for the transfer)."""

    sha256: bytes
    next_index: int
    TAG: ClassVar[int] = 9
    WIRE: ClassVar = (("sha256", DIGEST), ("next_index", U32))


@dataclass(frozen=True)
class SceneHave(Message):
    """Viewer: 'I hold the whole scene with this hash, verified' (cached or just received)."""

    sha256: bytes
    TAG: ClassVar[int] = 10
    WIRE: ClassVar = (("sha256", DIGEST),)


@dataclass(frozen=True)
class Ping(Message):
    nonce: int
    t_ms: int
    TAG: ClassVar[int] = 11
    WIRE: ClassVar = (("nonce", U64), ("t_ms", U64))


@dataclass(frozen=True)
class Pong(Message):
    """Answer to a Ping: echoes its nonce and t_ms, adds the responder's clock."""

    nonce: int
    ping_t_ms: int
    t_ms: int
    TAG: ClassVar[int] = 12
    WIRE: ClassVar = (("nonce", U64), ("ping_t_ms", U64), ("t_ms", U64))


@dataclass(frozen=True)
class Bye(Message):
    reason: str
    TAG: ClassVar[int] = 13
    WIRE: ClassVar = (("reason", _Text(200)),)


@dataclass(frozen=True)
class Welcome(Message):
    """Host -> viewer, after its Hello: the label the session shows for this viewer (unique),
    the name ControlState and GrantControl use for it."""

    name: str
    TAG: ClassVar[int] = 14
    WIRE: ClassVar = (("name", PEER_NAME),)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    Hello, Pose, RequestControl, GrantControl, ReleaseControl, ControlState, SceneOffer,
    SceneChunk, SceneAck, SceneHave, Ping, Pong, Bye, Welcome)
_BY_TAG = {cls.TAG: cls for cls in MESSAGE_TYPES}
if len(_BY_TAG) != len(MESSAGE_TYPES) or 0 in _BY_TAG:  # a real check: survives python -O
    raise RuntimeError("session message tags must be unique and non-zero")


def encode(msg: Message) -> bytes:
    """Message -> frame bytes. Raises CodecError for a non-message or an oversize frame."""
    if type(msg) not in MESSAGE_TYPES:
        raise CodecError(f"not a session message: {type(msg).__name__}")
    try:
        body = b"".join(kind.pack(getattr(msg, name)) for name, kind in msg.WIRE)
    except (struct.error, TypeError, ValueError, OverflowError) as exc:  # only a tampered object
        raise CodecError(f"cannot encode {type(msg).__name__}: {exc}") from exc
    frame = bytes((MAGIC, VERSION, msg.TAG)) + body
    if len(frame) > MAX_MESSAGE_BYTES:
        raise CodecError(f"{type(msg).__name__} is {len(frame)} bytes, over {MAX_MESSAGE_BYTES}")
    return frame


def decode(data: bytes) -> Message:
    """Frame bytes -> Message. Raises CodecError (and nothing else) for any invalid input."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_MESSAGE_BYTES:
        raise CodecError(f"message of {len(data)} bytes is over the limit of {MAX_MESSAGE_BYTES}")
    if len(data) < 3:
        raise CodecError(f"truncated message: {len(data)} bytes, a header is 3")
    if data[0] != MAGIC:
        raise CodecError(f"wrong magic byte 0x{data[0]:02x}")
    if data[1] != VERSION:
        raise CodecError(f"unsupported codec version {data[1]} (this build speaks {VERSION})")
    cls = _BY_TAG.get(data[2])
    if cls is None:
        raise CodecError(f"unknown message tag {data[2]}")
    reader = _Reader(data, 3)
    try:
        fields = {name: kind.unpack(reader) for name, kind in cls.WIRE}
    except struct.error as exc:  # defence in depth: reads are bounds-checked already
        raise CodecError(f"malformed {cls.__name__}: {exc}") from exc
    if reader.pos != len(data):
        raise CodecError(f"{len(data) - reader.pos} trailing bytes after {cls.__name__}")
    return cls(**fields)
