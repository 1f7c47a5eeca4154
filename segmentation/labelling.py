"""The labelling stage as plain functions: what `cloudstudio segment`, the editor's labelling
process (segmentation.label_process) and the benches call.

- ``resolve_kind(kind, project)``: "room" or "object" ("auto": segmentation.capture_kind decides
  from the cameras and the SfM points);
- ``make_source(project, kind, ...)``: the depth source to fuse: depth rendered from the trained
  field (segmentation.nerf_source) at the views and scale measured for that kind, or a synthetic
  scene's ground-truth depth;
- ``segment_config(gt_depth, voxel, split)``: the pipeline settings for that source;
- ``run_segment(src, kind, cfg, proposer)``: the room pipeline (segmentation.pipeline) or the
  object-centred one (segmentation.object_centric).

Import-light (the CLI's parser reads the defaults below): heavy modules load inside the functions.
Thread affinity: the caller's thread.
"""

from __future__ import annotations

from pathlib import Path

KINDS = ("auto", "room", "object")
# --kind room: 12 views of about 320x240 pixels (a lamp's 3 cm pole is 2-3 pixels wide there,
# under one at 0.4 of that; `bench panoptic --source nerf` measures PQ against render size)
DEFAULT_VIEWS, ROOM_PIXELS = 12, 320 * 240
# --kind object: what `bench panoptic-real` measured on cup, beer and figurine (16 views of about
# 160x120 pixels, depth median-filtered 5x5)
OBJECT_VIEWS, OBJECT_PIXELS, OBJECT_MEDIAN_PX = 16, 160 * 120, 5


def resolve_kind(kind: str, project: Path):
    """-> (kind "room"|"object", reason or None): ``kind`` itself unless it is "auto"
    (segmentation.capture_kind decides from the cameras and the SfM points)."""
    if kind != "auto":
        return kind, None
    from cloudstudio.segmentation.capture_kind import decide_for_project

    d = decide_for_project(project)
    return d.kind, d.reason


def require_model(project: Path) -> None:
    """InputError (what to do) unless ``project`` holds a trained radiance field."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf import checkpoint as ckpt

    if not ckpt.has_checkpoint(project / "model"):
        hint = (" or pass --gt-depth to fuse its ground-truth depth" if (project / "gt.json").is_file() else "")
        raise InputError(f"'{project}' has no trained radiance field (no checkpoint in {project / 'model'}).",
                         f"Train it first (cloudstudio train {project} --preset cpu-fast){hint}.")


def make_source(project: Path, kind: str, gt_depth: bool = False, scale: float | None = None,
                max_views: int | None = None, device: str = "cpu", on_view=None, cancel=None):
    """The depth source `segment` (and the editor's Segment button) fuses for ``kind``."""
    if gt_depth:
        from cloudstudio.segmentation.fusion import SyntheticDepthSource

        return SyntheticDepthSource(project, "train", max_views=max_views)
    require_model(project)
    from cloudstudio.segmentation.nerf_source import NerfDepthSource

    if kind == "object":
        src = NerfDepthSource(project, scale=1.0, max_views=max_views or OBJECT_VIEWS, on_view=on_view,
                              device=device, median_px=OBJECT_MEDIAN_PX, cancel=cancel)
        src.scale = scale or default_scale(src, OBJECT_PIXELS)
        return src
    src = NerfDepthSource(project, scale=1.0, max_views=max_views or DEFAULT_VIEWS, on_view=on_view,
                          device=device, cancel=cancel)
    src.scale = scale or default_scale(src, ROOM_PIXELS)
    return src


def default_scale(src, pixels: int) -> float:
    """The render scale giving ``src``'s first view about ``pixels`` pixels (see scale_for)."""
    intr0 = src.scene.intrinsics[src.indices[0]]
    return scale_for(intr0.width, intr0.height, pixels)


def scale_for(width: int, height: int, pixels: int) -> float:
    """The factor that brings a width x height image to about ``pixels`` pixels, at most 1."""
    return min(1.0, (pixels / (width * height)) ** 0.5)


def segment_config(gt_depth: bool = False, voxel: float | None = None, split: bool = True):
    """The room pipeline's SegmentConfig: its defaults for ground-truth depth, else
    ``rendered_depth_config()``; ``voxel`` the TSDF voxel (None: from the extent), ``split``
    whether objects are split along 2D boundaries."""
    import dataclasses

    from cloudstudio.segmentation.fusion import FusionConfig
    from cloudstudio.segmentation.pipeline import SegmentConfig, rendered_depth_config

    base = SegmentConfig() if gt_depth else rendered_depth_config()
    return dataclasses.replace(base, fusion=FusionConfig(voxel=voxel),
                               split=dataclasses.replace(base.split, enabled=split))


def run_segment(src, kind: str, cfg=None, proposer=None):
    """-> (PanopticScene, times) of ``src`` by the room or the object-centred pipeline."""
    if kind == "object":
        from cloudstudio.segmentation.object_centric import segment_object_centric

        return segment_object_centric(src, src.c2w[src.indices])
    from cloudstudio.segmentation.pipeline import segment

    return segment(src, src.c2w[src.indices], cfg, proposer=proposer)
