"""Jobs panel: one row per running job (title, progress bar, ETA, Pause/Resume, Cancel).

Rows are allocated once (MAX_ROWS) and shown/hidden; they redraw from EditorState.jobs (the
window subscribes ``update``). Pause/Cancel go to the job's JobHandle. Main thread only.
"""

from __future__ import annotations

from cloudstudio.editor.ui.widgets import Texts, duration
from open3d.visualization import gui

MAX_ROWS = 3


class _Row:
    def __init__(self, panel: JobsPanel, em: float) -> None:
        self.panel, self.job_id, self.paused = panel, None, False
        self.widget = gui.Vert(0.2 * em)
        self.title = gui.Label("")
        self.bar = gui.ProgressBar()
        self.eta = gui.Label("")
        buttons = gui.Horiz(0.3 * em)
        self.pause = gui.Button("")
        self.cancel = gui.Button("")
        self.pause.set_on_clicked(self._on_pause)
        self.cancel.set_on_clicked(self._on_cancel)
        buttons.add_child(self.pause)
        buttons.add_child(self.cancel)
        for w in (self.title, self.bar, self.eta, buttons):
            self.widget.add_child(w)
        self.widget.visible = False

    def _handle(self):
        return None if self.job_id is None else self.panel.app.runner.handle(self.job_id)

    def _on_pause(self) -> None:
        h = self._handle()
        if h is not None:
            h.resume() if self.paused else h.pause()

    def _on_cancel(self) -> None:
        h = self._handle()
        if h is not None:
            h.cancel()
            self.eta.text = self.panel.app.tr("job.cancelling")

    def show(self, status, tr) -> None:
        self.job_id, self.paused = status.job_id, status.phase == "paused"
        p = status.progress
        title, stage = self.panel.app.job_title(status), tr(p.message) if p.message else ""
        self.title.text = f"{title} - {stage}" if stage and stage != title else title
        self.bar.value = p.fraction or 0.0
        if self.paused:
            self.eta.text = tr("job.paused")
        elif p.total:
            self.eta.text = f"{tr('job.progress', done=int(p.done), total=int(p.total))} · {duration(p.eta_s, tr)}"
        else:
            self.eta.text = tr("job.eta_unknown")
        self.pause.text = tr("job.resume") if self.paused else tr("job.pause")
        self.cancel.text = tr("job.cancel")
        self.widget.visible = True


class JobsPanel:
    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.jobs.title", em)
        self.status = gui.Label("")  # the viewport's state (preview, field at 1/n), set by the window
        self.widget.add_child(self.status)
        self.idle = self.texts.label("app.ready")
        self.widget.add_child(self.idle)
        self.rows = [_Row(self, em) for _ in range(MAX_ROWS)]
        for row in self.rows:
            self.widget.add_child(row.widget)
        self._jobs = ()

    def update(self, jobs) -> None:
        self._jobs = jobs
        active = [s for s in jobs if s.active][-MAX_ROWS:]
        tr = self.app.tr
        for row, status in zip(self.rows, active):
            row.show(status, tr)
        for row in self.rows[len(active):]:
            row.widget.visible, row.job_id = False, None
        self.idle.visible = not active
        self.app.window.set_needs_layout()
        self.app.redraw_soon()

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        self.update(self._jobs)

    def project_changed(self, path) -> None:
        pass

    def tick(self) -> None:
        pass
