"""Bake a trained radiance field into a coloured point cloud or a triangle mesh.

Everything here is in CAPTURE coordinates (the frame of the project's cameras, capture units:
metres for the synthetic rooms) and the cloudstudio.io.cameras convention (c2w (4, 4) float64,
OpenCV axes, pixel-corner origin).

Pipeline: render RGB + depth + accumulation of the given views at ``scale`` of their resolution
(nerf.render_api.render_view; its depth is nerfacto's median DISTANCE ALONG THE RAY); keep pixels
whose accumulation reaches ``min_accumulation`` (the field is opaque there) and whose depth is not
on a depth edge (an edge pixel's median depth can land between foreground and background: a
"flying pixel"; ``valid_pixels``); then
- point cloud: back-project along each pixel-centre ray (x = o + t d), merge, voxel-downsample
  (Open3D averages the points and colours in a voxel), drop statistical outliers (Open3D), estimate
  normals and turn them towards the nearest camera (right for rooms filmed from inside);
- mesh: convert ray distance to z-depth (z = t cos(angle to the optical axis)), fuse by TSDF
  (Open3D ScalableTSDFVolume: sparse blocks, so a room costs only its surface), extract the
  marching-cubes surface with vertex colours, keep the big connected components, drop degenerate
  and duplicated faces, and hand it to manifold3d: where the surface is closed (a fully seen room
  or object) ``BakedMesh.watertight`` is True and the mesh is manifold3d's; otherwise it stays the
  cleaned open surface and says so.

The voxel size defaults to a fraction of the robust extent of the back-projected points, so it
follows the capture's units. Outputs: ``BakedCloud`` points (N, 3) float32, colors (N, 3) uint8,
normals (N, 3) float32 unit or None; ``BakedMesh`` vertices (V, 3) float64, faces (F, 3) int64,
vertex_colors (V, 3) float32 in [0, 1].

Thread affinity: runs on the caller's thread (a worker for the GUI, never the UI thread);
``cancel`` (threading.Event) is checked between views and stages, and a cancelled bake returns
None. ``progress(done, total)`` counts rendered views.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.geometry import (  # noqa: F401 (distance_to_z: imported from here by others)
    backproject_distance,
    default_voxel,
    distance_to_z,
    face_cameras,
)

# Idle OpenMP workers must sleep: spinning made Open3D's TSDF integration ~130x slower on the
# shared 2-core machine (measured in segmentation/fusion.py). Read once, when libgomp loads.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

Camera = tuple[Intrinsics, np.ndarray]
Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class BakeConfig:
    """Defaults of every bake (in one place). Fractions are of the robust scene extent."""

    voxel_fraction: float = 1 / 400  # 5.9 m room -> 1.5 cm
    depth_edge: float = 0.1  # inverse-depth second difference that marks a depth edge (valid_pixels)
    outlier_neighbours: int = 20
    outlier_std_ratio: float = 2.0
    normals: bool = True
    trunc_voxels: float = 4.0  # TSDF truncation in voxels
    min_component_fraction: float = 0.02  # mesh parts with fewer triangles than this share go


@dataclass
class RGBDView:
    """rgb (H, W, 3) uint8; distance (H, W) float32 along the ray, capture units; accumulation
    (H, W) float32; intr distortion-free; c2w (4, 4) capture frame."""

    rgb: np.ndarray
    distance: np.ndarray
    accumulation: np.ndarray
    intr: Intrinsics
    c2w: np.ndarray


@dataclass
class BakedCloud:
    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray | None
    voxel: float

    def __len__(self) -> int:
        return len(self.points)


@dataclass
class BakedMesh:
    vertices: np.ndarray
    faces: np.ndarray
    vertex_colors: np.ndarray
    watertight: bool
    voxel: float


# ------------------------------------------------------------------------------ geometry core
# (the camera geometry itself - ray distance <-> z, back-projection - is io.geometry's)
def valid_pixels(view: RGBDView, min_accumulation: float, depth_edge: float) -> np.ndarray:
    """(H, W) bool: opaque (accumulation >= min) and not on a depth edge.

    Edge test: a plane's inverse z-depth is linear in the pixel coordinates, so its second
    difference along rows and columns is 0 however grazing the view; at a depth step (or a
    flying pixel) it is of the order of the step. A pixel goes when |1/z_l + 1/z_r - 2/z| exceeds
    ``depth_edge`` * 1/z along either axis. Borders extrapolate linearly (never an edge); a
    pixel beside one with no depth at all counts as an edge."""
    t = view.distance
    ok = np.isfinite(t) & (t > 0) & (view.accumulation >= min_accumulation)
    if depth_edge > 0:
        has = np.isfinite(t) & (t > 0)  # a translucent pixel's depth still tells a step from a plane
        z = distance_to_z(np.where(has, t, 0), view.intr).astype(np.float64)
        inv = np.where(z > 0, 1.0 / np.maximum(z, 1e-12), 0.0)
        p = np.pad(inv, 1, mode="reflect", reflect_type="odd")  # linear extrapolation
        h, w = inv.shape
        second = np.maximum(np.abs(p[1:h + 1, :w] + p[1:h + 1, 2:] - 2 * inv),
                            np.abs(p[:h, 1:w + 1] + p[2:, 1:w + 1] - 2 * inv))
        ok &= second <= depth_edge * inv
    return ok


def render_rgbd(tm, cameras: Sequence[Camera], scale: float = 0.5, cancel: threading.Event | None = None,
                progress: Progress | None = None, chunk: int | None = None) -> list[RGBDView] | None:
    """Render every camera at ``scale`` of its resolution (``chunk`` rays per call, default the
    model's); None when cancelled."""
    from cloudstudio.nerf.render_api import render_view

    views = []
    for k, (intr, c2w) in enumerate(cameras):
        small = intr.without_distortion()
        if scale != 1.0:
            small = small.scaled(max(1, round(intr.width * scale)) / intr.width,
                                 max(1, round(intr.height * scale)) / intr.height)
        r = render_view(tm, small, np.asarray(c2w, np.float64), chunk=chunk, cancel=cancel)
        if r is None:
            return None
        views.append(RGBDView(np.clip(r.rgb * 255 + 0.5, 0, 255).astype(np.uint8), r.depth,
                              r.accumulation, small, np.asarray(c2w, np.float64)))
        if progress is not None:
            progress(k + 1, len(cameras))
    return views


def views_points(views: Sequence[RGBDView], min_accumulation: float, depth_edge: float
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(points (M, 3) float64, colours (M, 3) uint8) of every view's ``valid_pixels``, back-projected."""
    pts, cols = [], []
    for v in views:
        ok = valid_pixels(v, min_accumulation, depth_edge)
        pts.append(backproject_distance(v.distance, v.intr, v.c2w, ok))
        cols.append(v.rgb[ok])
    return (np.concatenate(pts) if pts else np.zeros((0, 3)),
            np.concatenate(cols) if cols else np.zeros((0, 3), np.uint8))




def views_voxel(views: Sequence[RGBDView], min_accumulation: float, config: BakeConfig = BakeConfig()) -> float:
    """The default voxel of a bake of ``views``: ``default_voxel`` of their valid back-projected
    points at ``config.voxel_fraction`` (the voxel follows the capture's units)."""
    return default_voxel(views_points(views, min_accumulation, config.depth_edge)[0], config.voxel_fraction)


# ------------------------------------------------------------------------------ point cloud
def cloud_from_views(views: Sequence[RGBDView], min_accumulation: float = 0.9, voxel: float | None = None,
                     config: BakeConfig = BakeConfig(),
                     keep: Callable[[np.ndarray], np.ndarray] | None = None) -> BakedCloud:
    """Back-project, merge, downsample, remove outliers, orient normals (module docstring).
    ``keep(points (M, 3)) -> (M,) bool`` filters the merged points first (e.g. one object)."""
    from cloudstudio.io.cameras import import_open3d

    o3d = import_open3d()
    pts, cols = views_points(views, min_accumulation, config.depth_edge)
    if keep is not None and len(pts):
        sel = np.asarray(keep(pts), bool)
        pts, cols = pts[sel], cols[sel]
    voxel = voxel or default_voxel(pts, config.voxel_fraction)
    if len(pts) == 0:
        return BakedCloud(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), None, voxel)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.colors = o3d.utility.Vector3dVector(cols.astype(np.float64) / 255.0)
    pcd = pcd.voxel_down_sample(voxel)
    if len(pcd.points) > config.outlier_neighbours:
        pcd, _ = pcd.remove_statistical_outlier(config.outlier_neighbours, config.outlier_std_ratio)
    points = np.asarray(pcd.points)
    normals = None
    if config.normals and len(points) >= 3:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        normals = face_cameras(points, np.asarray(pcd.normals), np.stack([v.c2w[:3, 3] for v in views]))
        normals = normals.astype(np.float32)
    colors = np.clip(np.asarray(pcd.colors) * 255 + 0.5, 0, 255).astype(np.uint8)
    return BakedCloud(points.astype(np.float32), colors, normals, voxel)


def bake_point_cloud(tm, cameras: Sequence[Camera], scale: float = 0.5, min_accumulation: float = 0.9,
                     voxel: float | None = None, cancel: threading.Event | None = None,
                     progress: Progress | None = None, config: BakeConfig = BakeConfig(),
                     keep: Callable[[np.ndarray], np.ndarray] | None = None) -> BakedCloud | None:
    """Coloured point cloud of the field as seen from ``cameras``; None when cancelled.

    The GUI's live proxy: ``scale=0.125`` over ~20 views (see bench/export.py for timings)."""
    views = render_rgbd(tm, cameras, scale, cancel, progress)
    if views is None or (cancel is not None and cancel.is_set()):
        return None
    return cloud_from_views(views, min_accumulation, voxel, config, keep)


# ------------------------------------------------------------------------------ mesh
def mesh_from_views(views: Sequence[RGBDView], min_accumulation: float = 0.9, voxel: float | None = None,
                    config: BakeConfig = BakeConfig(), watertight: bool = True,
                    masks: Sequence[np.ndarray] | None = None,
                    cancel: threading.Event | None = None) -> BakedMesh | None:
    """TSDF-fuse the views' RGB-D and clean the surface (module docstring). ``masks`` (one (H, W)
    bool per view) restricts the fused pixels further (e.g. to one object). None when cancelled."""
    from cloudstudio.io.cameras import (
        c2w_to_open3d_extrinsic,
        import_open3d,
        intrinsics_to_open3d,
    )

    o3d = import_open3d()
    if voxel is None:
        voxel = views_voxel(views[::max(1, len(views) // 10)], min_accumulation, config)
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=config.trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for k, v in enumerate(views):
        if cancel is not None and cancel.is_set():
            return None
        ok = valid_pixels(v, min_accumulation, config.depth_edge)
        if masks is not None:
            ok &= masks[k]
        z = np.where(ok, distance_to_z(v.distance, v.intr), 0).astype(np.float32)
        if not ok.any():
            continue
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(v.rgb)), o3d.geometry.Image(z), depth_scale=1.0,
            depth_trunc=float(z.max()) + 1.0, convert_rgb_to_intensity=False)
        vol.integrate(rgbd, intrinsics_to_open3d(v.intr), c2w_to_open3d_extrinsic(v.c2w))
    mesh = vol.extract_triangle_mesh()
    verts, faces, colors = clean_mesh(o3d, mesh, config.min_component_fraction)
    closed = False
    if watertight and len(faces):
        verts, faces, colors, closed = make_watertight(verts, faces, colors)
    return BakedMesh(verts, faces, colors.astype(np.float32), closed, voxel)


def clean_mesh(o3d, mesh, min_component_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Open3D mesh -> (vertices, faces, colours) without duplicated/degenerate/unreferenced parts
    and without connected components smaller than ``min_component_fraction`` of the largest."""
    mesh.remove_duplicated_vertices()
    mesh.remove_degenerate_triangles()
    mesh.remove_duplicated_triangles()
    if len(mesh.triangles):
        labels, counts, _ = mesh.cluster_connected_triangles()
        counts = np.asarray(counts)
        small = counts < min_component_fraction * counts.max()
        mesh.remove_triangles_by_mask(small[np.asarray(labels)])
    mesh.remove_unreferenced_vertices()
    v = np.asarray(mesh.vertices, np.float64)
    c = np.asarray(mesh.vertex_colors, np.float64) if mesh.has_vertex_colors() else np.full((len(v), 3), 0.5)
    return v, np.asarray(mesh.triangles, np.int64), c


def make_watertight(verts: np.ndarray, faces: np.ndarray, colors: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """Through manifold3d when the surface is closed and 2-manifold: -> (its vertices, faces,
    colours, True); otherwise the input unchanged and False (an open room scan cannot be
    closed without inventing surface)."""
    import manifold3d

    props = np.hstack([verts, colors]).astype(np.float32)
    mesh = manifold3d.Mesh(vert_properties=props, tri_verts=faces.astype(np.uint32))
    mesh.merge()  # weld vertices that share a position (marching cubes emits per-block copies)
    try:
        m = manifold3d.Manifold(mesh)
    except Exception as exc:  # manifold3d >= 4 raises ManifoldError("Not manifold") instead of a status
        if type(exc).__name__ != "ManifoldError":
            raise
        return verts, faces, colors, False
    if m.status() != manifold3d.Error.NoError or m.is_empty():
        return verts, faces, colors, False
    out = m.to_mesh()
    vp = np.asarray(out.vert_properties, np.float64)
    return vp[:, :3], np.asarray(out.tri_verts, np.int64), np.clip(vp[:, 3:6], 0, 1), True


def bake_mesh(tm, cameras: Sequence[Camera], voxel: float | None = None, scale: float = 0.5,
              min_accumulation: float = 0.9, cancel: threading.Event | None = None,
              progress: Progress | None = None, config: BakeConfig = BakeConfig(),
              watertight: bool = True) -> BakedMesh | None:
    """Triangle mesh of the field by TSDF fusion of rendered RGB-D; None when cancelled."""
    views = render_rgbd(tm, cameras, scale, cancel, progress)
    if views is None or (cancel is not None and cancel.is_set()):
        return None
    return mesh_from_views(views, min_accumulation, voxel, config, watertight, cancel=cancel)
