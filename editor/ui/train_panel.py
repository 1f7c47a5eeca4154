"""Train panel: preset, Start / Pause / Resume / Cancel, live loss and PSNR plot.

Training runs in its own process, driven by a JobRunner worker (editor.ui.training.train_job);
metrics, model snapshots and proxy clouds arrive through the bridge. Each snapshot goes to the
viewport (the field re-renders); every ``proxy_every_s`` of ``process``
(nerf.train_process.ProcessSettings) the training process bakes a proxy
(nerf.bake.bake_proxy: a cloud at 1/8 resolution over up to ``proxy_views`` capture cameras) that
replaces the SfM points. A model opened without training gets its proxy from a bake job here
(``refresh_proxy``). The plot is a numpy image (editor.ui.plot), redrawn at most every
``plot_every_s``. Main thread only.
"""

from __future__ import annotations

import time

import numpy as np
from cloudstudio.editor.ui.plot import train_plot
from cloudstudio.editor.ui.widgets import Texts, o3d_image
from cloudstudio.nerf.config import PRESET_NAMES
from cloudstudio.nerf.train_process import ProcessSettings
from open3d.visualization import gui

PLOT_W, PLOT_H = 300, 120


class TrainPanel:
    process = ProcessSettings()  # how the training process reports; its proxy settings serve the bakes here too
    plot_every_s = 0.25
    min_proxy_points = 500

    def __init__(self, app) -> None:
        self.app = app
        em = app.em
        self.texts = Texts(app.tr)
        self.widget = self.texts.section("panel.train.title", em)
        row = gui.Horiz(0.3 * em)
        row.add_child(self.texts.label("panel.train.preset"))
        self.preset = gui.Combobox()
        for name in PRESET_NAMES:
            self.preset.add_item(app.tr(f"preset.{name}"))
        self.preset.selected_index = PRESET_NAMES.index(app.state.preset)
        self.preset.set_on_selection_changed(self._on_preset)
        row.add_child(self.preset)
        self.widget.add_child(row)
        buttons = gui.Horiz(0.3 * em)
        self.start_button = self.texts.button("panel.train.start", lambda: self.start())
        self.pause_button = gui.Button("")
        self.pause_button.set_on_clicked(self.toggle_pause)
        self.cancel_button = self.texts.button("job.cancel", self.cancel)
        for b in (self.start_button, self.pause_button, self.cancel_button):
            buttons.add_child(b)
        self.widget.add_child(buttons)
        self.figures = gui.Label("")
        self.widget.add_child(self.figures)
        self.warning = gui.Label("")  # training is not converging (nerf/convergence.py), until the next start
        self.widget.add_child(self.warning)
        self.plot = gui.ImageWidget(o3d_image(train_plot([], [], [], PLOT_W, PLOT_H)))
        self.widget.add_child(self.plot)
        self.handle = None
        self.samples: list = []
        self._plot_t = 0.0
        self._plot_dirty = False
        self._proxy_t = -1e9
        self._baking = False
        self._update_buttons()

    # ---------------------------------------------------------------- actions
    def _on_preset(self, text: str, index: int) -> None:
        self.app.state.preset = PRESET_NAMES[index]

    def start(self, max_steps: int | None = None, minutes: float | None = None, fresh: bool = False,
              snapshot_every_s: float | None = None, early_stop: bool = True, on_finished=None):
        """Start (or resume from the last checkpoint) training the open project (``snapshot_every_s``
        None: ``self.process``'s)."""
        import dataclasses

        from cloudstudio.editor.ui.training import TrainSettings, train_job
        app = self.app
        if app.project is None:
            app.show_error(app.tr("panel.project.none"), "")
            return None
        if self.handle is not None and self.app.state.job(self.handle.job_id) is not None \
                and self.app.state.job(self.handle.job_id).active:
            return self.handle
        process = self.process if snapshot_every_s is None else \
            dataclasses.replace(self.process, snapshot_every_s=snapshot_every_s)
        settings = TrainSettings(preset=app.state.preset, max_steps=max_steps, minutes=minutes, fresh=fresh,
                                 early_stop=early_stop, process=process)
        self.samples = []
        self.warning.text = ""
        job = train_job(app.project, settings, app.bridge, self.add_samples,
                        lambda tm: app.set_snapshot(tm, bake_proxy=False), self.show_proxy, self.show_warning)
        self.handle = app.start_job("stage.train", job, lambda r: self._finished(r, on_finished))
        self._update_buttons()
        return self.handle

    def _finished(self, record, on_finished) -> None:
        self._update_buttons()
        if on_finished is not None:
            on_finished(record)

    def toggle_pause(self) -> None:
        status = self._status()
        if status is None or not status.active:
            return
        self.handle.resume() if status.phase == "paused" else self.handle.pause()

    def pause(self) -> None:
        if self.handle is not None:
            self.handle.pause()

    def resume(self) -> None:
        if self.handle is not None:
            self.handle.resume()

    def cancel(self) -> None:
        if self.handle is not None:
            self.handle.cancel()

    def _status(self):
        return None if self.handle is None else self.app.state.job(self.handle.job_id)

    def _update_buttons(self) -> None:
        tr, status = self.app.tr, self._status()
        running = status is not None and status.active
        self.pause_button.text = tr("job.resume") if status is not None and status.phase == "paused" \
            else tr("job.pause")
        self.pause_button.enabled = self.cancel_button.enabled = running
        self.start_button.enabled = not running

    # ---------------------------------------------------------------- updates (main thread)
    def show_warning(self, message: str) -> None:
        """Training is not converging: the measured likely cause and what to do (the training
        process's English text after a translated heading)."""
        self.warning.text = self.app.tr("panel.train.not_converging") + "\n" + message

    def add_samples(self, samples) -> None:
        self.samples.extend(samples)
        self._plot_dirty = True

    @property
    def last_step(self) -> int:
        return self.samples[-1].step if self.samples else 0

    def show_proxy(self, points, colors) -> None:
        """A new proxy cloud (from the training process or a bake job): draw it, offer it for
        export; ignored while it is too sparse to be better than the SfM points."""
        if len(points) >= self.min_proxy_points:
            self.app.view.set_points("proxy", points, colors, size=3.0)
            self.app.panels["export"].proxy = (points, colors)

    def _saved_proxy(self, tm) -> bool:
        """Show the proxy the training process saved for this very model (same step), if any:
        opening a trained project then needs no bake (a bake beside the first field renders
        stalled the window 0.5-1 s)."""
        from cloudstudio.nerf.proxy import PROXY_NAME
        from cloudstudio.nerf.train_process import ProtocolError, load_proxy
        path = None if self.app.project is None else self.app.project / "model" / PROXY_NAME
        if path is None or not path.is_file():
            return False
        try:
            points, colors, step = load_proxy(path)
        except ProtocolError:
            return False
        if step != tm.step:
            return False
        self.show_proxy(points, colors)
        self._proxy_t = time.monotonic()
        return True

    def refresh_proxy(self, tm) -> None:
        """Bake a new proxy from snapshot `tm` unless one is baking or the last is recent."""
        if self._baking or time.monotonic() - self._proxy_t < self.process.proxy_every_s:
            return
        if self._saved_proxy(tm):
            return
        from cloudstudio.nerf.proxy import bake_proxy, proxy_cameras
        cams = list(self.app.view.cameras)
        cams = proxy_cameras(cams, self.process.proxy_views)
        if not cams:
            return
        self._baking, self._proxy_t = True, time.monotonic()

        def job(ctx):
            # one torch thread (per calling thread with OpenMP): the bake runs beside training,
            # and every extra runnable thread delays the GIL's return to the main loop
            # (measured: 205-210 ms stalls during bakes with two)
            import torch
            torch.set_num_threads(1)
            return bake_proxy(tm, cams, scale=0.125, cancel=ctx.cancel_token,
                              progress=lambda d, t: ctx.progress(d, t))

        def done(cloud) -> None:
            self._baking = False
            if cloud is not None:
                self.show_proxy(cloud.points, cloud.colors)
        self._bake_id = self.app.start_job("stage.bake", job, done).job_id

    def tick(self) -> None:
        if self._baking:  # a failed or cancelled bake must clear the flag too
            bake = self.app.state.job(self._bake_id)
            if bake is not None and not bake.active:
                self._baking = False
        self._update_buttons()
        now = time.monotonic()
        if self._plot_dirty and now - self._plot_t >= self.plot_every_s:
            self._redraw_plot()
            self._plot_t, self._plot_dirty = now, False

    def _redraw_plot(self) -> None:
        s = self.samples
        steps = np.array([x.step for x in s], np.float64)
        loss = np.array([x.loss for x in s], np.float64)
        psnr = np.array([x.psnr for x in s], np.float64)
        self.plot.update_image(o3d_image(train_plot(steps, loss, psnr, PLOT_W, PLOT_H)))
        last = s[-1]
        text = f"{self.app.tr('panel.train.step', step=last.step)} · {self.app.tr('panel.train.loss')} " \
               f"{last.loss:.4f} · {self.app.tr('panel.train.psnr', psnr=last.psnr)}"
        if last.eval_psnr is not None:
            text += "\n" + self.app.tr("panel.train.eval_psnr", psnr=last.eval_psnr)
        self.figures.text = text
        self.app.redraw_soon()

    def retranslate(self, tr) -> None:
        self.texts.apply(tr)
        for i, name in enumerate(PRESET_NAMES):
            self.preset.change_item(i, tr(f"preset.{name}"))
        self._update_buttons()
        if self.samples:
            self._redraw_plot()

    def project_changed(self, path) -> None:
        self.samples = []
        self._proxy_t = -1e9
