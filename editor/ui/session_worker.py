"""The network side of the session panel, GUI-free: settings, pose conversion and the worker.

- ``SessionSettings``: mailbox URL, ICE servers and loopback, from the "session" section of
  ``$XDG_CONFIG_HOME/cloudstudio/settings.json`` (``{"session": {"mailbox": "ws://...", "ice":
  ["stun:...", "turn:host:3478?user=u&password=p" | "none"], "loopback": false}}``), with the
  defaults of `cloudstudio host/join` (editor/session/cli_commands.py: magic-wormhole's public
  mailbox, one public STUN server; the ICE strings are parsed by the same function).
- ``SessionWorker``: one daemon thread running an asyncio loop that owns the HostSession or
  ViewerSession (editor.session.runtime). Everything network happens there; what the window
  shows (the runtime's ShowPose / Notify / LeaderChanged / Invited / InviteFailed /
  SceneUnpacked effects, ``HostStatus`` when it changes, ``SessionError``, ``SessionEnded``)
  goes through the Bridge (editor.jobs) to the main thread; the rest (sends, timers) stays on
  the loop. Main-thread calls reach the loop only through ``call_soon_threadsafe`` and
  ``run_coroutine_threadsafe`` (no shared flags).
- ``pose_message`` / ``pose_c2w``: c2w (4,4) float64 <-> codec.Pose: position = c2w[:3, 3],
  quaternion (w, x, y, z) of c2w's rotation, OpenCV axes, capture units (float32 on the wire),
  intrinsics in pixels.

Thread affinity: SessionWorker's public methods on the main thread; its coroutines and the
session objects on the worker's loop thread.
"""

from __future__ import annotations

import asyncio
import json
import logging
import os
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cloudstudio.editor.session.cli_commands import (
    DEFAULT_ICE,  # the CLI's own defaults
)
from cloudstudio.editor.session.signalling import PUBLIC_MAILBOX as DEFAULT_MAILBOX
from cloudstudio.io.errors import InputError, UserError

LOG = logging.getLogger("cloudstudio.editor")


@dataclass(frozen=True)
class SessionSettings:
    mailbox_url: str = DEFAULT_MAILBOX
    ice: tuple[str, ...] = DEFAULT_ICE
    loopback: bool = False

    @classmethod
    def load(cls, path: Path | None = None) -> SessionSettings:
        """The "session" section of settings.json (missing file or section: the defaults)."""
        from cloudstudio.editor.ui.recent import config_dir
        path = path or config_dir() / "settings.json"
        if not path.is_file():
            return cls()
        try:
            sec = json.loads(path.read_text(encoding="utf-8")).get("session", {})
            return cls(str(sec.get("mailbox", DEFAULT_MAILBOX)),
                       tuple(str(s) for s in sec.get("ice", DEFAULT_ICE)), bool(sec.get("loopback", False)))
        except (OSError, ValueError, AttributeError, TypeError) as exc:
            raise InputError(f"The settings file '{path}' is damaged ({exc}).",
                             'Fix its "session" section ({"mailbox": "ws://...", "ice": ["stun:..."]}) '
                             "or delete the file to use the defaults.") from exc

    def transport(self):
        from cloudstudio.editor.session.transport import ice_servers
        from cloudstudio.editor.session.transport import TransportConfig
        return TransportConfig(ice_servers=ice_servers(list(self.ice)),
                               host_addresses=("127.0.0.1",) if self.loopback else None)


def received_dir() -> Path:
    """Where joined scenes land: $XDG_CACHE_HOME/cloudstudio/sessions (scene-<hash>/, .cache/)."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "cloudstudio" / "sessions"


@dataclass(frozen=True)
class HostStatus:
    viewers: int
    leader: str


@dataclass(frozen=True)
class SessionError:
    what: str
    fix: str


class SessionEnded:
    """The session is over (ended here, or by the host)."""


def pose_message(c2w: np.ndarray, intr) -> Any:
    """codec.Pose of a capture camera (seq, time and epoch are the host machine's to set)."""
    from cloudstudio.editor.session.codec import Pose
    from cloudstudio.io.cameras import rotmat_to_qvec
    q = rotmat_to_qvec(np.asarray(c2w)[:3, :3])
    q = q / np.linalg.norm(q)
    return Pose(0, 0, 0, tuple(float(v) for v in c2w[:3, 3]), tuple(float(v) for v in q),
                float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy),
                int(min(65535, max(1, intr.width))), int(min(65535, max(1, intr.height))))


def pose_c2w(pose) -> np.ndarray:
    from cloudstudio.io.cameras import qvec_to_rotmat
    m = np.eye(4)
    m[:3, :3] = qvec_to_rotmat(np.asarray(pose.quaternion, np.float64))
    m[:3, 3] = pose.position
    return m


FORWARDED = frozenset({"ShowPose", "Notify", "LeaderChanged", "Invited", "InviteFailed", "SceneUnpacked"})


class SessionWorker:
    """The asyncio thread (see the module docstring). Public methods: main thread."""

    def __init__(self, bridge, on_event: Callable[[Any], None], tr) -> None:
        self.bridge, self.on_event, self.tr = bridge, on_event, tr
        self.loop: asyncio.AbstractEventLoop | None = None
        self.session = None  # HostSession | ViewerSession, touched on the loop thread only
        self._thread: threading.Thread | None = None
        self._status: HostStatus | None = None  # last posted (loop thread)

    def _post(self, event: Any) -> None:
        self.bridge.post(lambda: self.on_event(event))

    def _forward(self, effect: Any) -> None:
        """Post only what the panel shows: SendTo/Broadcast/timers (60 Hz) stay on this thread."""
        if type(effect).__name__ in FORWARDED:
            self._post(effect)

    def _submit(self, coro_fn: Callable[[], Any]) -> None:
        if self.loop is None:
            self.loop = asyncio.new_event_loop()
            self._thread = threading.Thread(target=self.loop.run_forever, name="session", daemon=True)
            self._thread.start()
        asyncio.run_coroutine_threadsafe(self._guard(coro_fn), self.loop)

    async def _guard(self, coro_fn) -> None:
        try:
            await coro_fn()
        except UserError as exc:
            self._post(SessionError(exc.what, exc.fix))
        except Exception as exc:  # noqa: BLE001 - shown as a dialog, never kills the window
            self._post(self._explain(exc))

    def _explain(self, exc: Exception) -> SessionError:
        from cloudstudio.editor.session.signalling import WrongCodeError
        tr = self.tr()
        if isinstance(exc, WrongCodeError):
            return SessionError(tr("session.error.wrong_code"), tr("session.error.wrong_code_fix"))
        return SessionError(tr("session.error.no_connection", reason=str(exc) or type(exc).__name__),
                            tr("session.error.no_connection_fix"))

    def call(self, fn: Callable[[Any], None]) -> None:
        """Run fn(session) on the loop thread, if a session is running."""
        if self.loop is not None:
            self.loop.call_soon_threadsafe(lambda: self.session is not None and fn(self.session))

    def host(self, project: Path, settings: SessionSettings) -> None:
        async def run() -> None:
            from cloudstudio.editor.session.machines import BytesScene
            from cloudstudio.editor.session.package import pack_scene
            from cloudstudio.editor.session.runtime import HostSession
            data = await asyncio.get_running_loop().run_in_executor(None, pack_scene, project)
            host = HostSession(BytesScene(data, project.name[:128] or "scene"),
                               mailbox_url=settings.mailbox_url, transport=settings.transport(),
                               on_effect=lambda e: self._host_effect(host, e), reinvite=True)
            self.session, self._status = host, None
            host.start()
            try:
                await host.invite()
            except BaseException:
                self.session = None
                await host.stop()
                raise
        self._submit(run)

    def _host_effect(self, host, effect: Any) -> None:
        from cloudstudio.editor.session.host_machine import SlotState
        self._forward(effect)
        status = HostStatus(sum(1 for s in host.machine.slots.values() if s.state is SlotState.STREAMING),
                            host.machine.leader)
        if status != self._status:
            self._status = status
            self._post(status)

    def join(self, code: str, out_dir: Path, settings: SessionSettings, name: str = "viewer") -> None:
        async def run() -> None:
            from cloudstudio.editor.session.runtime import SceneCache, ViewerSession
            viewer = ViewerSession(code, name=name, mailbox_url=settings.mailbox_url,
                                   transport=settings.transport(), cache=SceneCache(out_dir / ".cache"),
                                   out_dir=out_dir, on_effect=self._forward)
            self.session = viewer
            try:
                await viewer.join()
            except BaseException:
                self.session = None
                raise
        self._submit(run)

    def stop(self) -> None:
        async def run() -> None:
            session, self.session = self.session, None
            if session is not None:
                await (session.stop() if hasattr(session, "stop") else session.leave())
            self._post(SessionEnded())
        if self.loop is not None:
            self._submit(run)

    def close(self, timeout_s: float = 5.0) -> None:
        """End any session and the thread (main thread, at exit)."""
        if self.loop is None:
            return
        session, self.session = self.session, None
        if session is not None:
            end = session.stop() if hasattr(session, "stop") else session.leave()
            try:
                asyncio.run_coroutine_threadsafe(end, self.loop).result(timeout_s)
            except Exception as exc:  # noqa: BLE001 - best effort while the window closes
                LOG.warning("the session did not end cleanly: %r", exc)
        self.loop.call_soon_threadsafe(self.loop.stop)
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._thread is None or not self._thread.is_alive():
            self.loop.close()
        self.loop = None
