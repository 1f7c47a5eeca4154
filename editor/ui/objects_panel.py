"""Objects panel: the panoptic segments (colour, name, visibility), selection, rename/merge/split.

Appears with content once PROJECT/labels holds a PanopticScene (segmentation.scene). Rows are
allocated once (MAX_ROWS, things first, then stuff) and refilled in place. A row's name button
toggles its selection (EditorState.selection); the checkbox hides or shows the segment in the
``labels`` layer of the viewport (label points in their segment colours). Ctrl+click in the view
picks: a 1x1 render of the field at the clicked pixel gives the distance along that ray, turned
into z-depth for PanopticScene.pick; without a field, the nearest projected label point within a
few pixels is taken. "Find the objects" labels the project as a room, as one object apart from
what it stands on, or (the default) as segmentation.capture_kind decides, by the choice beside it.
Edits are saved to PROJECT/labels at once. Main thread, except the pick
render and the save, which run in workers.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from cloudstudio.editor.ui.widgets import Texts, o3d_image
from open3d.visualization import gui

MAX_ROWS = 24
KINDS = ("auto", "room", "object")  # the capture-kind choice beside "Find the objects"
PICK_RADIUS_PX = 6.0


class _Row:
    def __init__(self, panel: ObjectsPanel, em: float) -> None:
        self.panel, self.seg_id = panel, None
        self.widget = gui.Horiz(0.3 * em)
        self.colour = gui.ImageWidget(o3d_image(np.zeros((12, 18, 3), np.uint8)))
        self.visible = gui.Checkbox("")
        self.visible.set_on_checked(lambda on: panel.set_visible(self.seg_id, on))
        self.name = gui.Button("")
        self.name.toggleable = True
        self.name.set_on_clicked(lambda: panel.toggle_select(self.seg_id))
        for w in (self.colour, self.visible, self.name):
            self.widget.add_child(w)
        self.widget.visible = False


class ObjectsPanel:
    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.objects.title", em)
        self.empty = self.texts.label("panel.objects.empty")
        self.widget.add_child(self.empty)
        self.show_colours = gui.Checkbox("")
        self.show_colours.checked = True
        self.show_colours.set_on_checked(lambda on: self._refresh_layer())
        row = gui.Horiz(0.3 * em)
        row.add_child(self.show_colours)
        row.add_child(self.texts.label("panel.objects.show_colours"))
        self.widget.add_child(row)
        self.rows = [_Row(self, em) for _ in range(MAX_ROWS)]
        for r in self.rows:
            self.widget.add_child(r.widget)
        self.selected_label = gui.Label("")
        self.widget.add_child(self.selected_label)
        self.new_name = gui.TextEdit()
        self.widget.add_child(self.new_name)
        edit = gui.Horiz(0.3 * em)
        edit.add_child(self.texts.button("panel.objects.rename", self.rename_selected))
        edit.add_child(self.texts.button("panel.objects.merge", self.merge_selected))
        edit.add_child(self.texts.button("panel.objects.split", self.split_selected))
        self.widget.add_child(edit)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.button("panel.objects.label", self.label))
        self.kind = gui.Combobox()  # what was captured: KINDS[i] (segment --kind)
        for key in ("panel.objects.kind_auto", "panel.objects.kind_room", "panel.objects.kind_object"):
            self.kind.add_item("")
            self.texts.bind(lambda t, i=self.kind.number_of_items - 1: self.kind.change_item(i, t), key)
        row.add_child(self.kind)
        self.widget.add_child(row)
        self.scene = None  # segmentation.scene.PanopticScene
        self.last_pick: int | None = None
        app.state.subscribe("selection", lambda ev: self._show())

    # ---------------------------------------------------------------- loading
    def project_changed(self, path: Path) -> None:
        self.scene = None
        self.app.state.selection = frozenset()
        if not (path / "labels" / "segments.json").is_file():
            self._show()
            return

        def job(ctx):
            from cloudstudio.segmentation.scene import PanopticScene
            return PanopticScene.load(path)

        def done(scene) -> None:
            if self.app.project == path:
                self.scene = scene
                self._show()
                self._refresh_layer()
        self.app.start_job("panel.objects.title", job, done)

    def label(self) -> None:
        """Label the open project's objects from its trained field (a job), then list them."""
        from cloudstudio.editor.ui.training import label_job
        from cloudstudio.nerf import checkpoint as ckpt
        app, project = self.app, self.app.project
        if project is None or not ckpt.has_checkpoint(project / "model"):
            app.show_error(app.tr("panel.export.no_field"), app.tr("panel.export.no_field_fix"))
            return
        app.start_job("stage.label", label_job(project, KINDS[self.kind.selected_index]),
                      lambda out: self.project_changed(project) if app.project == project else None)

    def _segments(self) -> list:
        segs = list(self.scene.segments.values()) if self.scene is not None else []
        return sorted(segs, key=lambda s: (not s.thing, s.id))[:MAX_ROWS]

    def _show(self) -> None:
        segs, sel, tr = self._segments(), self.app.state.selection, self.app.tr
        self.empty.visible = not segs
        for row, seg in zip(self.rows, segs):
            row.seg_id = seg.id
            row.colour.update_image(o3d_image(np.tile(np.array(seg.colour, np.uint8), (12, 18, 1))))
            row.visible.checked = seg.visible
            row.name.text = seg.name or tr("panel.objects.unnamed", cls=seg.cls, id=seg.id)
            row.name.is_on = seg.id in sel
            row.widget.visible = True
        for row in self.rows[len(segs):]:
            row.widget.visible, row.seg_id = False, None
        self.selected_label.text = tr("panel.objects.selected", count=len(sel)) if sel else ""
        self.app.window.set_needs_layout()
        self.app.redraw_soon()

    def _refresh_layer(self) -> None:
        """The `labels` layer (visible segments' points in their colours) and the selection."""
        view, sc = self.app.view, self.scene
        if sc is None:
            return
        f = sc.field
        if self.show_colours.checked:
            visible = np.array([sc.segments[int(k)].visible if int(k) in sc.segments else False
                                for k in range(int(f.segment.max(initial=0)) + 1)], bool)
            keep = visible[f.segment] & (f.segment > 0)
            colours = np.zeros((int(f.segment.max(initial=0)) + 1, 3), np.uint8)
            for s in sc.segments.values():
                colours[s.id] = s.colour
            view.set_points("labels", f.points[keep], colours[f.segment[keep]], size=2.0)
        else:
            view.set_points("labels", None, None)
        sel = np.isin(f.segment, list(self.app.state.selection))
        view.set_points("selection", f.points[sel], np.tile([255, 255, 0], (int(sel.sum()), 1)), size=4.0)

    # ---------------------------------------------------------------- selection, edits
    def toggle_select(self, seg_id: int | None) -> None:
        if seg_id is None:
            return
        sel = set(self.app.state.selection)
        sel.symmetric_difference_update({seg_id})
        self.app.state.selection = frozenset(sel)
        self._refresh_layer()

    def set_visible(self, seg_id: int | None, on: bool) -> None:
        if seg_id is None or self.scene is None:
            return
        self.scene.hide(seg_id, not on)
        self._save()
        self._refresh_layer()

    def _edited(self, selection) -> None:
        self.app.state.selection = frozenset(selection)
        self._save()
        self._show()
        self._refresh_layer()

    def rename_selected(self) -> None:
        sel = sorted(self.app.state.selection)
        name = self.new_name.text_value.strip()
        if self.scene is not None and len(sel) == 1 and name:
            self.scene.rename(sel[0], name)
            self._edited(sel)

    def merge_selected(self) -> None:
        sel = sorted(self.app.state.selection)
        if self.scene is not None and len(sel) >= 2:
            self._edited([self.scene.merge(sel)])

    def split_selected(self) -> None:
        sel = sorted(self.app.state.selection)
        if self.scene is not None and len(sel) == 1:
            self._edited(self.scene.split(sel[0]))

    def _save(self) -> None:
        import copy
        project = self.app.project
        doc = copy.deepcopy(self.scene)  # the worker saves a snapshot; the UI may edit on meanwhile
        self.app.start_job("stage.export", lambda ctx: doc.save(project))

    # ---------------------------------------------------------------- picking
    def pick(self, u: float, v: float) -> None:
        """Select the object under viewport pixel (u, v) (a Ctrl+click, or a script)."""
        if self.scene is None:
            return
        view = self.app.view
        c2w, intr = view.current_c2w(), view.viewport_intrinsics()
        tm = view.tm
        if tm is None:
            self._picked(self._pick_by_points(u, v, c2w, intr))
            return
        col, row = int(np.floor(u)), int(np.floor(v))
        from cloudstudio.io.cameras import Intrinsics
        one = Intrinsics(1, 1, intr.fx, intr.fy, intr.cx - col, intr.cy - row)

        def render(cancel):
            from cloudstudio.io.geometry import distance_to_z
            from cloudstudio.nerf.render_api import render_view
            out = render_view(tm, one, c2w)
            return distance_to_z(out.depth, one) * (out.accumulation > 0.5)
        view.worker.submit(render, lambda z: self._picked(self.scene.pick(z, one, c2w, 0.5, 0.5)),
                           lambda exc: self.app.report_exception(exc))

    def _pick_by_points(self, u, v, c2w, intr) -> int:
        from cloudstudio.io.cameras import project
        pts = self.scene.field.points
        uv, z = project(pts, c2w, intr)
        near = (z > 0) & (np.hypot(uv[:, 0] - u, uv[:, 1] - v) < PICK_RADIUS_PX)
        if not near.any():
            return 0
        idx = np.flatnonzero(near)
        return int(self.scene.field.segment[idx[np.argmin(z[idx])]])

    def _picked(self, seg_id: int) -> None:
        self.last_pick = int(seg_id)
        print(f"EDITOR-PICK {self.last_pick}", flush=True)
        if seg_id and seg_id in self.scene.segments:
            self.app.state.selection = frozenset({int(seg_id)})
            self._refresh_layer()

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        self._show()

    def tick(self) -> None:
        pass
