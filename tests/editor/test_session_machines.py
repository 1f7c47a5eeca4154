"""Session state machines: event-log tests with recording fakes (exact ordered effects)."""

from __future__ import annotations

import dataclasses
import hashlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloudstudio.editor.session import host_machine, viewer_machine
from cloudstudio.editor.session.codec import (
    CHUNK_BYTES, PROTOCOL_VERSION, Bye, ControlState, GrantControl, Hello, Ping, Pong, Pose,
    ReleaseControl, RequestControl, Role, SceneAck, SceneChunk, SceneHave, SceneOffer, Welcome,
    encode)
from cloudstudio.editor.session.host_machine import HostMachine, SlotState
from cloudstudio.editor.session.machines import (
    AskControl, Broadcast, BytesScene, CancelTimer, ClockEstimate, CloseConnection, Connected,
    ControlRequested, Follow, GrantTo, HandBack, HandTo, Ignored, Join, LeaderChanged, Leave,
    LocalPose, LookAround, Lost, Malformed, Notify, PoseFilter, ProtocolViolation, Received,
    Reconnect, SceneProgress, SceneReady, SendTo, SessionConfig, Share, ShowPose, StartTimer, Stop,
    TakeControl, TimerFired, seq_newer)
from cloudstudio.editor.session.viewer_machine import ViewerMachine, ViewerState

DATA = bytes(range(256)) * 160  # 40960 bytes = 2 full 16384-byte chunks + 8192
SHA = hashlib.sha256(DATA).digest()
OFFER = SceneOffer(SHA, 40960, 3, "room")
CHUNKS = [SceneChunk(i, DATA[i * CHUNK_BYTES:(i + 1) * CHUNK_BYTES]) for i in range(3)]
CFG = SessionConfig(window_chunks=2, ack_every_chunks=2)
V = Role.VIEWER
P = PROTOCOL_VERSION
HOST_HELLO = Hello(P, "host", Role.HOST, bytes(16))
ID_B = bytes(range(100, 116))  # a second client id


def vid(name: str) -> bytes:
    """The fixed client id of the test viewer called `name` (one id per name in these tests)."""
    return hashlib.sha256(name.encode()).digest()[:16]


def hello(name: str, client_id: bytes | None = None) -> Hello:
    return Hello(P, name, V, vid(name) if client_id is None else client_id)


class FakeClock:
    def __init__(self, t: int = 1000) -> None:
        self.t = t

    def __call__(self) -> int:
        return self.t


class RecordingCache:
    def __init__(self, holds: set[bytes] = frozenset()) -> None:
        self.holds, self.calls = set(holds), []

    def has(self, sha: bytes) -> bool:
        self.calls.append(sha)
        return sha in self.holds


class RecordingPolicy:
    def __init__(self, answer: bool) -> None:
        self.answer, self.calls = answer, []

    def __call__(self, name: str) -> bool:
        self.calls.append(name)
        return self.answer


def cam(**kw) -> Pose:
    base = dict(seq=0, t_ms=0, epoch=0, position=(1.0, 2.0, 3.0), quaternion=(1.0, 0.0, 0.0, 0.0),
                fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    base.update(kw)
    return Pose(**base)


def make_host(policy=None, **cfg) -> tuple[HostMachine, FakeClock]:
    clock = FakeClock()
    host = HostMachine("host", BytesScene(DATA, "room"), clock,
                       dataclasses.replace(CFG, **cfg), policy or RecordingPolicy(True))
    return host, clock


def stream_viewer(host: HostMachine, conn: str, name: str, client_id: bytes | None = None) -> None:
    """Bring a viewer with the scene cached to STREAMING (effects checked elsewhere)."""
    host.handle(Connected(conn))
    host.handle(Received(conn, hello(name, client_id)))
    host.handle(Received(conn, SceneHave(SHA)))
    assert host.slots[conn].state is SlotState.STREAMING


def make_viewer(cache=None, **cfg) -> tuple[ViewerMachine, FakeClock]:
    clock = FakeClock()
    return ViewerMachine("ana", clock, cache or RecordingCache(),
                         dataclasses.replace(CFG, **cfg), client_id=vid("ana")), clock


def following_viewer(**cfg) -> tuple[ViewerMachine, FakeClock]:
    """A viewer that joined with the scene cached, is FOLLOWING the host at epoch 1."""
    viewer, clock = make_viewer(RecordingCache({SHA}), **cfg)
    for ev in (Join(), Connected("c1"), Received("c1", HOST_HELLO), Received("c1", Welcome("ana")),
               Received("c1", OFFER), Received("c1", ControlState(1, "host"))):
        viewer.handle(ev)
    assert viewer.state is ViewerState.FOLLOWING
    return viewer, clock


# ------------------------------------------------------------------ tables are real
@pytest.mark.parametrize("table,cls", [(host_machine.HOST_TABLE, HostMachine),
                                       (host_machine.SLOT_TABLE, HostMachine),
                                       (viewer_machine.VIEWER_TABLE, ViewerMachine)])
def test_every_table_action_exists(table, cls):
    actions = {a for _, acts in table.values() for a in acts}
    assert actions and all(callable(getattr(cls, "_" + a, None)) for a in actions)


# ------------------------------------------------------------------ join + scene + streaming
def test_host_join_scene_and_streaming_effects():
    host, clock = make_host()
    assert host.handle(Share()) == [StartTimer("tick", 0.5), Notify("sharing")]
    assert host.handle(Connected("c1")) == [StartTimer("hello:c1", 5.0)]
    assert host.handle(Received("c1", hello("ana"))) == [
        CancelTimer("hello:c1"), SendTo("c1", HOST_HELLO), SendTo("c1", Welcome("ana")),
        SendTo("c1", OFFER)]
    # window of 2 chunks beyond the ack: ack 0 -> chunks 0, 1; ack 1 -> chunk 2 (1 + 2 = 3)
    assert host.handle(Received("c1", SceneAck(SHA, 0))) == [
        SendTo("c1", CHUNKS[0]), SendTo("c1", CHUNKS[1])]
    assert host.handle(Received("c1", SceneAck(SHA, 1))) == [SendTo("c1", CHUNKS[2])]
    assert host.handle(Received("c1", SceneAck(SHA, 2))) == []  # everything is in flight
    assert host.handle(Received("c1", SceneHave(SHA))) == [
        SendTo("c1", ControlState(1, "host")), Notify("joined", ("ana",))]
    clock.t = 1016
    assert host.handle(LocalPose(cam(seq=99))) == [
        Broadcast(("c1",), cam(seq=1, t_ms=1016, epoch=1))]
    assert host.handle(Received("c1", Ping(1, 990))) == [SendTo("c1", Pong(1, 990, 1016))]
    slot_rows = [(a.value, b.__name__, c.value) for a, b, c in host.history
                 if isinstance(a, SlotState)]
    assert slot_rows == [
        ("connecting", "Hello", "connecting"), ("connecting", "HelloAccepted", "offered"),
        ("offered", "SceneAck", "sending_scene"), ("sending_scene", "SceneAck", "sending_scene"),
        ("sending_scene", "SceneAck", "sending_scene"), ("sending_scene", "SceneHave", "streaming"),
        ("streaming", "Ping", "streaming")]


def test_viewer_join_scene_and_following_effects():
    cache = RecordingCache()
    viewer, clock = make_viewer(cache)
    assert viewer.handle(Join()) == [StartTimer("join", 10.0)]
    assert viewer.handle(Connected("c1")) == [SendTo("c1", hello("ana"))]
    assert viewer.handle(Received("c1", HOST_HELLO)) == [
        SendTo("c1", Ping(1, 1000)), StartTimer("tick", 0.5)]
    assert viewer.handle(Received("c1", OFFER)) == [
        CancelTimer("join"), SendTo("c1", SceneAck(SHA, 0)), SceneProgress(0, 40960)]
    assert cache.calls == [SHA]
    assert viewer.handle(Received("c1", CHUNKS[0])) == [SceneProgress(16384, 40960)]
    # ack_every_chunks=2: after the 2nd chunk the viewer acks 2
    assert viewer.handle(Received("c1", CHUNKS[1])) == [
        SceneProgress(32768, 40960), SendTo("c1", SceneAck(SHA, 2))]
    assert viewer.handle(Received("c1", CHUNKS[2])) == [
        SceneProgress(40960, 40960), SendTo("c1", SceneHave(SHA)), SceneReady(SHA, DATA)]
    assert viewer.state is ViewerState.FOLLOWING
    assert viewer.handle(Received("c1", ControlState(1, "host"))) == [
        LeaderChanged("host", 1), Notify("following", ("host",))]
    # Pong at local 1010 for the ping sent at 1000, host clock 5005:
    # offset = 5005 - (1000 + 1010) / 2 = 4000, so local 1020 is session time 5020.
    clock.t = 1010
    assert viewer.handle(Received("c1", Pong(1, 1000, 5005))) == []
    clock.t = 1020
    assert viewer.handle(Received("c1", cam(seq=1, t_ms=5000, epoch=1))) == [
        ShowPose(cam(seq=1, t_ms=5000, epoch=1))]


def test_viewer_with_cached_scene_skips_the_transfer():
    viewer, _ = make_viewer(RecordingCache({SHA}))
    viewer.handle(Join())
    viewer.handle(Connected("c1"))
    viewer.handle(Received("c1", HOST_HELLO))
    assert viewer.handle(Received("c1", OFFER)) == [
        CancelTimer("join"), SendTo("c1", SceneHave(SHA)), SceneReady(SHA, None)]


class Network:
    """Carries every SendTo/Broadcast as encoded bytes between one host and its viewers."""

    def __init__(self, host: HostMachine, viewers: dict[str, ViewerMachine]) -> None:
        self.host, self.viewers = host, viewers
        self.log: dict[str, list] = {"host": [], **{c: [] for c in viewers}}
        self.queue: list[tuple[str, str, bytes]] = []

    def feed(self, who: str, effects: list) -> None:
        for e in effects:
            if isinstance(e, SendTo):
                self.queue.append(("host" if who != "host" else e.peer, e.peer, encode(e.msg)))
            elif isinstance(e, Broadcast):
                self.queue += [(p, p, encode(e.msg)) for p in e.peers]
            else:
                self.log[who].append(e)

    def run(self) -> None:
        while self.queue:
            dest, conn, frame = self.queue.pop(0)
            machine = self.host if dest == "host" else self.viewers[dest]
            self.feed(dest, machine.receive_bytes(conn, frame))


def test_host_and_two_viewers_through_the_codec():
    host, clock = make_host(policy=RecordingPolicy(True))
    ana, bo = (ViewerMachine(n, clock, RecordingCache(), CFG) for n in ("ana", "bo"))
    net = Network(host, {"c1": ana, "c2": bo})
    net.feed("host", host.handle(Share()))
    for conn, viewer in (("c1", ana), ("c2", bo)):
        net.feed(conn, viewer.handle(Join()))
        net.feed("host", host.handle(Connected(conn)))
        net.feed(conn, viewer.handle(Connected(conn)))
        net.run()
        assert SceneReady(SHA, DATA) in net.log[conn]
        assert viewer.state is ViewerState.FOLLOWING and viewer.leader == "host"
    net.feed("host", host.handle(LocalPose(cam())))
    net.run()
    shown = cam(seq=1, t_ms=1000, epoch=1)
    assert net.log["c1"][-1] == net.log["c2"][-1] == ShowPose(shown)
    net.feed("c1", ana.handle(AskControl()))
    net.run()
    assert (ana.state, bo.state, bo.leader, host.epoch) == (
        ViewerState.LEADING, ViewerState.FOLLOWING, "ana", 2)
    net.feed("c1", ana.handle(LocalPose(cam(position=(5.0, 5.0, 5.0)))))
    net.run()
    relayed = ShowPose(cam(seq=1, t_ms=1000, epoch=2, position=(5.0, 5.0, 5.0)))
    assert net.log["host"][-1] == net.log["c2"][-1] == relayed  # ana's clock offset is 0 here


# ------------------------------------------------------------------ control hand-off and epochs
def test_control_hand_off_host_to_viewer_and_back():
    policy = RecordingPolicy(True)
    host, clock = make_host(policy)
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    stream_viewer(host, "c2", "bo")
    assert host.handle(Received("c1", RequestControl(1))) == [
        Broadcast(("c1", "c2"), ControlState(2, "ana")), LeaderChanged("ana", 2)]
    assert policy.calls == ["ana"]
    assert host.handle(LocalPose(cam())) == [Ignored("the host is not leading (ana is)")]
    p = cam(seq=7, t_ms=990, epoch=2)
    assert host.handle(Received("c1", p)) == [Broadcast(("c2",), p), ShowPose(p)]
    assert host.handle(Received("c2", cam(seq=8, t_ms=995, epoch=2))) == [
        Ignored("pose from bo, who is not leading")]
    assert host.handle(Received("c1", ReleaseControl(2))) == [
        Broadcast(("c1", "c2"), ControlState(3, "host")), LeaderChanged("host", 3)]
    assert (host.leader, host.epoch) == ("host", 3)


def test_stale_control_messages_are_ignored():
    policy = RecordingPolicy(True)
    host, _ = make_host(policy)
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    stream_viewer(host, "c2", "bo")
    host.handle(Received("c1", RequestControl(1)))  # epoch 2: ana leads
    assert host.handle(TakeControl()) == [
        Broadcast(("c1", "c2"), ControlState(3, "host")), LeaderChanged("host", 3)]
    # ana's release and bo's request were both made under epoch 2, overtaken by the take-back
    assert host.handle(Received("c1", ReleaseControl(2))) == [
        Ignored("stale ReleaseControl of epoch 2 (control is at epoch 3)")]
    assert host.handle(Received("c2", RequestControl(2))) == [
        Ignored("stale RequestControl of epoch 2 (control is at epoch 3)")]
    assert host.handle(Received("c1", GrantControl(2, "bo"))) == [
        Ignored("stale GrantControl of epoch 2 (control is at epoch 3)")]
    assert host.handle(Received("c1", cam(seq=9, t_ms=1000, epoch=2))) == [
        Ignored("pose from ana, who is not leading")]
    assert policy.calls == ["ana"] and (host.leader, host.epoch) == ("host", 3)


def test_viewer_hands_control_to_another_viewer_and_host_asks_its_user():
    policy = RecordingPolicy(False)
    host, _ = make_host(policy)
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    stream_viewer(host, "c2", "bo")
    assert host.handle(Received("c1", RequestControl(1))) == [ControlRequested("ana")]
    assert host.handle(GrantTo("ana")) == [
        Broadcast(("c1", "c2"), ControlState(2, "ana")), LeaderChanged("ana", 2)]
    assert host.handle(Received("c2", GrantControl(2, "host"))) == [
        ProtocolViolation("c2", "GrantControl from bo, who is not leading")]
    assert host.handle(Received("c1", GrantControl(2, "zoe"))) == [
        Ignored("cannot hand control to 'zoe'")]
    assert host.handle(Received("c1", GrantControl(2, "bo"))) == [
        Broadcast(("c1", "c2"), ControlState(3, "bo")), LeaderChanged("bo", 3)]


def test_viewer_leads_and_hands_back():
    viewer, clock = following_viewer()
    assert viewer.handle(AskControl()) == [SendTo("c1", RequestControl(1))]
    assert viewer.handle(Received("c1", ControlState(2, "ana"))) == [
        LeaderChanged("ana", 2), Notify("leading")]
    assert viewer.state is ViewerState.LEADING
    assert viewer.handle(LocalPose(cam(seq=50))) == [
        SendTo("c1", cam(seq=1, t_ms=1000, epoch=2))]  # no Pong yet: stamped with local time
    assert viewer.handle(HandTo("bo")) == [SendTo("c1", GrantControl(2, "bo"))]
    assert viewer.handle(HandBack()) == [SendTo("c1", ReleaseControl(2))]
    assert viewer.handle(Received("c1", ControlState(3, "host"))) == [
        LeaderChanged("host", 3), Notify("following", ("host",))]
    assert viewer.state is ViewerState.FOLLOWING
    assert viewer.handle(Received("c1", ControlState(2, "ana"))) == [
        Ignored("stale ControlState of epoch 2 (we are at 3)")]
    assert viewer.state is ViewerState.FOLLOWING
    assert viewer.handle(LocalPose(cam())) == [Ignored("LocalPose while following")]


# ------------------------------------------------------------------ drop and rejoin
def test_host_keeps_a_dropped_viewers_place_and_takes_it_back():
    host, _ = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    stream_viewer(host, "c2", "bo")
    host.handle(Received("c1", RequestControl(1)))  # ana leads at epoch 2
    assert host.handle(Lost("c1")) == [
        StartTimer("grace:c1", 30.0), Broadcast(("c2",), ControlState(3, "host")),
        LeaderChanged("host", 3), Notify("dropped", ("ana", "30"))]
    assert host.slots["c1"].state is SlotState.DISCONNECTED
    assert host.handle(Connected("c3")) == [StartTimer("hello:c3", 5.0)]
    assert host.handle(Received("c3", hello("ana"))) == [
        CancelTimer("hello:c3"), CancelTimer("grace:c1"), SendTo("c3", HOST_HELLO),
        SendTo("c3", Welcome("ana")), SendTo("c3", OFFER)]
    assert "c1" not in host.slots
    assert host.handle(Received("c3", SceneHave(SHA))) == [
        SendTo("c3", ControlState(3, "host")), Notify("rejoined", ("ana",))]
    assert host.handle(TimerFired("grace:c1")) == [Ignored("timer 'grace:c1' is not running")]


def test_host_forgets_a_viewer_after_the_grace_period():
    host, _ = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    host.handle(Lost("c1"))
    assert host.handle(TimerFired("grace:c1")) == [Notify("left", ("ana", "did not come back"))]
    assert host.slots == {}


def test_host_detects_a_silent_viewer():
    host, clock = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    clock.t += 2000  # exactly the liveness timeout: still alive
    assert host.handle(TimerFired("tick")) == [StartTimer("tick", 0.5)]
    clock.t += 1
    assert host.handle(TimerFired("tick")) == [
        StartTimer("tick", 0.5), CloseConnection("c1"), StartTimer("grace:c1", 30.0),
        Notify("dropped", ("ana", "30"))]


def test_host_replaces_a_live_connection_by_the_same_viewers_new_one():
    host, _ = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    host.handle(Connected("c2"))
    assert host.handle(Received("c2", hello("ana"))) == [
        CancelTimer("hello:c2"), CloseConnection("c1"), SendTo("c2", HOST_HELLO),
        SendTo("c2", Welcome("ana")), SendTo("c2", OFFER)]
    assert list(host.slots) == ["c2"]


def test_viewer_rejoins_after_transport_loss():
    viewer, clock = following_viewer()
    assert viewer.handle(Lost("c1")) == [
        CancelTimer("tick"), StartTimer("rejoin", 0.25), Notify("reconnecting", ("0.25", "1"))]
    assert viewer.state is ViewerState.RECONNECT_WAIT
    assert viewer.handle(Received("c1", cam(epoch=1))) == [
        Ignored("Received from old connection 'c1'")]
    assert viewer.handle(TimerFired("rejoin")) == [Reconnect(), StartTimer("join", 4.0)]
    assert viewer.handle(Connected("c7")) == [SendTo("c7", hello("ana"))]
    clock.t = 1300
    assert viewer.handle(Received("c7", HOST_HELLO)) == [
        SendTo("c7", Ping(2, 1300)), StartTimer("tick", 0.5)]
    assert viewer.handle(Received("c7", OFFER)) == [
        CancelTimer("join"), Notify("reconnected"), SendTo("c7", SceneHave(SHA))]
    assert viewer.state is ViewerState.FOLLOWING and viewer.epoch == 1
    assert viewer.handle(Received("c7", ControlState(1, "host"))) == []  # nothing changed


def test_viewer_resumes_a_scene_transfer_after_rejoin():
    viewer, _ = make_viewer()
    for ev in (Join(), Connected("c1"), Received("c1", HOST_HELLO),
               Received("c1", OFFER), Received("c1", CHUNKS[0])):
        viewer.handle(ev)
    viewer.handle(Lost("c1"))
    viewer.handle(TimerFired("rejoin"))
    viewer.handle(Connected("c2"))
    viewer.handle(Received("c2", HOST_HELLO))
    assert viewer.handle(Received("c2", OFFER)) == [
        CancelTimer("join"), Notify("reconnected"), SendTo("c2", SceneAck(SHA, 1)),
        SceneProgress(16384, 40960)]
    viewer.handle(Received("c2", CHUNKS[1]))
    assert viewer.handle(Received("c2", CHUNKS[2]))[-1] == SceneReady(SHA, DATA)
    # and the host resumes from the ack: window 2 beyond chunk 1 -> chunks 1 and 2
    host, _ = make_host()
    host.handle(Share())
    host.handle(Connected("c2"))
    host.handle(Received("c2", hello("ana")))
    assert host.handle(Received("c2", SceneAck(SHA, 1))) == [
        SendTo("c2", CHUNKS[1]), SendTo("c2", CHUNKS[2])]


def test_viewer_rejoin_attempts_back_off_then_give_up():
    viewer, _ = following_viewer(rejoin_backoff_s=(0.25, 1.0))
    viewer.handle(Lost("c1"))
    viewer.handle(TimerFired("rejoin"))
    viewer.handle(Connected("c2"))  # ICE stuck: nothing more comes
    assert viewer.handle(TimerFired("join")) == [
        CloseConnection("c2"), StartTimer("rejoin", 1.0), Notify("reconnecting", ("1", "2"))]
    viewer.handle(TimerFired("rejoin"))
    assert viewer.handle(TimerFired("join")) == [Notify("gave_up")]
    assert viewer.state is ViewerState.FAILED


def test_viewer_notices_a_silent_host_and_reconnects():
    viewer, clock = following_viewer()
    clock.t += 2001
    assert viewer.handle(TimerFired("tick")) == [
        CloseConnection("c1"), StartTimer("rejoin", 0.25), Notify("reconnecting", ("0.25", "1"))]
    assert viewer.state is ViewerState.RECONNECT_WAIT


# ------------------------------------------------------------------ timeouts while joining
def test_join_timeout_before_any_connection():
    viewer, _ = make_viewer()
    viewer.handle(Join())
    assert viewer.handle(TimerFired("join")) == [Notify("join_failed")]
    assert viewer.state is ViewerState.FAILED


def test_join_timeout_with_ice_stuck_after_hello():
    viewer, _ = make_viewer()
    viewer.handle(Join())
    viewer.handle(Connected("c1"))
    viewer.handle(Received("c1", HOST_HELLO))
    assert viewer.handle(TimerFired("join")) == [
        Notify("join_failed"), CloseConnection("c1"), CancelTimer("tick")]
    assert viewer.handle(Received("c1", OFFER)) == [Ignored("SceneOffer while failed")]


def test_host_hello_timeout_closes_the_connection():
    host, _ = make_host()
    host.handle(Share())
    host.handle(Connected("c1"))
    assert host.handle(TimerFired("hello:c1")) == [CloseConnection("c1")]
    assert host.slots == {}


# ------------------------------------------------------------------ malformed and illegal input
def test_host_rejects_malformed_and_illegal_messages_without_crashing():
    host, _ = make_host(max_violations=3)
    host.handle(Share())
    assert host.handle(Received("zz", Ping(1, 1))) == [
        Ignored("Received for unknown connection 'zz'")]
    host.handle(Connected("c1"))
    assert host.receive_bytes("c1", b"garbage") == [
        ProtocolViolation("c1", "malformed message: wrong magic byte 0x67")]
    assert host.handle(Received("c1", cam(epoch=1))) == [
        ProtocolViolation("c1", "Pose not expected while connecting")]
    host.handle(Received("c1", hello("ana")))
    assert host.handle(Received("c1", SceneAck(b"\x00" * 32, 0))) == [
        ProtocolViolation("c1", "SceneAck names another scene")]
    # the 4th violation (max 3) expels the viewer
    assert host.handle(Received("c1", SceneAck(SHA, 9))) == [
        ProtocolViolation("c1", "SceneAck 9 beyond the 3 chunks"),
        SendTo("c1", Bye("too many protocol violations")), CloseConnection("c1")]
    assert host.slots == {}


def test_host_checks_scene_acks_and_stream_only_messages():
    host, _ = make_host()
    host.handle(Share())
    host.handle(Connected("c1"))
    host.handle(Received("c1", hello("ana")))
    host.handle(Received("c1", SceneAck(SHA, 2)))
    assert host.handle(Received("c1", SceneAck(SHA, 1))) == [
        ProtocolViolation("c1", "SceneAck went back from 2 to 1")]
    assert host.handle(Received("c1", RequestControl(1))) == [
        ProtocolViolation("c1", "RequestControl not expected while sending_scene")]
    host.handle(Received("c1", SceneHave(SHA)))
    assert host.handle(Received("c1", CHUNKS[0])) == [
        ProtocolViolation("c1", "SceneChunk not expected while streaming")]


@pytest.mark.parametrize("hello,reason", [
    (Hello(P, "ana", Role.HOST, vid("ana")), "expected a viewer"),
    (Hello(P + 1, "ana", V, vid("ana")), f"protocol {P + 1}; the host speaks {P}"),
    (Hello(P, "ana", V, bytes(16)), "a viewer needs a client id"),
])
def test_host_refuses_bad_hellos(hello, reason):
    host, _ = make_host()
    host.handle(Share())
    host.handle(Connected("c1"))
    assert host.handle(Received("c1", hello)) == [
        CancelTimer("hello:c1"), SendTo("c1", Bye(reason)), CloseConnection("c1")]
    assert host.slots == {}


def test_host_ignores_events_out_of_session():
    host, _ = make_host()
    assert host.handle(Connected("c1")) == [Ignored("Connected while idle")]
    assert host.handle(Received("c1", Ping(1, 1))) == [Ignored("Received while idle")]
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    assert host.handle(Stop()) == [
        SendTo("c1", Bye("the host ended the session")), CloseConnection("c1"),
        CancelTimer("tick"), Notify("session_ended")]
    assert host.handle(LocalPose(cam())) == [Ignored("LocalPose while closed")]
    assert host.handle(TimerFired("tick")) == [Ignored("timer 'tick' is not running")]


def test_host_turns_away_viewers_beyond_the_limit():
    host, _ = make_host(max_viewers=1)
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    assert host.handle(Connected("c2")) == [
        SendTo("c2", Bye("the session is full")), CloseConnection("c2"), Notify("full")]


def test_viewer_rejects_illegal_sequences():
    viewer, _ = make_viewer()
    viewer.handle(Join())
    viewer.handle(Connected("c1"))
    assert viewer.handle(Received("c1", OFFER)) == [
        ProtocolViolation("c1", "SceneOffer before the host's Hello")]
    viewer.handle(Received("c1", HOST_HELLO))
    viewer.handle(Received("c1", OFFER))
    assert viewer.handle(Received("c1", CHUNKS[1])) == [
        ProtocolViolation("c1", "scene chunk 1 arrived, expected 0")]
    assert viewer.handle(Received("c1", SceneChunk(0, b"short"))) == [
        ProtocolViolation("c1", "scene chunk 0 has 5 bytes, expected 16384")]
    assert viewer.handle(Received("c1", cam(epoch=1))) == [
        ProtocolViolation("c1", "Pose not expected while receiving_scene")]
    assert viewer.handle(Follow()) == [Ignored("Follow while receiving_scene")]
    assert viewer.receive_bytes("c1", b"\xc5\x02\x63") == [
        ProtocolViolation("c1", "malformed message: unknown message tag 99")]
    assert viewer.state is ViewerState.RECEIVING_SCENE


def test_viewer_refuses_a_corrupt_scene():
    viewer, _ = make_viewer()
    for ev in (Join(), Connected("c1"), Received("c1", HOST_HELLO),
               Received("c1", OFFER), Received("c1", CHUNKS[0]), Received("c1", CHUNKS[1])):
        viewer.handle(ev)
    bad = SceneChunk(2, b"\x00" * 8192)
    assert viewer.handle(Received("c1", bad)) == [
        SceneProgress(40960, 40960), SendTo("c1", Bye("scene hash mismatch")),
        Notify("scene_corrupt"), CloseConnection("c1"), CancelTimer("tick")]
    assert viewer.state is ViewerState.FAILED


def test_viewer_refuses_an_oversize_scene_and_an_incompatible_host():
    viewer, _ = make_viewer(max_scene_bytes=40000)
    for ev in (Join(), Connected("c1"), Received("c1", HOST_HELLO)):
        viewer.handle(ev)
    assert viewer.handle(Received("c1", OFFER)) == [
        CancelTimer("join"), SendTo("c1", Bye("scene too large")),
        Notify("scene_too_large", ("40960",)), CloseConnection("c1"), CancelTimer("tick")]
    other, _ = make_viewer()
    other.handle(Join())
    other.handle(Connected("c1"))
    assert other.handle(Received("c1", Hello(P + 1, "host", Role.HOST, bytes(16)))) == [
        SendTo("c1", Bye(f"host protocol {P + 1}, ours {P}")),
        Notify("incompatible", (f"host protocol {P + 1}, ours {P}",)), CloseConnection("c1"),
        CancelTimer("join")]


def test_viewer_bye_and_leave():
    viewer, _ = following_viewer()
    assert viewer.handle(Received("c1", Bye("the host ended the session"))) == [
        Notify("host_left", ("the host ended the session",)), CloseConnection("c1"),
        CancelTimer("tick")]
    assert viewer.state is ViewerState.CLOSED
    other, _ = following_viewer()
    assert other.handle(Leave()) == [
        SendTo("c1", Bye("viewer left")), Notify("session_ended"), CloseConnection("c1"),
        CancelTimer("tick")]


# ------------------------------------------------------------------ pose ordering and free look
def test_seq_comparison_wraps_around():
    assert seq_newer(0, 2**32 - 1) and seq_newer(5, 4) and not seq_newer(4, 5)
    assert not seq_newer(7, 7) and not seq_newer(2**31 + 5, 5)  # half a circle away: not newer


def test_pose_filter_rules():
    f = PoseFilter(100.0, epoch=2)
    assert f.check(cam(seq=5, t_ms=1000, epoch=2), 1100) is None  # 100 ms old: still shown
    assert f.check(cam(seq=4, t_ms=1090, epoch=2), 1100) == "pose seq 4 is not newer than 5"
    assert f.check(cam(seq=6, t_ms=999, epoch=2), 1100) == "pose is 101 ms old"
    assert f.check(cam(seq=7, t_ms=900, epoch=1), 1100) == "pose of epoch 1, control is at epoch 2"
    assert f.check(cam(seq=6, t_ms=0, epoch=2), None) is None  # offset unknown: no age check


def test_clock_estimate_trusts_the_fastest_round_trip():
    est = ClockEstimate()
    assert est.offset_ms is None and est.to_session(5) is None
    assert est.add(0, 5020, 40)  # rtt 40: offset 5020 - 20 = 5000
    assert est.add(100, 5108, 110)  # rtt 10: offset 5108 - 105 = 5003
    assert est.offset_ms == 5003 and est.to_session(200) == 5203
    assert est.uncertainty_ms == 6.0  # trusted rtt 10 / 2 + 1 ms of timestamp rounding
    assert not est.add(100, 0, 90)  # negative round trip: not ours


def test_viewer_shows_only_newer_and_recent_poses():
    viewer, clock = following_viewer()
    clock.t = 1010
    viewer.handle(Received("c1", Pong(1, 1000, 5005)))  # offset 4000 (see join test)
    clock.t = 1100  # session time 5100
    p = cam(seq=10, t_ms=5050, epoch=1)
    assert viewer.handle(Received("c1", p)) == [ShowPose(p)]
    assert viewer.handle(Received("c1", cam(seq=9, t_ms=5090, epoch=1))) == [
        Ignored("pose seq 9 is not newer than 10")]  # arrived after a newer one
    assert viewer.handle(Received("c1", cam(seq=11, t_ms=4999, epoch=1))) == [
        Ignored("pose is 101 ms old")]  # 5100 - 4999
    # the clock is known to +-6 ms (rtt 10 / 2 + 1), so the limit is 100 - 6 = 94 ms
    assert viewer.handle(Received("c1", cam(seq=12, t_ms=5005, epoch=1))) == [
        Ignored("pose is 95 ms old")]
    q = cam(seq=13, t_ms=5006, epoch=1)  # 94 ms old: shown
    assert viewer.handle(Received("c1", q)) == [ShowPose(q)]
    assert viewer.handle(Received("c1", cam(seq=14, t_ms=5099, epoch=2))) == [
        Ignored("pose of epoch 2, control is at epoch 1")]


def test_free_look_and_follow_snaps_back():
    viewer, _ = following_viewer()
    assert viewer.handle(LookAround()) == []
    assert viewer.state is ViewerState.FREE_LOOK
    p = cam(seq=3, t_ms=1000, epoch=1)
    assert viewer.handle(Received("c1", p)) == []  # remembered, not shown
    assert viewer.handle(Follow()) == [ShowPose(p)]
    assert viewer.state is ViewerState.FOLLOWING


def test_leaders_resend_a_still_camera():
    host, clock = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    host.handle(LocalPose(cam()))
    clock.t += 500
    host.handle(Received("c1", Ping(2, clock.t)))
    assert host.handle(TimerFired("tick")) == [
        Broadcast(("c1",), cam(seq=2, t_ms=1500, epoch=1)), StartTimer("tick", 0.5)]
    viewer, vclock = following_viewer()
    viewer.handle(Received("c1", ControlState(2, "ana")))
    viewer.handle(LocalPose(cam()))
    vclock.t += 500
    viewer.handle(Received("c1", Pong(1, 1000, 1000)))  # keeps the host heard
    assert viewer.handle(TimerFired("tick")) == [
        SendTo("c1", Ping(2, 1500)), SendTo("c1", cam(seq=2, t_ms=1250, epoch=2)),
        StartTimer("tick", 0.5)]  # offset -250: 1000 - (1000 + 1500)/2, so 1500 -> 1250


# ------------------------------------------------------------------ never crash
def _events(pose_epochs=st.integers(0, 4)):
    conns = st.sampled_from(["c1", "c2", "c3"])
    msgs = st.one_of(
        st.just(hello("ana")), st.just(hello("bo")), st.just(HOST_HELLO),
        st.just(Welcome("ana")), st.just(Welcome("bo")), st.just(hello("ana", ID_B)),
        st.just(OFFER), st.sampled_from(CHUNKS), st.builds(SceneAck, st.just(SHA),
                                                           st.integers(0, 5)),
        st.just(SceneHave(SHA)), st.builds(RequestControl, st.integers(0, 4)),
        st.builds(ReleaseControl, st.integers(0, 4)),
        st.builds(GrantControl, st.integers(0, 4), st.sampled_from(["ana", "bo", "host"])),
        st.builds(ControlState, st.integers(0, 4), st.sampled_from(["ana", "bo", "host"])),
        st.builds(lambda s, e: cam(seq=s, epoch=e, t_ms=1000), st.integers(0, 5), pose_epochs),
        st.just(Ping(1, 1000)), st.just(Pong(1, 1000, 1000)), st.just(Bye("x")))
    return st.one_of(
        st.builds(Received, conns, msgs), st.builds(Connected, conns), st.builds(Lost, conns),
        st.builds(Malformed, conns, st.just("x")),
        st.builds(TimerFired, st.sampled_from(["tick", "join", "rejoin", "hello:c1",
                                               "grace:c1", "hello:c2", "bogus:c9"])),
        st.sampled_from([Share(), Stop(), TakeControl(), GrantTo("ana"), Join(), Leave(),
                         Follow(), LookAround(), AskControl(), HandBack(), HandTo("bo"),
                         LocalPose(cam())]),
        st.builds(lambda c, b: ("bytes", c, b), conns, st.binary(max_size=40)))


def _joined_pair() -> tuple[HostMachine, FakeClock, ViewerMachine, FakeClock]:
    host, clock = make_host()
    host.handle(Share())
    stream_viewer(host, "c1", "ana")
    viewer, vclock = following_viewer()
    return host, clock, viewer, vclock


@settings(max_examples=150, deadline=None)
@given(st.booleans(), st.lists(_events(), max_size=40))
def test_machines_never_raise_on_any_event_sequence(joined, events):
    if joined:  # start deep in the protocol, where most rows are
        host, clock, viewer, vclock = _joined_pair()
    else:
        (host, clock), (viewer, vclock) = make_host(), make_viewer()
    known = {Broadcast, CancelTimer, CloseConnection, ControlRequested, Ignored, LeaderChanged,
             Notify, ProtocolViolation, Reconnect, SceneProgress, SceneReady, SendTo, ShowPose,
             StartTimer}
    for ev in events:
        clock.t += 100
        vclock.t += 100
        for machine in (host, viewer):
            if isinstance(ev, tuple):
                effects = machine.receive_bytes(ev[1], ev[2])
            else:
                effects = machine.handle(ev)
            assert {type(e) for e in effects} <= known
            for e in effects:
                if isinstance(e, Notify):
                    assert e.text()  # every key has a text and the right number of args
        assert all(s.state is not SlotState.GONE for s in host.slots.values())
        assert host.epoch >= 1 and (host.leader == "host" or any(
            s.name == host.leader for s in host.slots.values()))
