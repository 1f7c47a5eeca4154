"""A DepthSource that renders depth and colour from a trained radiance field.

``NerfDepthSource(project_or_model, views=..., scale=...)`` yields the same
``(rgb (H,W,3) uint8, depth (H,W) float32 z-depth, Intrinsics, c2w (4,4))`` views as
segmentation.fusion.SyntheticDepthSource, so fusion, stuff, things and the label field do not
know where depth came from.

Conversions (why each is there):
- nerf.render_api.render_view gives nerfacto's median depth as a DISTANCE ALONG THE RAY (unit
  direction) in capture units; TSDF fusion and the label field want z-depth along camera +z, so
  each pixel is multiplied by the cosine between its ray and the optical axis,
  z = t / sqrt(1 + x_n^2 + y_n^2) with x_n = (u + 0.5 - cx) / fx, y_n = (v + 0.5 - cy) / fy
  (pixel-centre, corner-origin convention of io.cameras; io.geometry.distance_to_z);
- pixels whose accumulated opacity is below ``min_accumulation`` saw (mostly) nothing: their depth
  is the sampler's guess, not a surface, so they become 0 (no hit); pixels beyond ``max_depth``
  (capture units; None = no limit) too, since a briefly trained field puts its floaters far away.

``views``: indices of the project's cameras (default: its training split); ``max_views`` keeps that
many, evenly spaced; ``scale`` resizes the rendered images (0.5 = half width and height: 4x fewer
rays, the speed knob). Rendered views are cached, so a second ``views()`` call (the pipeline fuses
once, the 2D-boundary split reads the colours again) costs nothing.

Thread affinity: renders on the caller's thread (see nerf.render_api); ``cancel`` (an Event) stops
between views; ``on_view(k, n)`` is called after each rendered view (progress reporting).
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.geometry import distance_to_z
from cloudstudio.segmentation.fusion import View


def median_depth(z: np.ndarray, bad: np.ndarray, px: int) -> np.ndarray:
    """z-depth (H,W) float32 replaced by its ``px`` x ``px`` median (odd; 0 or 1 = unchanged),
    0 again where ``bad`` (H,W) bool. A briefly trained field's depth is speckled on plain
    surfaces (single pixels metres off); a median keeps edges where a box filter would smear
    them. OpenCV's float median supports 3 and 5 only, so larger sizes use 5."""
    if px and px % 2 == 0:
        raise ValueError(f"median size must be odd or 0, got {px}")
    if px <= 1:
        return z
    import cv2

    out = cv2.medianBlur(np.ascontiguousarray(z, np.float32), min(int(px), 5))
    out[bad] = 0.0
    return out


class NerfDepthSource:
    """Depth and colour rendered from a trained model (see the module docstring).

    ``project_or_model``: a project folder (with model/ and sfm/scene.json, or a dataset folder
    with transforms.json) or a ``(TrainedModel, SceneData)`` pair already in memory.
    """

    rendered_depth = True  # segmentation.pipeline.segment picks rendered_depth_config() for it

    def __init__(self, project_or_model, views: Sequence[int] | None = None, scale: float = 1.0,
                 max_views: int | None = None, min_accumulation: float = 0.5, max_depth: float | None = None,
                 cancel: threading.Event | None = None, on_view: Callable[[int, int], None] | None = None,
                 device: str = "cpu", median_px: int = 0) -> None:
        if not 0 < scale <= 4:
            raise ValueError(f"scale must be in (0, 4], got {scale}")
        if median_px and median_px % 2 == 0:
            raise ValueError(f"median_px must be odd or 0, got {median_px}")
        self.median_px = int(median_px)
        self.model, self.scene = _load(project_or_model, device)
        if views is None:
            views = self.scene.train_indices or list(range(len(self.scene.c2w)))
        views = [int(i) for i in views]
        bad = [i for i in views if not 0 <= i < len(self.scene.c2w)]
        if bad:
            raise ValueError(f"view indices {bad} out of range 0..{len(self.scene.c2w) - 1}")
        if max_views is not None and 0 < max_views < len(views):
            keep = np.linspace(0, len(views) - 1, max_views).round().astype(int)
            views = [views[k] for k in keep]
        self.indices = views
        self.c2w = np.asarray(self.scene.c2w, np.float64)
        self.scale, self.min_accumulation, self.max_depth = float(scale), float(min_accumulation), max_depth
        self.cancel, self.on_view = cancel, on_view
        self._cache: dict[int, View] = {}

    def intrinsics(self, i: int) -> Intrinsics:
        """The (scaled, distortion-free) intrinsics view ``i`` is rendered with."""
        intr = self.scene.intrinsics[i].without_distortion()
        return intr if self.scale == 1.0 else intr.scaled(self.scale)

    def render(self, i: int, c2w: np.ndarray | None = None, intr: Intrinsics | None = None) -> View:
        """One view (camera ``i``, or any ``c2w``/``intr``): rgb uint8, z-depth (0 = no hit)."""
        from cloudstudio.nerf.render_api import render_view

        intr = intr or self.intrinsics(i)
        c2w = self.c2w[i] if c2w is None else np.asarray(c2w, np.float64)
        out = render_view(self.model, intr, c2w, cancel=self.cancel)
        if out is None:
            raise InterruptedError("rendering was cancelled")
        z = distance_to_z(out.depth, intr)
        bad = ~np.isfinite(z) | (out.accumulation < self.min_accumulation) | (z <= 0)
        if self.max_depth is not None:
            bad |= z > self.max_depth
        z[bad] = 0.0
        z = median_depth(z, bad, self.median_px)
        rgb = (np.clip(out.rgb, 0, 1) * 255 + 0.5).astype(np.uint8)
        return rgb, z, intr, c2w

    def views(self) -> Iterator[View]:
        for k, i in enumerate(self.indices):
            if i not in self._cache:
                self._cache[i] = self.render(i)
                if self.on_view is not None:
                    self.on_view(k + 1, len(self.indices))
            yield self._cache[i]


def _load(project_or_model, device: str):
    """-> (TrainedModel, SceneData) of a project folder, or the pair passed in."""
    if isinstance(project_or_model, tuple):
        return project_or_model
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.nerf.render_api import TrainedModel

    root = Path(project_or_model)
    model_dir = root / "model"
    if not ckpt.has_checkpoint(model_dir):
        raise InputError(f"'{root}' has no trained model ({model_dir} holds no checkpoint).",
                         f"Train it first: cloudstudio train {root} --preset cpu-fast --minutes 5")
    return TrainedModel.load(model_dir, device=device), load_project_scene(root)
