"""`cloudstudio train` and `cloudstudio render`: argparse subcommands for the radiance field.

``add_parsers(subparsers)`` adds both to the CLI's subparsers; each sets ``func`` to a function
taking the parsed Namespace and returning the exit status (0 done, 130 stopped by Ctrl-C after
saving a checkpoint). Heavy imports (torch) happen inside the commands, so `--help` stays instant.
The training stage itself (config, trainer, stage record) is nerf.training; this module parses,
prints and handles Ctrl-C.

train: the preset defaults to cpu-fast on a CPU and nerfacto with CUDA; resumes from
PROJECT/model/checkpoint.pt when there is one (with the config it was started
with; --minutes, --max-steps and --device may change), unless --fresh. Ctrl-C asks the trainer to
stop after the current step and save, skipping the closing evaluation, --final-eval and the
viewport proxy, and exits 130; a Ctrl-C during --final-eval or the proxy stops them (the model is
saved already). A second Ctrl-C aborts at once, and a run that has not stopped within
io.interrupt.STOP_S of the first is ended there (the last checkpoint stays valid: every write is
atomic).
render: the camera is io.geometry.render_camera's (a project camera or a pose file), the bytes
io.render_output.encode_output's (depth: a 16-bit PNG holding the distance along the ray in capture
units x 1000, millimetres for metric captures, or raw float32 when the output ends in .npy).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path


def add_parsers(sub) -> None:
    """Add `train` and `render` to an argparse subparsers object."""
    from cloudstudio.io.render_output import RENDER_OUTPUTS  # light: no numpy
    from cloudstudio.nerf.config import METHODS, PRESET_NAMES  # light: no torch

    p = sub.add_parser("train", help="train the radiance field (nerfacto) of a project",
                       description="Train nerfacto on the project's cameras, with checkpoints in "
                       "PROJECT/model/; resumes from the last checkpoint after a crash, a kill or Ctrl-C.")
    p.add_argument("project", help="project folder (from `cloudstudio ingest` or `import`)")
    p.add_argument("--preset", choices=PRESET_NAMES, default=None,
                   help="model preset (default: cpu-fast when training on a CPU, nerfacto with CUDA; "
                   "a resumed run keeps its own)")
    p.add_argument("--method", choices=METHODS, default=None,
                   help="depth-nerfacto (sparse SfM points as depth supervision; the default when the project "
                   "has them) or nerfacto (the default without points); a resumed run keeps its own")
    p.add_argument("--minutes", type=float, default=None, help="training-time budget in minutes (total)")
    p.add_argument("--max-steps", type=int, default=None, help="stop after this many steps (total)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None, help="default auto")
    p.add_argument("--seed", type=int, default=None, help="random seed of a new run (default 0)")
    p.add_argument("--image-scale", type=float, default=None,
                   help="resize the images by this factor (a new run; default 1)")
    p.add_argument("--pixels", choices=("uniform", "error"), default=None,
                   help="training pixels drawn uniformly, or half of them where the field errs most "
                   "(an error map: thin parts such as a lamp's pole); default: the preset's, or the run's own on resume")
    p.add_argument("--no-early-stop", action="store_true", help="do not stop when held-out PSNR plateaus")
    p.add_argument("--fresh", action="store_true", help="discard an existing model and start over")
    p.add_argument("--final-eval", action="store_true", help="PSNR and SSIM of every held-out view at the end")
    p.add_argument("--calibrate", action="store_true",
                   help="measure again how to compute fastest on this machine (bf16 heads, threads, render "
                   "chunk, kernels; a few seconds) instead of the cached choice; `cloudstudio doctor` shows it")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("render", help="render an image of a trained project",
                       description="Render a training view (--view) or any camera (--pose) of a trained project.")
    p.add_argument("project", help="project folder with a trained model")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--view", type=int, help="index of one of the project's cameras")
    src.add_argument("--pose", help='JSON file: {"c2w": 4x4 (capture frame, OpenCV axes), '
                     '"intrinsics": {width, height, fx, fy, cx, cy} (optional: camera 0\'s)}')
    p.add_argument("-o", "--out", required=True, help="output image (.png; .npy for raw depth)")
    p.add_argument("--what", choices=RENDER_OUTPUTS, default="rgb")
    p.add_argument("--scale", type=float, default=1.0, help="resolution factor (0.5 = half size)")
    p.add_argument("--force", action="store_true", help="replace an existing output file (never the project's own files)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.set_defaults(func=cmd_render)


# ---------------------------------------------------------------------------------- train
def _train_config(args: argparse.Namespace, model_dir: Path):
    """The run's TrainConfig (nerf.training.resume_or_preset) with the flags applied."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf.training import resume_or_preset

    for name, low, high in (("image_scale", 0.0, 4.0), ("minutes", 0.0, None), ("max_steps", 0, None)):
        value = getattr(args, name, None)
        if value is not None and (not value > low or (high is not None and value > high)):
            flag = "--" + name.replace("_", "-")
            raise InputError(f"{flag} {value} is out of range.",
                             f"Use a value above {low:g}" + (f" and at most {high:g}." if high else "."))
    cfg, saved = resume_or_preset(model_dir, args.preset, getattr(args, "method", None), args.device or "auto")
    if saved:
        if args.preset is not None and args.preset != cfg.preset:
            raise InputError(f"The model in '{model_dir}' was trained with --preset {cfg.preset}.",
                             f"Resume it without --preset, or pass --fresh to start over with {args.preset}.")
        if getattr(args, "method", None) is not None and args.method != cfg.method:
            raise InputError(f"The model in '{model_dir}' was trained with --method {cfg.method}.",
                             f"Resume it without --method, or pass --fresh to start over with {args.method}.")
    else:
        if args.seed is not None:
            cfg.seed = args.seed
        if args.image_scale is not None:
            cfg.image_scale = args.image_scale
    if getattr(args, "pixels", None) is not None:  # may change on resume: the map starts afresh
        cfg.model.pixel_sampling.mode = args.pixels
    for name in ("minutes", "max_steps", "device"):
        if getattr(args, name) is not None:
            setattr(cfg, name, getattr(args, name))
    if args.no_early_stop:
        cfg.early_stop = False
    return cfg


class _ProgressBar:
    """tqdm bar on stderr fed with trainer Progress (on the training thread = main thread)."""

    def __init__(self, total: int, initial: int, enabled: bool) -> None:
        from tqdm import tqdm
        self.bar = tqdm(total=total, initial=initial, desc="Training", unit="step", file=sys.stderr,
                        dynamic_ncols=True, disable=not enabled)

    def __call__(self, p) -> None:
        self.bar.n = p.step
        post = {"loss": f"{p.loss:.4f}", "psnr": f"{p.psnr:.2f}", "eta": f"{p.eta_seconds / 60:.1f}min"}
        if p.eval_psnr is not None:
            post["test_psnr"] = f"{p.eval_psnr:.2f}"
        self.bar.set_postfix(post, refresh=True)


class _WatchedBar:
    """The progress bar plus the convergence watch (nerf/convergence.py): a run that stops
    improving while it fits badly is told so once, with the likely cause, on stderr and in the
    train stage record ("warnings")."""

    def __init__(self, bar: _ProgressBar, trainer, record: dict) -> None:
        from cloudstudio.nerf.convergence import ConvergenceWatch
        self.bar, self.inner, self.trainer, self.record = bar.bar, bar, trainer, record
        self.watch = ConvergenceWatch()

    def __call__(self, p) -> None:
        self.inner(p)
        msg = self.watch.check(self.trainer, p)
        if msg:
            self.bar.write(f"Warning: {msg}", file=sys.stderr)
            self.record.setdefault("warnings", []).append({"step": p.step, "message": msg})


def torch_threads() -> int:
    import torch
    return torch.get_num_threads()


def _run_with_sigint(trainer, bar):
    """trainer.run with Ctrl-C turned into a cancel (stop after this step, save); a second
    Ctrl-C raises KeyboardInterrupt. Under the CLI, io.interrupt's deadline ends a run that has
    not stopped STOP_S after the first. Signal handlers only exist on the main thread."""
    import signal
    import threading

    def on_sigint(signum, frame):
        if trainer.control.cancelled:
            raise KeyboardInterrupt
        print("\nStopping after this step and saving (Ctrl-C again to abort)...", file=sys.stderr)
        trainer.control.cancel()

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGINT, on_sigint) if main_thread else None
    try:
        return trainer.run(bar)
    finally:
        bar.bar.close()
        if main_thread:
            signal.signal(signal.SIGINT, previous)


def _report(trainer, summary, model_dir: Path, final_eval: bool) -> dict:
    """Print the outcome; returns the figures recorded in project.json's stages["train"]."""
    from cloudstudio.nerf.evaluate import evaluate_views
    from cloudstudio.nerf.training import WARMUP_STEPS, run_record, speed_record, step_speeds
    psnr = "n/a" if summary.eval_psnr is None else f"{summary.eval_psnr:.2f} dB"
    print(f"Stopped ({summary.reason.value}) at step {summary.steps} after {summary.seconds / 60:.1f} min "
          f"of training; held-out PSNR {psnr}. Model: {model_dir}")
    record = run_record(trainer, summary)
    speeds = step_speeds(trainer)
    if speeds is not None:
        per_step, cpu, mean = speeds
        record.update(speed_record(trainer))
        print(f"Speed: median {per_step:.3f} s/step (mean {mean:.3f}; {cpu:.3f} CPU-s/step, {torch_threads()} "
              f"threads) over steps {WARMUP_STEPS + 1}-{len(trainer.step_seconds)} of this session "
              f"({trainer.cfg.model.train_num_rays_per_batch / per_step:.0f} rays/s, device {trainer.device})")
    if final_eval and trainer.eval_data is not None:
        scores = evaluate_views(trainer.model, trainer.eval_data)
        record.update(test_psnr=scores.mean_psnr, test_ssim=scores.mean_ssim,
                      test_psnr_exposure_fit=scores.mean_psnr_exposure_fit)
        print(f"Held-out views: PSNR {scores.mean_psnr:.2f} dB, SSIM {scores.mean_ssim:.4f} "
              f"({scores.mean_psnr_exposure_fit:.2f} dB with each photo's exposure matched: the rest of "
              "the gap is exposure the average appearance cannot know)")
    return record


def cmd_train(args: argparse.Namespace) -> int:
    from cloudstudio.nerf.trainer import TrainControl
    from cloudstudio.nerf.training import build_trainer

    project = Path(args.project)
    model_dir = project / "model"
    # --fresh: everything is checked (config, project, images) before the old model moves aside,
    # and it comes back unless the new run saves a checkpoint of its own
    from cloudstudio.io.project import project_lock
    with project_lock(project, "train"):  # not while another run trains it
        _put_back_killed_fresh_start(project)
    cfg = _train_config(args, project / "model.new" if args.fresh else model_dir)
    trainer = build_trainer(project, cfg, TrainControl(), recalibrate=getattr(args, "calibrate", False),
                            report=lambda text: print(text, file=sys.stderr))
    from cloudstudio.io.project import project_lock
    with project_lock(project, "train"), _old_model_aside(project, args.fresh):
        return _train(args, project, model_dir, cfg, trainer)


@contextlib.contextmanager
def _old_model_aside(project: Path, fresh: bool):
    """With ``fresh``: PROJECT/model moves to PROJECT/model.previous for the run; afterwards it is
    deleted if the new run saved a checkpoint, else put back (a failed, cancelled or killed
    fresh start never loses the last good model; a leftover model.previous from a kill is put
    back by the next run)."""
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.training import discard_model

    model_dir, previous = project / "model", project / "model.previous"
    if not fresh or not model_dir.exists():
        yield
        return
    if previous.exists():
        import shutil
        shutil.rmtree(previous)
    model_dir.rename(previous)
    try:
        yield
    finally:
        if ckpt.has_checkpoint(model_dir):
            import shutil
            shutil.rmtree(previous, ignore_errors=True)
        else:
            discard_model(project)
            previous.rename(model_dir)
            print(f"The new run saved no checkpoint: the previous model is back in {model_dir}.", file=sys.stderr)


def _put_back_killed_fresh_start(project: Path) -> None:
    """A fresh start killed before its first save left PROJECT/model.previous: put it back."""
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.training import discard_model

    model_dir, previous = project / "model", project / "model.previous"
    if previous.is_dir() and not ckpt.has_checkpoint(model_dir):
        discard_model(project)
        previous.rename(model_dir)
        print(f"An interrupted fresh start had set the previous model aside: it is back in {model_dir}.",
              file=sys.stderr)


def _train(args, project: Path, model_dir: Path, cfg, trainer) -> int:
    from cloudstudio.nerf.trainer import StopReason, TrainingDiverged
    from cloudstudio.nerf.training import train_stage

    resumed = trainer.resume()
    print(f"{'Resuming at step ' + str(trainer.step_count) if resumed else 'Starting'}: preset {cfg.preset}, "
          f"method {cfg.method}, scene fit {trainer.fit.reasons or 'nerfacto defaults'}, "
          f"{len(trainer.train_data)} training views, device {trainer.device}", file=sys.stderr)
    with train_stage(project, trainer, cfg, resumed) as record:
        try:
            bar = _WatchedBar(_ProgressBar(cfg.total_steps, trainer.step_count, not args.quiet), trainer, record)
            summary = _run_with_sigint(trainer, bar)
        except TrainingDiverged as exc:
            print(f"\nTraining failed: {exc}. The last good model is still in {model_dir}; try --fresh "
                  "with another --seed, or report the project.", file=sys.stderr)
            record["error"] = str(exc)
            return 1
        cancelled = summary.reason is StopReason.CANCELLED
        try:
            record.update(_report(trainer, summary, model_dir, args.final_eval and not cancelled))
            if not cancelled:  # baking the proxy takes seconds: Ctrl-C means stop now
                from cloudstudio.nerf.proxy import try_save_trainer_proxy
                why = try_save_trainer_proxy(project, trainer)
                if why is not None:
                    print(f"(The viewport proxy was not saved: {why})", file=sys.stderr)
        except KeyboardInterrupt:  # during --final-eval or the proxy: the model is saved already
            from cloudstudio.nerf.training import run_record
            record.update(run_record(trainer, summary), interrupted="final evaluation or proxy")
            print(f"\nStopped by Ctrl-C before the final evaluation and the viewport proxy were done; "
                  f"the model of step {summary.steps} is saved in {model_dir}.", file=sys.stderr)
            return 130
        if cancelled:
            print("Stopped by Ctrl-C: the model is saved"
                  + (" (the final evaluation was skipped)" if args.final_eval else "")
                  + f"; `cloudstudio train {project}` resumes it.", file=sys.stderr)
    return 130 if cancelled else 0


# --------------------------------------------------------------------------------- render
def cmd_render(args: argparse.Namespace) -> int:
    from cloudstudio.io.atomic import atomic_write_bytes
    from cloudstudio.io.errors import InputError
    from cloudstudio.io.geometry import render_camera
    from cloudstudio.io.render_output import encode_output
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.nerf.render_api import TrainedModel, render_view

    if not 0 < args.scale <= 4:
        raise InputError(f"--scale must be above 0 and at most 4, got {args.scale}.",
                         "Use e.g. --scale 0.5 for half size, 2 for double.")
    project, out = Path(args.project), Path(args.out)
    from cloudstudio.io.project import check_output_file
    check_output_file(out, getattr(args, "force", False), project)
    intr, c2w = render_camera(load_project_scene(project), args.view, args.pose)
    from cloudstudio.nerf.edit.active import active_checkpoint
    edited = active_checkpoint(project)  # the newest applied edit's field, else the base model
    tm = TrainedModel.load(project / "model", args.device) if edited is None else TrainedModel.load_file(edited, args.device)
    if args.scale != 1.0:
        intr = intr.scaled(args.scale)
    view = render_view(tm, intr, c2w)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, encode_output(view, args.what, out.suffix.lower()))
    print(f"Wrote {args.what} {intr.width}x{intr.height} of step {tm.step} to {out}")
    return 0
