"""`cloudstudio bench panoptic`: PQ^scene, SQ, RQ, mIoU against time on synthetic rooms.

A scene is rendered by name (io.synthetic.named_scene: "room-<layout>-<seed>", "demo",
"bench-room"), segmented from its TRAINING views' depth and scored on its TEST views
(segmentation.metrics, Panoptic Lifting's PQ^scene). Depth is the renderer's ground truth for
now ("depth_source": "ground-truth"): the radiance field is not trained end to end yet, so these
figures bound what the geometry-first method reaches; rendered depth will be a second source.
"seconds" = segmentation time (fusion + stuff + things, what runs after training) plus the time
to produce the masks of all test views. A small speed-vs-error table varies the TSDF voxel size
and the number of training views used.

JSON keys (read by scripted checks): scene, pq_scene, sq, rq, miou, miou_stuff, seconds,
depth_source, stages, per_class, sweep.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path


DEFAULT_SIZE = (320, 240)


def evaluate(scene_dir: Path, voxel: float | None = None, max_views: int | None = None) -> dict:
    """Segment ``scene_dir`` (a written synthetic scene) and score its test views."""
    from cloudstudio.segmentation.fusion import FusionConfig, SyntheticDepthSource
    from cloudstudio.segmentation.metrics import panoptic_quality
    from cloudstudio.segmentation.pipeline import SegmentConfig, segment

    src = SyntheticDepthSource(scene_dir, "train", max_views=max_views)
    t0 = time.perf_counter()
    scene, stages = segment(src, src.c2w[src.indices], SegmentConfig(fusion=FusionConfig(voxel=voxel)))
    test = SyntheticDepthSource(scene_dir, "test")
    t1 = time.perf_counter()
    preds, gts = [], []
    for i, (_, depth, intr, c2w) in zip(test.indices, test.views()):
        preds.append(scene.panoptic_mask(depth, intr, c2w))
        gts.append(test.ground_truth(i))
    stages["masks"] = time.perf_counter() - t1
    res = panoptic_quality([p[0] for p in preds], [p[1] for p in preds], [g[0] for g in gts], [g[1] for g in gts])
    return {**res.as_dict(), "seconds": time.perf_counter() - t0, "stages": stages,
            "voxel": scene.field.voxel, "views_used": len(src.indices), "test_views": len(test.indices),
            "segments": [{"id": s.id, "class": s.cls, "name": s.name} for s in scene.segments.values()]}


def run(name: str, work: Path, size: tuple[int, int] = DEFAULT_SIZE, n_views: int | None = None,
        sweep: bool = True) -> dict:
    from cloudstudio.io.synthetic import write_scene

    scene_dir = work / name
    if not (scene_dir / "gt.json").is_file():
        write_scene(scene_dir, name, width=size[0], height=size[1], n_views=n_views, overwrite=True)
    rec = {"scene": name, "depth_source": "ground-truth", **evaluate(scene_dir)}
    if sweep:
        rows = []
        for voxel, views in ((0.05, None), (0.03, None), (0.02, None), (None, 8), (None, 16)):
            r = evaluate(scene_dir, voxel, views)
            rows.append({"voxel": r["voxel"], "views_used": r["views_used"], "pq_scene": r["pq_scene"],
                         "miou_stuff": r["miou_stuff"], "seconds": r["seconds"]})
        rec["sweep"] = rows
    return rec


def print_table(rec: dict) -> None:
    print(f"scene {rec['scene']} (depth: {rec['depth_source']}): PQ^scene {rec['pq_scene']:.3f}  "
          f"SQ {rec['sq']:.3f}  RQ {rec['rq']:.3f}  mIoU {rec['miou']:.3f}  mIoU stuff {rec['miou_stuff']:.3f}  "
          f"{rec['seconds']:.1f} s  (voxel {rec['voxel']:.3f} m, {rec['views_used']} views)")
    print(f"{'class':>8} {'PQ':>6} {'IoU':>6} {'TP':>3} {'FP':>3} {'FN':>3}")
    from cloudstudio.segmentation.scene import CLASS_NAMES
    for c, v in rec["per_class"].items():
        print(f"{CLASS_NAMES.get(int(c), c):>8} {v.get('pq', float('nan')):6.3f} {v.get('iou', float('nan')):6.3f} "
              f"{v.get('tp', 0):3d} {v.get('fp', 0):3d} {v.get('fn', 0):3d}")
    if rec.get("sweep"):
        print(f"{'voxel m':>8} {'views':>6} {'PQ^scene':>9} {'mIoU st':>8} {'seconds':>8}")
        for r in rec["sweep"]:
            print(f"{r['voxel']:8.3f} {r['views_used']:6d} {r['pq_scene']:9.3f} {r['miou_stuff']:8.3f} {r['seconds']:8.1f}")


def main(args) -> int:
    work = Path(args.work) if getattr(args, "work", None) else Path(tempfile.mkdtemp(prefix="cloudstudio-bench-pan-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rec = run(args.scene, work, sweep=not getattr(args, "no_sweep", False))
    finally:
        if not getattr(args, "work", None):
            shutil.rmtree(work, ignore_errors=True)
    print_table(rec)
    path = (Path(args.json) if getattr(args, "json", None)
            else Path(__file__).resolve().parent / "results" / f"panoptic-{args.scene}.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(rec, indent=2, default=float) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0
