"""Session runtime: wires the pure machines (host_machine, viewer_machine) to the wormhole and
the aiortc links. `EffectRunner` is the one place where effects are carried out (SendTo,
Broadcast, timers, CloseConnection); every other effect goes to the owner's observer
(``on_effect(effect)``: ShowPose, Notify, LeaderChanged, SceneProgress, ...), together with
the runtime's own events (Invited, InviteFailed, SceneUnpacked, JoinFailed).

Flow: the host allocates one wormhole per invitation (``invite() -> code``). A viewer claims the
code, both wait for key confirmation, then the viewer sends a WebRTC offer and the host answers
with a new PeerLink (connection id ``c1``, ``c2``, ...). When both data channels are open the
runtime feeds ``Connected`` and the machines take over (Hello, scene, poses). On a
``Reconnect`` effect the viewer sends a fresh offer through the same wormhole (attempt n+1):
rejoining needs no new code. The scene arrives before poses (machines' protocol), lands in a
`SceneCache` keyed by SHA-256 and is unpacked with package.unpack_scene into the viewer's
output folder.

Thread affinity: one asyncio loop per session object; only the wormhole calls hop to the
Twisted thread (signalling.py). Clocks: ``clock_ms`` is time.monotonic in integer ms.
"""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from ...io.atomic import atomic_write_bytes
from . import codec
from .host_machine import HostMachine
from .machines import (CancelTimer, CloseConnection, Connected, GrantTo, Join, Leave, LocalPose,
                       Lost, Reconnect, SceneReady, SendTo, Broadcast, SessionConfig, Share,
                       StartTimer, Stop, TakeControl, TimerFired, decode_event)
from .package import PackageError, unpack_scene
from .signalling import BadSignal, Signal, SignallingError, WormholeLink, WrongCodeError
from .transport import PeerLink, TransportConfig
from .viewer_machine import ViewerMachine

log = logging.getLogger("cloudstudio.session")


def clock_ms() -> int:
    return int(time.monotonic() * 1000)


@dataclass(frozen=True)
class Invited:
    code: str


@dataclass(frozen=True)
class InviteFailed:
    code: str
    reason: str


@dataclass(frozen=True)
class SceneUnpacked:
    folder: Path


@dataclass(frozen=True)
class JoinFailed:
    reason: str


class EffectRunner:
    """Feed a machine events and carry out its effects, in order (the only effect executor)."""

    def __init__(self, machine: Any, links: dict[str, PeerLink],
                 observer: Callable[[Any], None]) -> None:
        self.machine, self.links, self.observer = machine, links, observer
        self.timers: dict[str, asyncio.TimerHandle] = {}
        self.closing: set[asyncio.Task] = set()

    def feed(self, event: Any) -> None:
        for effect in self.machine.handle(event):
            self._execute(effect)

    def _send(self, peer: str, msg: codec.Message) -> None:
        link = self.links.get(peer)
        if link is not None:
            link.send(codec.encode(msg), pose=isinstance(msg, codec.Pose))

    def _execute(self, eff: Any) -> None:
        if isinstance(eff, SendTo):
            self._send(eff.peer, eff.msg)
        elif isinstance(eff, Broadcast):
            frame = codec.encode(eff.msg)
            for peer in eff.peers:
                link = self.links.get(peer)
                if link is not None:
                    link.send(frame, pose=isinstance(eff.msg, codec.Pose))
        elif isinstance(eff, StartTimer):
            self._cancel(eff.name)
            self.timers[eff.name] = asyncio.get_running_loop().call_later(
                eff.seconds, self._fire, eff.name)
        elif isinstance(eff, CancelTimer):
            self._cancel(eff.name)
        elif isinstance(eff, CloseConnection):
            link = self.links.pop(eff.peer, None)
            if link is not None:
                self.spawn(link.close())
        self.observer(eff)

    def _fire(self, name: str) -> None:
        self.timers.pop(name, None)
        self.feed(TimerFired(name))

    def _cancel(self, name: str) -> None:
        handle = self.timers.pop(name, None)
        if handle is not None:
            handle.cancel()

    def spawn(self, coro: Any) -> asyncio.Task:
        task = asyncio.ensure_future(coro)
        self.closing.add(task)
        task.add_done_callback(self.closing.discard)
        return task

    async def shutdown(self) -> None:
        for name in list(self.timers):
            self._cancel(name)
        for peer in list(self.links):
            await self.links.pop(peer).close()
        for task in list(self.closing):
            task.cancel()


class SceneCache:
    """Received scene packages, one file `<sha256 hex>.zip` per scene, verified on lookup."""

    def __init__(self, folder: Path | str) -> None:
        self.folder = Path(folder)
        self.folder.mkdir(parents=True, exist_ok=True)
        self._verified: set[bytes] = set()

    def path(self, sha: bytes) -> Path:
        return self.folder / f"{sha.hex()}.zip"

    def has(self, sha: bytes) -> bool:
        if sha in self._verified:
            return True
        p = self.path(sha)
        if p.is_file() and hashlib.sha256(p.read_bytes()).digest() == sha:
            self._verified.add(sha)
            return True
        return False

    def put(self, sha: bytes, data: bytes) -> None:
        if hashlib.sha256(data).digest() != sha:
            raise PackageError("The received scene does not match its hash.",
                               "Ask the host to share again.")
        atomic_write_bytes(self.path(sha), data)
        self._verified.add(sha)

    def get(self, sha: bytes) -> bytes:
        return self.path(sha).read_bytes()


class HostSession:
    """The sharing side: one HostMachine, one wormhole per invitation, one PeerLink per viewer."""

    def __init__(self, scene: Any, *, mailbox_url: str, transport: TransportConfig,
                 config: SessionConfig | None = None, name: str = "host",
                 on_effect: Callable[[Any], None] = lambda e: None,
                 grant_policy: Callable[[str], bool] = lambda n: False,
                 reinvite: bool = False) -> None:
        self.mailbox_url, self.transport, self.on_effect = mailbox_url, transport, on_effect
        self.machine = HostMachine(name, scene, clock_ms, config, grant_policy)
        self.links: dict[str, PeerLink] = {}
        self.runner = EffectRunner(self.machine, self.links, on_effect)
        self.wormholes: list[WormholeLink] = []
        self.offers_received = 0
        self.reinvite = reinvite  # open a fresh invitation whenever one is used or burned
        self._ids = itertools.count(1)

    def start(self) -> None:
        self.runner.feed(Share())

    async def invite(self) -> str:
        wh = WormholeLink(self.mailbox_url)
        code = await wh.allocate()
        self.wormholes.append(wh)
        self.runner.spawn(self._serve(wh))
        self.on_effect(Invited(code))
        return code

    async def _serve(self, wh: WormholeLink) -> None:
        try:
            await wh.verified()
        except (WrongCodeError, SignallingError) as exc:
            self.on_effect(InviteFailed(wh.code, str(exc)))
            await wh.close()
            if self.reinvite:
                await self.invite()
            return
        if self.reinvite:
            self.runner.spawn(self.invite())
        while True:
            try:
                sig = await wh.receive()
            except BadSignal as exc:
                log.warning("invitation %s: %s", wh.code, exc)
                continue
            except (SignallingError, WrongCodeError) as exc:
                log.info("invitation %s ended: %s", wh.code, exc)
                return
            if sig.kind == "offer":
                self.offers_received += 1
                await self._answer(wh, sig)

    async def _answer(self, wh: WormholeLink, sig: Signal) -> None:
        peer = f"c{next(self._ids)}"
        link = PeerLink(self.transport, lambda d: self.runner.feed(decode_event(peer, d)),
                        lambda: self._lost(peer))
        try:
            answer = await link.accept(sig.sdp)
        except Exception as exc:  # noqa: BLE001 - a bad SDP from an authenticated peer
            log.warning("offer %d refused: %s", sig.attempt, exc)
            await link.close()
            return
        await wh.send(Signal("answer", answer, sig.attempt))
        self.runner.spawn(self._open(peer, link))

    async def _open(self, peer: str, link: PeerLink) -> None:
        try:
            await link.opened()
        except asyncio.TimeoutError:
            await link.close()
            return
        self.links[peer] = link
        self.runner.feed(Connected(peer))
        link.start_delivery()

    def _lost(self, peer: str) -> None:
        if self.links.pop(peer, None) is not None:
            self.runner.feed(Lost(peer))

    # user actions (call on the session's loop)
    def local_pose(self, pose: codec.Pose) -> None:
        self.runner.feed(LocalPose(pose))

    def grant_to(self, name: str) -> None:
        self.runner.feed(GrantTo(name))

    def take_control(self) -> None:
        self.runner.feed(TakeControl())

    async def stop(self) -> None:
        self.runner.feed(Stop())
        await asyncio.sleep(0.05)  # let the Byes leave before the links close
        await self.runner.shutdown()
        for wh in self.wormholes:
            await wh.close()


class ViewerSession:
    """The joining side: claims the code, offers, receives and unpacks the scene, follows."""

    def __init__(self, code: str, *, name: str, mailbox_url: str, transport: TransportConfig,
                 cache: SceneCache, out_dir: Path | str, config: SessionConfig | None = None,
                 on_effect: Callable[[Any], None] = lambda e: None) -> None:
        self.code, self.transport, self.on_effect = code, transport, on_effect
        self.cache, self.out_dir = cache, Path(out_dir)
        self.machine = ViewerMachine(name, clock_ms, cache, config)
        self.links: dict[str, PeerLink] = {}
        self.runner = EffectRunner(self.machine, self.links, self._observe)
        self.wormhole = WormholeLink(mailbox_url)
        self.attempt = 0
        self.scene_folder: Path | None = None

    async def join(self, verify_timeout_s: float = 5.0) -> None:
        """Claim the code and connect. Raises WrongCodeError / SignallingError on failure."""
        self.runner.feed(Join())
        try:
            await self.wormhole.claim(self.code)
            await self.wormhole.verified(verify_timeout_s)
        except (WrongCodeError, SignallingError, asyncio.TimeoutError, ValueError) as exc:
            self.on_effect(JoinFailed(str(exc) or type(exc).__name__))
            self.runner.feed(Leave("could not join"))
            await self.wormhole.close()
            raise
        self.runner.spawn(self._connect())

    async def _connect(self) -> None:
        self.attempt += 1
        attempt, peer = self.attempt, f"h{self.attempt}"
        link = PeerLink(self.transport, lambda d: self.runner.feed(decode_event(peer, d)),
                        lambda: self._lost(peer))
        try:
            await self.wormhole.send(Signal("offer", await link.offer(), attempt))
            while True:
                sig = await self.wormhole.receive(self.transport.open_timeout_s)
                if sig.kind == "answer" and sig.attempt == attempt:
                    break
            await link.finish(sig.sdp)
            await link.opened()
        except (asyncio.TimeoutError, SignallingError, ValueError) as exc:
            log.info("connection attempt %d failed: %r", attempt, exc)
            await link.close()
            if attempt == self.attempt:
                self.runner.feed(Lost(peer))
            return
        if attempt != self.attempt:  # overtaken by a newer attempt
            await link.close()
            return
        self.links[peer] = link
        self.runner.feed(Connected(peer))
        link.start_delivery()

    def _lost(self, peer: str) -> None:
        if self.links.pop(peer, None) is not None:
            self.runner.feed(Lost(peer))

    def _observe(self, eff: Any) -> None:
        if isinstance(eff, Reconnect):
            self.runner.spawn(self._connect())
        elif isinstance(eff, SceneReady):
            self._store_scene(eff)
        self.on_effect(eff)

    def _store_scene(self, eff: SceneReady) -> None:
        try:
            if eff.data is not None:
                self.cache.put(eff.sha256, eff.data)
            target = self.out_dir / f"scene-{eff.sha256.hex()[:16]}"
            if not target.exists():
                self.out_dir.mkdir(parents=True, exist_ok=True)
                unpack_scene(eff.data if eff.data is not None else self.cache.get(eff.sha256),
                             target, expected_sha256=eff.sha256)
            self.scene_folder = target
            self.on_effect(SceneUnpacked(target))
        except PackageError as exc:
            log.warning("unusable scene: %s", exc)
            asyncio.get_running_loop().call_soon(self.runner.feed, Leave("unusable scene"))

    # user actions (call on the session's loop)
    def current_link(self) -> PeerLink | None:
        return self.links.get(self.machine.conn) if self.machine.conn else None

    def feed(self, event: Any) -> None:
        self.runner.feed(event)

    async def leave(self) -> None:
        self.runner.feed(Leave())
        await asyncio.sleep(0.05)
        await self.runner.shutdown()
        await self.wormhole.close()
