"""Point clouds as PLY files: binary little-endian x y z (float32) + red green blue (uint8).

Written by hand (a header and one numpy record array) because that is all it takes and it keeps
Open3D out of the import path of every module that saves points; read with trimesh, which
accepts any PLY another tool wrote.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudstudio.io.atomic import atomic_write_bytes


def write_points_ply(path: Path, xyz: np.ndarray, rgb: np.ndarray) -> None:
    """Binary little-endian PLY with float32 x y z and uint8 red green blue; written atomically."""
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    rgb = np.asarray(rgb, np.uint8).reshape(-1, 3)
    rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                    ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = xyz.T
    rec["red"], rec["green"], rec["blue"] = rgb.T
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"element vertex {len(rec)}\n"
              "property float x\nproperty float y\nproperty float z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    atomic_write_bytes(path, header.encode("ascii") + rec.tobytes())


def read_points_ply(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY written by write_points_ply (any PLY with x y z [+ colours] via trimesh)."""
    import trimesh
    cloud = trimesh.load(path, process=False)
    xyz = np.asarray(cloud.vertices, np.float32)
    colors = getattr(getattr(cloud, "visual", None), "vertex_colors", None)
    rgb = np.asarray(colors, np.uint8)[:, :3] if colors is not None and len(colors) == len(xyz) \
        else np.full((len(xyz), 3), 128, np.uint8)
    return xyz, rgb
