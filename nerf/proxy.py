"""The editor's live proxy: a display point cloud baked quickly from a radiance field snapshot.

``bake_proxy(tm, cameras)`` renders the cameras at 1/8 resolution in small ray chunks and merges
the back-projected pixels with ``voxel_average`` (the mean point and colour of every voxel holding
at least ``min_count`` points; lone floaters go). Unlike nerf.bake's export cloud there is no
statistical outlier removal and no normals (the proxy is drawn unlit), and the merge is numpy,
not Open3D: Open3D's Python bindings hold the GIL for the whole call, which stalled the editor's
main loop 100-150 ms per bake (py-spy --gil). ``voxel_average_reference`` is the plain-Python
reference the tests compare against.

Units and frames: capture coordinates (nerf.bake's convention). Outputs: nerf.bake.BakedCloud
(points (N, 3) float32, colors (N, 3) uint8, normals None). Thread affinity: the caller's thread
(the training process, nerf.train_process, or an editor worker); ``cancel`` is checked between views.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from cloudstudio.io.geometry import default_voxel
from cloudstudio.nerf.bake import (
    BakeConfig,
    BakedCloud,
    Camera,
    Progress,
    RGBDView,
    render_rgbd,
    views_points,
)


def voxel_average(points: np.ndarray, colors: np.ndarray, voxel: float, min_count: int = 1
                  ) -> tuple[np.ndarray, np.ndarray]:
    """One point per occupied voxel of side ``voxel`` (grid anchored at the origin): the mean of
    its points and colours, for voxels holding at least ``min_count`` points (a cheap density
    filter: lone floaters go). points (N, 3) float, colors (N, 3) uint8 -> (M, 3) float32, uint8.

    Written in numpy rather than Open3D's voxel_down_sample because Open3D's Python bindings hold
    the GIL for the whole call: the editor's live proxy ran it on a worker thread and the window's
    main loop stalled 100-150 ms per bake (py-spy --gil). Here each numpy pass is a few ms. The
    reference is ``voxel_average_reference``; tests compare the two."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    colors = np.asarray(colors).reshape(-1, 3)
    if len(points) == 0:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    key = np.floor(points / voxel).astype(np.int64)
    key -= key.min(axis=0)
    dims = key.max(axis=0) + 1
    lin = (key[:, 0] * dims[1] + key[:, 1]) * dims[2] + key[:, 2]
    _, inverse, counts = np.unique(lin, return_inverse=True, return_counts=True)
    keep = counts >= min_count
    out_p = np.stack([np.bincount(inverse, points[:, a], len(counts)) for a in range(3)], 1) / counts[:, None]
    out_c = np.stack([np.bincount(inverse, colors[:, a].astype(np.float64), len(counts)) for a in range(3)],
                     1) / counts[:, None]
    return (out_p[keep].astype(np.float32),
            np.clip(out_c[keep] + 0.5, 0, 255).astype(np.uint8))


def voxel_average_reference(points: np.ndarray, colors: np.ndarray, voxel: float, min_count: int = 1
                            ) -> tuple[np.ndarray, np.ndarray]:
    """Plain-Python reference of ``voxel_average`` (a dict of voxels; rows sorted by voxel key)."""
    cells: dict[tuple, list] = {}
    for p, c in zip(np.asarray(points, np.float64), np.asarray(colors, np.float64)):
        cells.setdefault(tuple(np.floor(p / voxel).astype(np.int64)), []).append((p, c))
    pts, cols = [], []
    for k in sorted(cells):
        if len(cells[k]) >= min_count:
            pts.append(np.mean([pc[0] for pc in cells[k]], 0))
            cols.append(np.mean([pc[1] for pc in cells[k]], 0))
    if not pts:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
    return np.asarray(pts, np.float32), np.clip(np.asarray(cols) + 0.5, 0, 255).astype(np.uint8)


def quick_cloud_from_views(views: Sequence[RGBDView], min_accumulation: float = 0.9,
                           voxel: float | None = None, min_count: int = 2,
                           config: BakeConfig = BakeConfig()) -> BakedCloud:
    """A display cloud: back-project, then ``voxel_average`` (no statistical outlier removal, no
    normals): what the editor's live proxy needs, without a GIL-holding Open3D call."""
    pts, cols = views_points(views, min_accumulation, config.depth_edge)
    voxel = voxel or default_voxel(pts, config.voxel_fraction)
    points, colors = voxel_average(pts, cols, voxel, min_count)
    return BakedCloud(points, colors, None, voxel)


PROXY_CHUNK_RAYS = 2048  # small chunks: a render of a big chunk ran long between GIL releases


def bake_proxy(tm, cameras: Sequence[Camera], scale: float = 0.125, cancel: threading.Event | None = None,
               progress: Progress | None = None, min_accumulation: float = 0.9,
               min_count: int = 2) -> BakedCloud | None:
    """The editor's live proxy from a model snapshot: ``quick_cloud_from_views`` of the views
    rendered at ``scale`` in small chunks, no normals (the proxy is drawn unlit). During training
    the training process bakes it (nerf.train_process), so none of this runs beside the GUI's
    main loop; the editor bakes it itself only for a model it opens. None if cancelled."""
    views = render_rgbd(tm, cameras, scale, cancel, progress, chunk=PROXY_CHUNK_RAYS)
    if views is None:
        return None
    return quick_cloud_from_views(views, min_accumulation, min_count=min_count)


def proxy_cameras(cameras: Sequence[Camera], n: int) -> list[Camera]:
    """Up to ``n`` cameras spread evenly over the capture order (the proxy's views)."""
    cams = list(cameras)
    return cams[:: max(1, len(cams) // max(1, n))][:n]


PROXY_NAME = "proxy.npz"  # PROJECT/model/proxy.npz: the proxy of the latest model, with its step


def save_proxy(project: Path, tm, cameras: Sequence[Camera], step: int) -> tuple[Path, int]:
    """Bake the proxy of ``tm`` over ``cameras`` and write PROJECT/model/proxy.npz atomically
    (``points`` (N, 3) float32, ``colors`` (N, 3) uint8, ``step``): the editor shows it on opening
    the project instead of baking. Returns (path, number of points)."""
    import io

    from cloudstudio.io.atomic import atomic_write_bytes
    cloud = bake_proxy(tm, cameras)
    buf = io.BytesIO()
    np.savez(buf, points=cloud.points, colors=cloud.colors, step=np.int64(step))
    path = Path(project) / "model" / PROXY_NAME
    atomic_write_bytes(path, buf.getvalue())
    return path, len(cloud.points)


def save_trainer_proxy(project: Path, trainer, n_views: int = 12) -> tuple[Path, int]:
    """``save_proxy`` of a trainer's current model over ``n_views`` of the project's cameras."""
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.nerf.render_api import TrainedModel
    scene = load_project_scene(project)
    cams = proxy_cameras(list(zip(scene.intrinsics, scene.c2w)), n_views)
    return save_proxy(project, TrainedModel.from_trainer(trainer), cams, trainer.step_count)


def try_save_trainer_proxy(project: Path, trainer, n_views: int = 12) -> str | None:
    """``save_trainer_proxy`` after a training run; None on success, else why it failed (only
    the editor's start-up bake depends on the file, so callers report this, never raise)."""
    try:
        save_trainer_proxy(project, trainer, n_views)
    except Exception as exc:  # noqa: BLE001 - see the docstring
        return str(exc)
    return None
