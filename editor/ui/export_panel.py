"""Export panel: point cloud (PLY), mesh (OBJ/PLY/GLB), screenshot (PNG), fly-through (MP4).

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
        self.widget.add_child(self.texts.button("panel.export.video", lambda: self.export("mp4")))
        self.saved = gui.Label("")
        self.widget.add_child(self.saved)
        self.snapshot = None  # latest TrainedModel
        self.proxy: tuple[np.ndarray, np.ndarray] | None = None
        self.last_path: Path | None = None
        self.video_width = 320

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
            job = exporting.export_mesh_job(self.snapshot, cams, path or self._path("mesh", suffix))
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

    def _saved(self, path: Path) -> None:
        self.last_path = Path(path)
        print(f"EDITOR-EXPORTED {path}", flush=True)
        self.saved.text = self.app.tr("panel.export.saved", path=Path(path).name)
        self.app.redraw_soon()

    def project_changed(self, path) -> None:
        self.snapshot, self.proxy, self.saved.text = None, None, ""

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        if self.last_path is not None:
            self.saved.text = tr("panel.export.saved", path=self.last_path.name)

    def tick(self) -> None:
        pass
