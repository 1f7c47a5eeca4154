"""Host side of a session: one pure state machine, a slot per viewer connection (no I/O).

Two declarative tables (read them as the protocol's specification):

- ``HOST_TABLE`` over HostState: IDLE --Share--> SHARING --Stop--> CLOSED. While SHARING,
  connection-level events are routed to the viewer's slot.
- ``SLOT_TABLE`` over SlotState, keyed by the message type (or internal event) of the slot:
  CONNECTING --Hello ok--> OFFERED (Hello + SceneOffer sent) --SceneAck--> SENDING_SCENE
  (chunks within a window beyond the last ack) --SceneHave--> STREAMING (ControlState sent;
  poses, control, pings). From OFFERED the viewer may answer SceneHave at once (cached).
  A lost or silent live viewer goes to DISCONNECTED for `grace_s`: a new connection whose Hello
  carries the same client id takes the place back (no "joined" again, scene resumes from its
  ack); otherwise GraceExpired -> GONE. Bye, a refused Hello, a hello timeout or too many
  protocol violations -> GONE (slot deleted).

Identity: a viewer is its Hello's random `client_id`, which only the host sees (no message
carries it onwards), so no viewer can take another's place by copying a name. The name it asks
for is cleaned and made unique among the host and every slot, dropped ones included
(names.clean_name / unique_name: "Ana", "Ana (2)"); the host tells each viewer its label
(Welcome), and ControlState, GrantControl, GrantTo and Notify use these labels. A rejoining
viewer keeps its label.

Control: the host keeps (leader name, epoch); epoch 1 = the host leads. Every change bumps the
epoch and is broadcast as ControlState to streaming viewers. RequestControl / GrantControl /
ReleaseControl carry the epoch their sender saw; one from an earlier epoch is Ignored (it was
overtaken). A leader that drops, leaves or is replaced gives control back to the host. Poses are
accepted only from the leader, in the current epoch, newer than the last one shown (PoseFilter);
they are shown locally and relayed to the other streaming viewers (star topology).

Collaborators (injected): `scene` (sha256, size_bytes, n_chunks, offer(), chunk(i); see
machines.BytesScene), `clock` (ms), `grant_policy(name) -> bool` (True: grant a request at once;
False: emit ControlRequested and wait for the host user's GrantTo).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import Any, Callable

from .codec import (CLIENT_ID_BYTES, PROTOCOL_VERSION, Bye, ControlState, GrantControl, Hello,
                    Ping, Pong, Pose, ReleaseControl, RequestControl, Role, SceneAck, SceneChunk,
                    SceneHave, Welcome)
from .machines import (Broadcast, CloseConnection, Connected, ControlRequested, GrantTo, Ignored,
                       LeaderChanged, LocalPose, Lost, MachineBase, Malformed, Notify, PoseFilter,
                       ProtocolViolation, Received, SendTo, SessionConfig, Share, ShowPose, Stop,
                       TakeControl, TimerFired)
from .names import clean_name, unique_name


class HostState(enum.Enum):
    IDLE = "idle"
    SHARING = "sharing"
    CLOSED = "closed"


class SlotState(enum.Enum):
    CONNECTING = "connecting"
    OFFERED = "offered"
    SENDING_SCENE = "sending_scene"
    STREAMING = "streaming"
    DISCONNECTED = "disconnected"
    GONE = "gone"


@dataclass(frozen=True)
class Tick:
    pass


@dataclass(frozen=True)
class HelloAccepted:
    peer: str
    name: str  # as asked for (raw)
    client_id: bytes


@dataclass(frozen=True)
class HelloRefused:
    peer: str
    reason: str


@dataclass(frozen=True)
class HelloTimeout:
    peer: str


@dataclass(frozen=True)
class GraceExpired:
    peer: str


@dataclass(frozen=True)
class PeerSilent:
    peer: str


@dataclass(frozen=True)
class TooManyViolations:
    peer: str


_SLOT_EVENTS = (Received, Malformed, Lost, HelloAccepted, HelloRefused, HelloTimeout,
                GraceExpired, PeerSilent, TooManyViolations)
H, S = HostState, SlotState
HOST_TABLE: dict[tuple[HostState, type], tuple[HostState, tuple[str, ...]]] = {
    (H.IDLE, Share): (H.SHARING, ("start_sharing",)),
    (H.IDLE, Stop): (H.CLOSED, ()),
    (H.SHARING, Connected): (H.SHARING, ("open_slot",)),
    **{(H.SHARING, ev): (H.SHARING, ("route_to_slot",)) for ev in _SLOT_EVENTS},
    (H.SHARING, Tick): (H.SHARING, ("tick",)),
    (H.SHARING, LocalPose): (H.SHARING, ("send_own_pose",)),
    (H.SHARING, TakeControl): (H.SHARING, ("take_control",)),
    (H.SHARING, GrantTo): (H.SHARING, ("grant_from_host",)),
    (H.SHARING, Stop): (H.CLOSED, ("end_session",)),
}
LIVE = (S.OFFERED, S.SENDING_SCENE, S.STREAMING)
SLOT_TABLE: dict[tuple[SlotState, type], tuple[SlotState, tuple[str, ...]]] = {
    (S.CONNECTING, Hello): (S.CONNECTING, ("check_hello",)),
    (S.CONNECTING, HelloAccepted): (S.OFFERED, ("bind_viewer", "send_offer")),
    (S.CONNECTING, HelloRefused): (S.GONE, ("refuse",)),
    (S.CONNECTING, HelloTimeout): (S.GONE, ("close",)),
    (S.CONNECTING, Lost): (S.GONE, ("forget",)),
    (S.CONNECTING, Bye): (S.GONE, ("close",)),
    (S.CONNECTING, Malformed): (S.CONNECTING, ("malformed",)),
    (S.CONNECTING, TooManyViolations): (S.GONE, ("expel",)),
    (S.OFFERED, SceneAck): (S.SENDING_SCENE, ("begin_transfer", "send_window")),
    (S.OFFERED, SceneHave): (S.STREAMING, ("start_streaming",)),
    (S.SENDING_SCENE, SceneAck): (S.SENDING_SCENE, ("send_window",)),
    (S.SENDING_SCENE, SceneHave): (S.STREAMING, ("start_streaming",)),
    (S.STREAMING, Pose): (S.STREAMING, ("relay_pose",)),
    (S.STREAMING, RequestControl): (S.STREAMING, ("control_request",)),
    (S.STREAMING, GrantControl): (S.STREAMING, ("control_grant",)),
    (S.STREAMING, ReleaseControl): (S.STREAMING, ("control_release",)),
    (S.DISCONNECTED, GraceExpired): (S.GONE, ("forget_dropped",)),
}
for _s in LIVE:
    SLOT_TABLE[(_s, Ping)] = (_s, ("answer_ping",))
    SLOT_TABLE[(_s, Malformed)] = (_s, ("malformed",))
    SLOT_TABLE[(_s, Bye)] = (S.GONE, ("viewer_left",))
    SLOT_TABLE[(_s, Lost)] = (S.DISCONNECTED, ("keep_place",))
    SLOT_TABLE[(_s, PeerSilent)] = (S.DISCONNECTED, ("close", "keep_place"))
    SLOT_TABLE[(_s, TooManyViolations)] = (S.GONE, ("expel",))


@dataclass
class Slot:
    """One viewer connection. `acked`/`sent`: scene chunks confirmed / sent so far; `name`: the
    viewer's unique label, `client_id`: who it is (both None until its Hello is accepted)."""

    peer: str
    state: SlotState = SlotState.CONNECTING
    name: str | None = None
    client_id: bytes | None = None
    acked: int = 0
    sent: int = 0
    last_seen_ms: int = 0
    violations: int = 0
    rejoined: bool = False


class HostMachine(MachineBase):
    """The sharing side. Drive with handle(event) / receive_bytes(peer, frame); see module doc."""

    def __init__(self, name: str, scene: Any, clock: Callable[[], int],
                 config: SessionConfig | None = None,
                 grant_policy: Callable[[str], bool] = lambda name: False) -> None:
        super().__init__(clock, config or SessionConfig())
        self.name, self.scene, self.grant_policy = clean_name(name, "host"), scene, grant_policy
        self.state = HostState.IDLE
        self.slots: dict[str, Slot] = {}
        self.leader, self.epoch = name, 1
        self.filter = PoseFilter(self.config.max_pose_age_ms, epoch=1)
        self._seq = 0
        self._own_pose: Pose | None = None
        self._own_pose_ms = 0

    # ---------------------------------------------------------------- dispatch
    def _dispatch(self, event: Any) -> None:
        if isinstance(event, TimerFired):
            if not self._timer_fired(event.name):
                return
            event = self._timer_event(event.name)
        if self._run(HOST_TABLE, self.state, type(event), event) is None:
            self._reject(event, self.state.value)

    @staticmethod
    def _timer_event(name: str) -> Any:
        kind, _, peer = name.partition(":")
        return {"tick": Tick, "hello": HelloTimeout, "grace": GraceExpired}[kind](
            *((peer,) if peer else ()))

    def _set_state(self, table: Any, event: Any, state: Any) -> None:
        if table is SLOT_TABLE:
            self.slots[event.peer].state = state
        else:
            self.state = state

    def _reject(self, event: Any, where: str, slot: Slot | None = None) -> None:
        if isinstance(event, Received) and self.state is HostState.SHARING:
            what = f"{type(event.msg).__name__} not expected while {where}"
            if slot is not None:
                self._violation(slot, what)
            else:
                self._emit(ProtocolViolation(event.peer, what))
        else:
            self._emit(Ignored(f"{type(event).__name__} while {where}"))

    def _route_to_slot(self, event: Any) -> None:
        slot = self.slots.get(event.peer)
        if slot is None:
            self._emit(Ignored(f"{type(event).__name__} for unknown connection {event.peer!r}"))
            return
        if isinstance(event, (Received, Malformed)):
            slot.last_seen_ms = self.clock()
        key = type(event.msg) if isinstance(event, Received) else type(event)
        problem = self._content_problem(slot, event.msg) if isinstance(event, Received) else None
        if problem:
            self._violation(slot, problem)
        elif self._run(SLOT_TABLE, slot.state, key, event) is None:
            self._reject(event, slot.state.value, slot)
        if slot.state is SlotState.GONE:
            self.slots.pop(slot.peer, None)

    def _content_problem(self, slot: Slot, msg: Any) -> str | None:
        """Checks on a message's values that the table's (state, type) key cannot express."""
        if isinstance(msg, (SceneAck, SceneHave)) and msg.sha256 != self.scene.sha256:
            return f"{type(msg).__name__} names another scene"
        if isinstance(msg, SceneAck):
            if msg.next_index > self.scene.n_chunks:
                return f"SceneAck {msg.next_index} beyond the {self.scene.n_chunks} chunks"
            if slot.state is SlotState.SENDING_SCENE and msg.next_index < slot.acked:
                return f"SceneAck went back from {slot.acked} to {msg.next_index}"
        return None

    def _violation(self, slot: Slot, detail: str) -> None:
        slot.violations += 1
        self._emit(ProtocolViolation(slot.peer, detail))
        if slot.violations == self.config.max_violations + 1:
            self._post(TooManyViolations(slot.peer))

    # ---------------------------------------------------------------- helpers
    def _streaming(self, but: str | None = None) -> tuple[str, ...]:
        return tuple(s.peer for s in self.slots.values()
                     if s.state is SlotState.STREAMING and s.peer != but)

    def _grant(self, name: str) -> None:
        self.epoch += 1
        self.leader = name
        self.filter.reset(self.epoch)
        self._own_pose = None
        peers = self._streaming()
        if peers:
            self._emit(Broadcast(peers, ControlState(self.epoch, name)))
        self._emit(LeaderChanged(name, self.epoch))

    def _broadcast_own_pose(self) -> None:
        """Stamp the host camera (self._own_pose, set) with seq, session time and epoch; send."""
        self._seq = (self._seq + 1) % (1 << 32)
        self._own_pose_ms = now = self.clock()
        pose = replace(self._own_pose, seq=self._seq, t_ms=now, epoch=self.epoch)
        peers = self._streaming()
        if peers:
            self._emit(Broadcast(peers, pose))

    # ---------------------------------------------------------------- host actions
    def _start_sharing(self, ev: Share) -> None:
        self._start_timer("tick", self.config.tick_s)
        self._emit(Notify("sharing"))

    def _open_slot(self, ev: Connected) -> None:
        if ev.peer in self.slots:
            self._emit(Ignored(f"connection {ev.peer!r} is open already"))
            return
        present = [s for s in self.slots.values() if s.state is not SlotState.DISCONNECTED]
        if len(present) >= self.config.max_viewers:
            self._emit(SendTo(ev.peer, Bye("the session is full")), CloseConnection(ev.peer),
                       Notify("full"))
            return
        self.slots[ev.peer] = Slot(ev.peer, last_seen_ms=self.clock())
        self._start_timer(f"hello:{ev.peer}", self.config.hello_timeout_s)

    def _tick(self, ev: Tick) -> None:
        now, limit_ms = self.clock(), self.config.liveness_timeout_s * 1e3
        for slot in list(self.slots.values()):
            if slot.state in LIVE and now - slot.last_seen_ms > limit_ms:
                self._post(PeerSilent(slot.peer))
        if (self.leader == self.name and self._own_pose is not None
                and now - self._own_pose_ms >= self.config.pose_keepalive_s * 1e3):
            self._broadcast_own_pose()  # a still camera must still reach late joiners
        self._start_timer("tick", self.config.tick_s)

    def _send_own_pose(self, ev: LocalPose) -> None:
        if self.leader != self.name:
            self._emit(Ignored(f"the host is not leading ({self.leader} is)"))
            return
        self._own_pose = ev.pose
        self._broadcast_own_pose()

    def _take_control(self, ev: TakeControl) -> None:
        if self.leader == self.name:
            self._emit(Ignored("the host is leading already"))
        else:
            self._grant(self.name)

    def _grant_from_host(self, ev: GrantTo) -> None:
        names = {self.slots[p].name for p in self._streaming()} | {self.name}
        if ev.name == self.leader or ev.name not in names:
            self._emit(Ignored(f"cannot hand control to {ev.name!r}"))
        else:
            self._grant(ev.name)

    def _end_session(self, ev: Stop) -> None:
        for slot in self.slots.values():
            if slot.state is not SlotState.DISCONNECTED:
                self._emit(SendTo(slot.peer, Bye("the host ended the session")),
                           CloseConnection(slot.peer))
        self._cancel_all_timers()
        self.slots.clear()
        self.leader = self.name  # nobody else is left to hold control
        self._emit(Notify("session_ended"))

    # ---------------------------------------------------------------- slot actions
    def _check_hello(self, ev: Received) -> None:
        m = ev.msg
        if m.role is not Role.VIEWER:
            self._post(HelloRefused(ev.peer, "expected a viewer"))
        elif m.protocol_version != PROTOCOL_VERSION:
            self._post(HelloRefused(ev.peer, f"protocol {m.protocol_version}; the host speaks "
                                             f"{PROTOCOL_VERSION}"))
        elif m.client_id == bytes(CLIENT_ID_BYTES):
            self._post(HelloRefused(ev.peer, "a viewer needs a client id"))
        else:
            self._post(HelloAccepted(ev.peer, m.peer_name, m.client_id))

    def _refuse(self, ev: HelloRefused) -> None:
        self._cancel_timer(f"hello:{ev.peer}")
        self._emit(SendTo(ev.peer, Bye(ev.reason)), CloseConnection(ev.peer))

    def _bind_viewer(self, ev: HelloAccepted) -> None:
        """Bind the slot to its client id; a slot already holding that id is this viewer's
        previous life (it keeps its label), else the viewer gets a fresh unique label."""
        self._cancel_timer(f"hello:{ev.peer}")
        slot = self.slots[ev.peer]
        slot.client_id = ev.client_id
        olds = [s for s in self.slots.values() if s is not slot and s.client_id == ev.client_id]
        others = [s.name for s in self.slots.values() if s is not slot and s not in olds]
        slot.name = olds[0].name if olds else unique_name(clean_name(ev.name), [self.name, *others])
        for old in olds:
            slot.rejoined = True
            if old.state is SlotState.DISCONNECTED:
                self._cancel_timer(f"grace:{old.peer}")
            else:  # it reconnected before this side noticed the old link die
                self._emit(CloseConnection(old.peer))
                old.state = SlotState.GONE
                if self.leader == old.name:
                    self._grant(self.name)
            del self.slots[old.peer]

    def _send_offer(self, ev: HelloAccepted) -> None:
        self._emit(SendTo(ev.peer, Hello(PROTOCOL_VERSION, self.name, Role.HOST,
                                         bytes(CLIENT_ID_BYTES))),
                   SendTo(ev.peer, Welcome(self.slots[ev.peer].name)),
                   SendTo(ev.peer, self.scene.offer()))

    def _begin_transfer(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        slot.acked = slot.sent = ev.msg.next_index  # a rejoining viewer resumes where it was

    def _send_window(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        slot.acked = ev.msg.next_index
        end = min(slot.acked + self.config.window_chunks, self.scene.n_chunks)
        for i in range(max(slot.sent, slot.acked), end):
            self._emit(SendTo(slot.peer, SceneChunk(i, self.scene.chunk(i))))
        slot.sent = max(slot.sent, end)

    def _start_streaming(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        self._emit(SendTo(slot.peer, ControlState(self.epoch, self.leader)),
                   Notify("rejoined" if slot.rejoined else "joined", (slot.name,)))

    def _relay_pose(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        if slot.name != self.leader:
            self._emit(Ignored(f"pose from {slot.name}, who is not leading"))
            return
        reason = self.filter.check(ev.msg, self.clock())
        if reason:
            self._emit(Ignored(reason))
            return
        others = self._streaming(but=slot.peer)
        if others:
            self._emit(Broadcast(others, ev.msg))
        self._emit(ShowPose(ev.msg))

    def _stale(self, msg: Any) -> bool:
        if msg.epoch != self.epoch:
            self._emit(Ignored(f"stale {type(msg).__name__} of epoch {msg.epoch} "
                               f"(control is at epoch {self.epoch})"))
            return True
        return False

    def _control_request(self, ev: Received) -> None:
        name = self.slots[ev.peer].name
        if self._stale(ev.msg):
            return
        if name == self.leader:
            self._emit(Ignored(f"{name} is leading already"))
        elif self.grant_policy(name):
            self._grant(name)
        else:
            self._emit(ControlRequested(name))

    def _control_grant(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        if self._stale(ev.msg):
            return
        if slot.name != self.leader:
            self._violation(slot, f"GrantControl from {slot.name}, who is not leading")
            return
        names = {self.slots[p].name for p in self._streaming()} | {self.name}
        if ev.msg.to_peer not in names or ev.msg.to_peer == self.leader:
            self._emit(Ignored(f"cannot hand control to {ev.msg.to_peer!r}"))
        else:
            self._grant(ev.msg.to_peer)

    def _control_release(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        if self._stale(ev.msg):
            return
        if slot.name != self.leader:
            self._violation(slot, f"ReleaseControl from {slot.name}, who is not leading")
        else:
            self._grant(self.name)

    def _answer_ping(self, ev: Received) -> None:
        self._emit(SendTo(ev.peer, Pong(ev.msg.nonce, ev.msg.t_ms, self.clock())))

    def _malformed(self, ev: Malformed) -> None:
        self._violation(self.slots[ev.peer], f"malformed message: {ev.detail}")

    def _close(self, ev: Any) -> None:
        self._cancel_timer(f"hello:{ev.peer}")
        self._emit(CloseConnection(ev.peer))

    def _forget(self, ev: Lost) -> None:
        self._cancel_timer(f"hello:{ev.peer}")

    def _viewer_left(self, ev: Received) -> None:
        slot = self.slots[ev.peer]
        self._emit(CloseConnection(slot.peer))
        if self.leader == slot.name:
            self._grant(self.name)
        self._emit(Notify("left", (slot.name, ev.msg.reason or "no reason given")))

    def _keep_place(self, ev: Any) -> None:
        slot = self.slots[ev.peer]
        self._start_timer(f"grace:{slot.peer}", self.config.grace_s)
        if self.leader == slot.name:
            self._grant(self.name)
        self._emit(Notify("dropped", (slot.name, f"{self.config.grace_s:g}")))

    def _forget_dropped(self, ev: GraceExpired) -> None:
        self._emit(Notify("left", (self.slots[ev.peer].name, "did not come back")))

    def _expel(self, ev: TooManyViolations) -> None:
        slot = self.slots[ev.peer]
        self._cancel_timer(f"hello:{slot.peer}")
        self._emit(SendTo(slot.peer, Bye("too many protocol violations")),
                   CloseConnection(slot.peer))
        if slot.name is not None and self.leader == slot.name:
            self._grant(self.name)
