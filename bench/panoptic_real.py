"""`cloudstudio bench panoptic-real`: the main object of a real capture, apart from its support.

Captures (bench.data.data_dir(): $CLOUDSTUDIO_DATA or ../shared/data; see its README): cup
(COLMAP sparse/0), beer (COLMAP sparse/0), figurine (transforms_*.json). Each is imported into
``--work``/<name> (io.importer, once), trained on the CPU (cpu-fast, ``--minutes``, images
resized by ``--image-scale``; an existing model is resumed up to that budget), then segmented
from rendered depth with the object-centred method (segmentation.object_centric: sizes relative
to the capture, whose scale is unknown).

Rendered views (rgb, ray depth, accumulation of ``n_views`` training cameras at about
RENDER_PIXELS pixels) are cached in ``--work``/<name>/renders-<step>-<n>v-<W>x<H>.npz, keyed by
the model's training step, so segmentation can be rerun without rendering again.

There is no ground truth, so what is reported is what can be measured, per shown view (the
central view: the training camera whose optical axis passes nearest the focus point; and one
half-way round the list of views): the main object's mask area fraction, the fraction of pixels
labelled (of all, and of those the field puts within the fused depth range), the number of instances seen,
and the agreement of the main object's mask with an independent 2D foreground estimate, OpenCV
GrabCut seeded with the rectangle of the projected main object (IoU, and the fraction of
GrabCut's foreground labelled main: coverage; the rectangle comes from the labels, so this
checks the mask's shape inside it, not where it is). Each view's masks come two ways: the label
field looked up at the view's own rendered depth (what the editor shows; keys without suffix),
and the 3D labels projected into the view with a z-buffer (``_projected``: independent of that
view's depth, which a briefly trained field renders as distant fog on plain surfaces). Per
capture: segments, instances, the main object's bounding box in capture units and in capture
radii (in the support's frame, up = support normal), and the seconds after training (render +
segmentation). Masks of the two views are written as PNGs (rendered colour | label-field
colours | projected 3D label colours | main object (projected) highlighted) to
bench/results/panoptic-real-<name>-view<i>.png (gitignored), figures to
bench/results/panoptic-real-<name>.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from cloudstudio.bench.data import data_dir

CAPTURES = {"cup": "cup/sparse/0", "beer": "beer/sparse/0", "figurine": "figurine"}
RENDER_PIXELS = 160 * 120  # rendered views are resized to about this many pixels (speed)
N_VIEWS = 16               # training cameras rendered and fused


def prepare(name: str, work: Path) -> Path:
    """The imported project of capture ``name`` (imported once)."""
    from cloudstudio.io.importer import import_dataset

    project = work / name
    if not (project / "sfm" / "scene.json").is_file():
        import_dataset(data_dir() / CAPTURES[name], project, overwrite=True)
    return project


def _train(project: Path, minutes: float, image_scale: float, log) -> dict:
    from cloudstudio.nerf.training import CPU_PRESET, build_trainer, resume_or_preset

    cfg, saved = resume_or_preset(project / "model", CPU_PRESET)
    if not saved:
        cfg.image_scale = image_scale
    cfg.minutes, cfg.device = minutes, "cpu"
    trainer = build_trainer(project, cfg)
    trainer.resume()
    log(f"training {project.name}: from step {trainer.step_count}, up to {minutes} min")
    s = trainer.run()
    return {"steps": s.steps, "train_seconds": round(s.seconds, 1), "eval_psnr": s.eval_psnr,
            "image_scale": cfg.image_scale, "preset": cfg.preset}


# ---------------------------------------------------------------- rendered views (cached)
def render_cached(project: Path, step: int, n_views: int = N_VIEWS, pixels: int = RENDER_PIXELS,
                  log=print) -> dict:
    """Render (or load) ``n_views`` evenly spaced training cameras of the trained ``project``.

    -> {"indices" (V,) int, "rgb" (V,H,W,3) uint8, "distance" (V,H,W) float32 median ray
    distance (capture units), "accumulation" (V,H,W) float32, "c2w" (V,4,4), "intrinsics"
    [Intrinsics] (scaled, distortion-free), "scale" float (of the full-size camera), "seconds"
    float (render time when rendered)}.
    Views of a portrait capture are H > W; all views share one camera size (one capture).
    """
    from cloudstudio.segmentation.nerf_source import NerfDepthSource

    src = NerfDepthSource(project, max_views=n_views, scale=1.0)
    intr0 = src.scene.intrinsics[src.indices[0]]
    src.scale = min(1.0, float(np.sqrt(pixels / (intr0.width * intr0.height))))
    intrs = [src.intrinsics(i) for i in src.indices]
    path = project / f"renders-{step}-{len(src.indices)}v-{intrs[0].width}x{intrs[0].height}.npz"
    data = {"indices": np.asarray(src.indices), "c2w": src.c2w[src.indices], "intrinsics": intrs,
            "scale": src.scale}
    if path.is_file():
        with np.load(path) as z:
            data.update(rgb=z["rgb"], distance=z["distance"], accumulation=z["accumulation"],
                        seconds=float(z["seconds"]))
        log(f"rendered views: {path} (cached)")
        return data
    from cloudstudio.nerf.render_api import render_view

    t0 = time.perf_counter()
    outs = [render_view(src.model, intr, src.c2w[i]) for i, intr in zip(src.indices, intrs)]
    data.update(rgb=np.stack([(np.clip(o.rgb, 0, 1) * 255 + 0.5).astype(np.uint8) for o in outs]),
                distance=np.stack([o.depth for o in outs]).astype(np.float32),
                accumulation=np.stack([o.accumulation for o in outs]).astype(np.float32),
                seconds=time.perf_counter() - t0)
    np.savez_compressed(path, **{k: data[k] for k in ("rgb", "distance", "accumulation", "seconds")})
    log(f"rendered {len(outs)} views in {data['seconds']:.1f} s -> {path}")
    return data


class CachedViews:
    """A DepthSource over ``render_cached`` data: z-depth, 0 where the accumulated opacity is
    below ``min_accumulation`` (the field saw nothing there; same rule as NerfDepthSource).

    ``median_px`` (odd, 0 = off): the z-depth is replaced by its ``median_px`` x ``median_px``
    median. A briefly trained field's median depth is speckled on plain surfaces (a white wall,
    a blurry table top: single pixels metres off); the median keeps edges where a box filter
    would smear them, and the same filtered depth is fused and looked up, so the shown masks
    are the fused labels' own.
    """

    def __init__(self, data: dict, min_accumulation: float = 0.5, median_px: int = 5) -> None:
        if median_px and median_px % 2 == 0:
            raise ValueError(f"median_px must be odd or 0, got {median_px}")
        self.data, self.min_accumulation, self.median_px = data, float(min_accumulation), int(median_px)
        self.indices = [int(i) for i in data["indices"]]

    def view(self, i: int):
        """(rgb (H,W,3) uint8, z-depth (H,W) float32, Intrinsics, c2w (4,4)) of camera ``i``."""
        from cloudstudio.io.geometry import distance_to_z
        from cloudstudio.segmentation.nerf_source import median_depth

        k = self.indices.index(i)
        intr = self.data["intrinsics"][k]
        z = distance_to_z(self.data["distance"][k], intr)
        bad = ~np.isfinite(z) | (z <= 0) | (self.data["accumulation"][k] < self.min_accumulation)
        z[bad] = 0.0
        z = median_depth(z, bad, self.median_px)
        return self.data["rgb"][k], z, intr, self.data["c2w"][k]

    def views(self):
        for i in self.indices:
            yield self.view(i)


# ---------------------------------------------------------------- figures of one view
def _overlay(scene, view, seg: np.ndarray, projected: np.ndarray, main_id: int) -> np.ndarray:
    """(H, 4W, 3) uint8: rendered rgb | segment colours of the label field looked up at the view's
    depth | of the 3D labels projected into the view | main object (projected) highlighted."""
    rgb = view[0]
    pal = np.zeros((max(scene.segments, default=0) + 1, 3), np.uint8)
    for s in scene.segments.values():
        pal[s.id] = s.colour
    hl = rgb.copy()
    m = projected == main_id
    hl[m] = (0.4 * hl[m] + 0.6 * np.array([255, 40, 40])).astype(np.uint8)
    return np.hstack([rgb, pal[np.clip(seg, 0, len(pal) - 1)], pal[np.clip(projected, 0, len(pal) - 1)], hl])


def project_labels(scene, intr, c2w: np.ndarray, splat_voxels: float = 2.0) -> np.ndarray:
    """(H,W) int32 segment ids of the labelled 3D points splatted into a view, nearest first
    (a z-buffer over labelled points only; 0 = none): the 3D labels' own mask of the view,
    independent of that view's rendered depth. Each point covers a square of side
    ``splat_voxels`` voxels at its depth (one to seven pixels)."""
    keep = scene.field.segment > 0
    pts, ids = scene.field.points[keep], scene.field.segment[keep]
    cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]
    front = cam[:, 2] > 1e-9
    cam, ids = cam[front], ids[front]
    u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
    v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
    # a point nearer than a few voxels to the camera would cover the image: at most 7x7 pixels
    half = np.clip(np.floor(0.5 * splat_voxels * scene.field.voxel * intr.fx / cam[:, 2]), 0, 3).astype(int)
    out = np.zeros((intr.height, intr.width), np.int32)
    zbuf = np.full((intr.height, intr.width), np.inf)
    order = np.argsort(-cam[:, 2])  # farthest first: nearer points overwrite
    for k in range(int(half.max(initial=0)) + 1):
        sel = order[half[order] >= k] if k else order
        for dy in range(-k, k + 1):
            for dx in range(-k, k + 1):
                if k and max(abs(dx), abs(dy)) != k:
                    continue  # ring k only: inner offsets were written at smaller k
                x = np.floor(u[sel]).astype(int) + dx
                y = np.floor(v[sel]).astype(int) + dy
                ok = (x >= 0) & (x < intr.width) & (y >= 0) & (y < intr.height)
                x, y, z, i = x[ok], y[ok], cam[sel[ok], 2], ids[sel[ok]]
                nearer = z < zbuf[y, x]
                # with repeated pixels the last write wins; ``sel`` is farthest first, so it is the nearest
                zbuf[y[nearer], x[nearer]] = z[nearer]
                out[y[nearer], x[nearer]] = i[nearer]
    return out


def project_rect(points: np.ndarray, intr, c2w: np.ndarray) -> tuple[int, int, int, int] | None:
    """(x, y, w, h) pixel rectangle of world ``points`` (K,3) in front of the camera, clipped to
    the image; None when fewer than 10 of them project into it."""
    cam = (np.asarray(points, float) - c2w[:3, 3]) @ c2w[:3, :3]
    cam = cam[cam[:, 2] > 1e-9]
    u = intr.fx * cam[:, 0] / cam[:, 2] + intr.cx
    v = intr.fy * cam[:, 1] / cam[:, 2] + intr.cy
    inside = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    if inside.sum() < 10:
        return None
    x0, x1 = int(np.floor(u[inside].min())), int(np.ceil(u[inside].max()))
    y0, y1 = int(np.floor(v[inside].min())), int(np.ceil(v[inside].max()))
    return x0, y0, max(1, x1 - x0), max(1, y1 - y0)


def grabcut_foreground(rgb: np.ndarray, rect: tuple[int, int, int, int], margin: float = 0.1,
                       iterations: int = 5) -> np.ndarray | None:
    """(H,W) bool foreground of OpenCV GrabCut seeded with ``rect`` grown by ``margin`` of its
    size on every side; None when the grown rectangle covers the whole image (no background
    sample) or GrabCut fails."""
    import cv2

    h, w = rgb.shape[:2]
    x, y, rw, rh = rect
    mx, my = int(round(margin * rw)), int(round(margin * rh))
    x0, y0 = max(0, x - mx), max(0, y - my)
    x1, y1 = min(w, x + rw + mx), min(h, y + rh + my)
    if x0 == 0 and y0 == 0 and x1 == w and y1 == h:
        return None
    mask = np.zeros((h, w), np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(rgb[..., ::-1]), mask, (x0, y0, x1 - x0, y1 - y0), bgd, fgd,
                    iterations, cv2.GC_INIT_WITH_RECT)
    except cv2.error:
        return None
    return (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)


def view_figures(scene, view, seg: np.ndarray, projected: np.ndarray, main_id: int | None, depth_max: float) -> dict:
    """Measured figures of one view (see the module docstring): ``seg`` (H,W) the label field
    looked up at the view's depth, ``projected`` (H,W) the 3D labels projected (suffix
    ``_projected``); ``depth_max``: the fusion's depth limit (capture units): pixels the field
    puts farther are background, never labelled (``near_fraction``: the pixels within it)."""
    hit = (view[1] > 0) & (view[1] <= depth_max)
    ids = np.unique(seg[seg > 0])
    rec = {"main_area_fraction": float(np.mean(seg == main_id)) if main_id else 0.0,
           "main_area_fraction_projected": float(np.mean(projected == main_id)) if main_id else 0.0,
           "labelled_fraction": float(np.mean(seg > 0)), "labelled_fraction_projected": float(np.mean(projected > 0)),
           "near_fraction": float(np.mean(hit)),
           "labelled_of_near": float(np.mean(seg[hit] > 0)) if hit.any() else 0.0,
           "instances_seen": int(sum(scene.segments[int(i)].thing for i in ids if int(i) in scene.segments)),
           "grabcut_iou": None, "grabcut_coverage": None, "grabcut_iou_projected": None,
           "grabcut_coverage_projected": None}
    if main_id:
        rect = project_rect(scene.points(main_id), view[2], view[3])
        fg = grabcut_foreground(view[0], rect) if rect is not None else None
        if fg is not None and fg.any():
            for suffix, labels in (("", seg), ("_projected", projected)):
                main = labels == main_id
                rec["grabcut_iou" + suffix] = float((main & fg).sum() / (main | fg).sum())
                rec["grabcut_coverage" + suffix] = float((main & fg).sum() / fg.sum())
    return rec


def main_box(scene, main_id: int, radius: float) -> dict:
    """The main object's box in the support's frame (up = support normal): sizes (across,
    across, height) in capture units and in capture radii, and its point count."""
    from cloudstudio.segmentation.things import up_frame

    local = scene.points(main_id) @ up_frame(scene.up).T
    size = local.max(0) - local.min(0)
    # across the support: the extent along the two horizontal axes is frame-dependent, so give
    # the smallest box over rotations about up, sampled every 5 degrees
    best = None
    for a in np.radians(np.arange(0, 90, 5)):
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        xy = local[:, :2] @ r.T
        ext = xy.max(0) - xy.min(0)
        if best is None or ext.prod() < best.prod():
            best = ext
    size = np.array([*sorted(best, reverse=True), size[2]])
    return {"main_bbox_size": size.tolist(), "main_bbox_size_radii": (size / radius).tolist(),
            "main_points": int(len(local))}


def central_and_second(c2w: np.ndarray, indices: list[int]) -> tuple[int, int]:
    """The camera whose optical axis passes nearest the focus point, and the one half-way round
    the list of views from it."""
    from cloudstudio.segmentation.object_centric import focus_point

    focus = focus_point(c2w)
    axis = [np.linalg.norm(np.cross(m[:3, 2], focus - m[:3, 3])) for m in c2w]
    k = int(np.argmin(axis))
    return indices[k], indices[(k + len(indices) // 2) % len(indices)]


# ---------------------------------------------------------------- one capture
def run(name: str, work: Path, minutes: float, image_scale: float, n_views: int = N_VIEWS, log=print) -> dict:
    import cv2

    from cloudstudio.segmentation.object_centric import segment_object_centric

    project = prepare(name, work)
    train = _train(project, minutes, image_scale, log)
    data = render_cached(project, train["steps"], n_views, log=log)
    src = CachedViews(data)
    t0 = time.perf_counter()
    scene, stages = segment_object_centric(src, data["c2w"])
    seg_seconds = time.perf_counter() - t0
    scene.save(project)
    main = next((s for s in scene.segments.values() if s.name == "main_object"), None)
    central, second = central_and_second(data["c2w"], src.indices)
    rec = {"capture": name, "train": train, "seconds": data["seconds"] + seg_seconds,
           "render_seconds": data["seconds"], "segment_seconds": seg_seconds, "stages": stages,
           "views_used": len(src.indices), "render_size": [data["intrinsics"][0].width, data["intrinsics"][0].height],
           "render_scale": data["scale"],
           "segments": [{"id": s.id, "class": s.cls, "name": s.name} for s in scene.segments.values()],
           "instances": len(scene.things()), "views": {}, "central_view": central}
    out_dir = Path(__file__).resolve().parent / "results"
    for i in (central, second):
        view = src.view(i)
        seg = scene.field.segment_map(view[1], view[2], view[3])
        projected = project_labels(scene, view[2], view[3])
        png = out_dir / f"panoptic-real-{name}-view{i}.png"
        cv2.imwrite(str(png), _overlay(scene, view, seg, projected, main.id if main else -1)[..., ::-1])
        rec["views"][str(i)] = {"png": png.name, **view_figures(scene, view, seg, projected, main.id if main else None,
                                                                stages["depth_max"])}
    if main is not None:
        rec.update(main_box(scene, main.id, stages["radius"]))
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
              f"{v['main_area_fraction']:.1%} of the central view (GrabCut IoU {v['grabcut_iou']}), "
              f"bbox {rec.get('main_bbox_size_radii')} radii; {rec['seconds']:.1f} s after training "
              f"(PSNR {rec['train']['eval_psnr']})")
        path = Path(__file__).resolve().parent / "results" / f"panoptic-real-{name}.json"
        from cloudstudio.bench.machine_record import with_machine
        path.write_text(json.dumps(with_machine(rec), indent=2, default=float) + "\n")
        print(f"wrote {path}", file=sys.stderr)
    return 0
