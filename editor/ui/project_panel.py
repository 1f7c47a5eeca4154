"""Project panel: what is open (name, source, frames, cameras) and how to open something else.

Open a video or a photo folder (file dialog) -> ingest in a job (extracting frames -> finding
camera positions, each with progress, ETA and Cancel) -> the new project opens, training starts,
and when it finishes the objects are labelled. The new project goes beside the source: ``<name>-project`` (a number is added if taken).
Main thread only; the work runs in JobRunner workers.
"""

from __future__ import annotations

import json
from pathlib import Path

from cloudstudio.editor.ui.widgets import Texts
from open3d.visualization import gui

VIDEO_FILTER = ".mp4 .mov .m4v .avi .mkv .webm"


def project_folder_for(source: Path) -> Path:
    """A free folder name beside `source` for the project made from it."""
    base = source.parent / f"{source.stem if source.is_file() else source.name}-project"
    out, n = base, 2
    while out.exists():
        out, n = base.with_name(f"{base.name}-{n}"), n + 1
    return out


class ProjectPanel:
    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.project.title", em)
        self.name = gui.Label("")
        self.info = gui.Label("")
        self.none = self.texts.label("panel.project.none")
        for w in (self.none, self.name, self.info):
            self.widget.add_child(w)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("menu.file.open_video", lambda: self.open_source(video=True)))
        row.add_child(self.texts.button("menu.file.open_photos", lambda: self.open_source(video=False)))
        self.widget.add_child(row)
        self.widget.add_child(self.texts.button("menu.file.open_project", self.open_project_dialog))
        self._info_params: dict | None = None

    # ---------------------------------------------------------------- dialogs
    def _dialog(self, mode, title_key: str, on_done, filters: str | None = None) -> None:
        app = self.app
        dlg = gui.FileDialog(mode, app.tr(title_key), app.window.theme)
        if filters:
            dlg.add_filter(filters, app.tr("menu.file.open_video"))
        dlg.add_filter("", "*")
        if app.project is not None:
            dlg.set_path(str(app.project.parent))

        def done(path: str) -> None:
            app.window.close_dialog()
            on_done(Path(path))
        dlg.set_on_cancel(app.window.close_dialog)
        dlg.set_on_done(done)
        app.window.show_dialog(dlg)

    def open_source(self, video: bool) -> None:
        if video:
            self._dialog(gui.FileDialog.OPEN, "menu.file.open_video", self.ingest, VIDEO_FILTER)
        else:
            self._dialog(gui.FileDialog.OPEN_DIR, "menu.file.open_photos", self.ingest)

    def open_project_dialog(self) -> None:
        self._dialog(gui.FileDialog.OPEN_DIR, "menu.file.open_project", self.open)

    def open_demo(self) -> None:
        from cloudstudio.editor.ui import recent
        demo = recent.demo_project()
        if demo is None:
            self.app.show_error(self.app.tr("panel.project.no_demo"), self.app.tr("panel.project.no_demo_fix"))
        else:
            self.open(demo)

    # ---------------------------------------------------------------- actions
    def open(self, path: Path) -> None:
        from cloudstudio.io.errors import UserError
        try:
            self.app.open_project(path)
        except UserError as exc:
            self.app.show_error(exc.what, exc.fix)

    def ingest(self, source: Path, out: Path | None = None, train: bool = True, max_frames: int | None = None):
        """Ingest `source` into a new project, then open it (and start training); ``max_frames``
        None: io.capture.CaptureConfig's keyframe budget."""
        from cloudstudio.editor.ui.training import ingest_job
        out = out or project_folder_for(source)

        def finished(summary) -> None:
            self.open(out)
            if train and self.app.project == out:  # the whole flow: frames, cameras, field, labels
                self.app.panels["train"].start(on_finished=lambda r: self.app.panels["objects"].label())
        return self.app.start_job("stage.sfm", ingest_job(source, out, max_frames), finished)

    # ---------------------------------------------------------------- panel protocol
    def project_changed(self, path: Path) -> None:
        self.none.visible = False
        self.name.text = path.name
        scene = self.app.scene_data
        params = {"frames": len(scene.image_paths), "cameras": len(scene.c2w), "source": ""}
        try:
            doc = json.loads((path / "project.json").read_text(encoding="utf-8"))
            params["source"] = Path(doc.get("source", {}).get("path", "")).name
        except (OSError, ValueError, AttributeError):
            pass
        self._info_params = params
        self._show_info()
        self.app.window.set_needs_layout()
        self.app.redraw_soon()

    def _show_info(self) -> None:
        if self._info_params is None:
            return
        tr, p = self.app.tr, self._info_params
        lines = [tr("panel.project.frames", count=p["frames"]),
                 tr("panel.project.cameras", registered=p["cameras"], total=p["frames"])]
        if p["source"]:
            lines.append(tr("panel.project.source", source=p["source"]))
        self.info.text = "\n".join(lines)

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        self._show_info()

    def tick(self) -> None:
        pass
