"""Export panel: point cloud (PLY), mesh (OBJ/PLY/GLB), screenshot (PNG), fly-through (MP4)
along the capture path or the saved viewpoints ("Save this view": PROJECT/viewpoints.json).

Files go to PROJECT/exports/ (named by kind and time); the panel shows the last path written.
Mesh and video run as jobs (progress, ETA, Cancel); point cloud and screenshot are immediate.
The point cloud is the current proxy (baked from the field when training has produced one,
else the SfM points). Main thread only.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from cloudstudio.editor.ui import exporting
from cloudstudio.editor.ui.widgets import Texts
from open3d.visualization import gui

MESH_FORMATS = (".ply", ".obj", ".glb")


class ExportPanel:
    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.export.title", em)
        self.widget.add_child(self.texts.button("panel.export.point_cloud", lambda: self.export("ply")))
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("panel.export.mesh", lambda: self.export("mesh")))
        self.mesh_format = gui.Combobox()
        for f in MESH_FORMATS:
            self.mesh_format.add_item(f[1:].upper())
        row.add_child(self.mesh_format)
        self.widget.add_child(row)
        self.widget.add_child(self.texts.button("panel.export.screenshot", lambda: self.export("png")))
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("panel.export.video", lambda: self.export("mp4")))
        self.video_path = gui.Combobox()  # fly along: 0 the capture path, 1 the saved views
        for key in ("panel.export.path_capture", "panel.export.path_saved"):
            self.video_path.add_item("")
            self.texts.bind(lambda t, i=self.video_path.number_of_items - 1: self.video_path.change_item(i, t), key)
        row.add_child(self.video_path)
        self.widget.add_child(row)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("panel.export.save_view", self.save_view))
        self.views_label = gui.Label("")
        row.add_child(self.views_label)
        self.widget.add_child(row)
        self.saved = gui.Label("")
        self.widget.add_child(self.saved)
        self.snapshot = None  # latest TrainedModel
        self.proxy: tuple[np.ndarray, np.ndarray] | None = None
        self.last_path: Path | None = None
        self.video_width = 320
        self.views_saved = 0

    def _path(self, kind: str, suffix: str) -> Path:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        return self.app.project / "exports" / f"{kind}-{stamp}{suffix}"

    def export(self, what: str, path: Path | None = None):
        """Export `what` (ply | mesh | png | mp4) to `path` (default PROJECT/exports/...)."""
        from cloudstudio.io.errors import UserError
        app = self.app
        if app.project is None:
            app.show_error(app.tr("panel.project.none"), "")
            return None
        try:
            return self._export(what, path)
        except UserError as exc:
            app.show_error(exc.what, exc.fix)
            return None

    def _need_field(self) -> None:
        from cloudstudio.io.errors import InputError
        if self.snapshot is None:
            raise InputError(self.app.tr("panel.export.no_field"), self.app.tr("panel.export.no_field_fix"))

    def _export(self, what: str, path: Path | None):
        app = self.app
        cams = app.view.cameras
        if what == "ply":
            pts, cols = self.proxy if self.proxy is not None else (app.scene_data.points, app.scene_data.point_colors)
            self._saved(exporting.export_point_cloud(path or self._path("points", ".ply"), pts, cols))
        elif what == "png":
            self.app.capture_window(path or self._path("screenshot", ".png"), self._saved)
        elif what == "mesh":
            self._need_field()
            suffix = MESH_FORMATS[self.mesh_format.selected_index]
            job = exporting.export_mesh_job(self.snapshot, cams, path or self._path("mesh", suffix), app.project)
            return app.start_job("stage.export", job, self._saved)
        elif what == "mp4" and self.video_path.selected_index == 1:
            self._need_field()
            from cloudstudio.editor.ui.viewpoints import load_viewpoints
            views = load_viewpoints(app.project)
            if len(views) < 2:
                from cloudstudio.io.errors import InputError
                raise InputError(app.tr("panel.export.no_views"), app.tr("panel.export.no_views_fix"))
            job = exporting.viewpoints_flythrough_job(self.snapshot, views, app.view.viewport_intrinsics(),
                                                      path or self._path("flythrough", ".mp4"),
                                                      width=self.video_width)
            return app.start_job("stage.export", job, self._saved)
        elif what == "mp4":
            self._need_field()
            every = max(1, len(cams) // 40)  # about 40 cameras x 2 frames: a short clip
            job = exporting.flythrough_job(self.snapshot, cams, path or self._path("flythrough", ".mp4"),
                                           width=self.video_width, every=every)
            return app.start_job("stage.export", job, self._saved)
        else:
            raise ValueError(f"unknown export {what!r}")
        return None

    def save_view(self) -> int:
        """Append the viewport camera to PROJECT/viewpoints.json; returns the number saved."""
        from cloudstudio.editor.ui.view_camera import fov_y_deg
        from cloudstudio.editor.ui.viewpoints import add_viewpoint
        from cloudstudio.io.errors import UserError
        app = self.app
        if app.project is None:
            app.show_error(app.tr("panel.project.none"), "")
            return self.views_saved
        try:
            views = add_viewpoint(app.project, app.view.current_c2w(), fov_y_deg(app.view.viewport_intrinsics()))
        except (UserError, OSError, ValueError) as exc:
            app.report_exception(exc)
            return self.views_saved
        self._show_views(len(views))
        return self.views_saved

    def _show_views(self, count: int) -> None:
        self.views_saved = count
        self.views_label.text = self.app.tr("panel.export.views_saved", count=count) if count else ""
        self.app.redraw_soon()

    def _saved(self, path: Path) -> None:
        self.last_path = Path(path)
        print(f"EDITOR-EXPORTED {path}", flush=True)
        self.saved.text = self.app.tr("panel.export.saved", path=Path(path).name)
        self.app.redraw_soon()

    def project_changed(self, path) -> None:
        from cloudstudio.editor.ui.viewpoints import load_viewpoints
        from cloudstudio.io.errors import UserError
        self.snapshot, self.proxy, self.saved.text = None, None, ""
        try:
            self._show_views(len(load_viewpoints(path)))
        except UserError:  # reported when the user saves a view or exports along them
            self._show_views(0)

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        if self.last_path is not None:
            self.saved.text = tr("panel.export.saved", path=self.last_path.name)
        self._show_views(self.views_saved)

    def tick(self) -> None:
        pass
