"""The editor window: the controller that wires state, jobs, the viewport and the panels.

Layout: the SceneView fills the left; a scrollable column on the right holds one panel per
file (jobs, project, train, objects, export, session, log). A menu bar (File / View / Language / Help)
is rebuilt on a language switch, since Open3D menu items cannot be re-labelled.

Jobs: ``start_job(title_key, fn, on_done)`` runs fn in a JobRunner worker; the runner's events reach
``_on_job_event`` through the GuiBridge (post_to_main_thread), fold into EditorState.jobs, and a
finished / failed job calls its on_done or opens an error dialog (what happened, what to do; the
traceback goes to the project log only).

Thread affinity: every method runs on the GUI main thread; workers only post through the bridge.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from cloudstudio.editor import i18n
from cloudstudio.editor.jobs import JobFailed, JobFinished, JobRunner
from cloudstudio.editor.state import EditorState
from cloudstudio.editor.ui.field_worker import FieldWorker
from cloudstudio.editor.ui.scene_view import SceneView
from open3d.visualization import gui

LOG = logging.getLogger("cloudstudio.editor")
PANEL_WIDTH_EM = 22
MENU = {"open_video": 1, "open_photos": 2, "open_project": 3, "open_demo": 4, "quit": 5,
        "reset": 11, "cameras": 12, "save_view": 13, "lang_en": 21, "lang_es": 22, "log": 31}


class GuiBridge:
    """jobs.Bridge for the GUI: post(fn) runs fn on the main thread (any thread may call it)."""

    def __init__(self, window: gui.Window) -> None:
        self.window = window

    def post(self, fn: Callable[[], None]) -> None:
        gui.Application.instance.post_to_main_thread(self.window, fn)


class EditorWindow:
    """See the module docstring. ``done`` turns True when the user (or a script) quits."""

    def __init__(self, language: str = "en", width: int = 1280, height: int = 800,
                 field_max_side: int = 320) -> None:
        app = gui.Application.instance
        self.window = app.create_window("cloudstudio", width, height)
        self.em = self.window.theme.font_size
        self.state = EditorState(language=language)
        self.bridge = GuiBridge(self.window)
        # Threads here share the GUI's GIL, so they keep the GUI's priority: a lower one made the
        # main thread wait for the GIL behind a thread that got no CPU (bench/editor.py traces,
        # 200-250 ms stalls). Training, the one long CPU-bound job, runs in its own process at
        # a lower priority instead (nerf.train_process).
        self.runner = JobRunner(self.bridge, self._on_job_event, language=language)
        self.worker = FieldWorker(self.bridge)
        self.view = SceneView(self.window, self.worker, self.state,
                              lambda msg: self.show_error(self.tr("view.render_failed", error=msg), ""),
                              max_side=field_max_side)
        self.project: Path | None = None
        self.scene_data = None
        self.done = False
        self.exit_code = 0
        self._on_done: dict[int, Callable[[Any], None]] = {}
        self._captures: list[list] = []  # [due time, path, on_saved]
        self._status_text = ""
        self._title_keys: dict[int, str] = {}
        self._redraw_ticks = 0
        self._build_panels()
        self.window.set_on_layout(self._on_layout)
        self.window.set_on_close(self._on_close)
        self._build_menu()
        self.state.subscribe("language", lambda ev: self._retranslate())
        self.state.subscribe("jobs", lambda ev: self.panels["jobs"].update(ev.new))

    # ---------------------------------------------------------------- building
    @property
    def tr(self) -> i18n.Translator:
        return i18n.translator(self.state.language)

    def _build_panels(self) -> None:
        from cloudstudio.editor.ui.export_panel import ExportPanel
        from cloudstudio.editor.ui.jobs_panel import JobsPanel
        from cloudstudio.editor.ui.log_panel import LogPanel
        from cloudstudio.editor.ui.objects_panel import ObjectsPanel
        from cloudstudio.editor.ui.project_panel import ProjectPanel
        from cloudstudio.editor.ui.session_panel import SessionPanel
        from cloudstudio.editor.ui.train_panel import TrainPanel
        self.column = gui.ScrollableVert(0.5 * self.em, gui.Margins(0.5 * self.em, 0.5 * self.em,
                                                                     0.5 * self.em, 0.5 * self.em))
        self.panels = {"jobs": JobsPanel(self), "project": ProjectPanel(self), "train": TrainPanel(self),
                       "objects": ObjectsPanel(self), "export": ExportPanel(self),
                       "session": SessionPanel(self), "log": LogPanel(self)}
        for panel in self.panels.values():
            self.column.add_child(panel.widget)
        # the view's status line heads the right column: a Label of its own under the viewport
        # did not redraw reliably (stale or blank text seen in screenshots)
        self.status = self.panels["jobs"].status
        self.window.add_child(self.view.widget)
        self.window.add_child(self.column)
        self.view.on_click = lambda u, v: self.panels["objects"].pick(u, v)

    def _build_menu(self) -> None:
        tr, app = self.tr, gui.Application.instance
        file_menu = gui.Menu()
        for key, name in (("open_video", "menu.file.open_video"), ("open_photos", "menu.file.open_photos"),
                          ("open_project", "menu.file.open_project"), ("open_demo", "menu.file.open_demo")):
            file_menu.add_item(tr(name), MENU[key])
        file_menu.add_separator()
        file_menu.add_item(tr("menu.file.quit"), MENU["quit"])
        view_menu = gui.Menu()
        view_menu.add_item(tr("menu.view.reset"), MENU["reset"])
        view_menu.add_item(tr("menu.view.show_cameras"), MENU["cameras"])
        view_menu.add_item(tr("menu.view.save_view"), MENU["save_view"])
        view_menu.set_checked(MENU["cameras"], self.view.show_cameras)
        lang_menu = gui.Menu()
        for lang in i18n.LANGUAGES:
            lang_menu.add_item(tr(f"language.{lang}"), MENU[f"lang_{lang}"])
            lang_menu.set_checked(MENU[f"lang_{lang}"], lang == self.state.language)
        help_menu = gui.Menu()
        help_menu.add_item(tr("menu.help.open_log"), MENU["log"])
        bar = gui.Menu()
        for title, menu in (("menu.file", file_menu), ("menu.view", view_menu),
                            ("menu.language", lang_menu), ("menu.help", help_menu)):
            bar.add_menu(tr(title), menu)
        app.menubar = bar
        self._menus = {"view": view_menu}
        handlers = {MENU["open_video"]: lambda: self.panels["project"].open_source(video=True),
                    MENU["open_photos"]: lambda: self.panels["project"].open_source(video=False),
                    MENU["open_project"]: lambda: self.panels["project"].open_project_dialog(),
                    MENU["open_demo"]: lambda: self.panels["project"].open_demo(),
                    MENU["quit"]: self.quit, MENU["reset"]: self.view.reset_view,
                    MENU["cameras"]: self._toggle_cameras,
                    MENU["save_view"]: lambda: self.panels["export"].save_view(),
                    MENU["lang_en"]: lambda: self.set_language("en"),
                    MENU["lang_es"]: lambda: self.set_language("es"),
                    MENU["log"]: lambda: self.panels["log"].show()}
        for item, fn in handlers.items():
            self.window.set_on_menu_item_activated(item, fn)

    def _toggle_cameras(self) -> None:
        self.view.set_show_cameras(not self.view.show_cameras)
        self._menus["view"].set_checked(MENU["cameras"], self.view.show_cameras)

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        width = int(PANEL_WIDTH_EM * self.em)
        self.view.widget.frame = gui.Rect(r.x, r.y, r.width - width, r.height)
        self.column.frame = gui.Rect(r.get_right() - width, r.y, width, r.height)

    # ---------------------------------------------------------------- language
    def set_language(self, language: str) -> None:
        self.state.language = language

    def _retranslate(self) -> None:
        self.runner.language = self.state.language
        for panel in self.panels.values():
            panel.retranslate(self.tr)
        self._build_menu()
        self._set_title()
        self.window.set_needs_layout()
        self.redraw_soon()  # a changed label is drawn only on a later redraw (measured)

    def _set_title(self) -> None:
        self.window.title = (self.tr("app.title_project", project=self.project.name) if self.project
                             else self.tr("app.title"))

    # ---------------------------------------------------------------- project
    def open_project(self, path: Path) -> None:
        """Show a project: its proxy (SfM points), cameras, model (if trained) and labels."""
        from cloudstudio.editor.ui import recent
        from cloudstudio.nerf.data import load_project_scene
        path = Path(path)
        scene = load_project_scene(path)  # raises UserError (caller shows it)
        self.project, self.scene_data = path, scene
        if scene.points is not None and len(scene.points):
            colors = scene.point_colors if scene.point_colors is not None else \
                (scene.points * 0 + 160).astype("uint8")
            self.view.set_points("proxy", scene.points, colors, size=3.0)
        self.view.set_cameras(list(zip(scene.intrinsics, scene.c2w)), scene.up)
        self.view.reset_view()
        self._set_title()
        try:
            recent.remember(path)
        except OSError as exc:
            LOG.warning("could not remember the recent project: %s", exc)
        for panel in self.panels.values():
            panel.project_changed(path)
        self.load_model()

    def load_model(self) -> None:
        """Load PROJECT/model in a worker, if there is a checkpoint; the view renders it."""
        from cloudstudio.nerf import checkpoint as ckpt
        if self.project is None or not ckpt.has_checkpoint(self.project / "model"):
            return
        model_dir = self.project / "model"

        def job(ctx):
            from cloudstudio.nerf.render_api import TrainedModel
            return TrainedModel.load(model_dir)
        self.start_job("stage.render", job, self.set_snapshot)

    def set_snapshot(self, tm, bake_proxy: bool = True) -> None:
        """A trained model (loaded or a training snapshot): render it and, unless the training
        process sends proxies itself (``bake_proxy=False``), bake a new proxy from it."""
        self.view.set_field(tm)
        self.panels["export"].snapshot = tm
        if bake_proxy:
            self.panels["train"].refresh_proxy(tm)

    # ---------------------------------------------------------------- jobs, errors
    def start_job(self, title_key: str, fn, on_done: Callable[[Any], None] | None = None):
        """Run fn(ctx) in a worker; its row shows tr(title_key) (re-translated on a switch)."""
        handle = self.runner.start(self.tr(title_key), fn)
        self._title_keys[handle.job_id] = title_key
        if on_done is not None:
            self._on_done[handle.job_id] = on_done
        return handle

    def job_title(self, status) -> str:
        key = self._title_keys.get(status.job_id)
        return self.tr(key) if key else status.title

    def _on_job_event(self, event) -> None:
        self.state.apply_job_event(event)
        if isinstance(event, JobFinished):
            fn = self._on_done.pop(event.job_id, None)
            if fn is not None:
                try:
                    fn(event.result)
                except Exception as exc:  # noqa: BLE001 - a UI bug must not kill the window
                    self.report_exception(exc)
        elif isinstance(event, JobFailed):
            self._on_done.pop(event.job_id, None)
            self._log_error(event.error.what, event.error.detail)
            self.show_error(event.error.what, event.error.fix)

    def report_exception(self, exc: BaseException) -> None:
        from cloudstudio.editor.jobs import error_from_exception
        err = error_from_exception(exc, self.tr("app.title"), self.state.language)
        self._log_error(err.what, err.detail)
        self.show_error(err.what, err.fix)

    def _log_error(self, what: str, detail: str) -> None:
        LOG.error("%s\n%s", what, detail)
        if self.project is not None and (self.project / "project.json").is_file():
            from cloudstudio.io.project import Project
            try:
                proj = Project.open(self.project)
                proj.logger().error("editor: %s\n%s", what, detail)
                proj.close_log()
            except Exception:
                LOG.exception("could not write the project log")

    def show_error(self, what: str, fix: str) -> None:
        """A modal dialog: what happened, what to do, OK."""
        self.last_error = (what, fix)
        print(f"EDITOR-ERROR {what} | {fix}", flush=True)
        dlg = gui.Dialog(self.tr("dialog.error.title"))
        col = gui.Vert(0.5 * self.em, gui.Margins(self.em, self.em, self.em, self.em))
        col.add_child(gui.Label(what))
        if fix:
            col.add_child(gui.Label(self.tr("dialog.error.fix", fix=fix)))
        ok = gui.Button(self.tr("dialog.ok"))
        ok.set_on_clicked(self.window.close_dialog)
        col.add_child(ok)
        dlg.add_child(col)
        self.window.show_dialog(dlg)

    def set_status(self, text: str) -> None:
        if text != self._status_text:
            self._status_text = self.status.text = text
            self.window.set_needs_layout()  # a longer text may wrap onto a second line
            self.redraw_soon()

    def redraw_soon(self, ticks: int = 10) -> None:
        """Ask for redraws on the next few ticks: one post_redraw alone sometimes left a changed
        label showing its old text (seen in screenshots; Open3D redraws only when asked)."""
        self._redraw_ticks = max(self._redraw_ticks, ticks)

    # ---------------------------------------------------------------- screenshots
    def capture_window(self, path: Path, on_saved: Callable[[Path], None] | None = None) -> None:
        """Save a PNG of the whole window after the next frames are drawn (X display: the
        window's pixels from the X server; without one, the 3D view alone via Open3D)."""
        self.redraw_soon(5)
        self._captures.append([time.monotonic() + 0.15, Path(path), on_saved])

    def _grab(self) -> np.ndarray:
        import os
        if os.environ.get("DISPLAY"):
            from PIL import ImageGrab
            fr = self.window.os_frame
            img = ImageGrab.grab(xdisplay=os.environ["DISPLAY"])
            box = (max(0, fr.x), max(0, fr.y), min(img.width, fr.x + fr.width), min(img.height, fr.y + fr.height))
            return np.asarray(img.crop(box).convert("RGB"))
        fr = self.view.widget.frame
        return np.asarray(gui.Application.instance.render_to_image(self.view.widget.scene, fr.width, fr.height))

    def _run_captures(self) -> None:
        """Grab due captures here (main thread); encode and write each PNG on a thread (a
        1280x800 PNG takes ~150 ms to encode, a stall the bench measured) and post the result."""
        now = time.monotonic()
        for item in [c for c in self._captures if c[0] <= now]:
            self._captures.remove(item)
            _, path, on_saved = item
            try:
                rgb = self._grab()
            except Exception as exc:  # noqa: BLE001 - shown as a dialog
                self.report_exception(exc)
                continue
            threading.Thread(target=self._save_capture, args=(path, rgb, on_saved), daemon=True,
                             name="save-png").start()

    def _save_capture(self, path: Path, rgb: np.ndarray, on_saved) -> None:
        """Runs on its own thread; reports back through the bridge."""
        from cloudstudio.editor.ui.exporting import save_png
        try:
            save_png(path, rgb)
        except Exception as exc:  # noqa: BLE001 - shown as a dialog
            self.bridge.post(lambda exc=exc: self.report_exception(exc))
            return
        if on_saved is not None:
            self.bridge.post(lambda: on_saved(path))

    # ---------------------------------------------------------------- loop, exit
    def tick(self) -> None:
        """One main-loop iteration (wall clock): the viewport's render loop, panel updates."""
        self._run_captures()
        if self._redraw_ticks > 0:
            self._redraw_ticks -= 1
            self.window.post_redraw()
        self.view.tick()
        for panel in self.panels.values():
            panel.tick()
        view = self.view.stats
        if self.project is None:
            self.set_status(self.tr("panel.project.none"))
        elif view.shown_level is not None:
            div = self.view.loop.config.ladder[view.shown_level]
            self.set_status(self.tr("view.field") if div == 1 else self.tr("view.rendering", divisor=div))
        else:
            self.set_status(self.tr("view.proxy") if self.view.tm is not None else self.tr("view.no_field"))

    def quit(self, code: int = 0) -> None:
        self.exit_code = code
        self.done = True

    def _on_close(self) -> bool:
        # Open3D 0.19 crashes tearing a window down (measured): keep it, end the loop instead.
        self.done = True
        return False

    def shutdown(self, timeout_s: float = 10.0) -> None:
        """Cancel and join every worker (training saves its checkpoint on cancel)."""
        t0 = time.monotonic()
        self.runner.cancel_all()
        while time.monotonic() - t0 < timeout_s and any(s.active for s in self.state.jobs):
            gui.Application.instance.run_one_tick()  # deliver the workers' last posts
        self.runner.cancel_all(max(0.0, timeout_s - (time.monotonic() - t0)))
        self.worker.close(2.0)
        self.panels["session"].close(max(1.0, timeout_s - (time.monotonic() - t0)))
