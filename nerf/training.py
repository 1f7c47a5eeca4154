"""The training stage as plain functions: what `cloudstudio train`, the demo flow
(editor.workflow), the editor's training process (nerf.train_process, started by
editor.ui.training) and the benches call, so they cannot drift apart.

- ``resume_or_preset(model_dir, preset, method, device)``: the config a checkpointed model was
  started with, or a fresh one from a preset (``preset`` None: ``default_preset(device)``).
- ``build_trainer(project, cfg, ...)``: the Trainer of a project, with this machine's compute
  plan (nerf.compute).
- ``train_stage(project, trainer, cfg, resumed)``: the project's "train" stage record and log
  around a run; ``run_record(trainer, summary)`` the figures every caller stores in it, and
  ``step_speeds`` / ``speed_record`` the per-step speeds `cloudstudio train` adds.

Thread affinity: the caller's thread (the trainer runs on it).
"""

from __future__ import annotations

import contextlib
import json
import shutil
from pathlib import Path

CPU_PRESET, CUDA_PRESET = "cpu-fast", "nerfacto"  # default_preset's answers
WARMUP_STEPS = 4  # the first steps of a session include one-off allocation and warm-up: not timed


def default_preset(device: str) -> str:
    """cpu-fast when training runs on a CPU, nerfacto on a CUDA GPU."""
    from cloudstudio.nerf.trainer import resolve_device
    return CUDA_PRESET if resolve_device(device).type == "cuda" else CPU_PRESET


def saved_config(model_dir: Path):
    """The TrainConfig a checkpointed model in ``model_dir`` was started with; None when there
    is no checkpoint (or no config beside it)."""
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.trainer import TrainConfig

    model_dir = Path(model_dir)
    path = model_dir / ckpt.CONFIG_NAME
    if not (ckpt.has_checkpoint(model_dir) and path.is_file()):
        return None
    from cloudstudio.io.file_schemas import MODEL_FIX, read_json
    read_json(path, "training config", MODEL_FIX)  # readable, UTF-8, JSON: else a ProjectError
    return TrainConfig.from_json(path.read_text(encoding="utf-8"), str(path))


MIN_DEPTH_POINTS = 100  # fewer sparse points than this: no depth supervision


def default_method(project: Path) -> str:
    """depth-nerfacto when the project has sparse points to supervise depth with (ingest's SfM
    points, a dataset's own, or points triangulated on import), else nerfacto. Measured at 600
    cpu-fast steps: +2.4 to +3.0 dB held-out PSNR and depth within 5 % of the truth on 97-98 %
    of the pixels instead of 77-83 % (nerf/config.py DEPTH_NERFACTO_LOSS_MULT)."""
    from cloudstudio.io.errors import UserError
    from cloudstudio.nerf.data import load_project_scene

    try:
        points = load_project_scene(project).points
    except (UserError, OSError, ValueError):
        return "nerfacto"  # the trainer reports what is wrong with the project itself
    return "depth-nerfacto" if points is not None and len(points) >= MIN_DEPTH_POINTS else "nerfacto"


def resume_or_preset(model_dir: Path, preset: str | None = None, method: str | None = None,
                     device: str = "auto"):
    """-> (TrainConfig, saved: bool): the saved config of the model in ``model_dir`` (a resumed
    run keeps its own preset and method), else a new one for ``preset`` (None:
    ``default_preset(device)``) and ``method`` (None: ``default_method`` of the project that
    holds ``model_dir``). The caller applies its own overrides (budget, device, ...) and checks
    a clash with the saved preset if it must."""
    from cloudstudio.nerf.trainer import TrainConfig

    cfg = saved_config(model_dir)
    if cfg is not None:
        return cfg, True
    method = method or default_method(Path(model_dir).parent)
    return TrainConfig.for_preset(preset or default_preset(device), method), False


def discard_model(project: Path) -> None:
    """Delete PROJECT/model (a fresh start)."""
    model_dir = Path(project) / "model"
    if model_dir.exists():
        shutil.rmtree(model_dir)


def build_trainer(project: Path, cfg, control=None, plan="auto", recalibrate: bool = False, report=None):
    """Trainer for a project: its scene, train/held-out split, model frame and model folder.
    ``plan``: "auto" = this machine's calibrated ComputePlan (nerf/compute.py plan_for: cached,
    measured on first use or with ``recalibrate``; ``report(text)`` hears the choice), None =
    what the config says, or a ComputePlan."""
    from cloudstudio.nerf.data import RayDataset, load_project_scene, model_similarity
    from cloudstudio.nerf.trainer import Trainer

    project = Path(project)
    scene = load_project_scene(project)
    to_model = model_similarity(scene)
    train = RayDataset(scene, scene.train_indices, to_model, cfg.image_scale)
    held = RayDataset(scene, scene.test_indices, to_model, cfg.image_scale) if scene.test_indices else None
    if isinstance(plan, str):
        from cloudstudio.nerf.compute import plan_for
        plan = plan_for(cfg.model, cfg.device, recalibrate=recalibrate, report=report)
    return Trainer(cfg, train, held, project / "model", control, plan=plan)


@contextlib.contextmanager
def train_stage(project: Path, trainer, cfg, resumed: bool, who: str = "train"):
    """The project's "train" stage record and log around a training run (`cloudstudio train`, the
    demo, the editor's training process): logs the config at the start and every held-out
    evaluation, yields the record dict to fill. A bare dataset folder (transforms.json, no
    project.json) gets a plain dict and no log. The project's lock (io.project.project_lock) is
    held throughout: a second training of the same project is refused, naming this one."""
    from cloudstudio.io.project import PROJECT_FILE, Project, project_lock
    from cloudstudio.nerf.trainer import CallbackPoint
    from cloudstudio.nerf.edit.active import refuse_while_edited
    refuse_while_edited(project, "training")
    proj = Project.open(project) if (Path(project) / PROJECT_FILE).is_file() else None
    stage = proj.stage("train") if proj is not None else contextlib.nullcontext({})
    try:
        with project_lock(project, who), stage as record:
            if proj is not None:
                log = proj.logger()
                log.info("%s: resumed=%s at step %d, config %s", who, resumed, trainer.step_count,
                         json.dumps(json.loads(cfg.to_json())))
                trainer.add_callback(CallbackPoint.AFTER_EVAL, lambda t, step: log.info(
                    "train: step %d, %.1f s, held-out PSNR %.3f dB", step, t.train_seconds, t.last_eval_psnr))
            yield record
    finally:
        if proj is not None:
            proj.close_log()


def run_record(trainer, summary) -> dict:
    """The figures of a finished run (nerf.trainer.RunSummary) kept in project.json's
    stages["train"]: reason, steps, train_seconds, eval_psnr (dB or None), preset, method,
    compute_plan."""
    return {"reason": summary.reason.value, "steps": summary.steps, "train_seconds": round(summary.seconds, 1),
            "eval_psnr": summary.eval_psnr, "preset": trainer.cfg.preset, "method": trainer.cfg.method,
            "compute_plan": trainer.plan.to_dict()}


def step_speeds(trainer) -> tuple[float, float, float] | None:
    """(median s/step, median CPU-s/step, mean s/step) of this session's steps, the first
    WARMUP_STEPS left out; None before there are more."""
    import statistics
    timed = trainer.step_seconds[WARMUP_STEPS:]
    if not timed:
        return None
    return (statistics.median(timed), statistics.median(trainer.step_cpu_seconds[WARMUP_STEPS:]),
            statistics.fmean(timed))


def speed_record(trainer) -> dict:
    """``step_speeds`` as the stage record keeps them (seconds_per_step, cpu_seconds_per_step,
    mean_seconds_per_step; 4 decimals); empty before there are any."""
    speeds = step_speeds(trainer)
    if speeds is None:
        return {}
    per_step, cpu, mean = speeds
    return {"seconds_per_step": round(per_step, 4), "cpu_seconds_per_step": round(cpu, 4),
            "mean_seconds_per_step": round(mean, 4)}
