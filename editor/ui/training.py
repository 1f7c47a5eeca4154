"""Training and ingest as editor jobs (GUI-free): what the train and project panels start.

``train_job(project, settings, bridge, on_metrics, on_snapshot)`` returns a job function for
``JobRunner.start``. The worker thread starts the project's training in a process of its own
(nerf.train_process: the same trainer as `cloudstudio train`, resuming PROJECT/model unless
``fresh``; in-process training held the GIL the window needs, see that module), reads its events
and reports:
- ``ctx.progress(step, total)``: the progress bar and ETA of the jobs row;
- ``on_metrics(list[Sample])`` through the bridge, every ``metrics_every_s`` of
  ``settings.process`` (nerf.train_process.ProcessSettings; the plot);
- ``on_snapshot(TrainedModel)`` through the bridge every ``snapshot_every_s`` and at the end:
  the weights the viewport renders from while training goes on (loaded from the process's
  snapshot file on this worker thread);
- ``on_proxy(points, colors)`` through the bridge every ``proxy_every_s`` and at the end: the
  viewport's proxy cloud, baked by the training process (so no bake runs beside the GUI).
Pause: the job handle's pause is passed on to the process (it stops between two steps) and the
worker blocks in its next progress report until resumed. Cancel: the process stops after the
current step and saves its checkpoint, then the job ends as cancelled; a cancelled run resumes
where it stopped. Failures in the process come back as its error event (a UserError keeps its
what/fix); a process that dies without one becomes a UserError naming its log.

``ingest_job(source, out)`` wraps io.ingest.ingest; its stage reports become progress with a
locale key as message (stage.extract, stage.sfm), and Cancel stops it cleanly (ingest builds in a temp folder).

Thread affinity: the returned functions run on a JobRunner worker; the callbacks on the main thread.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cloudstudio.editor.jobs import Bridge, Cancelled, JobContext
from cloudstudio.nerf.train_process import ProcessSettings
from cloudstudio.nerf.training import CPU_PRESET, discard_model, resume_or_preset

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrainSettings:
    preset: str = CPU_PRESET
    max_steps: int | None = None   # total steps (None: the preset's)
    minutes: float | None = None   # total training-time budget (None: none, even if the saved run had one)
    fresh: bool = False            # discard an existing model
    device: str = "auto"
    early_stop: bool = True
    process: ProcessSettings = field(default_factory=ProcessSettings)  # how the process reports


@dataclass(frozen=True)
class Sample:
    """One training step's figures: step, loss, batch PSNR (dB), held-out PSNR (dB or None)."""

    step: int
    loss: float
    psnr: float
    eval_psnr: float | None


def _config(project: Path, settings: TrainSettings):
    # a resumed run keeps the preset it was started with (as `cloudstudio train` does)
    cfg, _saved = resume_or_preset(project / "model", settings.preset)
    cfg.device = settings.device
    cfg.early_stop = settings.early_stop
    if settings.max_steps is not None:
        cfg.max_steps = settings.max_steps
    # The window has Pause and Cancel, so a budget saved by a CLI run (`--minutes`) must not end
    # an editor session at once when the user presses Start on a model trained before.
    cfg.minutes = settings.minutes
    return cfg


def _samples(rows: list[list]) -> list[Sample]:
    nan = float("nan")
    return [Sample(int(r[0]), nan if r[1] is None else float(r[1]), nan if r[2] is None else float(r[2]),
                   None if r[3] is None else float(r[3])) for r in rows]


def train_job(project: Path, settings: TrainSettings, bridge: Bridge,
              on_metrics: Callable[[list[Sample]], None],
              on_snapshot: Callable[[Any], None],
              on_proxy: Callable[[Any, Any], None] | None = None,
              on_warning: Callable[[str], None] | None = None) -> Callable[[JobContext], dict]:
    """A JobRunner job that trains `project` in its own process (nerf.train_process; see the
    module docstring); its result is the stage record (reason, steps, seconds, held-out PSNR).
    ``on_warning(message)`` (main thread, through the bridge): training is not converging."""
    project = Path(project)

    def job(ctx: JobContext) -> dict:
        from cloudstudio.io.errors import UserError
        from cloudstudio.nerf.render_api import TrainedModel
        from cloudstudio.nerf.train_process import TrainProcess, load_proxy
        ctx.progress(0, None, "")
        if settings.fresh:
            discard_model(project)
        cfg = _config(project, settings)
        process = settings.process if on_proxy else dataclasses.replace(settings.process, proxy_every_s=-1.0)
        proc = TrainProcess.start(project, cfg.to_json(), project / "logs" / "train-process.log", process)
        cancelled, outcome = False, None
        try:
            for ev in proc.events():
                kind = ev["event"]
                if kind == "progress":
                    samples = _samples(ev["samples"])
                    bridge.post(lambda s=samples: on_metrics(s))
                    if cancelled:
                        continue
                    try:
                        if ctx.pause_requested:
                            proc.send("pause")
                            ctx.progress(ev["step"], ev["total"])  # blocks until resumed
                            proc.send("resume")
                        else:
                            ctx.progress(ev["step"], ev["total"])
                    except Cancelled:
                        cancelled = True  # the process stops after this step and saves
                        proc.send("cancel")
                elif kind == "snapshot":
                    tm = TrainedModel.load_file(ev["path"], settings.device)
                    bridge.post(lambda tm=tm: on_snapshot(tm))
                elif kind == "proxy" and on_proxy is not None:
                    points, colors, _step = load_proxy(ev["path"])
                    bridge.post(lambda p=points, c=colors: on_proxy(p, c))
                elif kind == "warning" and on_warning is not None:
                    bridge.post(lambda m=ev["message"]: on_warning(m))
                elif kind in ("done", "error"):
                    outcome = ev
        finally:
            if outcome is None:
                proc.send("cancel")  # this thread is failing: never leave the process running
            code = proc.wait(60.0)
        if outcome is None:
            raise UserError(f"Training stopped unexpectedly (exit code {code}).",
                            f"The last checkpoint is kept: press Train to go on from it. Details are in "
                            f"{proc.log_path}.")
        if outcome["event"] == "error":
            if outcome.get("user"):
                raise UserError(outcome["what"], outcome.get("fix", ""))
            raise RuntimeError(f"{outcome['what']}\n{outcome.get('detail', '')}")
        if outcome["record"].get("reason") == "cancelled":
            raise Cancelled()
        return dict(outcome["record"])

    return job


def ingest_job(source: Path, out: Path, max_frames: int | None = None) -> Callable[[JobContext], Any]:
    """A JobRunner job that ingests a video or photo folder into the new project `out`
    (``max_frames`` None: io.capture.CaptureConfig's keyframe budget)."""

    def job(ctx: JobContext):
        from cloudstudio.io.capture import CaptureConfig
        from cloudstudio.io.ingest import ingest
        ctx.progress(0, None, "stage.extract")
        capture = CaptureConfig() if max_frames is None else CaptureConfig(max_frames=max_frames)
        # messages are locale keys (the jobs row translates them): frames, then cameras
        return ingest(Path(source), Path(out), capture_config=capture,
                      progress=lambda stage, done, total: ctx.progress(
                          done, total, "stage.extract" if stage.startswith("capture") else "stage.sfm"),
                      cancel=ctx.cancel_token)

    return job


def label_job(project: Path, kind: str = "auto") -> Callable[[JobContext], Path]:
    """A JobRunner job that labels a trained project (as `cloudstudio segment PROJECT`) in a child
    process (segmentation.label_process: its Open3D calls hold the GIL for seconds): depth
    rendered from the field over the segmentation's default views and scale, fused into a
    PanopticScene, saved to PROJECT/labels; a room, or one object apart from its support where
    the cameras circle it (``kind`` "auto": segmentation.capture_kind), or as ``kind`` says
    ("room", "object"). Cancel stops the process; the old labels stay."""
    project = Path(project)

    def job(ctx: JobContext) -> Path:
        from cloudstudio.io.errors import UserError
        from cloudstudio.segmentation import label_process
        ctx.progress(0, None, "stage.label")
        proc = label_process.start(project, project / "logs" / "label-process.log",
                                   label_process.LabelSettings(kind=kind))
        outcome = None
        try:
            for line in proc.lines():
                ev = label_process.parse_event(line)
                if ev["event"] == "progress":
                    try:
                        ctx.progress(ev["done"], ev["total"], "stage.label")
                    except Cancelled:
                        proc.send("cancel")
                elif ev["event"] == "kind":  # room or one object: the child decides (capture_kind)
                    log.info("labelling %s as %s: %s", project, ev["kind"], ev["reason"])
                else:
                    outcome = ev
        finally:
            if outcome is None:
                proc.send("cancel")
            code = proc.wait(60.0)
        if outcome is None:
            raise UserError(f"Labelling stopped unexpectedly (exit code {code}).",
                            f"Press Segment to try again. Details are in {proc.log_path}.")
        if outcome["event"] == "cancelled":
            raise Cancelled()
        if outcome["event"] == "error":
            if outcome.get("user"):
                raise UserError(outcome["what"], outcome.get("fix", ""))
            raise RuntimeError(f"{outcome['what']}\n{outcome.get('detail', '')}")
        return Path(outcome["path"])

    return job
