"""Signalling for a session: a magic-wormhole per invitation carries the WebRTC offer/answer.

Why a wormhole: the short code (``7-guitar-sunset``) feeds SPAKE2, so both sides derive one key
only if they typed the same code; a wrong code fails with WrongCodeError within a mailbox round
trip (~0.3 s) and burns the code. The offer/answer SDPs (which carry the DTLS fingerprints and the
ICE candidates, i.e. addresses) are sent only after the peer proved the key (``get_versions``
fires once the peer's first encrypted message decrypted), so the encrypted WebRTC connection is
bound to the code and a wrong code learns nothing. No dilation (no ``noiseprotocol``): the
wormhole carries only a few small JSON messages.

The wormhole stays open for the whole session: when a viewer's transport drops it sends a fresh
offer through the same wormhole and the host answers, so a rejoin needs no new code (the
mailbox server keeps the mailbox while both sides hold it; the client reconnects its websocket
by itself after a network drop).

Threads: magic-wormhole is Twisted code. Twisted runs here in ONE daemon thread per process
(``reactor.run`` without signal handlers, started on first use), and every call into Twisted is
posted there with ``reactor.callFromThread``; Deferred results come back to the caller's asyncio
loop with ``loop.call_soon_threadsafe``. This keeps any number of asyncio loops (aiortc's, one
per test) independent of the reactor, which can only be installed once per process (the
alternative, ``asyncioreactor.install(loop)``, would tie the whole process to one asyncio loop).
It is hand-written (about 30 lines) rather than crochet because crochet's EventualResult blocks
a thread per wait, and an asyncio caller wants an awaitable.

Messages (wormhole plaintext): UTF-8 JSON objects ``{"kind": "offer"|"answer", "sdp": str,
"attempt": int}`` of at most MAX_SIGNAL_BYTES, validated on receipt (never evaluated).
"""

from __future__ import annotations

import asyncio
import json
import re
import threading
from dataclasses import dataclass
from typing import Any, Callable

APPID = "cloudstudio.example/session/v1"
MAX_SIGNAL_BYTES = 64 * 1024
CODE_RE = re.compile(r"^[0-9]+(-[a-z]+)+$")
PUBLIC_MAILBOX = "ws://relay.magic-wormhole.io:4000/v1"  # the product default; tests pass theirs

_reactor_lock = threading.Lock()
_reactor_thread: threading.Thread | None = None


class WrongCodeError(Exception):
    """The other side used a different code (SPAKE2 key mismatch); the code is burned."""


class SignallingError(Exception):
    """The mailbox server could not be reached, or the peer sent an invalid message."""


class BadSignal(SignallingError):
    """One invalid message from the (authenticated) peer: reported, the wormhole stays open."""


def reactor():
    """Twisted's global reactor, running in its own daemon thread (started once)."""
    global _reactor_thread
    from twisted.internet import reactor as r
    with _reactor_lock:
        if _reactor_thread is None:
            _reactor_thread = threading.Thread(
                target=r.run, kwargs={"installSignalHandlers": False},
                name="twisted-reactor", daemon=True)
            _reactor_thread.start()
    return r


def _settle(fut: asyncio.Future, ok: bool, value: Any) -> None:
    if not fut.done():
        fut.set_result(value) if ok else fut.set_exception(value)


async def in_reactor(fn: Callable[..., Any], *args: Any) -> Any:
    """Run fn(*args) in the reactor thread; await its result (a Deferred is waited for)."""
    from twisted.internet import defer
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def back(ok: bool, value: Any) -> None:
        try:
            loop.call_soon_threadsafe(_settle, fut, ok, value)
        except RuntimeError:  # the asyncio loop is gone: nobody waits any more
            pass

    def start() -> None:
        d = defer.maybeDeferred(fn, *args)
        d.addCallbacks(lambda v: back(True, v), lambda f: back(False, f.value))

    reactor().callFromThread(start)
    return await fut


def check_code(code: str) -> str:
    """`code` stripped, if it looks like '7-guitar-sunset'; else ValueError saying why."""
    code = code.strip().lower()
    if not CODE_RE.match(code):
        raise ValueError(f"{code!r} is not a session code like 7-guitar-sunset")
    return code


@dataclass(frozen=True)
class Signal:
    kind: str  # "offer" | "answer"
    sdp: str
    attempt: int

    def encode(self) -> bytes:
        return json.dumps({"kind": self.kind, "sdp": self.sdp, "attempt": self.attempt},
                          sort_keys=True).encode("utf-8")

    @classmethod
    def decode(cls, data: bytes) -> "Signal":
        if not isinstance(data, bytes) or len(data) > MAX_SIGNAL_BYTES:
            raise BadSignal("signalling message missing or over its size limit")
        try:
            obj = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise BadSignal(f"signalling message is not JSON: {exc}") from exc
        if (not isinstance(obj, dict) or set(obj) != {"kind", "sdp", "attempt"}
                or obj["kind"] not in ("offer", "answer") or not isinstance(obj["sdp"], str)
                or isinstance(obj["attempt"], bool) or not isinstance(obj["attempt"], int)
                or not 0 <= obj["attempt"] < 1 << 31):
            raise BadSignal("signalling message has the wrong fields")
        return cls(obj["kind"], obj["sdp"], obj["attempt"])


class WormholeLink:
    """One wormhole (one invitation). Methods are coroutines for the caller's asyncio loop."""

    def __init__(self, mailbox_url: str) -> None:
        self.mailbox_url = mailbox_url
        self._w = None
        self.code: str | None = None
        self._inbox: asyncio.Queue | None = None
        self._reader: asyncio.Task | None = None

    async def _create(self) -> None:
        import wormhole

        def make():
            self._w = wormhole.create(APPID, self.mailbox_url, reactor(), stderr=_Quiet())
        await in_reactor(make)

    async def allocate(self, timeout_s: float = 10.0) -> str:
        """Host: claim a fresh nameplate; return the code to show."""
        await self._create()
        await in_reactor(lambda: self._w.allocate_code(2))
        self.code = await self._wait(self._w.get_code, timeout_s)
        return self.code

    async def claim(self, code: str) -> None:
        """Viewer: use the code the user typed."""
        code = check_code(code)
        await self._create()
        await in_reactor(lambda: self._w.set_code(code))
        self.code = code

    async def verified(self, timeout_s: float | None = None) -> None:
        """Wait until the peer proved the same code (WrongCodeError if it used another).

        Then one reader task takes every incoming message into a queue: an abandoned
        receive() (a timed-out rejoin attempt) must not swallow the next attempt's answer.
        """
        await self._wait(self._w.get_versions, timeout_s)
        self._inbox = asyncio.Queue()
        self._reader = asyncio.ensure_future(self._read())

    async def _read(self) -> None:
        while self._w is not None:
            try:
                item: Any = Signal.decode(await self._wait(self._w.get_message, None))
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - handed to the receiver, who decides
                item = exc if isinstance(exc, (SignallingError, WrongCodeError)) \
                    else SignallingError(f"wormhole closed: {exc}")
            self._inbox.put_nowait(item)
            if isinstance(item, Exception) and not isinstance(item, BadSignal):
                return

    async def send(self, sig: Signal) -> None:
        await in_reactor(self._w.send_message, sig.encode())

    async def receive(self, timeout_s: float | None = None) -> Signal:
        """The next signal (after verified()); raises what the reader met, or TimeoutError."""
        item = await asyncio.wait_for(self._inbox.get(), timeout_s)
        if isinstance(item, Exception):
            raise item
        return item

    async def close(self) -> None:
        if self._reader is not None:
            self._reader.cancel()
            self._reader = None
        if self._w is not None:
            w, self._w = self._w, None
            try:
                await asyncio.wait_for(in_reactor(w.close), 2.0)
            except Exception:  # noqa: BLE001 - closing after an error reports that error again
                pass

    async def _wait(self, getter: Callable[[], Any], timeout_s: float | None) -> Any:
        from wormhole.errors import LonelyError, ServerConnectionError, WrongPasswordError
        try:
            return await asyncio.wait_for(in_reactor(getter), timeout_s)
        except WrongPasswordError as exc:
            raise WrongCodeError("the other side used a different code") from exc
        except (ServerConnectionError, LonelyError) as exc:
            raise SignallingError(f"mailbox {self.mailbox_url}: {exc}") from exc


class _Quiet:
    """stderr for wormhole's own chatter (it prints connection retries); keep it out of stdout."""

    def write(self, text: str) -> None:
        import logging
        if text.strip():
            logging.getLogger("cloudstudio.session.wormhole").info(text.strip())

    def flush(self) -> None:
        pass


class LocalMailbox:
    """A magic-wormhole mailbox server on 127.0.0.1, port chosen by the OS (tests and bench)."""

    def __init__(self) -> None:
        self.port: int | None = None
        self._listener = None
        self._server = None

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/v1"

    async def start(self) -> "LocalMailbox":
        def listen():
            from wormhole_mailbox_server.database import create_channel_db
            from wormhole_mailbox_server.server import make_server
            from wormhole_mailbox_server.web import make_web_server
            self._server = make_server(create_channel_db(":memory:"))
            self._server.startService()
            site = make_web_server(self._server, log_requests=False)
            self._listener = reactor().listenTCP(0, site, interface="127.0.0.1")
            return self._listener.getHost().port
        self.port = await in_reactor(listen)
        return self

    async def stop(self) -> None:
        if self._listener is not None:
            lst, self._listener = self._listener, None
            await in_reactor(lst.stopListening)
            await in_reactor(self._server.stopService)
