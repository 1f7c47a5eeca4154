"""Export actions of the editor (GUI-free, so they are tested without a display).

- ``export_point_cloud(path, points, colors)``: binary PLY (io.ply) of the current proxy.
- ``export_mesh_job(tm, cameras, path, project)``: a job baking a mesh from the field
  (nerf.bake.bake_mesh) and writing it as `cloudstudio export` does (nerf.export.write_baked: a
  GLB stands upright, the file is read back and checked, an empty mesh is an error); the
  format follows the suffix (.obj, .ply, .glb).
- ``flythrough_job(tm, cameras, path, ...)``: a job rendering the field along the capture path
  (cameras in capture order, ``frames_per_camera`` frames between neighbours' poses:
  io.geometry.interpolate_poses, slerp rotations and linear centres) and
  writing an MP4 with OpenCV's mp4v codec, with progress per frame and Cancel;
  ``viewpoints_flythrough_job(tm, views, intr0, path, ...)`` the same through the saved
  viewpoints (editor.ui.viewpoints.interpolate_poses); both end in ``render_video_job``.
- ``save_png(path, rgb)``: a screenshot, written atomically.

Units and frames: capture coordinates, the io.cameras convention. Thread affinity: the jobs run
on a JobRunner worker; nothing here touches the GUI.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from cloudstudio.io.atomic import atomic_write_bytes
from cloudstudio.io.errors import InputError

MESH_SUFFIXES = (".obj", ".ply", ".glb")


def save_png(path: Path, rgb: np.ndarray) -> Path:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="PNG")
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, buf.getvalue())
    return path


def export_point_cloud(path: Path, points: np.ndarray, colors: np.ndarray) -> Path:
    from cloudstudio.io.ply import write_points_ply
    if points is None or len(points) == 0:
        raise InputError("There is no point cloud to export yet.",
                         "Open a project with cameras, or train until the preview appears.")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_points_ply(path, points, colors)
    return path


def export_mesh_job(tm, cameras: Sequence, path: Path, project: Path | None = None,
                    scale: float = 0.25) -> Callable:
    """Job baking the field's mesh from ``cameras`` at ``scale`` and writing it to ``path``
    through nerf.export.write_baked (the CLI's writer; ``project``'s up vector for a GLB)."""
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise InputError(f"'{path.name}' is not a mesh format cloudstudio writes.",
                         f"Use one of: {', '.join(MESH_SUFFIXES)}.")

    def job(ctx):
        from cloudstudio.nerf.bake import bake_mesh
        from cloudstudio.nerf.export import scene_up, write_baked
        mesh = bake_mesh(tm, list(cameras), scale=scale, cancel=ctx.cancel_token,
                         progress=lambda d, t: ctx.progress(d, t))
        if mesh is None:
            from cloudstudio.editor.jobs import Cancelled
            raise Cancelled()
        up = scene_up(project) if project is not None else None
        return write_baked(mesh, "mesh", path.suffix.lower()[1:], path, up=up)
    return job


def _video_intrinsics(intr0, width: int):
    """intr0 scaled to `width` px, height even (mp4v needs even sizes), keeping the aspect."""
    scale = width / intr0.width
    return intr0.without_distortion().scaled(scale, (2 * round(intr0.height * scale / 2)) / intr0.height)


def flythrough_job(tm, cameras: Sequence, path: Path, width: int = 320, every: int = 1,
                   frames_per_camera: int = 2, fps: float = 12.0) -> Callable:
    """Job writing an MP4 along cameras[::every] at `width` px (height keeps the aspect)."""
    cams = list(cameras)[::max(1, every)]
    if not cams:
        raise InputError("The project has no cameras to fly along.", "Open a project with cameras first.")
    from cloudstudio.io.geometry import interpolate_poses
    # linear centres between neighbours (the capture path itself), every camera bit for bit
    poses = list(interpolate_poses(np.stack([c for _, c in cams]), frames_per_camera, "linear"))
    return render_video_job(tm, _video_intrinsics(cams[0][0], width), poses, path, fps)


def viewpoints_flythrough_job(tm, views: Sequence, intr0, path: Path, width: int = 320,
                              frames_per_view: int = 12, fps: float = 12.0,
                              centres: str = "catmull-rom") -> Callable:
    """Job writing an MP4 through saved viewpoints (editor.ui.viewpoints: slerp rotations,
    Catmull-Rom centres); the image has intr0's aspect and the first view's field of view."""
    from cloudstudio.editor.ui.view_camera import intrinsics_from_fov
    from cloudstudio.editor.ui.viewpoints import interpolate_poses
    views = list(views)
    if len(views) < 2:
        raise InputError("There are fewer than two saved views to fly through.",
                         'Press "Save this view" at two places or more, or fly along the capture path.')
    size = _video_intrinsics(intr0, width)
    intr = intrinsics_from_fov(size.width, size.height, views[0].fov_y_deg)
    poses = list(interpolate_poses(np.stack([v.matrix() for v in views]), frames_per_view, centres))
    return render_video_job(tm, intr, poses, path, fps)


def render_video_job(tm, intr, poses: Sequence[np.ndarray], path: Path, fps: float = 12.0) -> Callable:
    """Job rendering the field at each c2w of `poses` with `intr` into an MP4 (atomic rename)."""

    def job(ctx):
        import cv2
        from cloudstudio.nerf.render_api import render_view
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.part.mp4")
        writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), fps, (intr.width, intr.height))
        if not writer.isOpened():
            raise InputError(f"OpenCV cannot write the video '{path}'.", "Choose another folder.")
        try:
            for i, c2w in enumerate(poses):
                ctx.progress(i, len(poses))
                view = render_view(tm, intr, c2w, cancel=ctx.cancel_token)
                if view is None:
                    ctx.check_cancelled()
                rgb = np.round(np.clip(view.rgb, 0, 1) * 255).astype(np.uint8)
                writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            ctx.progress(len(poses), len(poses))
        except BaseException:
            writer.release()
            tmp.unlink(missing_ok=True)
            raise
        writer.release()
        tmp.replace(path)  # the finished file appears at once (rename is atomic)
        return path
    return job
