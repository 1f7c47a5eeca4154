"""`cloudstudio bench panoptic-real`: the main object of a real capture, apart from its support.

Captures (../shared/data, see its README): cup (COLMAP sparse/0), beer (COLMAP sparse/0),
figurine (transforms_*.json). Each is imported into ``--work``/<name> (io.importer, once), trained
on the CPU (cpu-fast, ``--minutes``, images resized by ``--image-scale``; an existing model is
resumed up to that budget), then segmented from rendered depth with the object-centred method
(segmentation.object_centric: sizes relative to the capture, whose scale is unknown).

There is no ground truth, so what is reported is what can be measured: the number of segments
and instances, the main object's mask area fraction in the central view (the training camera
whose optical axis passes nearest the focus point) and in a second view, its bounding box in
capture units and in capture radii, and the segmentation time after training. Masks of the two
views are written as PNGs (rendered colour | panoptic colours | main object highlighted) to
bench/results/panoptic-real-<name>-view<i>.png (gitignored), figures to
bench/results/panoptic-real-<name>.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

CAPTURES = {"cup": "cup/sparse/0", "beer": "beer/sparse/0", "figurine": "figurine"}
RENDER_PIXELS = 160 * 120  # rendered views are resized to about this many pixels (speed)


def data_root() -> Path:
    return Path(__file__).resolve().parents[2] / "shared" / "data"


def prepare(name: str, work: Path) -> Path:
    """The imported project of capture ``name`` (imported once)."""
    from cloudstudio.io.importer import import_dataset

    project = work / name
    if not (project / "sfm" / "scene.json").is_file():
        import_dataset(data_root() / CAPTURES[name], project, overwrite=True)
    return project


def _train(project: Path, minutes: float, image_scale: float, log) -> dict:
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.cli_commands import build_trainer
    from cloudstudio.nerf.trainer import TrainConfig

    model_dir = project / "model"
    if ckpt.has_checkpoint(model_dir) and (model_dir / ckpt.CONFIG_NAME).is_file():
        cfg = TrainConfig.from_json((model_dir / ckpt.CONFIG_NAME).read_text(encoding="utf-8"))
    else:
        cfg = TrainConfig.for_preset("cpu-fast")
        cfg.image_scale = image_scale
    cfg.minutes, cfg.device = minutes, "cpu"
    trainer = build_trainer(project, cfg)
    trainer.resume()
    log(f"training {project.name}: from step {trainer.step_count}, up to {minutes} min")
    s = trainer.run()
    return {"steps": s.steps, "train_seconds": round(s.seconds, 1), "eval_psnr": s.eval_psnr,
            "image_scale": cfg.image_scale, "preset": cfg.preset}


def _overlay(scene, view, main_id: int):
    """(H, 3W, 3) uint8: rendered rgb | segment colours | main object highlighted."""
    import numpy as np

    rgb, depth, intr, c2w = view
    seg = scene.field.segment_map(depth, intr, c2w)
    pal = np.zeros((max(scene.segments, default=0) + 1, 3), np.uint8)
    for s in scene.segments.values():
        pal[s.id] = s.colour
    colours = pal[np.clip(seg, 0, len(pal) - 1)]
    hl = rgb.copy()
    hl[seg == main_id] = (0.4 * hl[seg == main_id] + 0.6 * np.array([255, 40, 40])).astype(np.uint8)
    return np.hstack([rgb, colours, hl]), seg


def run(name: str, work: Path, minutes: float, image_scale: float, n_views: int = 12, log=print) -> dict:
    import cv2
    import numpy as np

    from cloudstudio.segmentation.nerf_source import NerfDepthSource
    from cloudstudio.segmentation.object_centric import focus_point, segment_object_centric

    project = prepare(name, work)
    train = _train(project, minutes, image_scale, log)
    t0 = time.perf_counter()
    src = NerfDepthSource(project, max_views=n_views, scale=1.0)
    intr0 = src.scene.intrinsics[src.indices[0]]
    src.scale = min(1.0, float(np.sqrt(RENDER_PIXELS / (intr0.width * intr0.height))))
    scene, stages = segment_object_centric(src, src.c2w[src.indices])
    seconds = time.perf_counter() - t0
    scene.save(project)
    main = next((s for s in scene.segments.values() if s.name == "main_object"), None)
    focus = focus_point(src.c2w[src.indices])
    axis_dist = [np.linalg.norm(np.cross(src.c2w[i][:3, 2], focus - src.c2w[i][:3, 3])) for i in src.indices]
    central = src.indices[int(np.argmin(axis_dist))]
    second = src.indices[(src.indices.index(central) + len(src.indices) // 2) % len(src.indices)]
    rec = {"capture": name, "train": train, "seconds": seconds, "stages": stages, "views_used": len(src.indices),
           "render_scale": src.scale, "segments": [{"id": s.id, "class": s.cls, "name": s.name}
                                                   for s in scene.segments.values()],
           "instances": len(scene.things()), "views": {}}
    out_dir = Path(__file__).resolve().parent / "results"
    for i in (central, second):
        img, seg = _overlay(scene, src.render(i) if i not in src._cache else src._cache[i],
                            main.id if main else -1)
        png = out_dir / f"panoptic-real-{name}-view{i}.png"
        cv2.imwrite(str(png), img[..., ::-1])
        rec["views"][str(i)] = {"png": png.name, "main_area_fraction": float(np.mean(seg == main.id)) if main else 0.0,
                                "labelled_fraction": float(np.mean(seg > 0))}
    rec["central_view"] = central
    if main is not None:
        box = scene.bbox(main.id)
        rec["main_bbox_size"] = (box[1] - box[0]).tolist()
        rec["main_bbox_size_radii"] = ((box[1] - box[0]) / stages["radius"]).tolist()
        rec["main_points"] = int(len(scene.points(main.id)))
    return rec


def main(args) -> int:
    import torch

    torch.set_num_threads(min(2, torch.get_num_threads()))
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    names = list(CAPTURES) if args.capture == "all" else [args.capture]
    for name in names:
        rec = run(name, work, args.minutes, args.image_scale, log=lambda m: print(m, file=sys.stderr, flush=True))
        rec["loadavg"] = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").is_file() else []
        v = rec["views"][str(rec["central_view"])]
        print(f"{name}: {rec['instances']} instances, {len(rec['segments'])} segments; main object "
              f"{v['main_area_fraction']:.1%} of the central view, bbox {rec.get('main_bbox_size')} "
              f"capture units ({rec.get('main_bbox_size_radii')} radii); {rec['seconds']:.1f} s after training "
              f"(PSNR {rec['train']['eval_psnr']})")
        path = Path(__file__).resolve().parent / "results" / f"panoptic-real-{name}.json"
        path.write_text(json.dumps(rec, indent=2, default=float) + "\n")
        print(f"wrote {path}", file=sys.stderr)
    return 0
