"""Object-centred captures (a phone walked round a cup on a table): the main object apart from
what it stands on, in capture units of unknown scale.

The room pipeline (segmentation.pipeline) measures in metres (a floor 1 m under the eyes, 0.6 m^2
walls, 0.3 m objects on tables); a COLMAP or transforms.json capture has an arbitrary scale, so
here every size is relative to the capture itself:
- the focus point is the point nearest to every camera's optical axis (least squares); the
  capture radius is the median camera-to-focus distance. Depth beyond ``depth_max_radii`` radii
  is background and is not fused; the voxel is ``voxel_radii`` radii;
- the support (a table or the floor) is the RANSAC plane nearest below the focus point, on the
  cameras' side, preferring planes within ``angle_deg`` of the cameras' up (io.dataset.estimate_up),
  which is only a hint: the support's normal becomes up;
- what lies more than ``lift_voxels`` voxels above the support is cut into 26-connected voxel
  components; the main object is the component nearest the focus point, the others are objects
  too (tiny ones, under ``min_voxels``, are dropped); other large planes are walls.

Output: a PanopticScene (segment 1 "support", stuff class floor; then "main_object" and the
other things, class object) whose label field answers any view like the room pipeline's does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cloudstudio.segmentation.fusion import DepthSource, FusionConfig, fuse
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import PanopticScene, Segment, colour_for
from cloudstudio.segmentation.stuff import FLOOR, WALL, StuffConfig, _ransac_planes
from cloudstudio.segmentation.things import OBJECT, _components


@dataclass(frozen=True)
class ObjectCentricConfig:
    voxel_radii: float = 1 / 150
    depth_max_radii: float = 2.5
    angle_deg: float = 25.0
    lift_voxels: float = 2.0
    min_voxels: int = 50
    stuff: StuffConfig = field(default_factory=lambda: StuffConfig(min_plane_m2=0.0, max_planes=6))


def focus_point(c2w: np.ndarray) -> np.ndarray:
    """(3,) point minimising the summed squared distance to every camera's +z axis."""
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    A, b = np.zeros((3, 3)), np.zeros(3)
    for m in c2w:
        d = m[:3, 2] / np.linalg.norm(m[:3, 2])
        P = np.eye(3) - np.outer(d, d)  # projector onto the plane orthogonal to the axis
        A += P
        b += P @ m[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def segment_object_centric(source: DepthSource, c2w: np.ndarray,
                           config: ObjectCentricConfig = ObjectCentricConfig()
                           ) -> tuple[PanopticScene, dict[str, float]]:
    """-> (PanopticScene, {stage: seconds}); see the module docstring."""
    from cloudstudio.io.dataset import estimate_up

    t0 = time.perf_counter()
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    focus = focus_point(c2w)
    radius = float(np.median(np.linalg.norm(c2w[:, :3, 3] - focus, axis=1)))
    voxel = radius * config.voxel_radii
    cloud = fuse(source, FusionConfig(voxel=voxel, depth_max=config.depth_max_radii * radius))
    t1 = time.perf_counter()
    up = estimate_up(c2w)
    seg = np.zeros(len(cloud), np.int32)
    segments: list[Segment] = []
    planes = _ransac_planes(cloud, config.stuff) if len(cloud) else []
    support = _support(planes, c2w[:, :3, 3], focus, up, config.angle_deg)
    above = np.ones(len(cloud), bool)
    if support is not None:
        n, d, inl = support
        segments.append(Segment(1, FLOOR, "support", colour_for(1)))
        seg[inl] = 1
        above = cloud.points @ n + d > config.lift_voxels * voxel
        up = n
    for n, d, inl in planes:
        if support is not None and inl is support[2]:
            continue
        if abs(n @ up) < np.sin(np.radians(config.angle_deg)) and len(inl) * voxel ** 2 > 0.5 * radius ** 2:
            sid = len(segments) + 1
            free = inl[seg[inl] == 0]
            seg[free] = sid
            above[free] = False
            segments.append(Segment(sid, WALL, f"wall_{sid}", colour_for(sid)))
    _things(cloud.points, above & (seg == 0), focus, voxel, config.min_voxels, seg, segments)
    scene = PanopticScene(LabelField(cloud.points, seg, voxel), segments, up)
    return scene, {"fusion": t1 - t0, "segment": time.perf_counter() - t1, "voxel": voxel, "radius": radius}


def _support(planes, centres: np.ndarray, focus: np.ndarray, up: np.ndarray, angle_deg: float):
    """(n towards the cameras, d, inliers) of the plane the object stands on, or None: the plane
    nearest the focus point, among those with the focus on the cameras' side. Planes within
    ``angle_deg`` of the cameras' up are preferred; the cameras' up is only a hint (a capture
    whose images are stored rotated has its camera axes 90 degrees off)."""
    cands = []
    for n, d, inl in planes:
        side = np.sign(np.mean(centres @ n + d)) or 1.0
        n, d = n * side, d * side
        h = float(focus @ n + d)  # height of the focus point over the plane
        if h > 0:
            level = abs(float(n @ up)) >= np.cos(np.radians(angle_deg))
            cands.append((not level, h, (n, d, inl)))
    return min(cands, key=lambda c: c[:2])[2] if cands else None


def _things(points: np.ndarray, mask: np.ndarray, focus: np.ndarray, voxel: float, min_voxels: int,
            seg: np.ndarray, segments: list[Segment]) -> None:
    """Components of the masked points -> things; the one nearest the focus is the main object."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return
    cells = np.floor(points[idx] / voxel).astype(np.int64)
    comp = _components(cells)
    groups = [idx[comp == k] for k in range(comp.max() + 1)
              if len(np.unique(cells[comp == k], axis=0)) >= min_voxels]
    if not groups:
        return
    dist = [float(np.min(np.linalg.norm(points[g] - focus, axis=1))) for g in groups]
    order = [int(np.argmin(dist))] + [k for k in np.argsort([-len(g) for g in groups]) if k != np.argmin(dist)]
    for rank, k in enumerate(order):
        sid = len(segments) + 1
        seg[groups[k]] = sid
        segments.append(Segment(sid, OBJECT, "main_object" if rank == 0 else f"object_{rank}", colour_for(sid)))
