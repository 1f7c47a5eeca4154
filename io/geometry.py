"""Camera geometry on images and point sets, in the io.cameras convention (one copy of each).

Conventions (see io.cameras): c2w (4, 4) float64 camera-to-world with OpenCV axes (+x right,
+y down, +z forward); pixel (0, 0) is the top-left CORNER, so pixel (col i, row j) has its centre
at (i + 0.5, j + 0.5); depth images are (H, W) and say either

- z-depth: the distance along camera +z (what pyrender, TSDF fusion and the label field use), or
- ray distance: the distance t along the unit pixel-centre ray (what nerfacto renders).

The two differ by the ray's length per unit z, |(x_n, y_n, 1)| with x_n = (u + 0.5 - cx) / fx,
y_n = (v + 0.5 - cy) / fy: z = t / |(x_n, y_n, 1)| (the cosine between the ray and the optical
axis). Intrinsics must be distortion-free here (rendered images are).

Also here: turning normals towards the cameras, the default voxel of a point set, pose
interpolation (slerp rotations) and the camera `cloudstudio render` draws (one of a scene's
cameras, or a pose file's). numpy/scipy only; any thread.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cloudstudio.io.cameras import Intrinsics, pixel_rays


def _check_image(image: np.ndarray, intr: Intrinsics, what: str) -> np.ndarray:
    image = np.asarray(image)
    if image.shape != (intr.height, intr.width):
        raise ValueError(f"{what} is {image.shape}, intrinsics say {(intr.height, intr.width)}")
    return image


def ray_lengths(intr: Intrinsics) -> np.ndarray:
    """(H, W) float64 |(x_n, y_n, 1)|: the length of each pixel-centre ray per unit of z-depth."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    x = (u + 0.5 - intr.cx) / intr.fx
    y = (v + 0.5 - intr.cy) / intr.fy
    return np.sqrt(x * x + y * y + 1.0)


def distance_to_z(distance: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Distance along each pixel-centre ray (H, W) -> z-depth along camera +z (H, W) float32,
    same units; 0, inf and NaN stay what they are. ValueError if the shape is not intr's."""
    t = _check_image(distance, intr, "depth")
    return (np.asarray(t, np.float64) / ray_lengths(intr)).astype(np.float32)


def z_to_distance(z: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """z-depth (H, W) -> distance along each pixel-centre ray (H, W) float32 (``distance_to_z``
    inverted)."""
    z = _check_image(z, intr, "depth")
    return (np.asarray(z, np.float64) * ray_lengths(intr)).astype(np.float32)


def pixel_points(cols: np.ndarray, rows: np.ndarray, depth: np.ndarray, intr: Intrinsics,
                 c2w: np.ndarray, ray_distance: bool = False) -> np.ndarray:
    """World points (M, 3) float64 of the pixel centres (cols + 0.5, rows + 0.5) (M,) at
    ``depth`` (M,): z-depth, or with ``ray_distance`` the distance along the unit pixel-centre
    ray (z = t / |(x_n, y_n, 1)|)."""
    x = (np.asarray(cols) + 0.5 - intr.cx) / intr.fx
    y = (np.asarray(rows) + 0.5 - intr.cy) / intr.fy
    z = np.asarray(depth, np.float64)
    if ray_distance:
        z = z / np.sqrt(x * x + y * y + 1.0)
    x, y, z = np.broadcast_arrays(x, y, z)
    cam = np.stack([x * z, y * z, z], -1).reshape(-1, 3)
    return cam @ np.asarray(c2w)[:3, :3].T + np.asarray(c2w)[:3, 3]


def backproject(depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, stride: int = 1) -> np.ndarray:
    """World points (M, 3) float64 of the pixel centres with z-depth > 0 on a ``stride`` grid
    (rows and columns ``stride // 2, stride // 2 + stride, ...``), in row-major order (as
    ``np.nonzero`` orders the hit pixels). ``depth`` (H, W) z-depth, 0 = no hit."""
    v, u = np.mgrid[stride // 2:depth.shape[0]:stride, stride // 2:depth.shape[1]:stride]
    z = depth[v, u].astype(np.float64)
    hit = z > 0
    return pixel_points(u[hit], v[hit], z[hit], intr, c2w)


def backproject_distance(distance: np.ndarray, intr: Intrinsics, c2w: np.ndarray,
                         mask: np.ndarray | None = None) -> np.ndarray:
    """World points (M, 3) float64 o + t d of the pixels in ``mask`` (default: finite t > 0),
    row-major, where t = ``distance`` (H, W) along each unit pixel-centre ray."""
    o, d = pixel_rays(intr.without_distortion(), c2w, undistort=False)
    t = np.asarray(distance, np.float64)
    keep = np.isfinite(t) & (t > 0) if mask is None else mask & np.isfinite(t) & (t > 0)
    return o[keep] + d[keep] * t[keep][:, None]


def face_cameras(points: np.ndarray, normals: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Normals (N, 3) with each one flipped to face the camera centre (K, 3) nearest its point
    (N, 3): cheap, and right for a room filmed from inside. Returns a new array."""
    from scipy.spatial import cKDTree

    _, k = cKDTree(centres).query(points)
    flip = np.einsum("ij,ij->i", normals, centres[k] - points) < 0
    out = np.array(normals, copy=True)
    out[flip] *= -1
    return out


def default_voxel(points: np.ndarray, fraction: float) -> float:
    """``fraction`` of the largest side of the 1-99 % percentile box of ``points`` (N, 3) (> 0;
    1e-3 for fewer than two points), so a voxel follows the capture's units."""
    if len(points) < 2:
        return 1e-3
    lo, hi = np.percentile(points, [1, 99], axis=0)
    return float(max(np.max(hi - lo) * fraction, 1e-6))


# ------------------------------------------------------------------------------ pose paths
def slerp_rotations(key_times: np.ndarray, key_rotations: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Rotations (n, 3, 3) at ``times`` (n,) by slerp between the keys (K, 3, 3) at increasing
    ``key_times`` (K,) (scipy's Slerp: the shortest great-circle arc between neighbours)."""
    from scipy.spatial.transform import Rotation, Slerp

    slerp = Slerp(np.asarray(key_times, np.float64), Rotation.from_matrix(np.asarray(key_rotations)))
    return slerp(np.asarray(times, np.float64)).as_matrix()


def poses_at(key_times: np.ndarray, keys: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Poses (n, 4, 4) at ``times`` (n,) within [key_times[0], key_times[-1]] between the key
    poses (K, 4, 4) at increasing ``key_times`` (K,): rotations by slerp, centres linearly."""
    keys = np.asarray(keys, np.float64)
    times = np.asarray(times, np.float64)
    out = np.tile(np.eye(4), (len(times), 1, 1))
    out[:, :3, :3] = slerp_rotations(key_times, keys[:, :3, :3], times)
    out[:, :3, 3] = np.stack([np.interp(times, key_times, keys[:, a, 3]) for a in range(3)], -1)
    return out


CENTRE_MODES = ("catmull-rom", "linear")


def _catmull_rom(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray, p3: np.ndarray,
                 t: np.ndarray) -> np.ndarray:
    """Uniform Catmull-Rom between p1 (t=0) and p2 (t=1); t (n,) -> (n, 3)."""
    t = t[:, None]
    return 0.5 * (2 * p1 + (p2 - p0) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2
                  + (3 * p1 - p0 - 3 * p2 + p3) * t ** 3)


def interpolate_poses(keys: np.ndarray, frames_per_segment: int, centres: str = "catmull-rom") -> np.ndarray:
    """(K, 4, 4) key poses -> ((K-1) * frames_per_segment + 1, 4, 4) poses passing exactly through
    every key (key i is output i * frames_per_segment, bit for bit). Rotations: slerp between
    consecutive keys. Centres: uniform Catmull-Rom (C1-smooth through the keys; phantom end keys
    extrapolated linearly) or ``"linear"``. Evenly spaced collinear keys (two in particular) give
    the straight line at constant speed either way. ``keys`` must be valid poses (callers check)."""
    keys = np.asarray(keys, np.float64).reshape(-1, 4, 4)
    if len(keys) == 0:
        raise ValueError("interpolate_poses needs at least one key pose")
    if centres not in CENTRE_MODES:
        raise ValueError(f"centres must be one of {CENTRE_MODES}, got {centres!r}")
    n = max(1, int(frames_per_segment))
    if len(keys) == 1:
        return keys.copy()
    k = len(keys)
    times = np.arange((k - 1) * n + 1) / n  # key i sits at time i exactly
    rots = slerp_rotations(np.arange(k, dtype=np.float64), keys[:, :3, :3], times)
    pts = keys[:, :3, 3]
    # phantom end keys extrapolated linearly (p_-1 = 2 p_0 - p_1): the end tangent is the first
    # segment's direction, so evenly spaced collinear keys give exactly the straight line
    padded = np.concatenate([2 * pts[:1] - pts[1:2], pts, 2 * pts[-1:] - pts[-2:-1]])
    seg = np.minimum(np.floor(times).astype(int), k - 2)
    t = times - seg
    if centres == "linear":
        centre = (1 - t)[:, None] * pts[seg] + t[:, None] * pts[seg + 1]
    else:
        centre = _catmull_rom(padded[seg], padded[seg + 1], padded[seg + 2], padded[seg + 3], t)
    out = np.tile(np.eye(4), (len(times), 1, 1))
    out[:, :3, :3] = rots
    out[:, :3, 3] = centre
    out[::n, :3, 3] = pts  # the keys themselves, bit for bit
    out[::n, :3, :3] = keys[:, :3, :3]
    return out


# ------------------------------------------------------------------------- cameras to render
def read_pose_file(path: Path | str, default: Intrinsics) -> tuple[Intrinsics, np.ndarray]:
    """(intrinsics, c2w (4, 4) float64) from a JSON file ``{"c2w": 4x4 (capture frame, OpenCV
    axes), "intrinsics": {width, height, fx, fy, cx, cy, ...}}``; without "intrinsics",
    ``default``. InputError (naming the file) if it cannot be read or has the wrong shape."""
    from cloudstudio.io.errors import InputError

    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
        c2w = np.asarray(doc["c2w"], np.float64).reshape(4, 4)
        intr = Intrinsics.from_dict(doc["intrinsics"]) if "intrinsics" in doc else default
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise InputError(f"Cannot read the pose file '{path}' ({exc}).",
                         'Give a JSON file like {"c2w": [[...4 numbers...] x4], "intrinsics": {...}}.') from exc
    return intr, c2w


def render_camera(scene, view: int | None = None,
                  pose_file: Path | str | None = None) -> tuple[Intrinsics, np.ndarray]:
    """(intrinsics, c2w (4, 4)) of camera ``view`` of ``scene`` (an io.dataset.SceneData), or
    else of ``pose_file`` (read_pose_file; camera 0's intrinsics when it has none). InputError
    for a view the scene does not have."""
    from cloudstudio.io.errors import InputError

    n = len(scene.c2w)
    if view is not None:
        if not 0 <= view < n:
            raise InputError(f"--view {view} does not exist: the project has {n} cameras.",
                             f"Use a number from 0 to {n - 1}.")
        return scene.intrinsics[view], scene.c2w[view]
    if pose_file is None:
        raise ValueError("render_camera needs a view or a pose file")
    return read_pose_file(pose_file, scene.intrinsics[0])
