"""Export a trained project's whole scene: a point cloud (PLY) or a mesh (OBJ / PLY / GLB).

``export_scene(project, what, fmt)`` loads PROJECT/model (TrainedModel.load), takes the project's
training cameras (nerf.data.load_project_scene; ``views`` evenly spaced ones when given), renders
them at the resolution the voxel needs (``export_scale``: rendering is nearly all of an export's
time on a CPU), bakes (nerf.bake) and writes (io.export) to PROJECT/exports/scene-<what>.<fmt> unless ``out`` says
otherwise. Capture coordinates throughout (the frame of the project's cameras).

``progress(stage, done, total)``: stage is "render:Rendering views" while views render (done =
views so far), then "fuse:Building the mesh" / "fuse:Cleaning the points" and
"write:Writing <file>" with (0, 1) -> (1, 1); the text after ":" is a label for a progress bar
(io.progress_bars.StageBars shows it). Thread affinity: the caller's thread; when ``cancel`` (threading.Event)
is set the export stops after the current view and raises ``ExportCancelled``; nothing is written.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cloudstudio.io.errors import InputError

StageProgress = Callable[[str, int, int], None]


class ExportCancelled(Exception):
    """The export was cancelled (cancel Event set); nothing was written."""


# with scale None a pixel at the median distance covers this many voxels: each surface patch is
# seen by several of the views, whose samples together fill every voxel (bench export measures it)
FOOTPRINT_VOXELS = 2.0


@dataclass(frozen=True)
class ExportSettings:
    """views: None = every training view; scale: render resolution factor, None = what the voxel
    needs (``export_scale``); voxel: None = from the scene extent (nerf.bake.BakeConfig);
    device: auto | cpu | cuda."""

    views: int | None = 40
    scale: float | None = None
    voxel: float | None = None
    min_accumulation: float = 0.9
    device: str = "auto"
    footprint_voxels: float = FOOTPRINT_VOXELS  # with scale None: a pixel covers this many voxels


# the render scale the voxel needs (export_scale): a coarse probe of a few views first
PROBE_SCALE = 1 / 8
PROBE_VIEWS = 5
MIN_SCALE, MAX_SCALE = 1 / 8, 0.5  # 0.5 was the fixed default before: never finer than that


def export_scale(tm, cams: Sequence[tuple], voxel: float | None, min_accumulation: float = 0.9,
                 cancel: threading.Event | None = None, footprint_voxels: float = FOOTPRINT_VOXELS
                 ) -> tuple[float, float]:
    """-> (render scale, voxel): the coarsest resolution at which a pixel's footprint at the
    scene's median distance is ``footprint_voxels`` voxels (TSDF fusion and the voxel-averaged
    point cloud keep nothing finer than a voxel, and several views see each patch, so finer
    pixels only cost time). The median distance, and the voxel when not given
    (nerf.bake.views_voxel), come from a probe render of PROBE_VIEWS views at PROBE_SCALE.
    Footprint of a pixel at distance t, rendered at scale s of focal length f (pixels):
    t / (f s), so s = t_median / (f voxel footprint_voxels), clipped to [MIN_SCALE, MAX_SCALE]."""
    from cloudstudio.nerf.bake import render_rgbd, views_voxel

    probe_cams = [cams[k] for k in np.linspace(0, len(cams) - 1, min(PROBE_VIEWS, len(cams))).round().astype(int)]
    probe = render_rgbd(tm, probe_cams, PROBE_SCALE, cancel)
    if probe is None:
        raise ExportCancelled()
    if voxel is None:
        voxel = views_voxel(probe, min_accumulation)
    dist = np.concatenate([v.distance[(v.accumulation >= min_accumulation) & np.isfinite(v.distance)] for v in probe])
    if len(dist) == 0:
        return MAX_SCALE, voxel
    focal = float(np.median([min(intr.fx, intr.fy) for intr, _ in cams]))
    scale = float(np.median(dist)) / (focal * voxel * footprint_voxels)
    return float(np.clip(scale, MIN_SCALE, MAX_SCALE)), voxel


def render_export_views(tm, cams: Sequence[tuple], settings: ExportSettings, progress: StageProgress | None = None,
                        cancel: threading.Event | None = None, voxel: float | None = None):
    """-> (RGB-D views, scale, voxel or None) of ``cams`` at ``settings.scale`` (None: ``export_scale``)."""
    from cloudstudio.nerf.bake import render_rgbd

    voxel = voxel if voxel is not None else settings.voxel
    scale = settings.scale
    if scale is None:
        scale, voxel = export_scale(tm, cams, voxel, settings.min_accumulation, cancel, settings.footprint_voxels)
    rgbd = render_rgbd(tm, cams, scale, cancel, _render_progress(progress))
    if rgbd is None or (cancel is not None and cancel.is_set()):
        raise ExportCancelled()
    return rgbd, scale, voxel


def require_model(project: Path | str) -> Path:
    """PROJECT/model when it holds a checkpoint (cheap: no loading), else InputError."""
    from cloudstudio.nerf import checkpoint as ckpt

    model_dir = Path(project) / "model"
    if not ckpt.has_checkpoint(model_dir):
        raise InputError(f"'{project}' has no trained model ({model_dir / ckpt.CHECKPOINT_NAME} is missing).",
                         f"Run `cloudstudio train {project}` first.")
    return model_dir


def load_trained(project: Path | str, device: str = "auto"):
    """TrainedModel of the model PROJECT shows now (the newest applied edit's checkpoint,
    nerf.edit.active, else PROJECT/model), or InputError naming the missing checkpoint."""
    from cloudstudio.nerf.edit.active import active_checkpoint
    from cloudstudio.nerf.render_api import TrainedModel

    model_dir = require_model(project)
    edited = active_checkpoint(project)
    return TrainedModel.load(model_dir, device) if edited is None else TrainedModel.load_file(edited, device)


def project_cameras(project: Path | str, views: int | None = None) -> list[tuple]:
    """(Intrinsics, c2w) of the project's training cameras; ``views`` evenly spaced ones."""
    from cloudstudio.nerf.data import load_project_scene

    scene = load_project_scene(project)
    idx = list(scene.train_indices) or list(range(len(scene.c2w)))
    if views is not None and 0 < views < len(idx):
        idx = [idx[k] for k in np.linspace(0, len(idx) - 1, views).round().astype(int)]
    return [(scene.intrinsics[i], scene.c2w[i]) for i in idx]


def default_out(project: Path | str, what: str, fmt: str, name: str = "scene") -> Path:
    return Path(project) / "exports" / f"{name}-{what}.{fmt}"


def _render_progress(progress: StageProgress | None) -> Callable[[int, int], None] | None:
    if progress is None:
        return None
    return lambda done, total: progress("render:Rendering views", done, total)


def bake_scene(project: Path | str, what: str, settings: ExportSettings = ExportSettings(),
               progress: StageProgress | None = None, cancel: threading.Event | None = None):
    """-> (BakedCloud | BakedMesh, cameras) of the project's whole scene (no file written)."""
    baked, cams = bake_scene_all(project, (what,), settings, progress, cancel)
    return baked[what], cams


def bake_scene_all(project: Path | str, whats: Sequence[str], settings: ExportSettings = ExportSettings(),
                   progress: StageProgress | None = None, cancel: threading.Event | None = None):
    """-> ({what: BakedCloud | BakedMesh}, cameras): the views are rendered once for all ``whats``
    (rendering is nearly all of an export's time on a CPU)."""
    from cloudstudio.nerf.bake import cloud_from_views, mesh_from_views

    s = settings
    tm = load_trained(project, s.device)
    cams = project_cameras(project, s.views)
    rgbd, _scale, voxel = render_export_views(tm, cams, s, progress, cancel)
    out = {}
    for what in whats:
        stage = "fuse:Building the mesh" if what == "mesh" else "fuse:Cleaning the points"
        if progress is not None:
            progress(stage, 0, 1)
        if what == "mesh":
            out[what] = mesh_from_views(rgbd, s.min_accumulation, voxel, cancel=cancel)
            if out[what] is None:
                raise ExportCancelled()
        else:
            out[what] = cloud_from_views(rgbd, s.min_accumulation, voxel)
        if progress is not None:
            progress(stage, 1, 1)
    return out, cams


def write_baked(baked, what: str, fmt: str, out: Path, progress: StageProgress | None = None,
                up: np.ndarray | None = None) -> Path:
    """Write a BakedCloud / BakedMesh to ``out`` in ``fmt``; -> out. ``up`` (the scene's up vector)
    makes a GLB stand upright in glTF viewers (io.export.mesh_bytes)."""
    from cloudstudio.io.export import write_mesh, write_point_cloud

    if progress is not None:
        progress(f"write:Writing {out.name}", 0, 1)
    if what == "mesh":
        if len(baked.faces) == 0:
            raise InputError("The mesh came out empty: the model saw no opaque surface from these views.",
                             "Train the model longer, or export with more --views.")
        write_mesh(out, baked.vertices, baked.faces, baked.vertex_colors, fmt, up)
    else:
        if len(baked.points) == 0:
            raise InputError("The point cloud came out empty: no pixel was opaque enough.",
                             "Train the model longer, or export with more --views.")
        write_point_cloud(out, baked.points, baked.colors, baked.normals)
    if progress is not None:
        progress(f"write:Writing {out.name}", 1, 1)
    return out


def export_scene(project: Path | str, what: str, fmt: str, out: Path | None = None,
                 settings: ExportSettings = ExportSettings(), progress: StageProgress | None = None,
                 cancel: threading.Event | None = None) -> Path:
    """Bake and write the whole scene; -> the written file (module docstring)."""
    from cloudstudio.io.export import check_export

    check_export(what, fmt)
    out = Path(out) if out is not None else default_out(project, what, fmt)
    baked, _ = bake_scene(project, what, settings=settings, progress=progress, cancel=cancel)
    return write_baked(baked, what, fmt, out, progress, up=scene_up(project))


def export_scenes(project: Path | str, targets: Sequence[tuple[str, str]], settings: ExportSettings = ExportSettings(),
                  progress: StageProgress | None = None, cancel: threading.Event | None = None) -> list[Path]:
    """Several exports [(what, fmt), ...] from one set of rendered views; -> the written files
    (each at its default place PROJECT/exports/scene-<what>.<fmt>)."""
    from cloudstudio.io.export import check_export

    for what, fmt in targets:
        check_export(what, fmt)
    baked, _ = bake_scene_all(project, sorted({w for w, _ in targets}), settings, progress, cancel)
    up = scene_up(project)
    return [write_baked(baked[w], w, f, default_out(project, w, f), progress, up=up) for w, f in targets]


def scene_up(project: Path | str) -> np.ndarray | None:
    """The project's up vector (3,) in capture coordinates, None when it has no cameras file."""
    from cloudstudio.nerf.data import load_project_scene

    root = Path(project)
    if not ((root / "sfm" / "scene.json").is_file() or (root / "transforms.json").is_file()):
        return None
    return np.asarray(load_project_scene(root).up, np.float64)
