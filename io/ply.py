"""Point clouds of the project (sfm/points.ply, a dataset's points3D.ply) as PLY files.

Binary little-endian x y z (float32) + red green blue (uint8), written and parsed by
cloudstudio.io.export (one PLY implementation for the project); any other PLY another tool wrote
is read through trimesh. An empty cloud (0 points) reads back as empty arrays.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudstudio.io.atomic import atomic_write_bytes


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY with float32 x y z and uint8 red green blue; written atomically."""
    from cloudstudio.io.export import point_cloud_ply_bytes
    atomic_write_bytes(path, point_cloud_ply_bytes(np.asarray(xyz, np.float32).reshape(-1, 3),
                                                   np.asarray(rgb, np.uint8).reshape(-1, 3)))


def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(xyz (N, 3) float32, rgb (N, 3) uint8; grey where the file has no colours) of a PLY."""
    from cloudstudio.io.export import read_point_cloud
    cloud = read_point_cloud(path)
    xyz = np.asarray(cloud["points"], np.float32).reshape(-1, 3)
    rgb = cloud.get("colors")
    if rgb is None or len(rgb) != len(xyz):
        rgb = np.full((len(xyz), 3), 128, np.uint8)
    return xyz, np.asarray(rgb, np.uint8).reshape(-1, 3)
