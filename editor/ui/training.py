"""Training and ingest as editor jobs (GUI-free): what the train and project panels start.

``train_job(project, settings, bridge, on_metrics, on_snapshot)`` returns a job function for
``JobRunner.start``. On the worker thread it builds the project's trainer (the same way as
`cloudstudio train`: resume from PROJECT/model unless ``fresh``), runs it and reports:
- ``ctx.progress(step, total)``: the progress bar and ETA of the jobs row;
- ``on_metrics(list[Sample])`` through the bridge, at most every ``metrics_every_s`` (the plot);
- ``on_snapshot(TrainedModel)`` through the bridge every ``snapshot_every_s`` and at the end:
  a copy of the weights the viewport renders and bakes from while training goes on.
Pause: the job handle's pause blocks the worker inside its next progress report (between two
steps). Cancel: the trainer is told to stop after the current step and saves its checkpoint, then
the job ends as cancelled; a cancelled run resumes where it stopped.

``ingest_job(source, out)`` wraps io.ingest.ingest; its stage reports become progress with a
locale key as message (stage.extract, stage.sfm), and Cancel stops it cleanly (ingest builds in a temp folder).

Thread affinity: the returned functions run on a JobRunner worker; the callbacks on the main thread.
"""

from __future__ import annotations

import contextlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cloudstudio.editor.jobs import Bridge, Cancelled, JobContext


@dataclass(frozen=True)
class TrainSettings:
    preset: str = "cpu-fast"
    max_steps: int | None = None   # total steps (None: the preset's)
    minutes: float | None = None   # total training-time budget (None: none, even if the saved run had one)
    fresh: bool = False            # discard an existing model
    device: str = "auto"
    snapshot_every_s: float = 10.0
    metrics_every_s: float = 0.2
    early_stop: bool = True


@dataclass(frozen=True)
class Sample:
    """One training step's figures: step, loss, batch PSNR (dB), held-out PSNR (dB or None)."""

    step: int
    loss: float
    psnr: float
    eval_psnr: float | None


def _config(project: Path, settings: TrainSettings):
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.trainer import TrainConfig
    model_dir = project / "model"
    if not settings.fresh and ckpt.has_checkpoint(model_dir) and (model_dir / ckpt.CONFIG_NAME).is_file():
        # a resumed run keeps the preset it was started with (as `cloudstudio train` does)
        cfg = TrainConfig.from_json((model_dir / ckpt.CONFIG_NAME).read_text(encoding="utf-8"),
                                    str(model_dir / ckpt.CONFIG_NAME))
    else:
        cfg = TrainConfig.for_preset(settings.preset)
    cfg.device = settings.device
    cfg.early_stop = settings.early_stop
    if settings.max_steps is not None:
        cfg.max_steps = settings.max_steps
    # The window has Pause and Cancel, so a budget saved by a CLI run (`--minutes`) must not end
    # an editor session at once when the user presses Start on a model trained before.
    cfg.minutes = settings.minutes
    return cfg


class _Reporter:
    """The trainer's on_progress: progress, throttled metrics and snapshots (worker thread)."""

    def __init__(self, ctx: JobContext, trainer, settings: TrainSettings, bridge: Bridge,
                 on_metrics: Callable[[list[Sample]], None], on_snapshot: Callable[[Any], None]) -> None:
        self.ctx, self.trainer, self.settings, self.bridge = ctx, trainer, settings, bridge
        self.on_metrics, self.on_snapshot = on_metrics, on_snapshot
        self.buffer: list[Sample] = []
        self.t_metrics = self.t_snapshot = time.monotonic()

    def __call__(self, p) -> None:
        self.buffer.append(Sample(p.step, p.loss, p.psnr, p.eval_psnr))
        now = time.monotonic()
        if now - self.t_metrics >= self.settings.metrics_every_s:
            self.flush_metrics()
        if now - self.t_snapshot >= self.settings.snapshot_every_s:
            self.snapshot()
        try:
            self.ctx.progress(p.step, p.total_steps)
        except Cancelled:
            self.trainer.control.cancel()  # stop after this step; run() saves the checkpoint

    def flush_metrics(self) -> None:
        samples, self.buffer = self.buffer, []
        self.t_metrics = time.monotonic()
        if samples:
            self.bridge.post(lambda: self.on_metrics(samples))

    def snapshot(self) -> None:
        from cloudstudio.nerf.render_api import TrainedModel
        tm = TrainedModel.from_trainer(self.trainer)
        self.t_snapshot = time.monotonic()
        self.bridge.post(lambda: self.on_snapshot(tm))


def train_job(project: Path, settings: TrainSettings, bridge: Bridge,
              on_metrics: Callable[[list[Sample]], None],
              on_snapshot: Callable[[Any], None]) -> Callable[[JobContext], dict]:
    """A JobRunner job that trains `project` (see the module docstring); its result is the
    stage record (reason, steps, seconds, held-out PSNR)."""
    project = Path(project)

    def job(ctx: JobContext) -> dict:
        import shutil

        from cloudstudio.io.project import PROJECT_FILE, Project
        from cloudstudio.nerf.cli_commands import build_trainer
        from cloudstudio.nerf.trainer import CallbackPoint, StopReason, TrainControl
        ctx.progress(0, None, "")
        if settings.fresh and (project / "model").exists():
            shutil.rmtree(project / "model")
        cfg = _config(project, settings)
        trainer = build_trainer(project, cfg, TrainControl())
        resumed = trainer.resume()
        proj = Project.open(project) if (project / PROJECT_FILE).is_file() else None
        stage = proj.stage("train") if proj is not None else contextlib.nullcontext({})
        reporter = _Reporter(ctx, trainer, settings, bridge, on_metrics, on_snapshot)
        try:
            with stage as record:
                if proj is not None:
                    log = proj.logger()
                    log.info("train (editor): resumed=%s at step %d, config %s", resumed,
                             trainer.step_count, json.dumps(json.loads(cfg.to_json())))
                    trainer.add_callback(CallbackPoint.AFTER_EVAL, lambda t, step: log.info(
                        "train: step %d, %.1f s, held-out PSNR %.3f dB", step, t.train_seconds,
                        t.last_eval_psnr))
                ctx.check_cancelled()
                summary = trainer.run(reporter)
                record.update(reason=summary.reason.value, steps=summary.steps,
                              train_seconds=round(summary.seconds, 1), eval_psnr=summary.eval_psnr,
                              preset=cfg.preset, editor=True)
        finally:
            if proj is not None:
                proj.close_log()
        reporter.flush_metrics()
        reporter.snapshot()
        if summary.reason is StopReason.CANCELLED:
            raise Cancelled()
        return dict(record)

    return job


def ingest_job(source: Path, out: Path, max_frames: int = 150) -> Callable[[JobContext], Any]:
    """A JobRunner job that ingests a video or photo folder into the new project `out`."""

    def job(ctx: JobContext):
        from cloudstudio.io.capture import CaptureConfig
        from cloudstudio.io.ingest import ingest
        ctx.progress(0, None, "stage.extract")
        # messages are locale keys (the jobs row translates them): frames, then cameras
        return ingest(Path(source), Path(out), capture_config=CaptureConfig(max_frames=max_frames),
                      progress=lambda stage, done, total: ctx.progress(
                          done, total, "stage.extract" if stage.startswith("capture") else "stage.sfm"),
                      cancel=ctx.cancel_token)

    return job


def label_job(project: Path) -> Callable[[JobContext], Path]:
    """A JobRunner job that labels a trained project (as `cloudstudio segment PROJECT`): depth
    rendered from the field over the segmentation's default views and scale, fused into a
    PanopticScene, saved to PROJECT/labels."""
    project = Path(project)

    def job(ctx: JobContext) -> Path:
        from cloudstudio.segmentation.cli_commands import DEFAULT_SCALE, DEFAULT_VIEWS
        from cloudstudio.segmentation.nerf_source import NerfDepthSource
        from cloudstudio.segmentation.pipeline import segment
        ctx.progress(0, None, "stage.label")
        src = NerfDepthSource(project, scale=DEFAULT_SCALE, max_views=DEFAULT_VIEWS, cancel=ctx.cancel_token,
                              on_view=lambda k, n: ctx.progress(k, n, "stage.label"))
        scene, _times = segment(src, src.c2w[src.indices])
        ctx.check_cancelled()
        return scene.save(project)

    return job


PROXY_CHUNK_RAYS = 2048  # see scene_view.VIEW_CHUNK_RAYS: the C++ hash grid holds the GIL per call


def bake_proxy(tm, cameras, scale: float = 0.125, cancel=None, progress=None, min_accumulation: float = 0.9,
               min_count: int = 2):
    """The viewport's proxy from a model snapshot: nerf.bake's point cloud, but rendered in small
    chunks (render_rgbd's default chunk held the GIL for seconds: measured 1.4-2.1 s main-loop
    stalls by bench/editor.py) and without normals (the proxy is drawn unlit), merged by nerf.bake's
    numpy voxel filter rather than Open3D's (which holds the GIL: 100-150 ms stalls). None if
    cancelled."""
    import numpy as np
    from cloudstudio.nerf.bake import RGBDView, quick_cloud_from_views
    from cloudstudio.nerf.render_api import render_view
    views = []
    for k, (intr, c2w) in enumerate(cameras):
        small = intr.without_distortion()
        small = small.scaled(max(1, round(intr.width * scale)) / intr.width,
                             max(1, round(intr.height * scale)) / intr.height)
        r = render_view(tm, small, np.asarray(c2w, np.float64), chunk=PROXY_CHUNK_RAYS, cancel=cancel)
        if r is None:
            return None
        views.append(RGBDView(np.clip(r.rgb * 255 + 0.5, 0, 255).astype(np.uint8), r.depth,
                              r.accumulation, small, np.asarray(c2w, np.float64)))
        if progress is not None:
            progress(k + 1, len(cameras))
    return quick_cloud_from_views(views, min_accumulation, min_count=min_count)
