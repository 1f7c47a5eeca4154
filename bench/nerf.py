"""`cloudstudio bench nerf`: held-out PSNR / SSIM of the radiance field against training time.

A synthetic scene is rendered with ``cloudstudio.io.synthetic.write_scene`` into WORK/scene
("bench-room": 320x240, 100 views, every 5th held out; or any synthetic name ``named_scene``
knows, e.g. demo or room-<layout>-<seed>), then trained with the project's own Trainer
(``cloudstudio.nerf.trainer``) for ``--minutes`` of training time and/or ``--max-steps`` steps,
early stop off (a benchmark spends its whole budget).

Measures:
- ``curve``: [[train seconds, PSNR dB], ...] of a FIXED set of held-out rays (the trainer's
  ``eval_rays``, drawn once from the held-out views), measured about ``CURVE_POINTS`` times over
  the budget and once at the end; train seconds are the trainer's (step time only: evaluation
  time is not counted), strictly increasing. Rendering every held-out image at every point would
  cost more than the training on a CPU, hence the fixed rays.
- ``test_psnr`` / ``test_ssim``: means over every held-out image rendered in full at the end
  (``nerf.evaluate.evaluate_views``; SSIM as skimage's Gaussian SSIM).
- ``rays_per_s``: training rays per wall second, batch size / median step time over the steps
  after the first 4 (warm-up and one-off allocation); all steps when there are fewer.
JSON (keys read by scripted checks, in this order first): scene, preset, test_psnr, test_ssim,
iterations, train_seconds, rays_per_s, curve; then stop_reason, device, views and resolution.
A PNG of the curve is drawn with matplotlib (Agg backend) when it is installed.

Not yet: the real captures cup / figurine (a clear error for now) and ``--vs nerfstudio``
(running nerfstudio's nerfacto on the same data), which come in a later step.
"""

from __future__ import annotations

import json
import math
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

PRESETS = ("nerfacto", "cpu-fast", "big")
REAL_SCENES = ("cup", "figurine")
CURVE_POINTS = 20  # periodic evaluations over the budget (plus one at the end)
JSON_KEYS = ("scene", "preset", "test_psnr", "test_ssim", "iterations", "train_seconds", "rays_per_s", "curve")


def add_parser(bench_subparsers) -> None:
    """Add `nerf` to the `cloudstudio bench` subparsers."""
    p = bench_subparsers.add_parser("nerf", help="held-out PSNR/SSIM of nerfacto against training time",
                                    description="Train the radiance field on a synthetic scene and report "
                                    "held-out PSNR and SSIM, throughput and a PSNR-against-time curve.")
    p.add_argument("--scene", default="bench-room",
                   help="bench-room (default), or a synthetic scene name (demo, room-<layout>-<seed>)")
    p.add_argument("--preset", choices=PRESETS, default="cpu-fast")
    p.add_argument("--minutes", type=float, default=5.0, help="training-time budget in minutes (default 5)")
    p.add_argument("--max-steps", type=int, default=None, help="also stop after this many steps")
    p.add_argument("--json", required=True, help="write the results here")
    p.add_argument("--png", default=None, help="draw PSNR against training time here")
    p.add_argument("--work", default=None, help="working folder (kept; the scene is reused from it); "
                   "default a temporary folder, deleted at the end")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.set_defaults(func=main)


def _scene_folder(work: Path, name: str, overrides: dict) -> tuple[Path, list[int], list[int]]:
    """Render (or reuse) WORK/scene; -> (folder, train indices, test indices)."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.io.synthetic import write_scene

    if name in REAL_SCENES:
        raise InputError(f"--scene {name} is a real capture, which bench nerf does not run yet.",
                         "Use --scene bench-room or another synthetic scene for now.")
    folder = work / "scene"
    gt_path = folder / "gt.json"
    if gt_path.is_file():
        gt = json.loads(gt_path.read_text(encoding="utf-8"))
        if gt.get("scene") != name or overrides:
            raise InputError(f"'{folder}' already holds scene '{gt.get('scene')}', not a fresh '{name}'.",
                             "Use another --work folder, or delete that one.")
        print(f"Reusing the scene in {folder}", file=sys.stderr)
        return folder, list(gt["train_indices"]), list(gt["test_indices"])
    print(f"Rendering scene {name} into {folder} ...", file=sys.stderr)
    files = write_scene(folder, name, **overrides)
    if not files.test_indices:
        raise InputError(f"Scene '{name}' has no held-out views.", "Use a scene with held-out views.")
    return folder, list(files.train_indices), list(files.test_indices)


def _build(folder: Path, train_idx: list[int], test_idx: list[int], cfg):
    from cloudstudio.io.dataset import load_transforms_json
    from cloudstudio.nerf.data import RayDataset, model_similarity
    from cloudstudio.nerf.trainer import Trainer

    scene = load_transforms_json(folder / "transforms.json")
    scene.train_indices, scene.test_indices = train_idx, test_idx
    to_model = model_similarity(scene)
    train = RayDataset(scene, train_idx, to_model, cfg.image_scale)
    held = RayDataset(scene, test_idx, to_model, cfg.image_scale)
    return Trainer(cfg, train, held, None)


def _train_with_curve(trainer, minutes: float | None, max_steps: int | None) -> tuple[object, list[list[float]]]:
    """trainer.run, evaluating the fixed held-out rays about CURVE_POINTS times over whichever
    budget binds first (a point is due when the time or the step interval has passed); -> (summary, curve)."""
    curve: list[list[float]] = []
    dt = math.inf if minutes is None else minutes * 60 / CURVE_POINTS
    dn = math.inf if max_steps is None else max(1, math.ceil(max_steps / CURVE_POINTS))
    due = {"t": dt, "n": dn}

    def on_progress(p) -> None:
        t, n = trainer.train_seconds, trainer.step_count
        if t >= due["t"] or n >= due["n"]:
            curve.append([round(t, 3), trainer.evaluate()])
            due["t"], due["n"] = t + dt, n + dn

    summary = trainer.run(on_progress)
    if not curve or round(trainer.train_seconds, 3) > curve[-1][0]:
        curve.append([round(trainer.train_seconds, 3), trainer.evaluate()])
    return summary, curve


def _rays_per_s(trainer) -> float:
    times = trainer.step_seconds[4:] or trainer.step_seconds
    if not times:
        return 0.0
    return trainer.cfg.model.train_num_rays_per_batch / statistics.median(times)


def run_bench(scene: str, preset: str, minutes: float | None, max_steps: int | None, work: Path,
              device: str = "auto", scene_overrides: dict | None = None, eval_rays: int | None = None) -> dict:
    """Render, train and evaluate; -> the result dict (JSON_KEYS first). ``scene_overrides``
    (n_views, width, height, holdout_every) and ``eval_rays`` let tests run a tiny scene."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf.evaluate import evaluate_views
    from cloudstudio.nerf.trainer import TrainConfig

    if minutes is None and max_steps is None:
        raise InputError("bench nerf needs a budget.", "Pass --minutes and/or --max-steps.")
    folder, train_idx, test_idx = _scene_folder(work, scene, dict(scene_overrides or {}))
    cfg = TrainConfig.for_preset(preset, minutes=minutes, device=device, early_stop=False)
    cfg.max_steps = max_steps if max_steps is not None else 10**9  # the time budget decides
    cfg.model.steps_per_eval_batch = 0  # the curve is evaluated here, on a time schedule
    if eval_rays is not None:
        cfg.eval_rays = eval_rays
    trainer = _build(folder, train_idx, test_idx, cfg)
    summary, curve = _train_with_curve(trainer, minutes, max_steps)
    scores = evaluate_views(trainer.model, trainer.eval_data, cfg.model.eval_num_rays_per_chunk)
    intr = trainer.eval_data.intrinsics[0]
    return {"scene": scene, "preset": preset, "test_psnr": scores.mean_psnr, "test_ssim": scores.mean_ssim,
            "iterations": summary.steps, "train_seconds": round(summary.seconds, 3),
            "rays_per_s": round(_rays_per_s(trainer), 1), "curve": curve,
            "stop_reason": summary.reason.value, "device": str(trainer.device),
            "views": {"train": len(train_idx), "test": len(test_idx)},
            "resolution": [intr.width, intr.height]}


def draw_curve(result: dict, png: Path) -> bool:
    """PSNR against training time to ``png``; False when matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        return False
    matplotlib.use("Agg")  # headless: no display needed
    import matplotlib.pyplot as plt

    secs, psnrs = zip(*result["curve"])
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([s / 60 for s in secs], psnrs, marker="o", label=f"cloudstudio {result['preset']}")
    ax.set_xlabel("training time (min)")
    ax.set_ylabel("held-out PSNR (dB, fixed rays)")
    ax.set_title(f"{result['scene']}: test PSNR {result['test_psnr']:.2f} dB after {result['iterations']} steps")
    ax.grid(True, alpha=0.3)
    ax.legend()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return True


def print_table(result: dict) -> None:
    rows = [("scene", result["scene"]), ("preset", result["preset"]), ("device", result["device"]),
            ("iterations", str(result["iterations"])), ("train seconds", f"{result['train_seconds']:.1f}"),
            ("rays/s", f"{result['rays_per_s']:.0f}"), ("test PSNR (dB)", f"{result['test_psnr']:.2f}"),
            ("test SSIM", f"{result['test_ssim']:.4f}"), ("stopped by", result["stop_reason"])]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def main(args, scene_overrides: dict | None = None, eval_rays: int | None = None) -> int:
    """Entry point of `cloudstudio bench nerf` (see add_parser); extra keywords are for tests."""
    from cloudstudio.io.atomic import atomic_write_json

    keep = args.work is not None
    work = Path(args.work) if keep else Path(tempfile.mkdtemp(prefix="bench-nerf-"))
    try:
        result = run_bench(args.scene, args.preset, args.minutes, args.max_steps, work,
                           getattr(args, "device", "auto"), scene_overrides, eval_rays)
    finally:
        if not keep:
            shutil.rmtree(work, ignore_errors=True)
    print_table(result)
    out = Path(args.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"Wrote {out}")
    if args.png:
        if draw_curve(result, Path(args.png)):
            print(f"Wrote {args.png}")
        else:
            print("matplotlib is not installed: no PNG drawn", file=sys.stderr)
    return 0
