"""`cloudstudio bench panoptic`: PQ^scene, SQ, RQ, mIoU against time on synthetic rooms.

A scene is rendered by name (io.synthetic.named_scene: "room-<layout>-<seed>", "demo",
"bench-room"), segmented from its TRAINING views' depth and scored on its TEST views
(segmentation.metrics, Panoptic Lifting's PQ^scene). Two depth sources:

- ``--source gt`` ("depth_source": "ground-truth"): the renderer's exact depth, full size. This
  bounds what the geometry-first method reaches. "seconds" = segmentation (fusion + stuff +
  things) plus the masks of all test views.
- ``--source nerf`` ("depth_source": "nerf"): the room is trained first (cpu-fast, ``--minutes``;
  an existing model in ``--work`` is resumed up to that budget, so a rerun does not retrain),
  then depth and colour are RENDERED from the field (segmentation.nerf_source) at
  ``render_scale`` of the capture size (default: what `segment` uses, 12 views of about 320x240
  pixels, the synthetic rooms' full size). "seconds" = what a user waits after training: rendering
  the training views used + fusion + stuff + things. Test views are scored at ``score_scale`` of
  the capture size (default 1: the test images' own resolution, as Panoptic Lifting scores; a
  smaller scale resizes the ground-truth masks, nearest, and shrinks thin parts such as a lamp's
  pole below a pixel) with masks from RENDERED test depth ("pq_scene"), and, to separate label
  errors from depth errors, from ground-truth test depth ("pq_scene_gt_test_depth"); rendering
  the test views is scoring, not counted in "seconds". The test views are rendered once and
  shared by every sweep row.

A small speed-vs-error table ("sweep") varies the TSDF voxel size and the number of views (gt),
or the render scale and number of views (nerf; rendered views are cached and each row's
"seconds" is its own views' render time plus its segmentation time).

JSON keys (read by scripted checks): scene, pq_scene, sq, rq, miou, miou_stuff, seconds,
depth_source, stages, per_class, sweep (+ nerf: train, pq_scene_gt_test_depth, render_scale).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

from cloudstudio.nerf.training import CPU_PRESET

DEFAULT_SIZE = (320, 240)
# the after-training default is `segment`'s own (segmentation.labelling: 12 views of about
# 320x240 pixels, the synthetic rooms' full size); the sweep varies the render scale and views
NERF_SWEEP = ((0.4, 12), (0.7, 12), (1.0, 8), (1.0, 16))
SCORE_SCALE = 1.0                       # test views are scored at their own resolution
GT_SWEEP = ((0.05, None), (0.03, None), (0.02, None), (None, 8), (None, 16))


def _score(scene, test_views, gts) -> dict:
    """Panoptic scores of ``scene`` on ``test_views`` [(depth, intr, c2w)] against ``gts`` [(sem, inst)]."""
    from cloudstudio.segmentation.metrics import panoptic_quality

    preds = [scene.panoptic_mask(d, intr, c2w) for d, intr, c2w in test_views]
    return panoptic_quality([p[0] for p in preds], [p[1] for p in preds],
                            [g[0] for g in gts], [g[1] for g in gts]).as_dict()


def _segments(scene) -> list[dict]:
    return [{"id": s.id, "class": s.cls, "name": s.name} for s in scene.segments.values()]


def evaluate(scene_dir: Path, voxel: float | None = None, max_views: int | None = None,
             config=None) -> dict:
    """Segment ``scene_dir`` (a written synthetic scene) from ground-truth depth; score its test views."""
    from cloudstudio.segmentation.fusion import FusionConfig, SyntheticDepthSource
    from cloudstudio.segmentation.pipeline import SegmentConfig, segment

    src = SyntheticDepthSource(scene_dir, "train", max_views=max_views)
    config = config or SegmentConfig()
    if voxel is not None:
        config = dataclasses.replace(config, fusion=FusionConfig(voxel=voxel))
    t0 = time.perf_counter()
    scene, stages = segment(src, src.c2w[src.indices], config)
    test = SyntheticDepthSource(scene_dir, "test")
    t1 = time.perf_counter()
    views = [(d, intr, c2w) for _, d, intr, c2w in test.views()]
    res = _score(scene, views, [test.ground_truth(i) for i in test.indices])
    stages["masks"] = time.perf_counter() - t1
    return {**res, "seconds": time.perf_counter() - t0, "stages": stages,
            "voxel": scene.field.voxel, "views_used": len(src.indices), "test_views": len(test.indices),
            "segments": _segments(scene)}


def train_room(scene_dir: Path, minutes: float, preset: str = CPU_PRESET, log=print,
               max_steps: int | None = None, method: str | None = None) -> dict:
    """Train (or resume up to ``minutes`` / ``max_steps`` in total) the field of a synthetic scene
    folder on the CPU; ``method`` None: nerf.training.default_method (depth-nerfacto: the rooms
    have sparse points)."""
    from cloudstudio.nerf.training import build_trainer, resume_or_preset

    cfg, _saved = resume_or_preset(scene_dir / "model", preset, method)
    cfg.minutes, cfg.device = minutes, "cpu"
    if max_steps is not None:
        cfg.max_steps, cfg.early_stop = max_steps, False
    trainer = build_trainer(scene_dir, cfg)
    trainer.resume()
    log(f"training {scene_dir.name}: {cfg.preset}, from step {trainer.step_count}, up to {minutes} min")
    s = trainer.run()
    return {"preset": cfg.preset, "method": cfg.method, "steps": s.steps, "train_seconds": round(s.seconds, 1),
            "eval_psnr": s.eval_psnr, "reason": s.reason.value}


class _TimedNerfViews:
    """Rendered views of one scale, cached, each with its render seconds (for the sweep's rows)."""

    def __init__(self, scene_dir: Path, scale: float) -> None:
        from cloudstudio.segmentation.nerf_source import NerfDepthSource

        self.src = NerfDepthSource(scene_dir, scale=scale)
        self.seconds: dict[int, float] = {}

    def source(self, n_views: int):
        """A NerfDepthSource over ``n_views`` evenly spaced training views, renders shared."""
        from cloudstudio.segmentation.nerf_source import NerfDepthSource

        src = NerfDepthSource((self.src.model, self.src.scene), scale=self.src.scale, max_views=n_views)
        for i in src.indices:
            if i not in self.src._cache:
                t = time.perf_counter()
                self.src._cache[i] = self.src.render(i)
                self.seconds[i] = time.perf_counter() - t
        src._cache = self.src._cache
        return src


def evaluate_nerf(scene_dir: Path, views: _TimedNerfViews, n_views: int, test_views, gts, gt_test_views,
                  config=None) -> dict:
    """Segment from ``n_views`` rendered views; score on rendered (and ground-truth) test depth."""
    from cloudstudio.segmentation.pipeline import rendered_depth_config, segment

    src = views.source(n_views)
    render_s = sum(views.seconds.get(i, 0.0) for i in src.indices)
    t0 = time.perf_counter()
    scene, stages = segment(src, src.c2w[src.indices], config or rendered_depth_config())
    seg_s = time.perf_counter() - t0
    stages["render"] = render_s
    res = _score(scene, test_views, gts)
    res_gt = _score(scene, gt_test_views, gts)
    return {**res, "pq_scene_gt_test_depth": res_gt["pq_scene"], "miou_stuff_gt_test_depth": res_gt["miou_stuff"],
            "seconds": render_s + seg_s, "stages": stages, "voxel": scene.field.voxel,
            "views_used": len(src.indices), "render_scale": views.src.scale, "segments": _segments(scene)}


def _nerf_test_views(scene_dir: Path, model_src, score_scale: float = SCORE_SCALE):
    """(rendered test views, ground truth, ground-truth-depth test views) at ``score_scale`` of the
    capture size, rendered by the field of ``model_src`` (a NerfDepthSource)."""
    import cv2

    from cloudstudio.segmentation.fusion import SyntheticDepthSource
    from cloudstudio.segmentation.nerf_source import NerfDepthSource

    test = SyntheticDepthSource(scene_dir, "test")
    src = NerfDepthSource((model_src.model, model_src.scene), scale=score_scale, views=test.indices)
    rendered, gts, gt_depth = [], [], []
    for i, (_, depth, _, c2w) in zip(test.indices, test.views()):
        _, z, intr, _ = src.render(i)
        size = (intr.width, intr.height)
        same = depth.shape[::-1] == size
        rendered.append((z, intr, c2w))
        gt_depth.append((depth if same else cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST), intr, c2w))
        gts.append(tuple(m if same else cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
                         for m in test.ground_truth(i)))
    return rendered, gts, gt_depth


def run_nerf(name: str, work: Path, minutes: float, size=DEFAULT_SIZE, sweep: bool = True, log=print,
             scale: float | None = None, score_scale: float = SCORE_SCALE, max_steps: int | None = None,
             method: str | None = None) -> dict:
    """``scale`` None: what `segment` renders (segmentation.labelling.ROOM_PIXELS)."""
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.segmentation.labelling import DEFAULT_VIEWS, ROOM_PIXELS, scale_for

    scene_dir = work / name
    if not (scene_dir / "gt.json").is_file():
        write_scene(scene_dir, name, width=size[0], height=size[1], overwrite=True)
    train = train_room(scene_dir, minutes, log=log, max_steps=max_steps, method=method)
    if scale is None:
        from cloudstudio.segmentation.fusion import SyntheticDepthSource

        gt = SyntheticDepthSource(scene_dir, "train")
        scale = scale_for(gt.intrinsics.width, gt.intrinsics.height, ROOM_PIXELS)
    by_scale = {s: _TimedNerfViews(scene_dir, s) for s in {scale} | ({r[0] for r in NERF_SWEEP} if sweep else set())}
    main_views = by_scale[scale]
    t = time.perf_counter()
    tests = _nerf_test_views(scene_dir, main_views.src, score_scale)
    log(f"rendered {len(tests[0])} test views at {score_scale:g} of the capture size in "
        f"{time.perf_counter() - t:.1f} s (scoring, not counted)")
    from cloudstudio.nerf.evaluate import depth_errors
    depth = depth_errors([z for z, _, _ in tests[0]], [d for d, _, _ in tests[2]])  # the test views' z-depth
    rec = {"scene": name, "depth_source": "nerf", "train": train, "score_scale": score_scale, **depth,
           **evaluate_nerf(scene_dir, main_views, DEFAULT_VIEWS, *tests)}
    if sweep:
        rows = []
        for s, n in NERF_SWEEP:
            v = by_scale[s]
            r = evaluate_nerf(scene_dir, v, n, *tests)
            rows.append({"render_scale": s, "views_used": r["views_used"], "voxel": r["voxel"],
                         "pq_scene": r["pq_scene"], "pq_scene_gt_test_depth": r["pq_scene_gt_test_depth"],
                         "miou_stuff": r["miou_stuff"], "seconds": r["seconds"]})
        rec["sweep"] = rows
    return rec


def run(name: str, work: Path, size: tuple[int, int] = DEFAULT_SIZE, n_views: int | None = None,
        sweep: bool = True) -> dict:
    from cloudstudio.io.synthetic import write_scene

    scene_dir = work / name
    if not (scene_dir / "gt.json").is_file():
        write_scene(scene_dir, name, width=size[0], height=size[1], n_views=n_views, overwrite=True)
    rec = {"scene": name, "depth_source": "ground-truth", **evaluate(scene_dir)}
    if sweep:
        rows = []
        for voxel, views in GT_SWEEP:
            r = evaluate(scene_dir, voxel, views)
            rows.append({"voxel": r["voxel"], "views_used": r["views_used"], "pq_scene": r["pq_scene"],
                         "miou_stuff": r["miou_stuff"], "seconds": r["seconds"]})
        rec["sweep"] = rows
    return rec


def print_table(rec: dict) -> None:
    from cloudstudio.segmentation.scene import CLASS_NAMES

    extra = f", render scale {rec['render_scale']}" if "render_scale" in rec else ""
    print(f"scene {rec['scene']} (depth: {rec['depth_source']}): PQ^scene {rec['pq_scene']:.3f}  "
          f"SQ {rec['sq']:.3f}  RQ {rec['rq']:.3f}  mIoU {rec['miou']:.3f}  mIoU stuff {rec['miou_stuff']:.3f}  "
          f"{rec['seconds']:.1f} s  (voxel {rec['voxel']:.3f} m, {rec['views_used']} views{extra})")
    if "pq_scene_gt_test_depth" in rec:
        print(f"  with ground-truth test depth: PQ^scene {rec['pq_scene_gt_test_depth']:.3f}; training {rec['train']}")
    if rec.get("depth_abs_rel_median") is not None:
        print(f"  rendered test depth: median abs rel {100 * rec['depth_abs_rel_median']:.2f} %, "
              f"within 5 % {100 * rec['depth_within_5pct']:.1f} %")
    print(f"{'class':>8} {'PQ':>6} {'IoU':>6} {'TP':>3} {'FP':>3} {'FN':>3}")
    for c, v in rec["per_class"].items():
        print(f"{CLASS_NAMES.get(int(c), c):>8} {v.get('pq', float('nan')):6.3f} {v.get('iou', float('nan')):6.3f} "
              f"{v.get('tp', 0):3d} {v.get('fp', 0):3d} {v.get('fn', 0):3d}")
    if rec.get("sweep"):
        knob = "scale" if rec["depth_source"] == "nerf" else "voxel m"
        print(f"{knob:>8} {'views':>6} {'PQ^scene':>9} {'mIoU st':>8} {'seconds':>8}")
        for r in rec["sweep"]:
            k = r["render_scale"] if rec["depth_source"] == "nerf" else r["voxel"]
            print(f"{k:8.3f} {r['views_used']:6d} {r['pq_scene']:9.3f} {r['miou_stuff']:8.3f} {r['seconds']:8.1f}")


def main(args) -> int:
    source = getattr(args, "source", "gt")
    work = Path(args.work) if getattr(args, "work", None) else Path(tempfile.mkdtemp(prefix="cloudstudio-bench-pan-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        if source == "nerf":
            import torch

            torch.set_num_threads(min(2, torch.get_num_threads()))  # a shared 2-core machine
            rec = run_nerf(args.scene, work, args.minutes, sweep=not getattr(args, "no_sweep", False),
                           log=lambda m: print(m, file=sys.stderr, flush=True),
                           scale=getattr(args, "scale", None),
                           score_scale=getattr(args, "score_scale", None) or SCORE_SCALE,
                           max_steps=getattr(args, "max_steps", None), method=getattr(args, "method", None))
        else:
            rec = run(args.scene, work, sweep=not getattr(args, "no_sweep", False))
    finally:
        if not getattr(args, "work", None):
            shutil.rmtree(work, ignore_errors=True)
    load = Path("/proc/loadavg")
    rec["loadavg"] = load.read_text().split()[:3] if load.is_file() else []  # a shared machine
    print_table(rec)
    suffix = "-nerf" if source == "nerf" else ""
    path = (Path(args.json) if getattr(args, "json", None)
            else Path(__file__).resolve().parent / "results" / f"panoptic-{args.scene}{suffix}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine
    path.write_text(json.dumps(with_machine(rec), indent=2, default=float) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0
