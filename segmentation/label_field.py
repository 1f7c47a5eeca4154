"""A 3D label field: surface samples at voxel spacing, each carrying a segment id.

Panoptic masks of any view come from the expected ray termination: each pixel's depth is
back-projected to a world point and takes the segment of the nearest labelled sample within
``max_dist_voxels`` voxels (else void). Because every view reads the same 3D labels, a segment
has the same id in every view by construction.

Shapes: points (M,3) float64 world; segment (M,) int32, 0 = unlabelled; ``classes`` (S+1,) uint8
class id per segment id (index 0 = void); ``is_thing`` (S+1,) bool. Masks follow the synthetic
ground truth: semantic (H,W) uint8 class ids, instance (H,W) uint16 = segment id for things and 0
for stuff and void. Depth: (H,W) z-depth along camera +z, 0 = no hit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cloudstudio.io.cameras import Intrinsics


@dataclass
class LabelField:
    points: np.ndarray
    segment: np.ndarray
    voxel: float
    classes: np.ndarray = field(default_factory=lambda: np.zeros(1, np.uint8))
    is_thing: np.ndarray = field(default_factory=lambda: np.zeros(1, bool))
    max_dist_voxels: float = 3.0

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, float).reshape(-1, 3)
        self.segment = np.asarray(self.segment, np.int32).reshape(-1)
        if len(self.points) != len(self.segment):
            raise ValueError(f"points ({len(self.points)}) and segment ({len(self.segment)}) differ in length")
        self._tree = None

    def invalidate(self) -> None:
        """Call after changing ``points`` (the KD-tree is rebuilt on the next lookup)."""
        self._tree = None

    def _kdtree(self):
        from scipy.spatial import cKDTree

        if self._tree is None:
            keep = self.segment > 0
            self._tree = (cKDTree(self.points[keep]) if keep.any() else None, self.segment[keep])
        return self._tree

    def lookup(self, world: np.ndarray) -> np.ndarray:
        """Segment id (K,) of world points (K,3): nearest labelled sample, 0 beyond the radius."""
        world = np.asarray(world, float).reshape(-1, 3)
        tree, seg = self._kdtree()
        if tree is None or len(world) == 0:
            return np.zeros(len(world), np.int32)
        d, k = tree.query(world, distance_upper_bound=self.max_dist_voxels * self.voxel)
        out = np.zeros(len(world), np.int32)
        hit = np.isfinite(d)
        out[hit] = seg[k[hit]]
        return out

    def segment_map(self, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> np.ndarray:
        """(H,W) int32 segment id per pixel of a view with expected depth ``depth`` (0 = void)."""
        from cloudstudio.io.geometry import backproject

        depth = np.asarray(depth, np.float32)
        if depth.shape != (intr.height, intr.width):
            raise ValueError(f"depth is {depth.shape}, intrinsics say {(intr.height, intr.width)}")
        hit = np.isfinite(depth) & (depth > 0)
        out = np.zeros(depth.shape, np.int32)
        out[hit] = self.lookup(backproject(np.where(hit, depth, 0), intr, c2w))
        return out

    def panoptic_mask(self, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(semantic (H,W) uint8, instance (H,W) uint16) of one view (see the module docstring)."""
        seg = self.segment_map(depth, intr, c2w)
        sem = self.classes[np.clip(seg, 0, len(self.classes) - 1)].astype(np.uint8)
        inst = np.where(self.is_thing[np.clip(seg, 0, len(self.is_thing) - 1)], seg, 0).astype(np.uint16)
        return sem, inst
