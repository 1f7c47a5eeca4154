"""Exact RGB-D views of analytic rooms (Open3D's ray caster): the baking and export tests' scenes.

``box_room_views`` is a closed 2 m room seen from 10 cameras inside it; ``raycast_views`` renders
any triangle meshes; distances are along unit pixel-centre rays (what nerf.render_api gives).
"""

from __future__ import annotations

import numpy as np
from cloudstudio.io.cameras import Intrinsics, import_open3d, pixel_rays
from cloudstudio.nerf.bake import RGBDView

ROOM_LO, ROOM_HI = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0])  # a 2 m cube room


def look_at(centre, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w (OpenCV axes: +z forward, +y down) of a camera at centre looking at target."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    x = np.cross(z, up) if abs(np.dot(z, up)) < 0.99 else np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, np.cross(z, x), z], 1)
    c2w[:3, 3] = centre
    return c2w


def raycast_views(meshes, cameras, colours) -> list[RGBDView]:
    """Exact RGB-D views of triangle meshes: distance = Open3D's t_hit along unit pixel-centre
    rays; each mesh coloured ``colours[k]`` (uint8 rgb); misses get accumulation 0."""
    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    ids = [scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                               o3d.core.Tensor(np.asarray(m.faces, np.uint32))) for m in meshes]
    lut = np.zeros((max(ids) + 2, 3), np.uint8)
    lut[ids] = colours
    views = []
    for intr, c2w in cameras:
        o, d = pixel_rays(intr, c2w, undistort=False)
        rays = np.concatenate([o, d], -1).reshape(-1, 6).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().reshape(intr.height, intr.width)
        geom = hit["geometry_ids"].numpy().astype(np.int64).reshape(intr.height, intr.width)
        ok = np.isfinite(t)
        rgb = lut[np.where(ok, geom, len(lut) - 1)]
        views.append(RGBDView(rgb, np.where(ok, t, 0).astype(np.float32), ok.astype(np.float32), intr, c2w))
    return views


def room_box():
    import trimesh

    box = trimesh.creation.box(bounds=np.stack([ROOM_LO, ROOM_HI]))
    box.invert()  # faces point into the room, as seen from inside
    return box


def box_room_views(size: int = 48, extra_meshes=(), extra_colours=()) -> list[RGBDView]:
    """A closed 2 m room seen from 10 cameras inside it (96 deg FOV), covering every wall."""
    intr = Intrinsics(size, size, size * 0.45, size * 0.45, size / 2, size / 2)
    centre = np.array([0.0, 0.0, 1.0])
    cams = []
    for target in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1),
                   (1, 1, -1), (-1, -1, -1), (1, -1, 1), (-1, 1, 1)):
        for shift in ((0.2, 0.1, 0.0),):
            c = centre + np.array(shift)
            cams.append((intr, look_at(c, c + np.asarray(target, float))))
    return raycast_views([room_box(), *extra_meshes], cams, [(200, 60, 40), *extra_colours])


def box_distance(points: np.ndarray) -> np.ndarray:
    """Unsigned distance (N,) of points inside the room to its surface (the nearest wall)."""
    return np.minimum(points - ROOM_LO, ROOM_HI - points).min(1)


def ring_c2w(n: int, radius: float = 2.0, height: float = 0.3) -> np.ndarray:
    """(n, 4, 4) OpenCV c2w of n cameras on a horizontal ring (+z up) looking at the origin."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = np.array([radius * np.cos(a), radius * np.sin(a), height])
        z = -eye / np.linalg.norm(eye)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = eye
        out.append(T)
    return np.stack(out)
