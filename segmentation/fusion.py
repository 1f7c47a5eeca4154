"""Depth sources and TSDF fusion into a coloured surface point cloud with normals.

Conventions (cloudstudio.io.cameras): c2w (4, 4) float64 camera-to-world with OpenCV camera axes
(+x right, +y down, +z forward); depth (H, W) float32 z-depth in world units (metres for the
synthetic rooms) along camera +z, 0 = no hit; rgb (H, W, 3) uint8.

A :class:`DepthSource` is anything whose ``views()`` yields ``(rgb, depth, intrinsics, c2w)``.
:class:`SyntheticDepthSource` reads a synthetic room's ground-truth depth;
segmentation.nerf_source.NerfDepthSource renders it from a trained radiance field.

Fusion uses Open3D's ScalableTSDFVolume (sparse voxel blocks, so a whole room costs only its
surface). The voxel size follows the scene extent (``voxel_for_extent``) so a bigger room does not
blow up memory and a table top still gets several voxels.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Protocol, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.geometry import backproject, face_cameras

# Measured here (2 shared cores under load): Open3D's OpenMP workers spin-waiting made one TSDF
# integration 130x slower (1.8 s vs 0.014 s per 160x120 view). libgomp reads this once, when it
# is first loaded, so it only helps when this module is imported before open3d / torch.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

View = tuple[np.ndarray, np.ndarray, Intrinsics, np.ndarray]


class DepthSource(Protocol):
    """Posed RGB-D views in world coordinates."""

    def views(self) -> Iterator[View]:
        """Yield (rgb (H,W,3) uint8, depth (H,W) float32, Intrinsics, c2w (4,4) float64)."""
        ...


class SyntheticDepthSource:
    """Ground-truth depth of a synthetic scene folder (io.synthetic.write_scene).

    ``split``: "train", "test" or "all" views; ``indices`` overrides it; ``max_views`` keeps
    that many, evenly spaced (the speed-vs-error knob).
    """

    def __init__(self, scene_dir: Path | str, split: str = "train",
                 indices: Sequence[int] | None = None, max_views: int | None = None) -> None:
        from cloudstudio.io.errors import InputError

        self.root = Path(scene_dir)
        gt_path = self.root / "gt.json"
        if not gt_path.is_file():
            raise InputError(f"'{gt_path}' does not exist.",
                             "Pass a folder written by `cloudstudio synth` (it holds gt.json).")
        self.gt = json.loads(gt_path.read_text())
        self.intrinsics = Intrinsics.from_dict(self.gt["intrinsics"])
        self.c2w = np.asarray(self.gt["c2w"], float).reshape(-1, 4, 4)
        if indices is None:
            indices = {"train": self.gt["train_indices"], "test": self.gt["test_indices"],
                       "all": list(range(len(self.c2w)))}[split]
        indices = list(indices)
        if max_views is not None and 0 < max_views < len(indices):
            keep = np.linspace(0, len(indices) - 1, max_views).round().astype(int)
            indices = [indices[k] for k in keep]
        self.indices = indices

    def views(self) -> Iterator[View]:
        import cv2

        for i in self.indices:
            bgr = cv2.imread(str(self.root / "images" / f"{i:05d}.png"), cv2.IMREAD_COLOR)
            depth = np.load(self.root / "depth" / f"{i:05d}.npy", allow_pickle=False).astype(np.float32)
            yield np.ascontiguousarray(bgr[..., ::-1]), depth, self.intrinsics, self.c2w[i]

    def ground_truth(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(semantic (H,W) uint8, instance (H,W) uint16) of frame ``i``."""
        import cv2

        sem = cv2.imread(str(self.root / "semantic" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        inst = cv2.imread(str(self.root / "instance" / f"{i:05d}.png"), cv2.IMREAD_UNCHANGED)
        return sem.astype(np.uint8), inst.astype(np.uint16)


@dataclass(frozen=True)
class FusionConfig:
    """voxel: TSDF voxel size in world units, or None = ``voxel_for_extent``; trunc_voxels: SDF
    truncation in voxels; depth_max: ignore depth beyond this (world units)."""

    voxel: float | None = None
    voxel_fraction: float = 1 / 200  # of the scene's largest extent: 5 m room -> 2.5 cm
    trunc_voxels: float = 4.0
    depth_max: float = 20.0
    despeckle_rel: float | None = 0.05  # drop depth pixels with < 2 of 8 neighbours within 5 %
    box_margin: float | None = 0.25  # drop depth pixels whose point lies outside the views' robust
                                     # box (1st-99th percentiles) grown by this fraction of its size
                                     # on each side: a field's far background seen through a gap
                                     # (room-table_top-0, full-size views: depths up to 190 m put
                                     # 6.7 % of the fused points 0.25 m or more under the floor, and
                                     # the floor failed the boundary test); None: keep every pixel


@dataclass
class SurfaceCloud:
    """points (N,3) float64 world; colors (N,3) float64 in [0,1]; normals (N,3) unit; voxel (m)."""

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    voxel: float

    def __len__(self) -> int:
        return len(self.points)


def voxel_for_extent(extent: float, fraction: float = 1 / 200, lo: float = 0.01, hi: float = 0.08) -> float:
    """Voxel size for a scene whose largest bounding-box side is ``extent``, clamped to [lo, hi]."""
    return float(np.clip(extent * fraction, lo, hi))


def _scene_box(views: list[View], stride: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(lo (3,), hi (3,)): the 1st and 99th percentiles of sparsely back-projected depth."""
    pts = [backproject(d, intr, c2w, stride) for _, d, intr, c2w in views]
    pts = np.concatenate([p for p in pts if len(p)] or [np.zeros((1, 3))])
    lo, hi = np.percentile(pts, [1, 99], axis=0)
    return lo, hi


def outside_box(depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, lo: np.ndarray, hi: np.ndarray
                ) -> np.ndarray:
    """(H,W) bool: pixels with depth > 0 whose world point lies outside the box [lo, hi]."""
    p = backproject(depth, intr, c2w)  # the hit pixels, row-major, as np.nonzero orders them
    out = np.zeros(depth.shape, bool)
    out[depth > 0] = np.any((p < lo) | (p > hi), axis=1)
    return out


def despeckle(depth: np.ndarray, rel: float = 0.05, min_agree: int = 2) -> np.ndarray:
    """Depth (H,W) with isolated pixels set to 0: those with fewer than ``min_agree`` of their 8
    neighbours within ``rel`` (relative) of their own depth. A floater of a briefly trained
    field or a lone wrong pixel has none; a 1-pixel-wide pole still has its two along the pole,
    so thin structures survive (a median filter would erase them)."""
    d = np.asarray(depth, np.float32)
    pad = np.pad(d, 1, mode="constant")
    h, w = d.shape
    agree = np.zeros(d.shape, np.int8)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                nb = pad[1 + dy:1 + dy + h, 1 + dx:1 + dx + w]
                agree += (np.abs(nb - d) <= rel * d) & (nb > 0)
    return np.where((d > 0) & (agree >= min_agree), d, 0).astype(np.float32)


def fuse(source: DepthSource, config: FusionConfig = FusionConfig()) -> SurfaceCloud:
    """TSDF-fuse every view of ``source`` -> surface points with colours and normals.

    Normals come from the TSDF gradient, so they point out of the solid into free space.
    """
    from cloudstudio.io.cameras import import_open3d

    o3d = import_open3d()
    views = list(source.views())
    if not views:
        raise ValueError("the depth source yielded no views")
    lo, hi = _scene_box(views)
    voxel = config.voxel or voxel_for_extent(float(np.max(hi - lo)), config.voxel_fraction)
    if config.box_margin is not None:
        grow = config.box_margin * (hi - lo)
        lo, hi = lo - grow, hi + grow
    vol = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=voxel, sdf_trunc=config.trunc_voxels * voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.RGB8)
    for rgb, depth, intr, c2w in views:
        depth = np.where(np.isfinite(depth), depth, 0)
        if config.box_margin is not None:
            depth = np.where(outside_box(depth, intr, c2w, lo, hi), 0, depth)
        if config.despeckle_rel is not None:
            depth = despeckle(depth, config.despeckle_rel)
        _integrate(o3d, vol, rgb, depth, intr, c2w, config.depth_max)
    pcd = vol.extract_point_cloud()
    pts = np.asarray(pcd.points, float)
    if len(pts) == 0:
        return SurfaceCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), voxel)
    if pcd.has_normals():  # the TSDF gradient: already points into free space
        normals = np.asarray(pcd.normals, float)
    else:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=3 * voxel, max_nn=30))
        normals = face_cameras(pts, np.asarray(pcd.normals, float),
                               np.stack([v[3][:3, 3] for v in views]))
    return SurfaceCloud(pts, np.asarray(pcd.colors, float), normals, voxel)


def _integrate(o3d, vol, rgb, depth, intr, c2w, depth_max: float) -> None:
    from cloudstudio.io.cameras import c2w_to_open3d_extrinsic, intrinsics_to_open3d

    d = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
        o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(d), depth_scale=1.0,
        depth_trunc=depth_max, convert_rgb_to_intensity=False)
    vol.integrate(rgbd, intrinsics_to_open3d(intr.without_distortion()), c2w_to_open3d_extrinsic(c2w))
