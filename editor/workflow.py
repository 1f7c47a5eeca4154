"""The whole flow on one project, as plain functions: capture -> cameras -> field -> labels -> exports.

The CLI's `cloudstudio demo` and the editor's jobs both call these, so the two cannot drift apart.
Each stage is resumable and skips work that is already done: ``train_project`` continues the
project's checkpoint up to the time budget, ``ensure_demo_project`` keeps an ingested demo project
instead of re-running SfM. Nothing here touches a GUI.

Progress: ``progress(stage, done, total)`` with stage one of "render", "capture", "features",
"matching", "mapping" (ingest's own stages), nerf.export's
"render:...", "fuse:...", "write:..." stages (the text after ":" is a label). Thread affinity: every function runs on the caller's
thread (a worker in the editor); ``control`` (nerf.trainer.TrainControl) may be poked from any
thread to pause, resume or cancel training.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from cloudstudio.nerf.training import CPU_PRESET

Progress = Callable[[str, int, int], None]

DEMO_MINUTES = 3.0  # long enough for a recognisable room with cpu-fast on a 2-core laptop
DEMO_PRESET = CPU_PRESET  # the demo trains on a laptop's CPU


@dataclass
class FlowResult:
    """What a pipeline run produced (for the CLI summary and the editor's status line)."""

    project: Path
    lines: list[str] = field(default_factory=list)
    exports: list[Path] = field(default_factory=list)
    train_record: dict = field(default_factory=dict)
    export_seconds: float | None = None  # wall seconds of the exports (rendering the views included)


def ensure_demo_project(out: Path, rebuild: bool = False, progress: Progress | None = None):
    """The demo project under ``out`` (rendered + ingested once; reused after that unless ``rebuild``).

    Returns (project folder, ingest summary lines)."""
    from cloudstudio.io.demo import run_demo
    project = Path(out).expanduser() / "demo-project"
    if not rebuild and (project / "project.json").is_file() and (project / "sfm" / "scene.json").is_file():
        return project, [f"Reusing the demo project in {project} (--rebuild makes it again)"]
    summary = run_demo(Path(out), progress=progress)
    return summary.project, summary.lines()


def train_project(project: Path, preset: str = DEMO_PRESET, minutes: float | None = DEMO_MINUTES,
                  control=None, on_progress: Callable | None = None, early_stop: bool = True) -> dict:
    """Train (or resume) PROJECT/model; returns the record stored in project.json's stages["train"].

    A model already trained with another preset is resumed with its own preset (its config wins),
    so re-running the demo never throws a model away. ``on_progress(nerf.trainer.Progress)`` runs on
    this thread after every step."""
    from cloudstudio.nerf.proxy import try_save_trainer_proxy
    from cloudstudio.nerf.trainer import StopReason
    from cloudstudio.nerf.training import build_trainer, resume_or_preset, run_record, train_stage

    project = Path(project)
    cfg, _saved = resume_or_preset(project / "model", preset)
    cfg.minutes, cfg.early_stop = minutes, early_stop
    trainer = build_trainer(project, cfg, control)
    resumed = trainer.resume()
    with train_stage(project, trainer, cfg, resumed, "train (demo)") as record:
        summary = trainer.run(on_progress)
        if summary.reason is not StopReason.CANCELLED:  # a cancel (Ctrl-C) means stop now
            why = try_save_trainer_proxy(project, trainer)  # the editor shows it on opening, no bake
            if why is not None:
                logging.getLogger(__name__).warning("could not save the viewport proxy: %s", why)
        record.update(run_record(trainer, summary))
        return dict(record)


DEMO_EXPORT_VIEWS = 20  # bench export on bench-room: 20 views give the same mesh Chamfer as 40 in 2/3 of the time


def export_project(project: Path, targets=(("pointcloud", "ply"), ("mesh", "ply")),
                   progress: Progress | None = None, views: int | None = DEMO_EXPORT_VIEWS) -> list[Path]:
    """PROJECT/exports/scene-<what>.<fmt> for each (what, fmt), from one set of rendered views."""
    from cloudstudio.nerf.export import ExportSettings, export_scenes
    return export_scenes(Path(project), list(targets), settings=ExportSettings(views=views), progress=progress)


def run_demo_flow(out: Path, minutes: float = DEMO_MINUTES, rebuild: bool = False, exports: bool = True,
                  progress: Progress | None = None, control=None, on_train_progress: Callable | None = None,
                  on_stage: Callable[[str], None] | None = None) -> FlowResult:
    """Demo room -> cameras -> cpu-fast field for ``minutes`` -> point cloud and mesh exports;
    a cancelled ``control`` (nerf.trainer.TrainControl) ends it after training's save.
    ``on_stage(name)`` hears "train" before the training and "rest" after it (the CLI's Ctrl-C
    cancels the training but interrupts anything else)."""
    project, lines = ensure_demo_project(out, rebuild, progress)
    result = FlowResult(project, list(lines))
    if minutes > 0:
        if on_stage is not None:
            on_stage("train")
        try:
            rec = train_project(project, DEMO_PRESET, minutes, control, on_train_progress)
        finally:
            if on_stage is not None:
                on_stage("rest")
        result.train_record = rec
        psnr = "n/a" if rec.get("eval_psnr") is None else f"{rec['eval_psnr']:.2f} dB"
        result.lines.append(f"Trained:            {rec['steps']} steps, {rec['train_seconds'] / 60:.1f} min "
                            f"({rec['preset']}{', ' + rec['method'] if rec.get('method') else ''}), held-out PSNR {psnr}")
        if rec.get("train_seconds"):
            from cloudstudio.nerf.config import preset as _preset
            from cloudstudio.nerf.compute import ComputePlan
            rays = _preset(rec["preset"]).train_num_rays_per_batch * rec["steps"] / rec["train_seconds"]
            result.lines.append(f"Speed:              {rays:.0f} rays/s with "
                                f"{ComputePlan.from_dict(rec['compute_plan']).describe()}")
    if control is not None and control.cancelled:
        result.lines.append("Stopped:            the model is saved; the exports were skipped")
        return result
    if exports and minutes > 0:
        t0 = time.perf_counter()
        for path in export_project(project, progress=progress):
            result.exports.append(path)
            result.lines.append(f"Exported:           {path}")
        result.export_seconds = round(time.perf_counter() - t0, 1)
        result.lines.append(f"Export time:        {result.export_seconds:.1f} s "
                            f"({DEMO_EXPORT_VIEWS} views rendered once for both files)")
    return result


def print_result(result: FlowResult) -> None:
    print("\n".join(result.lines))
    print(f"\nThe demo project is ready: {result.project}", file=sys.stdout)


def summary_json(result: FlowResult) -> str:
    return json.dumps({"project": str(result.project), "exports": [str(p) for p in result.exports],
                       "export_seconds": result.export_seconds, "train": result.train_record}, indent=2)
