"""Session panel: Share this project (a code to read out, viewers, who leads, End) or Join one
(type a code, follow the leader's camera, look around freely, snap back).

The networking lives in editor.ui.session_worker (GUI-free: settings, the asyncio worker thread,
pose conversion); this file is widgets and main-thread state only. While hosting and leading,
``tick`` sends the viewport camera as a Pose whenever it moved (the host machine repeats the
last one on its own timer, so a late viewer still gets it). While following, each ShowPose
moves this window's camera (the viewer machine stops emitting them while the user looks around
freely and re-emits the latest on snap back). Moving the camera by hand while following
switches to looking around freely by itself (the checkbox shows it); "Follow the leader" snaps
back. A received scene is opened as the window's project when it can be (a scene without
cameras leaves a notice; the camera is followed anyway).

Errors (malformed or wrong code, unreachable mailbox or host, a session already running, a
damaged settings file) are dialogs that say what to do. Thread affinity: main thread only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from cloudstudio.editor.ui.session_worker import (
    HostStatus,
    SessionEnded,
    SessionError,
    SessionSettings,
    SessionWorker,
    pose_c2w,
    pose_message,
    received_dir,
)
from cloudstudio.editor.ui.widgets import Texts, displayable
from cloudstudio.io.errors import UserError
from open3d.visualization import gui


class SessionPanel:
    """Widgets and main-thread state of the session (see the module docstring)."""

    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.worker = SessionWorker(app.bridge, self.on_event, lambda: self.app.tr)
        self.role: str | None = None  # None | "host" | "viewer"
        self.code: str | None = None
        self.viewers, self.leader = 0, ""
        self.poses_shown = 0
        self.last_notice = ""
        self._sent_c2w: np.ndarray | None = None
        self._shown_c2w: np.ndarray | None = None  # following: the camera the last pose set
        self.widget = self.texts.section("panel.session.title", em)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("panel.session.share", self.share))
        row.add_child(self.texts.button("panel.session.stop", self.stop))
        self.widget.add_child(row)
        self.code_label, self.viewers_label, self.leader_label = gui.Label(""), gui.Label(""), gui.Label("")
        for w in (self.code_label, self.viewers_label, self.leader_label):
            self.widget.add_child(w)
        row = gui.Horiz(0.3 * em)
        self.code_edit = gui.TextEdit()
        self.code_edit.placeholder_text = "7-guitar-sunset"
        row.add_child(self.code_edit)
        row.add_child(self.texts.button("panel.session.join", lambda: self.join(self.code_edit.text_value)))
        self.widget.add_child(row)
        self.look_box = gui.Checkbox("")  # Open3D cannot re-label a Checkbox: a Label beside it
        self.look_box.set_on_checked(self.set_look_around)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.look_box)
        row.add_child(self.texts.label("panel.session.look_around"))
        self.widget.add_child(row)
        self.widget.add_child(self.texts.button("panel.session.follow", lambda: self.set_look_around(False)))
        self.notice = gui.Label("")
        self.widget.add_child(self.notice)

    # ---------------------------------------------------------------- user actions
    def share(self) -> None:
        app = self.app
        if app.project is None:
            app.show_error(app.tr("panel.project.none"), app.tr("session.error.no_project_fix"))
            return
        if not self._idle():
            return
        settings = self._settings()
        if settings is not None:
            self.role, self.code, self._sent_c2w = "host", None, None
            self._set_notice(app.tr("panel.session.connecting"))
            self.worker.host(Path(app.project), settings)

    def _settings(self) -> SessionSettings | None:
        try:
            return SessionSettings.load()
        except UserError as exc:
            self.app.show_error(exc.what, exc.fix)
            return None

    def join(self, code: str) -> None:
        from cloudstudio.editor.session.signalling import check_code
        app = self.app
        try:
            code = check_code(code)
        except ValueError:
            app.show_error(app.tr("session.error.bad_code", code=code.strip()), app.tr("session.error.bad_code_fix"))
            return
        settings = self._settings() if self._idle() else None
        if settings is None:
            return
        self.role, self.poses_shown = "viewer", 0
        self._set_notice(app.tr("panel.session.connecting"))
        # one folder for every session: scenes land in scene-<hash>/ and the cache is shared,
        # so joining the same scene again transfers nothing
        self.worker.join(code, received_dir(), settings)

    def _idle(self) -> bool:
        if self.role is None:
            return True
        self.app.show_error(self.app.tr("session.error.busy"), self.app.tr("session.error.busy_fix"))
        return False

    def stop(self) -> None:
        if self.role is not None:
            self.worker.stop()

    def set_look_around(self, free: bool) -> None:
        from cloudstudio.editor.session.machines import Follow, LookAround
        self.look_box.checked = bool(free)
        if self.role == "viewer":
            self.worker.call(lambda s: s.feed(LookAround() if free else Follow()))

    # ---------------------------------------------------------------- events (main thread)
    def on_event(self, e: Any) -> None:
        from cloudstudio.editor.session.machines import LeaderChanged, Notify, ShowPose
        from cloudstudio.editor.session.runtime import (
            Invited,
            InviteFailed,
            SceneUnpacked,
        )
        tr = self.app.tr
        if isinstance(e, ShowPose):
            if self.role == "viewer" and not self._user_moved() and not self.look_box.checked:
                self.app.view.look_from(pose_c2w(e.pose))
                self._shown_c2w = self.app.view.current_c2w()  # as Open3D holds it (float32)
                self.poses_shown += 1
        elif isinstance(e, HostStatus):
            if (e.viewers, e.leader) != (self.viewers, self.leader):
                self.viewers, self.leader = e.viewers, e.leader
                self._labels()
        elif isinstance(e, Invited):
            self.code = e.code
            print(f"EDITOR-SESSION-CODE {e.code}", flush=True)
            self._labels()
        elif isinstance(e, InviteFailed):
            self._set_notice(tr("session.notify.burned", code=e.code))
        elif isinstance(e, LeaderChanged):
            self.leader = e.leader
            self._labels()
        elif isinstance(e, Notify):
            self._set_notice(tr(f"session.notify.{e.key}", **{f"a{i}": v for i, v in enumerate(e.args)}))
            if e.key in ("gave_up", "host_left") and self.role == "viewer":
                self.worker.stop()  # leave cleanly; SessionEnded then resets the panel
        elif isinstance(e, SceneUnpacked):
            self._show_received(e.folder)
        elif isinstance(e, SessionError):
            self._ended()
            self.app.show_error(e.what, e.fix)
        elif isinstance(e, SessionEnded):
            self._ended()
            self._set_notice(tr("session.notify.session_ended"))

    def _user_moved(self) -> bool:
        """Following, and the camera is not where the last pose put it: the user moved it (checked
        before each pose is applied too, since a pose arriving first would hide the move)."""
        if self.role != "viewer" or self._shown_c2w is None or self.look_box.checked:
            return False
        if np.allclose(self.app.view.current_c2w(), self._shown_c2w, atol=1e-6):
            return False
        self.set_look_around(True)
        return True

    def _show_received(self, folder: Path) -> None:
        self._shown_c2w = None  # opening the scene resets the camera: not the user's doing
        try:
            self.app.open_project(folder)
        except Exception as exc:  # noqa: BLE001 - e.g. a project shared before it had cameras:
            # the camera is still followed, over whatever the window shows
            what = exc.what if isinstance(exc, UserError) else f"{type(exc).__name__}: {exc}"
            self._set_notice(self.app.tr("session.scene_not_shown", reason=what))

    def _ended(self) -> None:
        self.role, self.code, self.viewers, self.leader = None, None, 0, ""
        self._shown_c2w = None
        self._labels()

    def _set_notice(self, text: str) -> None:
        self.last_notice = text
        self.notice.text = displayable(text)
        self.app.redraw_soon()

    def _labels(self) -> None:
        tr = self.app.tr
        self.code_label.text = displayable(tr("panel.session.code_hint", code=self.code)) if self.code else ""
        host = self.role == "host"
        self.viewers_label.text = tr("panel.session.viewers", count=self.viewers) if host else ""
        me = host and self.leader in ("", "host")
        self.leader_label.text = "" if self.role is None else displayable(
            tr("session.notify.leading") if me else tr("session.notify.following", a0=self.leader or "?"))
        self.app.window.set_needs_layout()
        self.app.redraw_soon()

    # ---------------------------------------------------------------- panel protocol
    def tick(self) -> None:
        """Hosting and leading: send the viewport camera when it moved. Following: a camera
        the user moved (it differs from the one the last pose set) means look around freely.
        Main thread."""
        view = self.app.view
        self._user_moved()
        if self.role != "host" or self.code is None or self.leader not in ("", "host"):
            return
        c2w = view.current_c2w()
        if self._sent_c2w is not None and np.allclose(c2w, self._sent_c2w, atol=1e-9):
            return
        try:
            pose = pose_message(c2w, view.viewport_intrinsics())
        except Exception:  # noqa: BLE001 - a degenerate camera during layout; next tick
            return
        self._sent_c2w = c2w
        self.worker.call(lambda s: s.local_pose(pose))

    def project_changed(self, path) -> None:
        pass

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        self._labels()

    def close(self, timeout_s: float = 5.0) -> None:
        self.worker.close(timeout_s)
