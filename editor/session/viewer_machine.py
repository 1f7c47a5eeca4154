"""Viewer side of a session: one pure state machine (no I/O). ``VIEWER_TABLE`` is the protocol::

    IDLE --Join--> JOINING --Connected: Hello--> (host Hello ok: ping + tick; Welcome: our
    label) --SceneOffer-->
    RECEIVING_SCENE --(cached: SceneHave | chunks, acks, hash ok: SceneHave + SceneReady)-->
    FOLLOWING <--LookAround / Follow (snap back to the latest leader pose)--> FREE_LOOK
    FOLLOWING / FREE_LOOK --ControlState naming us--> LEADING --ControlState naming another-->
    FOLLOWING.  Bye from the host or Leave -> CLOSED.

App-level timeouts, because ICE can sit in `checking` forever: the join timer (code entered ->
SceneOffer within `join_timeout_s`, else FAILED), and liveness (nothing heard from the host for
`liveness_timeout_s`, checked every tick, while a Ping goes out each tick). Once a session has
worked (RECEIVING_SCENE or later), losing the transport goes to RECONNECT_WAIT: a backoff timer
(`rejoin_backoff_s`), then REJOINING (Reconnect effect: the wiring opens a new transport without
a new code; an attempt has `rejoin_attempt_timeout_s`); when backoffs run out -> FAILED. A
rejoin keeps the control epoch, the pose filter and any scene bytes (the transfer resumes from
the last full chunk via SceneAck).

Identity: the Hello carries `client_id`, random per machine (per session) and the same on every
rejoin, which is how the host knows us; the name we ask for is only a label, and the host's
Welcome says the label it gave us (cleaned and unique, e.g. "Ana (2)"). ControlState names the
leader by label, so "we lead" is ``leader == label``, never a comparison with the asked-for name.

Poses: a received pose is shown only if it passes machines.PoseFilter (current epoch, newer seq,
<= max_pose_age_ms on the session clock estimated from Ping/Pong). A leading viewer stamps its
poses with its estimate of the session clock. Collaborators (injected): `clock` (ms),
`scene_cache.has(sha256: bytes) -> bool`.
"""

from __future__ import annotations

import enum
import hashlib
import secrets
from dataclasses import dataclass, replace
from typing import Any, Callable

from .codec import (CHUNK_BYTES, CLIENT_ID_BYTES, PROTOCOL_VERSION, Bye, ControlState,
                    GrantControl, Hello, Ping, Pong, Pose, ReleaseControl, RequestControl, Role,
                    SceneAck, SceneChunk, SceneHave, SceneOffer, Welcome)
from .machines import (AskControl, ClockEstimate, CloseConnection, Connected, Follow, HandBack,
                       HandTo, Ignored, Join, LeaderChanged, Leave, LocalPose, LookAround, Lost,
                       MachineBase, Malformed, Notify, PoseFilter, ProtocolViolation, Received,
                       Reconnect, SceneProgress, SceneReady, SendTo, SessionConfig, ShowPose,
                       TimerFired)
from .names import clean_name


class ViewerState(enum.Enum):
    IDLE = "idle"
    JOINING = "joining"
    RECEIVING_SCENE = "receiving_scene"
    FOLLOWING = "following"
    FREE_LOOK = "free_look"
    LEADING = "leading"
    RECONNECT_WAIT = "reconnect_wait"
    REJOINING = "rejoining"
    CLOSED = "closed"
    FAILED = "failed"


def _event(name: str, *fields: str) -> type:
    """An internal event: a frozen dataclass with these str fields (timers, guard outcomes)."""
    return dataclass(frozen=True)(type(name, (), {"__annotations__": dict.fromkeys(fields, str)}))


JoinTimeout, RejoinDue, Tick = _event("JoinTimeout"), _event("RejoinDue"), _event("Tick")
HostAccepted, HostRefused = _event("HostAccepted"), _event("HostRefused", "reason")
SceneCached, SceneComplete = _event("SceneCached"), _event("SceneComplete")
SceneCorrupt, SceneTooLarge = _event("SceneCorrupt"), _event("SceneTooLarge")
BecameLeader, LeaderIsOther = _event("BecameLeader"), _event("LeaderIsOther")
HostSilent, GiveUp = _event("HostSilent"), _event("GiveUp")
TooManyViolations = _event("TooManyViolations")

V = ViewerState
CONNECTING = (V.JOINING, V.REJOINING)
WATCHING = (V.FOLLOWING, V.FREE_LOOK, V.LEADING)
IN_SESSION = (V.RECEIVING_SCENE,) + WATCHING
OPEN = CONNECTING + IN_SESSION + (V.RECONNECT_WAIT,)
TERMINAL = (V.CLOSED, V.FAILED)
_RESEND = ("abandon_attempt", "schedule_rejoin")
VIEWER_TABLE: dict[tuple[ViewerState, type], tuple[ViewerState, tuple[str, ...]]] = {
    (V.IDLE, Join): (V.JOINING, ("arm_join_timer",)),
    (V.JOINING, Lost): (V.FAILED, ("join_failed",)),
    (V.JOINING, JoinTimeout): (V.FAILED, ("join_failed",)),
    (V.JOINING, HostSilent): (V.FAILED, ("join_failed",)),
    (V.REJOINING, Lost): (V.RECONNECT_WAIT, _RESEND),
    (V.REJOINING, JoinTimeout): (V.RECONNECT_WAIT, _RESEND),
    (V.REJOINING, HostSilent): (V.RECONNECT_WAIT, _RESEND),
    (V.RECONNECT_WAIT, RejoinDue): (V.REJOINING, ("reconnect",)),
    (V.RECONNECT_WAIT, GiveUp): (V.FAILED, ("gave_up",)),
    (V.RECEIVING_SCENE, SceneCached): (V.FOLLOWING, ("use_cached_scene",)),
    (V.RECEIVING_SCENE, SceneChunk): (V.RECEIVING_SCENE, ("store_chunk",)),
    (V.RECEIVING_SCENE, SceneComplete): (V.FOLLOWING, ("deliver_scene",)),
    (V.RECEIVING_SCENE, SceneCorrupt): (V.FAILED, ("scene_corrupt",)),
    (V.RECEIVING_SCENE, SceneTooLarge): (V.FAILED, ("scene_too_large",)),
    (V.FOLLOWING, Pose): (V.FOLLOWING, ("show_pose",)),
    (V.FREE_LOOK, Pose): (V.FREE_LOOK, ("remember_pose",)),
    (V.LEADING, Pose): (V.LEADING, ("remember_pose",)),
    (V.FOLLOWING, LookAround): (V.FREE_LOOK, ()),
    (V.FREE_LOOK, LookAround): (V.FREE_LOOK, ()),
    (V.FREE_LOOK, Follow): (V.FOLLOWING, ("snap_back",)),
    (V.FOLLOWING, AskControl): (V.FOLLOWING, ("request_control",)),
    (V.FREE_LOOK, AskControl): (V.FREE_LOOK, ("request_control",)),
    (V.FOLLOWING, BecameLeader): (V.LEADING, ("notify_leading",)),
    (V.FREE_LOOK, BecameLeader): (V.LEADING, ("notify_leading",)),
    (V.LEADING, LeaderIsOther): (V.FOLLOWING, ("notify_following",)),
    (V.FOLLOWING, LeaderIsOther): (V.FOLLOWING, ("notify_following",)),
    (V.FREE_LOOK, LeaderIsOther): (V.FREE_LOOK, ("notify_following",)),
    (V.LEADING, LocalPose): (V.LEADING, ("send_pose",)),
    (V.LEADING, HandBack): (V.LEADING, ("release_control",)),
    (V.LEADING, HandTo): (V.LEADING, ("hand_to",)),
}
for _s in CONNECTING:
    VIEWER_TABLE[(_s, Connected)] = (_s, ("say_hello",))
    VIEWER_TABLE[(_s, Hello)] = (_s, ("check_host",))
    VIEWER_TABLE[(_s, HostAccepted)] = (_s, ("start_ticking",))
    VIEWER_TABLE[(_s, Welcome)] = (_s, ("take_label",))
    VIEWER_TABLE[(_s, HostRefused)] = (V.FAILED, ("refuse_host",))
    VIEWER_TABLE[(_s, SceneOffer)] = (V.RECEIVING_SCENE, ("answer_offer",))
for _s in WATCHING:
    VIEWER_TABLE[(_s, ControlState)] = (_s, ("apply_control",))
for _s in CONNECTING + IN_SESSION:
    VIEWER_TABLE[(_s, Pong)] = (_s, ("note_pong",))
    VIEWER_TABLE[(_s, Tick)] = (_s, ("tick",))
    VIEWER_TABLE[(_s, Malformed)] = (_s, ("malformed",))
    VIEWER_TABLE[(_s, TooManyViolations)] = (V.FAILED, ("expel_host",))
for _s in IN_SESSION:
    VIEWER_TABLE[(_s, Lost)] = (V.RECONNECT_WAIT, ("drop_link", "schedule_rejoin"))
    VIEWER_TABLE[(_s, HostSilent)] = (V.RECONNECT_WAIT, ("close_link", "drop_link",
                                                        "schedule_rejoin"))
for _s in OPEN:
    VIEWER_TABLE[(_s, Bye)] = (V.CLOSED, ("host_left",))
    VIEWER_TABLE[(_s, Leave)] = (V.CLOSED, ("leave",))
_TIMER_EVENTS = {"join": JoinTimeout, "rejoin": RejoinDue, "tick": Tick}


class ViewerMachine(MachineBase):
    """The joining side. Drive with handle(event) / receive_bytes(peer, frame); see module doc."""

    def __init__(self, name: str, clock: Callable[[], int], scene_cache: Any,
                 config: SessionConfig | None = None, client_id: bytes | None = None) -> None:
        """`name`: the label asked for; `client_id`: CLIENT_ID_BYTES random bytes (made here if
        None), kept for every rejoin of this machine."""
        super().__init__(clock, config or SessionConfig())
        self.name, self.scene_cache = name, scene_cache
        self.client_id = client_id if client_id is not None else secrets.token_bytes(
            CLIENT_ID_BYTES)
        self.label: str | None = None  # the host's (unique) name for us, from its Welcome
        self.state = ViewerState.IDLE
        self.conn: str | None = None
        self._dead: set[str] = set()  # connections dropped: their late events are stale
        self.host_name: str | None = None
        self.epoch, self.leader = 0, None
        self.filter = PoseFilter(self.config.max_pose_age_ms)
        self.session_clock = ClockEstimate()
        self.have_sha: bytes | None = None  # the verified scene we hold
        self.latest_pose: Pose | None = None  # the leader's, for Follow
        self.attempts = 0
        self._greeted = False
        self._offer: SceneOffer | None = None
        self._buffer, self._buffer_sha = bytearray(), b""
        self._nonce = self._seq = self._violations = 0
        self._last_heard = 0
        self._own_pose: Pose | None = None
        self._own_pose_ms = 0

    # ---------------------------------------------------------------- dispatch
    def _dispatch(self, event: Any) -> None:
        if isinstance(event, TimerFired):
            if not self._timer_fired(event.name):
                return
            event = _TIMER_EVENTS[event.name]()
        if isinstance(event, (Received, Malformed, Lost)) and (
                event.peer in self._dead or self.conn not in (None, event.peer)):
            self._emit(Ignored(f"{type(event).__name__} from old connection {event.peer!r}"))
            return
        if isinstance(event, (Received, Malformed)):
            self._last_heard = self.clock()
        key = type(event.msg) if isinstance(event, Received) else type(event)
        problem = self._content_problem(event.msg) if isinstance(event, Received) else None
        if problem:
            self._violation(problem)
        elif self._run(VIEWER_TABLE, self.state, key, event) is None:
            where = self.state.value
            if isinstance(event, Received) and self.state not in TERMINAL:
                self._violation(f"{key.__name__} not expected while {where}")
            else:
                self._emit(Ignored(f"{key.__name__} while {where}"))

    def _set_state(self, table: Any, event: Any, state: Any) -> None:
        self.state = state

    def _content_problem(self, msg: Any) -> str | None:
        if isinstance(msg, (SceneOffer, Welcome)) and not self._greeted:
            return f"{type(msg).__name__} before the host's Hello"
        if isinstance(msg, SceneChunk) and self._offer is not None:
            offer, have = self._offer, len(self._buffer) // CHUNK_BYTES
            want = min(CHUNK_BYTES, offer.size_bytes - have * CHUNK_BYTES)
            if msg.index != have:
                return f"scene chunk {msg.index} arrived, expected {have}"
            if len(msg.data) != want:
                return f"scene chunk {msg.index} has {len(msg.data)} bytes, expected {want}"
        return None

    def _violation(self, detail: str) -> None:
        self._violations += 1
        self._emit(ProtocolViolation(self.conn or "", detail))
        if self._violations == self.config.max_violations + 1:
            self._post(TooManyViolations())

    def _send(self, msg: Any) -> None:
        self._emit(SendTo(self.conn, msg))

    def _send_ping(self) -> None:
        self._nonce += 1
        self._send(Ping(self._nonce, self.clock()))

    def _send_own_pose(self) -> None:
        self._seq = (self._seq + 1) % (1 << 32)
        self._own_pose_ms = now = self.clock()
        t = self.session_clock.to_session(now)
        stamp = now if t is None else max(0, round(t))
        self._send(replace(self._own_pose, seq=self._seq, t_ms=stamp, epoch=self.epoch))

    def _end(self, *effects: Any, close: bool = True) -> None:
        """Leave the session for good: effects, close the link, stop every timer."""
        self._emit(*effects)
        if close and self.conn is not None:
            self._emit(CloseConnection(self.conn))
        self._cancel_all_timers()

    # ---------------------------------------------------------------- joining
    def _arm_join_timer(self, ev: Join) -> None:
        self._start_timer("join", self.config.join_timeout_s)

    def _say_hello(self, ev: Connected) -> None:
        self.conn, self._greeted = ev.peer, False
        self._send(Hello(PROTOCOL_VERSION, self.name, Role.VIEWER, self.client_id))

    def _check_host(self, ev: Received) -> None:
        m = ev.msg
        if m.role is not Role.HOST:
            self._post(HostRefused("expected the host"))
        elif m.protocol_version != PROTOCOL_VERSION:
            self._post(HostRefused(f"host protocol {m.protocol_version}, ours {PROTOCOL_VERSION}"))
        else:
            self.host_name, self._greeted = clean_name(m.peer_name, "host"), True
            self._post(HostAccepted())

    def _take_label(self, ev: Received) -> None:
        self.label = ev.msg.name

    def _start_ticking(self, ev: Any) -> None:
        self._send_ping()  # the first round trip gives the clock offset before any pose
        self._start_timer("tick", self.config.tick_s)

    def _refuse_host(self, ev: Any) -> None:
        self._end(SendTo(self.conn, Bye(ev.reason)), Notify("incompatible", (ev.reason,)))

    def _join_failed(self, ev: Any) -> None:
        self._end(Notify("join_failed"), close=not isinstance(ev, Lost))

    def _answer_offer(self, ev: Received) -> None:
        offer = self._offer = ev.msg
        self._cancel_timer("join")
        if self.attempts:
            self.attempts = 0
            self._emit(Notify("reconnected"))
        if offer.size_bytes > self.config.max_scene_bytes:
            self._post(SceneTooLarge())
        elif offer.sha256 == self.have_sha or self.scene_cache.has(offer.sha256):
            self._post(SceneCached())
        else:
            if self._buffer_sha != offer.sha256:  # keep a partial transfer of the same scene
                self._buffer, self._buffer_sha = bytearray(), offer.sha256
            self._send(SceneAck(offer.sha256, len(self._buffer) // CHUNK_BYTES))
            self._emit(SceneProgress(len(self._buffer), offer.size_bytes))

    # ---------------------------------------------------------------- scene
    def _use_cached_scene(self, ev: Any) -> None:
        sha = self._offer.sha256
        self._send(SceneHave(sha))
        if self.have_sha != sha:
            self.have_sha = sha
            self._emit(SceneReady(sha, None))

    def _store_chunk(self, ev: Received) -> None:
        offer = self._offer
        self._buffer += ev.msg.data
        self._emit(SceneProgress(len(self._buffer), offer.size_bytes))
        have = ev.msg.index + 1
        if have == offer.n_chunks:
            ok = hashlib.sha256(self._buffer).digest() == offer.sha256
            self._post(SceneComplete() if ok else SceneCorrupt())
        elif have % self.config.ack_every_chunks == 0:
            self._send(SceneAck(offer.sha256, have))

    def _deliver_scene(self, ev: Any) -> None:
        data, self._buffer, self._buffer_sha = bytes(self._buffer), bytearray(), b""
        self.have_sha = self._offer.sha256
        self._send(SceneHave(self.have_sha))
        self._emit(SceneReady(self.have_sha, data))

    def _scene_corrupt(self, ev: Any) -> None:
        self._buffer, self._buffer_sha = bytearray(), b""
        self._end(SendTo(self.conn, Bye("scene hash mismatch")), Notify("scene_corrupt"))

    def _scene_too_large(self, ev: Any) -> None:
        size = str(self._offer.size_bytes)
        self._end(SendTo(self.conn, Bye("scene too large")), Notify("scene_too_large", (size,)))

    # ---------------------------------------------------------------- poses and control
    def _accept(self, pose: Pose) -> bool:
        reason = self.filter.check(pose, self.session_clock.to_session(self.clock()),
                                   self.session_clock.uncertainty_ms)
        if reason:
            self._emit(Ignored(reason))
            return False
        self.latest_pose = pose
        return True

    def _show_pose(self, ev: Received) -> None:
        if self._accept(ev.msg):
            self._emit(ShowPose(ev.msg))

    def _remember_pose(self, ev: Received) -> None:
        self._accept(ev.msg)

    def _snap_back(self, ev: Follow) -> None:
        if self.latest_pose is not None:  # the leader's camera now, however old its stamp
            self._emit(ShowPose(self.latest_pose))

    def _apply_control(self, ev: Received) -> None:
        m = ev.msg
        if m.epoch < self.epoch:
            self._emit(Ignored(f"stale ControlState of epoch {m.epoch} (we are at {self.epoch})"))
            return
        changed = (m.epoch, m.leader_peer) != (self.epoch, self.leader)
        if m.epoch != self.epoch:
            self.filter.reset(m.epoch)
        self.epoch, self.leader = m.epoch, m.leader_peer
        if changed:
            self._emit(LeaderChanged(m.leader_peer, m.epoch))
        leads = self.label is not None and m.leader_peer == self.label
        if changed or leads != (self.state is ViewerState.LEADING):
            self._post(BecameLeader() if leads else LeaderIsOther())

    def _notify_leading(self, ev: Any) -> None:
        self._own_pose = None
        self._emit(Notify("leading"))

    def _notify_following(self, ev: Any) -> None:
        # a label the host made already; cleaned again, as any text a peer sends for display
        self._emit(Notify("following", (clean_name(self.leader, "host"),)))

    def _request_control(self, ev: AskControl) -> None:
        self._send(RequestControl(self.epoch))

    def _release_control(self, ev: HandBack) -> None:
        self._send(ReleaseControl(self.epoch))

    def _hand_to(self, ev: HandTo) -> None:
        self._send(GrantControl(self.epoch, ev.name))

    def _send_pose(self, ev: LocalPose) -> None:
        self._own_pose = ev.pose
        self._send_own_pose()

    # ---------------------------------------------------------------- liveness and rejoin
    def _note_pong(self, ev: Received) -> None:
        m = ev.msg
        if not 0 < m.nonce <= self._nonce or not self.session_clock.add(
                m.ping_t_ms, m.t_ms, self.clock()):
            self._emit(Ignored(f"Pong {m.nonce} answers no ping of ours"))

    def _tick(self, ev: Any) -> None:
        now = self.clock()
        if now - self._last_heard > self.config.liveness_timeout_s * 1e3:
            self._post(HostSilent())
            return
        self._send_ping()
        if (self.state is ViewerState.LEADING and self._own_pose is not None
                and now - self._own_pose_ms >= self.config.pose_keepalive_s * 1e3):
            self._send_own_pose()
        self._start_timer("tick", self.config.tick_s)

    def _malformed(self, ev: Malformed) -> None:
        self._violation(f"malformed message: {ev.detail}")

    def _expel_host(self, ev: Any) -> None:
        self._end(SendTo(self.conn, Bye("too many protocol violations")),
                  Notify("incompatible", ("protocol violations",)))

    def _close_link(self, ev: Any) -> None:
        self._emit(CloseConnection(self.conn))

    def _drop_link(self, ev: Any) -> None:
        self._cancel_timer("tick")
        if self.conn is not None:
            self._dead.add(self.conn)
        self.conn, self._greeted = None, False

    def _abandon_attempt(self, ev: Any) -> None:
        self._cancel_timer("join")
        if not isinstance(ev, Lost) and self.conn is not None:
            self._emit(CloseConnection(self.conn))
        self._drop_link(ev)

    def _schedule_rejoin(self, ev: Any) -> None:
        self.attempts += 1
        if self.attempts > len(self.config.rejoin_backoff_s):
            self._post(GiveUp())
            return
        delay = self.config.rejoin_backoff_s[self.attempts - 1]
        self._start_timer("rejoin", delay)
        self._emit(Notify("reconnecting", (f"{delay:g}", str(self.attempts))))

    def _reconnect(self, ev: Any) -> None:
        self._emit(Reconnect())
        self._start_timer("join", self.config.rejoin_attempt_timeout_s)

    def _gave_up(self, ev: Any) -> None:
        self._end(Notify("gave_up"))

    def _host_left(self, ev: Received) -> None:
        self._end(Notify("host_left", (ev.msg.reason or "no reason given",)))

    def _leave(self, ev: Leave) -> None:
        bye = (SendTo(self.conn, Bye(ev.reason)),) if self.conn is not None else ()
        self._end(*bye, Notify("session_ended"))
