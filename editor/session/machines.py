"""What the session state machines share: events in, effects out, pose ordering, clock estimate.

The host and viewer machines (host_machine.py, viewer_machine.py) do no I/O. The wiring layer
feeds them events (`handle(event)`, or `receive_bytes(peer, data)` for raw frames) and carries
out the effects they return, in order: send a message, start a one-shot timer, show a pose,
close a connection. Each machine is a declarative table ``{(state, event type): (new state,
(action, ...))}``; the state is set first, then the actions run. Actions may post internal events
(e.g. "scene complete"), run after the current one, so every branch is a table row. An event with
no row is never an exception: a peer's message becomes a `ProtocolViolation` effect, a local
event or a stale timer an `Ignored` effect.

Conventions: times in integer milliseconds from an injected clock ``now_ms() -> int`` (monotonic;
the host's clock is the *session clock*, see codec.Pose), durations in seconds in effects. Peers
are opaque connection ids chosen by the wiring layer; viewers are known by the random client id
in their Hello and shown by a unique label the host gives them (host_machine, names.py). The
wiring sends `codec.Pose` on the unordered, maxRetransmits=0 channel and every other message on
the reliable one. Thread affinity: a machine is not thread-safe; drive it from one
thread (the session's event loop).
"""

from __future__ import annotations

import hashlib
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from . import codec
from .codec import Message, Pose

HOST_PEER = "host"  # fallback connection id a viewer uses before the wiring names its connection


# --------------------------------------------------------------------------- events (inputs)
@dataclass(frozen=True)
class Connected:
    """Transport to `peer` is open (host: a new viewer connection; viewer: link to the host)."""
    peer: str


@dataclass(frozen=True)
class Received:
    peer: str
    msg: Message


@dataclass(frozen=True)
class Malformed:
    """Bytes from `peer` that did not decode (detail: the CodecError text)."""
    peer: str
    detail: str


@dataclass(frozen=True)
class Lost:
    """Transport to `peer` closed or failed."""
    peer: str


@dataclass(frozen=True)
class TimerFired:
    name: str


@dataclass(frozen=True)
class LocalPose:
    """The local camera moved; seq, t_ms and epoch of `pose` are ignored and stamped here."""
    pose: Pose


@dataclass(frozen=True)
class Share:
    """Host user pressed Share."""


@dataclass(frozen=True)
class Stop:
    """Host user ended the session."""


@dataclass(frozen=True)
class TakeControl:
    """Host user takes the camera back."""


@dataclass(frozen=True)
class GrantTo:
    """Host user hands control to the viewer called `name` (also answers ControlRequested)."""
    name: str


@dataclass(frozen=True)
class Join:
    """Viewer user entered a code; the wiring is connecting."""


@dataclass(frozen=True)
class Leave:
    """Viewer user (or the wiring, e.g. an unusable scene package) ends the session."""
    reason: str = "viewer left"


@dataclass(frozen=True)
class Follow:
    """Viewer pressed Follow: snap back to the leader's camera."""


@dataclass(frozen=True)
class LookAround:
    """Viewer moved its own camera while following."""


@dataclass(frozen=True)
class AskControl:
    """Viewer asks the host for control."""


@dataclass(frozen=True)
class HandBack:
    """Leading viewer returns control to the host."""


@dataclass(frozen=True)
class HandTo:
    """Leading viewer hands control to the peer called `name`."""
    name: str


# --------------------------------------------------------------------------- effects (outputs)
@dataclass(frozen=True)
class SendTo:
    peer: str
    msg: Message


@dataclass(frozen=True)
class Broadcast:
    """Send `msg` to each of `peers` (explicit, so the wiring needs no session state)."""
    peers: tuple[str, ...]
    msg: Message


@dataclass(frozen=True)
class StartTimer:
    """(Re)arm the one-shot timer `name`; when it fires, feed TimerFired(name)."""
    name: str
    seconds: float


@dataclass(frozen=True)
class CancelTimer:
    name: str


@dataclass(frozen=True)
class ShowPose:
    pose: Pose


@dataclass(frozen=True)
class Notify:
    """Something to tell the user; `key` selects a translatable text (NOTIFY_TEXT), args fill it."""
    key: str
    args: tuple[str, ...] = ()

    def text(self) -> str:
        return NOTIFY_TEXT[self.key].format(*self.args)


@dataclass(frozen=True)
class CloseConnection:
    peer: str


@dataclass(frozen=True)
class Reconnect:
    """Viewer: open a new transport to the host (rejoin without a new code)."""


@dataclass(frozen=True)
class LeaderChanged:
    leader: str
    epoch: int


@dataclass(frozen=True)
class ControlRequested:
    """Host: viewer `name` asks for control and the policy said ask; answer with GrantTo(name)."""
    name: str


@dataclass(frozen=True)
class SceneProgress:
    received_bytes: int
    total_bytes: int


@dataclass(frozen=True)
class SceneReady:
    """Viewer: the scene package, hash-verified (data None: it is in the cache already)."""
    sha256: bytes
    data: bytes | None


@dataclass(frozen=True)
class ProtocolViolation:
    peer: str
    detail: str


@dataclass(frozen=True)
class Ignored:
    detail: str


NOTIFY_TEXT: Mapping[str, str] = {
    "sharing": "Sharing started.",
    "session_ended": "The session has ended.",
    "joined": "{0} joined.",
    "rejoined": "{0} is back.",
    "dropped": "{0} lost the connection; keeping a place for them for {1} s.",
    "left": "{0} left ({1}).",
    "full": "A viewer was turned away: the session is full.",
    "host_left": "The host ended the session ({0}).",
    "join_failed": "Could not reach the host. Check the code and the network, then try again.",
    "reconnecting": "Connection lost; reconnecting in {0} s (attempt {1}).",
    "reconnected": "Reconnected.",
    "gave_up": "The connection to the host is lost.",
    "scene_corrupt": "The scene arrived damaged; ask the host to share again.",
    "scene_too_large": "The shared scene ({0} bytes) is larger than this viewer accepts.",
    "incompatible": "The other side runs an incompatible version ({0}).",
    "leading": "You have the camera.",
    "following": "{0} has the camera.",
}


@dataclass(frozen=True)
class SessionConfig:
    """Protocol timings and limits (the one place their defaults live).

    The timings are starting values chosen against the targets of issue 6 (rejoin <= 5 s:
    liveness 2 s + first backoff 0.25 s + a join), not yet measured; bench/session tunes them.
    """

    tick_s: float = 0.5  # ping + liveness check period
    liveness_timeout_s: float = 2.0  # silence after which a peer counts as gone
    hello_timeout_s: float = 5.0  # host: a new connection must say Hello within this
    join_timeout_s: float = 10.0  # viewer: code entered -> scene offer (ICE can hang in checking)
    rejoin_attempt_timeout_s: float = 4.0
    rejoin_backoff_s: tuple[float, ...] = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
    grace_s: float = 30.0  # host keeps a dropped viewer's place this long
    window_chunks: int = 64  # scene chunks in flight beyond the last ack (1 MiB)
    ack_every_chunks: int = 32
    max_pose_age_ms: float = 100.0
    pose_keepalive_s: float = 0.5  # a still leader re-sends its pose this often
    max_violations: int = 20
    max_viewers: int = 32
    max_scene_bytes: int = 1 << 30


# --------------------------------------------------------------------------- shared helpers
def seq_newer(a: int, b: int) -> bool:
    """True if u32 sequence number `a` is after `b` (RFC 1982 serial arithmetic, wraps at 2**32)."""
    d = (a - b) % (1 << 32)
    return 0 < d < (1 << 31)


@dataclass
class PoseFilter:
    """Which received poses to show: poses arrive unordered and unreliably.

    A pose is shown only if it belongs to the current control epoch, its seq is newer than the
    last shown one, and it is at most `max_age_ms` old on the session clock (skipped while the
    clock offset is unknown).
    """

    max_age_ms: float = 100.0
    epoch: int = 0
    last_seq: int | None = None

    def reset(self, epoch: int) -> None:
        self.epoch, self.last_seq = epoch, None

    def check(self, pose: Pose, session_now_ms: float | None, margin_ms: float = 0.0) -> str | None:
        """None if `pose` should be shown (and remember it as the last shown), else why not.

        margin_ms: how wrong `session_now_ms` may be (ClockEstimate.uncertainty_ms); the age limit
        shrinks by it so that no pose older than max_age_ms is shown even with that error
        (measured: without it, 12 of 1.15 M poses were shown at 100-101 ms in a 10-minute
        32-viewer soak).
        """
        if pose.epoch != self.epoch:
            return f"pose of epoch {pose.epoch}, control is at epoch {self.epoch}"
        if self.last_seq is not None and not seq_newer(pose.seq, self.last_seq):
            return f"pose seq {pose.seq} is not newer than {self.last_seq}"
        if session_now_ms is not None and session_now_ms - pose.t_ms > self.max_age_ms - margin_ms:
            return f"pose is {session_now_ms - pose.t_ms:.0f} ms old"
        self.last_seq = pose.seq
        return None


@dataclass
class ClockEstimate:
    """Offset of the host's clock from ours, from Ping/Pong round trips (NTP's midpoint rule).

    offset = t_host - (t_sent + t_received) / 2, trusting the sample with the smallest round trip
    among the last `keep` (the least queueing, so the least asymmetric).
    """

    keep: int = 8
    samples: list[tuple[int, float]] = field(default_factory=list)  # (rtt_ms, offset_ms)

    def add(self, sent_ms: int, host_ms: int, received_ms: int) -> bool:
        """Record one round trip; False (ignored) if its timing is impossible."""
        rtt = received_ms - sent_ms
        if rtt < 0 or rtt > 10_000:  # an echo of a ping we did not send (or of a previous life)
            return False
        self.samples.append((rtt, host_ms - (sent_ms + received_ms) / 2))
        del self.samples[:-self.keep]
        return True

    @property
    def offset_ms(self) -> float | None:
        return min(self.samples)[1] if self.samples else None

    @property
    def uncertainty_ms(self) -> float:
        """Bound on the offset's error: half the trusted round trip (the midpoint rule's worst
        case) plus 1 ms for the whole-millisecond timestamps; 0 while there is no sample."""
        return min(self.samples)[0] / 2 + 1.0 if self.samples else 0.0

    def to_session(self, local_ms: int) -> float | None:
        off = self.offset_ms
        return None if off is None else local_ms + off


class BytesScene:
    """The host's scene package in memory, served in CHUNK_BYTES chunks (machines' SceneSource)."""

    def __init__(self, data: bytes, name: str = "scene") -> None:
        if not data:
            raise ValueError("an empty scene package cannot be shared")
        self.data, self.name = bytes(data), name
        self.sha256 = hashlib.sha256(self.data).digest()
        self.size_bytes = len(self.data)
        self.n_chunks = codec.chunk_count(self.size_bytes)

    def chunk(self, index: int) -> bytes:
        return self.data[index * codec.CHUNK_BYTES:(index + 1) * codec.CHUNK_BYTES]

    def offer(self) -> codec.SceneOffer:
        return codec.SceneOffer(self.sha256, self.size_bytes, self.n_chunks, self.name)


Table = Mapping[tuple[Any, type], tuple[Any, tuple[str, ...]]]


def decode_event(peer: str, data: bytes) -> Received | Malformed:
    """Raw frame from `peer` -> Received or Malformed (never raises)."""
    try:
        return Received(peer, codec.decode(data))
    except codec.CodecError as exc:
        return Malformed(peer, str(exc))


class MachineBase:
    """Event queue + effect list + timer bookkeeping common to both roles."""

    def __init__(self, clock: Callable[[], int], config: SessionConfig) -> None:
        self.clock, self.config = clock, config
        self._out: list[Any] = []
        self._queue: deque[Any] = deque()
        self._timers: set[str] = set()
        # the last transitions taken, (old state, event type, new state): for logs and tests
        self.history: deque[tuple[Any, type, Any]] = deque(maxlen=256)

    def handle(self, event: Any) -> list[Any]:
        """Process `event` and the internal events it causes; return the effects in order."""
        self._queue.append(event)
        while self._queue:
            self._dispatch(self._queue.popleft())
        out, self._out = self._out, []
        return out

    def receive_bytes(self, peer: str, data: bytes) -> list[Any]:
        return self.handle(decode_event(peer, data))

    def _dispatch(self, event: Any) -> None:
        raise NotImplementedError  # each role routes its own events

    def _run(self, table: Table, state: Any, key: type, event: Any) -> Any:
        """Look up (state, key); run its actions; return the new state (None: no row)."""
        row = table.get((state, key))
        if row is None:
            return None
        new_state, actions = row
        self.history.append((state, key, new_state))
        self._set_state(table, event, new_state)
        for action in actions:
            getattr(self, "_" + action)(event)
        return new_state

    def _set_state(self, table: Table, event: Any, state: Any) -> None:
        raise NotImplementedError  # the host keeps one state per slot, the viewer just one

    def _emit(self, *effects: Any) -> None:
        self._out.extend(effects)

    def _post(self, event: Any) -> None:
        self._queue.append(event)

    def _start_timer(self, name: str, seconds: float) -> None:
        self._timers.add(name)
        self._emit(StartTimer(name, seconds))

    def _cancel_timer(self, name: str) -> None:
        if name in self._timers:
            self._timers.discard(name)
            self._emit(CancelTimer(name))

    def _timer_fired(self, name: str) -> bool:
        """True if `name` was armed (and is now spent); a stale firing is Ignored."""
        if name not in self._timers:
            self._emit(Ignored(f"timer {name!r} is not running"))
            return False
        self._timers.discard(name)
        return True

    def _cancel_all_timers(self) -> None:
        for name in sorted(self._timers):
            self._cancel_timer(name)
