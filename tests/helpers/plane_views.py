"""A textured plane z = 2 seen from cameras on a small arc: the 2D-boundary split's scene
(tests/segmentation/test_split2d.py, test_proposals.py)."""

from __future__ import annotations

import numpy as np
from cloudstudio.io.cameras import Intrinsics

INTR = Intrinsics(160, 120, 120.0, 120.0, 80.0, 60.0)
VOXEL = 0.02


def plane_views(colour_of, n: int = 6) -> list:
    """Cameras on a small arc looking along +z at the plane z = 2; rgb from ``colour_of(x, y)``."""
    views = []
    v, u = np.mgrid[0:INTR.height, 0:INTR.width]
    for k in range(n):
        c2w = np.eye(4)
        c2w[:3, 3] = [0.3 * (k / (n - 1) - 0.5), 0.1 * np.sin(k), 0.0]
        # pixel centre ray (x_n, y_n, 1) from the centre meets z = 2 at depth 2
        x = c2w[0, 3] + 2.0 * (u + 0.5 - INTR.cx) / INTR.fx
        y = c2w[1, 3] + 2.0 * (v + 0.5 - INTR.cy) / INTR.fy
        views.append((colour_of(x, y), np.full(x.shape, 2.0, np.float32), INTR, c2w))
    return views


def plane_points() -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) on a VOXEL grid of the plane z = 2, their x (N,))."""
    g = np.arange(-0.6, 0.6, VOXEL) + VOXEL / 2
    x, y = np.meshgrid(g, g[: len(g) * 3 // 4])
    pts = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1)
    return pts, x.ravel()


def spots(x, y):
    """Dark confetti fixed on the surface (so it moves with the surface between views)."""
    return (np.sin(37 * x) * np.sin(41 * y) > 0.9)[..., None]
