"""Session over real sockets on 127.0.0.1 only: local mailbox server, aiortc links, 3 viewers.

Network rule: the mailbox listens on 127.0.0.1, ICE servers are [] and aioice gathers only
127.0.0.1 host candidates (TransportConfig.host_addresses); each test asserts that no link was
given a STUN/TURN server and that every nominated ICE pair is loopback-to-loopback.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
from pathlib import Path

import pytest

from cloudstudio.editor.session import codec
from cloudstudio.editor.session.machines import (BytesScene, HandBack, LeaderChanged, LocalPose,
                                                 Notify, SessionConfig, ShowPose)
from cloudstudio.editor.session.package import pack_scene
from cloudstudio.editor.session.runtime import (HostSession, SceneCache, SceneUnpacked,
                                                ViewerSession)
from cloudstudio.editor.session.signalling import LocalMailbox, Signal, WrongCodeError
from cloudstudio.editor.session.transport import TransportConfig
from cloudstudio.editor.session.viewer_machine import ViewerState

pytest.importorskip("aiortc")
pytest.importorskip("wormhole_mailbox_server")

LOOPBACK = TransportConfig(ice_servers=(), host_addresses=("127.0.0.1",), open_timeout_s=5.0)


def make_project(root: Path) -> Path:
    proj = root / "project"
    (proj / "model").mkdir(parents=True)
    (proj / "project.json").write_text(json.dumps({"schema": 1, "name": "room"}))
    # 300 000 random bytes: incompressible, so the package needs ceil(~300 kB / 16384) = 19 chunks
    (proj / "model" / "checkpoint.pt").write_bytes(os.urandom(300_000))
    (proj / "frames").mkdir()
    (proj / "frames" / "secret.png").write_bytes(b"not for viewers")  # not whitelisted
    return proj


def pose(x: float) -> codec.Pose:
    return codec.Pose(0, 0, 0, (x, 0.5, -1.0), (1.0, 0.0, 0.0, 0.0), 500.0, 500.0, 320.0, 240.0,
                      640, 480)


class Log(list):
    def shown(self) -> list[codec.Pose]:
        return [e.pose for e in self if isinstance(e, ShowPose)]

    def notes(self) -> list[tuple[str, tuple]]:
        return [(e.key, e.args) for e in self if isinstance(e, Notify)]


async def until(cond, timeout_s: float, what: str) -> float:
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.02)
    return time.monotonic() - t0


def assert_loopback_only(*sessions) -> None:
    for s in sessions:
        for link in s.links.values():
            assert link.ice_servers_in_use() == (None, None)
            local, remote, *_ = link.selected_pair()
            assert local[0] == "127.0.0.1" and remote[0] == "127.0.0.1"


async def stream(host: HostSession, stop: asyncio.Event, start_x: float = 0.0) -> None:
    x = start_x
    while not stop.is_set():
        x += 0.01
        if host.machine.leader == host.machine.name:
            host.local_pose(pose(x))
        await asyncio.sleep(1 / 60)


def test_three_viewers_scene_control_and_rejoin(tmp_path: Path) -> None:
    data = pack_scene(make_project(tmp_path))
    scene = BytesScene(data, "room")

    async def main() -> None:
        mailbox = await LocalMailbox().start()
        hlog = Log()
        host = HostSession(scene, mailbox_url=mailbox.url, transport=LOOPBACK,
                           on_effect=hlog.append)
        host.start()
        # viewer 2 has the scene cached already: it must not be sent again
        cache2 = SceneCache(tmp_path / "cache2")
        cache2.put(scene.sha256, data)
        viewers, logs = [], []
        for i in (1, 2, 3):
            code = await host.invite()
            logs.append(Log())
            cache = cache2 if i == 2 else SceneCache(tmp_path / f"cache{i}")
            viewers.append(ViewerSession(code, name=f"viewer{i}", mailbox_url=mailbox.url,
                                         transport=LOOPBACK, cache=cache,
                                         out_dir=tmp_path / f"out{i}", on_effect=logs[-1].append))
        stop = asyncio.Event()
        streamer = asyncio.ensure_future(stream(host, stop))
        t0 = time.monotonic()
        await asyncio.gather(*(v.join() for v in viewers))
        for lg in logs:
            await until(lambda lg=lg: lg.shown(), 5.0, "a first mirrored pose")
        join_s = time.monotonic() - t0
        assert join_s < 5.0  # 3 joins at once on 2 shared cores; the bench reports the figure
        assert_loopback_only(host, *viewers)

        # scene: unpacked byte-identical, whitelist only, hash-checked; viewer2 used its cache
        for v, lg in zip(viewers, logs):
            folder = next(e.folder for e in lg if isinstance(e, SceneUnpacked))
            assert (folder / "model" / "checkpoint.pt").read_bytes() == \
                (tmp_path / "project" / "model" / "checkpoint.pt").read_bytes()
            assert not (folder / "frames").exists()
        assert viewers[0].cache.has(scene.sha256)
        chunks_to = {p: link.stats.sent for p, link in host.links.items()}
        names = {s.peer: s.name for s in host.machine.slots.values()}
        by_name = {names[p]: n for p, n in chunks_to.items()}
        # viewer1 got >= 19 chunks + Hello + offer; viewer2 (cached) only a handful of frames
        assert by_name["viewer1"] >= scene.n_chunks + 2
        assert by_name["viewer2"] < scene.n_chunks

        # mirrored poses are the host's (position x rises along the host's path)
        shown = logs[0].shown()
        assert all(p.epoch == 1 for p in shown)
        assert [p.seq for p in shown] == sorted(p.seq for p in shown)

        # control hand-off: host -> viewer1; viewer1's camera reaches viewers 2 and 3
        host.grant_to("viewer1")
        await until(lambda: viewers[0].machine.state is ViewerState.LEADING, 2.0, "leading")
        n2, n3 = len(logs[1].shown()), len(logs[2].shown())
        for k in range(10):
            viewers[0].feed(LocalPose(pose(100.0 + k)))
            await asyncio.sleep(1 / 60)
        await until(lambda: any(p.position[0] >= 100.0 for p in logs[1].shown()[n2:]), 2.0,
                    "viewer1's pose at viewer2")
        await until(lambda: any(p.position[0] >= 100.0 for p in logs[2].shown()[n3:]), 2.0,
                    "viewer1's pose at viewer3")
        assert any(isinstance(e, LeaderChanged) and e.leader == "viewer1" and e.epoch == 2
                   for e in logs[2])
        viewers[0].feed(HandBack())
        await until(lambda: host.machine.leader == "host" and host.machine.epoch == 3, 2.0,
                    "control back at the host")

        # viewer3's network drops: both sides notice by liveness, it rejoins without a code
        n_offers = host.offers_received
        viewers[2].current_link().sever()
        t_cut = time.monotonic()
        await until(lambda: ("rejoined", ("viewer3",)) in hlog.notes(), 8.0, "rejoin")
        rejoin_s = time.monotonic() - t_cut
        assert rejoin_s <= 5.0
        assert host.offers_received == n_offers + 1  # a fresh offer through the same wormhole
        n3 = len(logs[2].shown())
        await until(lambda: len(logs[2].shown()) > n3 + 5, 3.0, "poses after the rejoin")
        assert viewers[2].machine.state is ViewerState.FOLLOWING

        stop.set()
        await streamer
        await host.stop()
        await until(lambda: all(v.machine.state is ViewerState.CLOSED for v in viewers), 3.0,
                    "everyone told the session ended")
        for v in viewers:
            await v.leave()
        await mailbox.stop()

    asyncio.run(main())


def test_wrong_code_rejected_fast_with_no_data(tmp_path: Path) -> None:
    scene = BytesScene(pack_scene(make_project(tmp_path)), "room")

    async def main() -> None:
        mailbox = await LocalMailbox().start()
        hlog = Log()
        host = HostSession(scene, mailbox_url=mailbox.url, transport=LOOPBACK,
                           on_effect=hlog.append)
        host.start()
        code = await host.invite()
        nameplate = code.split("-")[0]
        vlog = Log()
        viewer = ViewerSession(f"{nameplate}-wrong-words", name="intruder",
                               mailbox_url=mailbox.url, transport=LOOPBACK,
                               cache=SceneCache(tmp_path / "c"), out_dir=tmp_path / "o",
                               on_effect=vlog.append)
        t0 = time.monotonic()
        with pytest.raises(WrongCodeError):
            await viewer.join()
        assert time.monotonic() - t0 <= 1.0
        await until(lambda: any(type(e).__name__ == "InviteFailed" for e in hlog), 2.0,
                    "the host sees the burned code")
        # nothing reached the host: no offer, no link, no slot; the viewer made no link
        assert host.offers_received == 0 and not host.links and not host.machine.slots
        assert not viewer.links and viewer.attempt == 0
        # the burned code cannot be used afterwards, even with the right words
        late = ViewerSession(code, name="late", mailbox_url=mailbox.url, transport=LOOPBACK,
                             cache=SceneCache(tmp_path / "c2"), out_dir=tmp_path / "o2")
        with pytest.raises(asyncio.TimeoutError):  # nobody holds that nameplate any more
            await late.join(verify_timeout_s=1.0)
        assert host.offers_received == 0
        await host.stop()
        await mailbox.stop()

    asyncio.run(main())


def test_signal_decoding_rejects_junk() -> None:
    sig = Signal("offer", "v=0", 3)
    assert Signal.decode(sig.encode()) == sig
    assert sig.encode() == b'{"attempt": 3, "kind": "offer", "sdp": "v=0"}'
    from cloudstudio.editor.session.signalling import BadSignal
    for junk in (b"", b"\xff", b"[]", b'{"kind": "offer", "sdp": "x"}',
                 b'{"attempt": true, "kind": "offer", "sdp": "x"}',
                 b'{"attempt": 1, "kind": "bye", "sdp": "x"}', b" " * 70_000):
        with pytest.raises(BadSignal):
            Signal.decode(junk)


def test_bench_session_writes_the_keys(tmp_path: Path) -> None:
    import argparse
    from cloudstudio.bench.cli import add_session_parser
    from cloudstudio.editor.session.cli_commands import add_parsers
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    add_parsers(sub)
    bsub = sub.add_parser("bench").add_subparsers(dest="suite", required=True)
    add_session_parser(bsub)
    out = tmp_path / "s.json"
    args = parser.parse_args(["bench", "session", "--viewers", "2", "--seconds", "1",
                              "--scene-mb", "0.5", "--json", str(out)])
    assert args.func(args) == 0
    rec = json.loads(out.read_text())
    assert list(rec)[:7] == ["viewers", "join_seconds", "pose_latency_ms_p50",
                             "pose_latency_ms_p99", "scene_mb_per_s", "rejoin_seconds",
                             "lost_control_messages"]  # the keys scripted checks read come first
    assert rec["poses_over_100ms"] == 0 and rec["pose_latency_ms_max"] >= rec["pose_latency_ms_p99"]
    assert rec["viewers"] == 2 and rec["lost_control_messages"] == 0
    assert 0 < rec["pose_latency_ms_p50"] <= rec["pose_latency_ms_p99"] < 100  # loose: shared CPU
    assert 0 < rec["join_seconds"] < 10 and 0 < rec["rejoin_seconds"] < 10
    assert rec["scene_mb_per_s"] > 0

    join = parser.parse_args(["join", "7-guitar-sunset", "--out", str(tmp_path / "o"),
                              "--follow-log", "f.jsonl", "--ice", "none", "--loopback"])
    assert (join.code, join.follow_log, join.loopback) == ("7-guitar-sunset", "f.jsonl", True)
    from cloudstudio.editor.session.transport import ice_servers
    from cloudstudio.editor.session.transport import IceServer
    assert ice_servers(["none"]) == ()
    assert ice_servers(["turn:10.0.0.1:3478?user=u&password=p"]) == (
        IceServer("turn:10.0.0.1:3478", "u", "p"),)
    host = parser.parse_args(["host", "proj", "--mailbox", "ws://127.0.0.1:1/v1"])
    assert host.project == "proj" and host.mailbox == "ws://127.0.0.1:1/v1"


SOAK_S = float(os.environ.get("CLOUDSTUDIO_SESSION_SOAK_S", "20"))


@pytest.mark.slow  # 16 aiortc viewers on 2 shared cores: ~20-40 s to join, then SOAK_S
def test_sixteen_viewers_with_one_name_stay_connected(tmp_path: Path) -> None:
    """Issue 21: viewers were identified by name, so two default names evicted each other
    forever (8 viewers: 217 reconnects in 30 s). Now 16 viewers all called "viewer" keep their
    links for SOAK_S seconds (20 by default; CLOUDSTUDIO_SESSION_SOAK_S=300 is the issue's
    5-minute target) with 0 drops and 0 reconnects, each under its own label."""
    data = pack_scene(make_project(tmp_path))
    scene = BytesScene(data, "room")
    n = 16

    async def main() -> None:
        mailbox = await LocalMailbox().start()
        hlog = Log()
        host = HostSession(scene, mailbox_url=mailbox.url, transport=LOOPBACK,
                           config=SessionConfig(max_viewers=n), on_effect=hlog.append)
        host.start()
        cache = SceneCache(tmp_path / "cache")
        cache.put(scene.sha256, data)  # the soak is about identity, not 16 scene transfers
        viewers, logs = [], []
        for i in range(n):
            code = await host.invite()
            logs.append(Log())
            viewers.append(ViewerSession(code, name="viewer", mailbox_url=mailbox.url,
                                         transport=LOOPBACK, cache=cache,
                                         out_dir=tmp_path / f"out{i}", on_effect=logs[-1].append))
        stop = asyncio.Event()

        async def camera() -> None:  # 10 Hz is enough here: a still camera is re-sent anyway
            x = 0.0
            while not stop.is_set():
                x += 0.01
                host.local_pose(pose(x))
                await asyncio.sleep(0.1)

        streamer = asyncio.ensure_future(camera())
        for v in viewers:  # one at a time: 16 DTLS handshakes at once starve 2 cores
            await v.join()
            await until(lambda v=v: v.machine.state is ViewerState.FOLLOWING, 30.0, "following")
        assert_loopback_only(host, *viewers)
        labels = sorted(v.machine.label for v in viewers)
        assert labels == sorted(["viewer"] + [f"viewer ({k})" for k in range(2, n + 1)])
        assert len({v.machine.client_id for v in viewers}) == n

        bad = ("reconnecting", "reconnected", "gave_up", "host_left", "join_failed")
        shown_before = [len(lg.shown()) for lg in logs]
        t_end = time.monotonic() + SOAK_S
        while time.monotonic() < t_end:
            await asyncio.sleep(0.5)
            assert [v.machine.state for v in viewers] == [ViewerState.FOLLOWING] * n
            assert not [k for lg in logs for k, _ in lg.notes() if k in bad]
            assert not [k for k, _ in hlog.notes() if k in ("dropped", "rejoined", "left")]
        assert host.offers_received == n  # one offer each: nobody reconnected
        streaming = [s for s in host.machine.slots.values() if s.state.value == "streaming"]
        assert len(streaming) == n
        assert all(len(lg.shown()) > k for lg, k in zip(logs, shown_before))  # still mirrored

        stop.set()
        await streamer
        await host.stop()
        for v in viewers:
            await v.leave()
        await mailbox.stop()

    asyncio.run(main())
