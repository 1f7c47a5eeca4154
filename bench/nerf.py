"""`cloudstudio bench nerf`: held-out PSNR / SSIM of the radiance field against training time.

Scenes and resolution (the JSON's "resolution" is the [width, height] trained and evaluated):
- synthetic (``bench-room``: 320x240, 100 views, every 5th held out; or any name ``named_scene``
  knows): rendered with ``cloudstudio.io.synthetic.write_scene`` into WORK/scene, scale 1;
- ``cup`` (../shared/data/cup, 77 photos 800x600, COLMAP sparse/0 via ``load_colmap_model``):
  held out every 8th image by sorted name (the loader's LLFF rule: 10 test, 67 train);
- ``figurine`` (../shared/data/figurine, transforms_{train,test}.json via
  ``load_transforms_json``): its own split, 88 train / 22 test (val is the same frames);
  OpenCV distortion is removed at load by ``nerf.data.RayDataset`` (``undistort_image``).
- real rooms (``bench/real_rooms.py`` ``ROOMS``: room_video, real_estate_room, llff_room,
  indoor_hall): staged outside the repository (``--data DIR`` or ``$CLOUDSTUDIO_REAL_ROOMS``),
  every 8th image by sorted name held out; room_video is ingested into WORK first (reused when
  WORK holds it). The JSON's "source" names the repository and commit the data came from.
Real scenes default to ``--image-scale 0.5`` (cup 400x300, figurine 400x400; the rooms 480x270,
llff_room 498x373), room_video to 1 (its frames are 848x364).

Training: the project's Trainer, early stop off (a benchmark spends its whole budget).
Warm-up: before timing, ``Trainer.warm_up()`` runs one untimed forward + backward (the C++
hash-grid JIT load/build, allocator and thread-pool warm-up; the model's state is left as it was),
so it counts in neither train_seconds nor the curve (``warmup_seconds`` reports it). A Trainer
without that API gets one step on a throwaway copy instead (what results made before it used).

Measures:
- ``curve``: [[train seconds, PSNR dB], ...] of a FIXED set of held-out rays (the trainer's
  ``eval_rays``, drawn once from the held-out views), about ``CURVE_POINTS`` times over the
  budget and at the end; train seconds are step time only (evaluation is not counted).
  ``curve_steps``: the same points as [step, seconds, psnr]; ``curve_cpu``: [[CPU seconds of the
  steps (all threads of this process), psnr], ...], the steadier clock on a shared machine.
- ``test_psnr`` / ``test_ssim``: means over every held-out image rendered in full at the end
  (the first ``--max-test-views`` only, when given: "views"."test_scored" says how many).
- ``at_minutes`` (with ``--report-at 5,15``): the same full held-out evaluation when the train
  seconds first pass each mark, [{"minutes", "step", "train_seconds", "test_psnr", "test_ssim"}, ...];
  its rendering time is not counted in train seconds (like the curve's).
- ``rays_per_s``: batch size / median step time (steps after the first 4).
- ``render_ms``: one frame at 80x60, 320x240 and 640x480 from the first held-out pose
  (``render_api.render_view`` on a snapshot; median of 5 after one untimed render), and
  "80x60_preview": the 80x60 frame at render quality "preview" (fewer samples per ray), timed
  alternately with the full 80x60 one.
- ``peak_rss_mb``: ru_maxrss of this process after our run (includes the loaded images).
- ``--vs nerfstudio`` (bench/nerfstudio.py): nerfstudio 1.1.5's nerfacto on the same pixels and
  split, run AFTER ours in the same invocation (sequential, never concurrent), measured on the same
  fixed rays with our code; adds "nerfstudio" (its curve, test PSNR/SSIM, s/iter, peak RSS of
  the child) and "vs". ``--equal-iterations`` then trains ours with preset nerfacto for
  nerfstudio's iteration count and compares PSNR at nerfstudio's evaluated steps and s/iter.
  ``--ns-result JSON`` reuses the "nerfstudio" block of an earlier result on the same data.
JSON keys read by scripted checks come first (JSON_KEYS). A PNG of the curves is drawn with
matplotlib (Agg) when it is installed.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
import resource
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PRESETS = ("nerfacto", "cpu-fast", "big")
REAL_SCENES = ("cup", "figurine")
REAL_SCALE = 0.5
# the shared data README's sources of cup and figurine (short commits as it gives them)
REAL_SOURCES = {"cup": {"repository": "kwrous/final_tensorf", "commit": "85c25f1"},
                "figurine": {"repository": "lambkin108/TensoRF_mydata", "commit": "7df228d"}}
CURVE_POINTS = 20  # periodic evaluations over the budget (plus one at the end)
RENDER_SIZES = ((80, 60), (320, 240), (640, 480))
PREVIEW_SIZE = (80, 60)  # also rendered at quality "preview" (render_ms "80x60_preview")
JSON_KEYS = ("scene", "preset", "test_psnr", "test_ssim", "iterations", "train_seconds", "rays_per_s", "curve")


def add_parser(bench_subparsers) -> None:
    """Add `nerf` to the `cloudstudio bench` subparsers."""
    p = bench_subparsers.add_parser("nerf", help="held-out PSNR/SSIM of nerfacto against training time",
                                    description="Train the radiance field on a scene and report held-out PSNR "
                                    "and SSIM, throughput, render times and a PSNR-against-time curve.")
    p.add_argument("--scene", default="bench-room",
                   help="bench-room (default), cup, figurine, a real room (room_video, real_estate_room, "
                        "llff_room, indoor_hall: bench/real_rooms.py), or a synthetic scene name (demo, room-<layout>-<seed>)")
    p.add_argument("--preset", choices=PRESETS, default="cpu-fast")
    p.add_argument("--minutes", type=float, default=5.0, help="training-time budget in minutes (default 5)")
    p.add_argument("--max-steps", type=int, default=None, help="also stop after this many steps")
    p.add_argument("--pixels", choices=("uniform", "error"), default=None,
                   help="training pixels drawn uniformly or guided by an error map (default: the preset's)")
    p.add_argument("--max-test-views", type=int, default=None, metavar="N",
                   help="score only the first N held-out views in full (a memory probe at full resolution; "
                        "default: all)")
    p.add_argument("--report-at", default=None, metavar="MINUTES",
                   help="also evaluate every held-out view in full at these training minutes, e.g. 5,15 "
                        "(JSON 'at_minutes'; one 30-minute run then reports 5, 15 and 30 minutes)")
    p.add_argument("--image-scale", type=float, default=None,
                   help=f"resize images by this factor (default {REAL_SCALE} for cup/figurine, 1 for synthetic)")
    p.add_argument("--json", required=True, help="write the results here")
    p.add_argument("--png", default=None, help="draw PSNR against training time here")
    p.add_argument("--work", default=None, help="working folder (kept; a synthetic scene is reused from it); "
                   "default a temporary folder, deleted at the end")
    p.add_argument("--data", default=None, help="folder of the shared data (default ../shared/data); for a "
                   "real room other than room_video: the folder of staged rooms (default $CLOUDSTUDIO_REAL_ROOMS, "
                   "else realrooms beside the shared data)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("--compute", choices=("auto", "fixed"), default="auto",
                   help="auto (default): this machine's calibrated compute plan, as `cloudstudio train` uses; "
                        "fixed: what the preset's config says (nerf/compute.py)")
    p.add_argument("--calibrate", action="store_true", help="with --compute auto: measure the plan again first")
    p.add_argument("--method", choices=("nerfacto", "depth-nerfacto"), default="nerfacto",
                   help="nerfacto (default) or depth-nerfacto (sparse-point depth supervision)")
    p.add_argument("--depth-loss-mult", type=float, default=None,
                   help="depth-nerfacto's depth loss weight (default nerf.config.DEPTH_NERFACTO_LOSS_MULT)")
    p.add_argument("--set", action="append", default=[], metavar="PATH=VALUE", dest="overrides",
                   help="change one model setting of the preset (repeatable), e.g. --set fit.bounds=aabb "
                        "--set near_plane=0.02 (nerf.config.apply_overrides; the JSON's preset_config shows the result)")
    p.add_argument("--keep-model", action="store_true",
                   help="save the trained model into WORK/scene/model (a project `bench export --project` takes)")
    p.add_argument("--no-render-times", action="store_true", help="skip the render-time measurement")
    p.add_argument("--vs", choices=("nerfstudio",), default=None,
                   help="also run nerfstudio 1.1.5's nerfacto on the same data (bench/install_nerfstudio.sh)")
    p.add_argument("--ns-minutes", type=float, default=None, help="nerfstudio's budget (default --minutes)")
    p.add_argument("--ns-max-steps", type=int, default=None, help="also stop nerfstudio after this many steps")
    p.add_argument("--ns-env", default=None, help="nerfstudio's venv (default $CLOUDSTUDIO_NS_ENV, else nsenv beside the checkout)")
    p.add_argument("--ns-result", default=None, help="reuse nerfstudio's run: the nerfstudio block of an earlier "
                   "result JSON, or a kept run folder (WORK/nerfstudio/run), measured again")
    p.add_argument("--ns-full-views", type=int, default=None,
                   help="held-out views nerfstudio renders in full at the end (default all)")
    p.add_argument("--equal-iterations", action="store_true",
                   help="with --vs: also train ours with preset nerfacto for nerfstudio's iteration count")
    p.set_defaults(func=main)


def load_scene(name: str, work: Path, data_dir: Path | None, overrides: dict):
    """-> (SceneData, train indices, test indices, split description)."""
    from cloudstudio.bench.data import data_dir as shared_data_dir
    from cloudstudio.bench.real_rooms import is_real_room, load_room
    from cloudstudio.io.dataset import load_colmap_model, load_transforms_json
    from cloudstudio.io.errors import InputError

    if is_real_room(name):
        return load_room(name, data_dir, work)
    if name in REAL_SCENES:
        root = (data_dir or shared_data_dir()) / name
        if not root.is_dir():
            raise InputError(f"The real capture '{root}' is missing.", "Pass --data with the shared data folder.")
        if name == "cup":
            scene = load_colmap_model(root / "sparse" / "0", root / "images")
            return scene, scene.train_indices, scene.test_indices, "every 8th image by sorted name held out"
        scene = load_transforms_json(root)
        return scene, scene.train_indices, scene.test_indices, "transforms_train.json / transforms_test.json"
    folder, train_idx, test_idx = synthetic_folder(work, name, overrides)
    scene = load_transforms_json(folder / "transforms.json")
    scene.train_indices, scene.test_indices = train_idx, test_idx
    return scene, train_idx, test_idx, "the generator's held-out views (gt.json test_indices)"


def is_real(name: str) -> bool:
    """cup, figurine or a registered real room (bench/real_rooms.py)."""
    from cloudstudio.bench.real_rooms import is_real_room
    return name in REAL_SCENES or is_real_room(name)


def default_scale(name: str) -> float:
    """The default --image-scale: the room's own (bench/real_rooms.py), REAL_SCALE for cup and
    figurine, 1 for synthetic scenes."""
    from cloudstudio.bench.real_rooms import ROOMS
    if name in ROOMS:
        return ROOMS[name].image_scale
    return REAL_SCALE if name in REAL_SCENES else 1.0


def source_record(name: str) -> dict | None:
    """Where a real scene's data came from (repository, commit), None for synthetic scenes."""
    from cloudstudio.bench.real_rooms import ROOMS
    if name in ROOMS:
        return ROOMS[name].source_record()
    return REAL_SOURCES.get(name)


def synthetic_folder(work: Path, name: str, overrides: dict) -> tuple[Path, list[int], list[int]]:
    """Render (or reuse) WORK/scene; -> (folder, train indices, test indices)."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.io.synthetic import write_scene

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


def build_datasets(scene, train_idx: list[int], test_idx: list[int], image_scale: float):
    from cloudstudio.nerf.data import RayDataset, model_similarity

    to_model = model_similarity(scene)
    return RayDataset(scene, train_idx, to_model, image_scale), RayDataset(scene, test_idx, to_model, image_scale)


def _warm_up(trainer) -> float:
    """Untimed warm-up before timing (see the module docstring); -> its seconds."""
    if hasattr(trainer, "warm_up"):
        return round(trainer.warm_up(), 3)
    # a trainer without the API: one step on a throwaway copy
    from cloudstudio.nerf.trainer import Trainer

    t0 = time.perf_counter()
    Trainer(copy.deepcopy(trainer.cfg), trainer.train_data, trainer.eval_data, None).step()
    return round(time.perf_counter() - t0, 3)


def parse_report_at(text: str | None) -> list[float]:
    """"5,15" -> [5.0, 15.0] (sorted, positive); InputError on anything else."""
    from cloudstudio.io.errors import InputError

    if not text:
        return []
    try:
        marks = sorted(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise InputError(f"--report-at {text!r} is not a list of minutes.", "Write it like 5,15.") from None
    if not marks or marks[0] <= 0:
        raise InputError(f"--report-at {text!r}: the minutes must be positive.", "Write it like 5,15.")
    return marks


def _train_with_curve(trainer, dt: float, dn: float, at_steps: set[int], report_at: list[float] | None = None,
                      report=None):
    """trainer.run, evaluating the fixed held-out rays every ``dt`` train seconds, every ``dn``
    steps and at the steps ``at_steps``, and calling ``report(minutes)`` once when the train
    seconds first pass each of ``report_at`` (minutes); -> (summary, [[step, seconds, psnr, cpu
    seconds], ...])."""
    points: list[list[float]] = []
    due = {"t": dt, "n": dn}
    marks = list(report_at or [])

    def point() -> list[float]:
        cpu = round(sum(trainer.step_cpu_seconds), 3)
        return [trainer.step_count, round(trainer.train_seconds, 3), trainer.evaluate(), cpu]

    def on_progress(p) -> None:
        t, n = trainer.train_seconds, trainer.step_count
        if t >= due["t"] or n >= due["n"] or n in at_steps:
            if not points or points[-1][0] != n:
                points.append(point())
            while due["t"] <= t:
                due["t"] += dt
            while due["n"] <= n:
                due["n"] += dn
        while marks and t >= marks[0] * 60:
            report(marks.pop(0))

    summary = trainer.run(on_progress)
    if not points or points[-1][0] != trainer.step_count:
        points.append(point())
    return summary, points


def train_ours(preset: str, train, held, minutes: float | None, max_steps: int | None, device: str,
               image_scale: float, eval_rays: int | None = None, at_steps: set[int] | None = None,
               schedule: bool = True, report_at: list[float] | None = None,
               at_minutes: list[dict] | None = None,
               max_views: int | None = None, pixels: str | None = None, plan=None,
               method: str = "nerfacto", depth_loss_mult: float | None = None,
               overrides: list[str] | None = None
               ) -> tuple[object, object, list[list[float]], float]:
    """Warm up, then train; -> (trainer, summary, [[step, s, psnr, cpu s], ...], warm-up seconds).
    Each mark of ``report_at`` (minutes) appends a full held-out evaluation to ``at_minutes``.
    ``pixels``: "uniform" or "error" overrides the preset's pixel sampling (None: the preset's).
    ``plan``: a ComputePlan, "auto" (this machine's calibrated one) or None (the config's).
    ``overrides``: "path=value" model settings applied after the preset (``--set``)."""
    from cloudstudio.nerf.evaluate import evaluate_views
    from cloudstudio.nerf.trainer import TrainConfig, Trainer

    cfg = TrainConfig.for_preset(preset, method, minutes=minutes, device=device, early_stop=False,
                                 image_scale=image_scale)
    if depth_loss_mult is not None:
        cfg.model.losses.depth_loss_mult = depth_loss_mult
    if overrides:
        from cloudstudio.nerf.config import apply_overrides
        apply_overrides(cfg.model, overrides)
    cfg.max_steps = max_steps if max_steps is not None else 10**9  # the time budget decides
    cfg.model.steps_per_eval_batch = 0  # the curve is evaluated here
    if pixels is not None:
        cfg.model.pixel_sampling.mode = pixels
    if eval_rays is not None:
        cfg.eval_rays = eval_rays
    if isinstance(plan, str):
        from cloudstudio.nerf.compute import plan_for
        plan = plan_for(cfg.model, device, report=lambda text: print(text, file=sys.stderr))
    trainer = Trainer(cfg, train, held, None, plan=plan)
    warm = _warm_up(trainer)
    dt = minutes * 60 / CURVE_POINTS if (schedule and minutes is not None) else math.inf
    dn = max(1, math.ceil(max_steps / CURVE_POINTS)) if (schedule and max_steps is not None) else math.inf

    def report(minutes: float) -> None:
        scores = evaluate_views(trainer.model, held, trainer.model.cfg.eval_num_rays_per_chunk, max_views=max_views)
        at_minutes.append({"minutes": minutes, "step": trainer.step_count,
                           "train_seconds": round(trainer.train_seconds, 3),
                           "test_psnr": scores.mean_psnr, "test_ssim": scores.mean_ssim, "load": _loadavg()})
        print(f"at {minutes:g} min (step {trainer.step_count}): test PSNR {scores.mean_psnr:.2f} dB, "
              f"SSIM {scores.mean_ssim:.4f}", flush=True)

    summary, points = _train_with_curve(trainer, dt, dn, at_steps or set(), report_at, report)
    return trainer, summary, points, warm


def render_times(trainer, scene, test_idx: list[int], repeats: int = 5) -> dict[str, float]:
    """Milliseconds of one frame per RENDER_SIZES entry ("WxH", quality "full") and of the 80x60
    preview ("80x60_preview", render quality "preview"): median of ``repeats`` after one warm
    render; full and preview renders alternate so both see the same machine load."""
    from cloudstudio.nerf.render_api import TrainedModel, render_view

    tm = TrainedModel.from_trainer(trainer)
    intr, c2w = scene.intrinsics[test_idx[0]].without_distortion(), scene.c2w[test_idx[0]]
    out = {}
    for w, h in RENDER_SIZES:
        small = intr.scaled(w / intr.width, h / intr.height)
        qualities = ("full", "preview") if (w, h) == PREVIEW_SIZE else ("full",)
        times: dict[str, list[float]] = {q: [] for q in qualities}
        for q in qualities:
            render_view(tm, small, c2w, quality=q)
        for _ in range(repeats):
            for q in qualities:
                t0 = time.perf_counter()
                render_view(tm, small, c2w, quality=q)
                times[q].append(time.perf_counter() - t0)
        for q, ts in times.items():
            out[f"{w}x{h}" + ("" if q == "full" else "_preview")] = round(1000 * statistics.median(ts), 1)
    return out


def _rays_per_s(trainer) -> float:
    times = trainer.step_seconds[4:] or trainer.step_seconds
    return trainer.cfg.model.train_num_rays_per_batch / statistics.median(times) if times else 0.0


def _loadavg() -> str:
    try:
        return Path("/proc/loadavg").read_text(encoding="utf-8").strip()
    except OSError:
        return "unavailable"


def nerf_source_sha() -> str:
    """sha256 (12 hex) of nerf/*.py and nerf/csrc/*: which state of the trainer was measured."""
    root = Path(__file__).resolve().parent.parent / "nerf"
    h = hashlib.sha256()
    for f in sorted([*root.glob("*.py"), *root.glob("csrc/*")]):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return h.hexdigest()[:12]


def run_bench(args, scene_overrides: dict | None = None, eval_rays: int | None = None) -> dict:
    """Load, train, evaluate (and compare); -> the result dict (JSON_KEYS first)."""
    # imported before a long run: a file edited during the run must not be half old, half new
    from cloudstudio.bench import nerfstudio as _ns  # noqa: F401
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf import render_api  # noqa: F401
    from cloudstudio.nerf.evaluate import evaluate_views

    if args.minutes is None and args.max_steps is None:
        raise InputError("bench nerf needs a budget.", "Pass --minutes and/or --max-steps.")
    work = Path(args.work)
    source_sha = nerf_source_sha()  # before training: the files may change while a long run goes on
    scale = args.image_scale if args.image_scale is not None else default_scale(args.scene)
    scene, train_idx, test_idx, split = load_scene(args.scene, work, Path(args.data) if args.data else None,
                                                   dict(scene_overrides or {}))
    train, held = build_datasets(scene, train_idx, test_idx, scale)
    report_at = parse_report_at(getattr(args, "report_at", None))
    max_views = getattr(args, "max_test_views", None)
    if max_views is not None and max_views < 1:
        raise InputError(f"--max-test-views {max_views}: at least one view must be scored.",
                         "Pass a positive number, or leave it out to score every held-out view.")
    at_minutes: list[dict] = []
    from cloudstudio.nerf.machine import describe
    compute = getattr(args, "compute", "fixed")
    plan = None
    if compute == "auto":
        from cloudstudio.nerf.compute import plan_for
        from cloudstudio.nerf.config import preset
        plan = plan_for(preset(args.preset), args.device, recalibrate=getattr(args, "calibrate", False),
                        report=lambda text: print(text, file=sys.stderr))
    load_before = _loadavg()
    machine = describe()
    trainer, summary, points, warm = train_ours(args.preset, train, held, args.minutes, args.max_steps,
                                                args.device, scale, eval_rays, report_at=report_at,
                                                at_minutes=at_minutes, max_views=max_views,
                                                pixels=getattr(args, "pixels", None), plan=plan,
                                                method=getattr(args, "method", "nerfacto"),
                                                depth_loss_mult=getattr(args, "depth_loss_mult", None),
                                                overrides=getattr(args, "overrides", None))
    gt_depth = _gt_depths(work, args.scene, test_idx)
    scores = evaluate_views(trainer.model, held, trainer.model.cfg.eval_num_rays_per_chunk, max_views=max_views,
                            keep_depth=gt_depth is not None)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    intr = held.intrinsics[0]
    result = {"scene": args.scene, "preset": args.preset, "test_psnr": scores.mean_psnr,
              "test_ssim": scores.mean_ssim, "iterations": summary.steps, "train_seconds": round(summary.seconds, 3),
              "rays_per_s": round(_rays_per_s(trainer), 1), "curve": [[s, p] for _, s, p, _ in points],
              "curve_cpu": [[c, p] for _, _, p, c in points], "train_cpu_seconds": round(sum(trainer.step_cpu_seconds), 3),
              "curve_steps": [[n, s, p] for n, s, p, _ in points], "stop_reason": summary.reason.value, "device": str(trainer.device),
              "pixels": trainer.cfg.model.pixel_sampling.mode,
              "views": {"train": len(train_idx), "test": len(test_idx),
                        "test_scored": len(scores.psnr)}, "resolution": [intr.width, intr.height],
              "image_scale": scale, "split": split, "warmup_seconds": warm,
              "warmup": "Trainer.warm_up() before timing (one untimed forward/backward: JIT load, allocator)",
              "peak_rss_mb": round(rss, 1), "torch_threads": _torch_threads(),
              "eval_rays": trainer.cfg.eval_rays, "seed": trainer.cfg.seed,
              "preset_config": dataclasses.asdict(trainer.cfg.model), "nerf_source_sha256": source_sha,
              "load": {"before": load_before, "after_ours": _loadavg()},
              "machine": machine, "compute": compute, "compute_plan": trainer.plan.to_dict()}
    result["source"] = source_record(args.scene)
    result["method"] = trainer.cfg.method
    result["overrides"] = list(getattr(args, "overrides", None) or [])
    result["scene_fit"] = trainer.fit.to_dict() if getattr(trainer, "fit", None) is not None else None
    from cloudstudio.nerf.evaluate import training_view_alignment
    # does the field reproduce its own photos, in place? (a shifted render means wrong cameras)
    # held-out PSNR with each view's best per-channel gain: the share of the error that is exposure
    result["test_psnr_exposure_fit"] = scores.mean_psnr_exposure_fit
    result["test_exposure_gains"] = scores.gains
    if trainer.model.field.embedding_appearance is not None:
        # each held-out view with its nearest training camera's appearance (exposure) instead of
        # the average: what a user sees rendering from near a capture camera (nerfstudio: average)
        near = evaluate_views(trainer.model, held, trainer.model.cfg.eval_num_rays_per_chunk, max_views=max_views,
                              appearance_from=train)
        result["test_psnr_nearest_appearance"] = near.mean_psnr
        result["test_ssim_nearest_appearance"] = near.mean_ssim
    result["train_view_alignment"] = training_view_alignment(trainer.model, train, views=3,
                                                             chunk=trainer.model.cfg.eval_num_rays_per_chunk)
    result["depth_loss_mult"] = trainer.cfg.model.losses.depth_loss_mult
    if gt_depth is not None:
        result.update(_depth_metrics(scores, held, gt_depth))
    if report_at:
        result["at_minutes"] = at_minutes
    if not getattr(args, "no_render_times", False):
        result["render_ms"] = render_times(trainer, scene, test_idx)
    if getattr(args, "keep_model", False) and not is_real(args.scene):
        trainer.model_dir = work / "scene" / "model"
        trainer.save()
        print(f"Kept the model in {trainer.model_dir}", file=sys.stderr)
    del trainer
    if args.vs == "nerfstudio":
        from cloudstudio.bench.nerfstudio import add_nerfstudio
        add_nerfstudio(result, args, scene, train, held, train_idx, test_idx, work)
    return result


def _gt_depths(work: Path, scene: str, test_idx: list[int]) -> list[np.ndarray] | None:
    """Ground-truth z-depth (metres) of a synthetic scene's held-out views, None for real ones."""
    folder = work / "scene"
    if is_real(scene) or not (folder / "gt.json").is_file():
        return None
    return [np.load(folder / "depth" / f"{i:05d}.npy").astype(np.float32) for i in test_idx]


def _depth_metrics(scores, held, gt_depth: list[np.ndarray]) -> dict:
    """depth_abs_rel_median / depth_within_5pct of the rendered held-out depth (model-unit ray
    distance -> capture metres -> z-depth) against the ground truth (nerf.evaluate.depth_errors)."""
    from cloudstudio.io.geometry import distance_to_z
    from cloudstudio.nerf.evaluate import depth_errors

    scale = float(np.cbrt(np.linalg.det(np.asarray(held.to_model, np.float64)[:3, :3])))
    pred = [distance_to_z(d / scale, held.intrinsics[k]) for k, d in enumerate(scores.depths)]
    return depth_errors(pred, gt_depth[:len(pred)])


def _torch_threads() -> int:
    import torch
    return torch.get_num_threads()


def draw_curve(result: dict, png: Path) -> bool:
    """PSNR against training time to ``png``; False when matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        return False
    matplotlib.use("Agg")  # headless: no display needed
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    series = [(f"cloudstudio {result['preset']}", result["curve"])]
    if "nerfstudio" in result:
        series.append(("nerfstudio 1.1.5 nerfacto", result["nerfstudio"]["curve"]))
    if "equal_iterations" in result:
        series.append(("cloudstudio nerfacto (equal iterations)", result["equal_iterations"]["ours_curve"]))
    for label, curve in series:
        secs, psnrs = zip(*curve)
        ax.plot([s / 60 for s in secs], psnrs, marker="o", markersize=3, label=label)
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
    rows = [("scene", result["scene"]), ("preset", result["preset"]), ("resolution", "x".join(map(str, result["resolution"]))),
            ("device", result["device"]), ("iterations", str(result["iterations"])),
            ("train seconds", f"{result['train_seconds']:.1f}"), ("rays/s", f"{result['rays_per_s']:.0f}"),
            ("test PSNR (dB)", f"{result['test_psnr']:.2f}"), ("test SSIM", f"{result['test_ssim']:.4f}"),
            ("peak RSS (MB)", f"{result['peak_rss_mb']:.0f}"), ("stopped by", result["stop_reason"])]
    if result.get("depth_abs_rel_median") is not None:
        rows += [("depth abs rel (median)", f"{100 * result['depth_abs_rel_median']:.2f} %"),
                 ("depth within 5 %", f"{100 * result['depth_within_5pct']:.1f} %")]
    rows += [(f"render {k} (ms)", f"{v:.0f}") for k, v in result.get("render_ms", {}).items()]
    rows += [(f"at {a['minutes']:g} min", f"{a['test_psnr']:.2f} dB, SSIM {a['test_ssim']:.4f}, step {a['step']}")
             for a in result.get("at_minutes", [])]
    if "vs" in result:
        vs, ns = result["vs"], result["nerfstudio"]
        ratio = vs["time_to_nerfstudio_psnr_ratio"]
        ns_psnr = f"{vs['nerfstudio_psnr']:.2f} after {vs['nerfstudio_seconds']:.0f} s, {ns['iterations']} it"
        rows += [("nerfstudio PSNR (dB)", ns_psnr),
                 ("time-to-nerfstudio ratio", "never" if ratio is None else f"{ratio:.3f}")]
    if "equal_iterations" in result:
        eq = result["equal_iterations"]
        rows += [("equal-iteration max |dPSNR|", f"{eq['max_abs_psnr_diff_db']:.2f} dB"),
                 ("s/iter ours : nerfstudio", f"{eq['ours_s_per_iter']:.2f} : {eq['nerfstudio_s_per_iter']:.2f}")]
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


def main(args, scene_overrides: dict | None = None, eval_rays: int | None = None) -> int:
    """Entry point of `cloudstudio bench nerf` (see add_parser); extra keywords are for tests."""
    from cloudstudio.io.atomic import atomic_write_json

    keep = args.work is not None
    work = Path(args.work) if keep else Path(tempfile.mkdtemp(prefix="bench-nerf-"))
    try:
        result = run_bench(argparse_copy(args, work=str(work)), scene_overrides, eval_rays)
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


def argparse_copy(args, **changes):
    import argparse
    return argparse.Namespace(**{**vars(args), **changes})
