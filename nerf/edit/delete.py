"""Delete one object from a trained field: targets (nerf.edit.targets) + masked re-optimisation
(nerf.edit.reoptimise), on the training views of the RayDataset the field was trained on.

``delete_from_field(tm, data, region, cfg)`` changes ``tm.model`` in place and returns a
``DeleteReport`` (changed pixels, how their depth and colour were found, timings). The caller
(editor.object_edits for a project, the bench, the tests) owns the model states before and after.

Frames: ``region`` is in capture coordinates like the labels; ``data`` and the model in the model
frame (``data.to_model``); this module converts between them. Thread affinity: the caller's.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from cloudstudio.nerf.edit.reoptimise import ChangedPixels, ReoptConfig, ReoptProgress, ReoptResult, reoptimise
from cloudstudio.nerf.edit.targets import (COLOUR_INPAINTED, COLOUR_REPROJECTED, DEPTH_PLANE, DEPTH_SURFACE,
                                           DeleteRegion, ViewTargets, delete_targets)


@dataclass
class DeleteReport:
    views: int  # training views the deletion changed
    changed_pixels: int
    depth_from_surface: int  # changed pixels whose depth other views' fused surface gave
    depth_from_planes: int
    colour_reprojected: int
    colour_inpainted: int
    targets_seconds: float
    reopt: ReoptResult

    def to_dict(self) -> dict:
        return {"views": self.views, "changed_pixels": self.changed_pixels,
                "depth_from_surface": self.depth_from_surface, "depth_from_planes": self.depth_from_planes,
                "colour_reprojected": self.colour_reprojected, "colour_inpainted": self.colour_inpainted,
                "targets_seconds": round(self.targets_seconds, 2), "reopt_steps": self.reopt.steps,
                "reopt_seconds": round(self.reopt.seconds, 2), "reopt_stop": self.reopt.reason}


def capture_cameras(data) -> list[tuple]:
    """[(Intrinsics, capture-frame c2w (4, 4))] of a RayDataset's views (its model-frame poses
    taken back through ``to_capture``; rotations stay orthonormal)."""
    A, b = data.to_capture[:3, :3], data.to_capture[:3, 3]
    s = data.scale
    out = []
    for intr, c2w in zip(data.intrinsics, data.c2w):
        T = np.eye(4)
        T[:3, :3] = (A * s) @ c2w[:3, :3]
        T[:3, 3] = A @ c2w[:3, 3] + b
        out.append((intr, T))
    return out


def field_depth(model, data) -> Callable[[int, np.ndarray, np.ndarray], np.ndarray]:
    """``depth_of(view, rows, cols) -> (K,)`` the field's median ray distance (capture units) at
    those pixels of a training view (eval mode, average appearance, as render_view)."""
    from cloudstudio.nerf.model import render_in_chunks

    def depth_of(k: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        flat = int(data.offsets[k]) + torch.from_numpy(rows * data.intrinsics[k].width + cols).long()
        batch = data.rays_of_pixels(flat)
        dev = next(model.parameters()).device
        rays = model.make_rays(batch.origins.to(dev), batch.directions.to(dev), None)
        out = render_in_chunks(model, rays)
        return (out.depth / data.scale).float().cpu().numpy()

    return depth_of


def changed_pixels(targets: list[ViewTargets], data) -> ChangedPixels:
    """The masked pixels of ``targets`` as global pixel indices with model-unit depth targets."""
    flats, rgbs, depths = [], [], []
    for t in targets:
        rows, cols = np.nonzero(t.mask)
        flats.append(int(data.offsets[t.view]) + rows * data.intrinsics[t.view].width + cols)
        rgbs.append(t.rgb[rows, cols])
        depths.append(t.depth[rows, cols] * data.scale)
    if not flats:
        return ChangedPixels(torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3), torch.zeros(0))
    return ChangedPixels(torch.from_numpy(np.concatenate(flats)).long(),
                         torch.from_numpy(np.concatenate(rgbs).astype(np.float32)),
                         torch.from_numpy(np.concatenate(depths).astype(np.float32)))


def empty_points(region: DeleteRegion, data, n: int = 200_000, seed: int = 0) -> torch.Tensor:
    """(Q, 3) float32 model-frame points uniformly inside the object's box grown by one voxel,
    less those within 1.5 voxels of a plane (the floor under it stays)."""
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(region.box[0]) - region.voxel, np.asarray(region.box[1]) + region.voxel
    pts = lo + rng.random((n, 3)) * (hi - lo)
    for pl in region.planes:
        pts = pts[np.abs(pl.distance(pts)) > 1.5 * region.voxel]
    model_pts = pts @ data.to_model[:3, :3].T + data.to_model[:3, 3]
    return torch.from_numpy(model_pts.astype(np.float32))


def delete_from_field(model, data, region: DeleteRegion, cfg: ReoptConfig = ReoptConfig(),
                      start_step: int = 0, progress: Callable[[str, float, float], None] | None = None,
                      cancel: threading.Event | None = None, optimizers=None
                      ) -> tuple[DeleteReport, list[ViewTargets]]:
    """Targets, then the re-optimisation of ``model`` (in place; ``optimizers``: the training's,
    nerf.edit.reoptimise.warm_optimizers). ``progress(stage, done, total)`` with stage "targets"
    (views) and "reoptimise" (steps)."""
    t0 = time.perf_counter()
    cams = capture_cameras(data)
    images = [data.image(k) for k in range(len(data))]
    tell = None if progress is None else (lambda d, t: progress("targets", d, t))
    targets = delete_targets(region, cams, images, field_depth(model, data), progress=tell)
    t_targets = time.perf_counter() - t0
    changed = changed_pixels(targets, data)
    on_step = None if progress is None else (lambda p: progress("reoptimise", p.step, p.max_steps))
    result = reoptimise(model, data, changed, empty_points(region, data, seed=cfg.seed), cfg, on_step, cancel,
                        start_step, optimizers)
    count = lambda attr, code: int(sum(((getattr(t, attr) == code) & t.mask).sum() for t in targets))  # noqa: E731
    report = DeleteReport(len(targets), len(changed), count("depth_source", DEPTH_SURFACE),
                          count("depth_source", DEPTH_PLANE), count("colour_source", COLOUR_REPROJECTED),
                          count("colour_source", COLOUR_INPAINTED), t_targets, result)
    return report, targets


__all__ = ["DeleteReport", "ReoptProgress", "capture_cameras", "changed_pixels", "delete_from_field",
           "empty_points", "field_depth"]
