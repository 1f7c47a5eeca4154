"""One labelled object of a trained project as a point cloud or a mesh: what `cloudstudio export
--object` (segmentation.export_cli) and `bench export --object` call. It lives in
segmentation/ because it needs the labels (segmentation.scene.PanopticScene, PROJECT/labels/);
the whole-scene export is nerf.export, whose rendering and writing (``render_export_views``,
``write_baked``) this module reuses.

One object (``export_object``), in capture coordinates like every export:
- views: the training cameras that see most of the object's labelled 3D points (projected into
  each camera), so no time goes on views where it is absent;
- point cloud: the scene bake (nerf.bake.cloud_from_views) keeping only back-projected points
  whose nearest label-field sample (within the field's radius) belongs to the object: the same
  3D lookup that gives PanopticScene.mask in every view, applied once to the merged points;
- mesh: TSDF fusion of the rendered depth masked to the object (PanopticScene's per-view mask of
  the rendered z-depth, i.e. ``field.segment_map``), cleaned and kept to its large components.
  Chosen over Poisson / ball pivoting on the object's points because it keeps only surface the
  cameras saw, with the scene mesh's colours and voxel size, and needs no normals; the price is
  an open underside where the object stands on the floor (no camera sees it), so the result is
  rarely watertight and says so. Measured on bench-room's chair (`cloudstudio bench export
  --project <segmented copy> --object 10 --views 10`, against its ground-truth mesh, the ~23.8 dB
  model): mesh Chamfer 2.3 cm, 94.7 % of the exported surface within 2 cm of the true chair,
  58.8 % of the chair's seen surface covered within 2 cm. A one-off probe of Poisson (depth 7-8,
  on the object's points, cropped to its box) gave 4.0 cm and 59 % / 60 %: it invents surface
  where no camera looked.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np


def load_labels(project: Path | str):
    """PanopticScene of PROJECT/labels, or InputError saying to run `cloudstudio segment`."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.scene import PanopticScene

    labels = Path(project) / "labels" / "segments.json"
    if not labels.is_file():
        raise InputError(f"'{project}' has no object labels ({labels} is missing).",
                         f"Run `cloudstudio segment {project}` first.")
    return PanopticScene.load(project)


def check_object(scene, obj_id: int) -> None:
    """InputError listing the valid ids with their names unless ``obj_id`` is a segment."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.scene import CLASS_NAMES

    if obj_id not in scene.segments:
        valid = ", ".join(f"{s.id} {s.name} ({CLASS_NAMES.get(s.cls, '?')})"
                          for s in sorted(scene.segments.values(), key=lambda s: s.id))
        raise InputError(f"There is no object {obj_id} in the labels.", f"Use one of: {valid}.")
    if len(scene.points(obj_id)) == 0:
        raise InputError(f"Object {obj_id} has no labelled surface points.",
                         "Run `cloudstudio segment` again or pick another object.")


def object_cameras(cameras: list, points: np.ndarray, n: int | None) -> list:
    """The ``n`` cameras (all when None) in whose image most of ``points`` (K, 3) project."""
    from cloudstudio.io.cameras import project

    pts = points[:: max(1, len(points) // 2000)]
    seen = []
    for intr, c2w in cameras:
        uv, z = project(pts, c2w, intr.without_distortion())
        inside = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
        seen.append(int(inside.sum()))
    order = [k for k in np.argsort(seen, kind="stable")[::-1] if seen[k] > 0]
    keep = sorted(order[:n] if n else order)
    return [cameras[k] for k in keep]


def object_masks(scene, obj_id: int, views) -> list[np.ndarray]:
    """Per view (H, W) bool: PanopticScene.mask of the object from the rendered z-depth."""
    from cloudstudio.nerf.bake import distance_to_z

    out = []
    for v in views:
        z = np.where(np.isfinite(v.distance), distance_to_z(v.distance, v.intr), 0)
        out.append(scene.mask(obj_id, z, v.intr, v.c2w))
    return out


def bake_object(project: Path | str, obj_id: int, what: str, settings, progress=None,
                cancel: threading.Event | None = None):
    """-> BakedCloud | BakedMesh of one labelled object (module docstring)."""
    from cloudstudio.nerf.bake import cloud_from_views, mesh_from_views
    from cloudstudio.nerf.export import (
        load_trained,
        project_cameras,
        render_export_views,
        require_model,
    )

    require_model(project)  # the cheap checks first: a user learns of every problem at once
    scene = load_labels(project)
    check_object(scene, obj_id)
    tm = load_trained(project, settings.device)
    cams = object_cameras(project_cameras(project, None), scene.points(obj_id), settings.views)
    voxel = settings.voxel or _object_voxel(scene, obj_id)
    views, _scale, voxel = render_export_views(tm, cams, settings, progress, cancel, voxel)
    stage = "fuse:Building the mesh" if what == "mesh" else "fuse:Cleaning the points"
    if progress is not None:
        progress(stage, 0, 1)
    if what == "mesh":
        baked = mesh_from_views(views, settings.min_accumulation, voxel, masks=object_masks(scene, obj_id, views))
    else:
        baked = cloud_from_views(views, settings.min_accumulation, voxel,
                                 keep=lambda p: scene.field.lookup(p) == obj_id)
    if progress is not None:
        progress(stage, 1, 1)
    return baked


def _object_voxel(scene, obj_id: int) -> float:
    """1/150 of the object's largest bbox side, at most the label field's voxel (a chair at
    0.9 m gets 6 mm; a 5 m wall gets the field's own voxel)."""
    lo, hi = scene.bbox(obj_id)
    return float(min(max(np.max(hi - lo) / 150, 1e-6), scene.field.voxel))


def export_object(project: Path | str, obj_id: int, what: str, fmt: str, out: Path | str | None = None,
                  settings=None, progress=None, cancel: threading.Event | None = None) -> Path:
    """Bake and write one object; -> the written file (default PROJECT/exports/object-<id>-<what>.<fmt>)."""
    from cloudstudio.io.export import check_export
    from cloudstudio.nerf.export import ExportSettings, default_out, write_baked

    check_export(what, fmt)
    settings = settings or ExportSettings()
    out = Path(out) if out is not None else default_out(project, what, fmt, f"object-{obj_id}")
    from cloudstudio.nerf.export import scene_up

    baked = bake_object(project, obj_id, what, settings, progress, cancel)
    return write_baked(baked, what, fmt, out, progress, up=scene_up(project))
