"""Stuff: gravity, then floor, ceiling and walls as large boundary planes (Open3D RANSAC).

Input: a fused SurfaceCloud (world coordinates, normals into free space) and the cameras
c2w (N, 4, 4) (OpenCV axes). Output: the up vector (3,) unit, the planes found, and a per-point
stuff label (0 = not stuff; 1 floor, 2 wall, 3 ceiling: io.synthetic_room.CLASSES) and the index
of the plane each stuff point belongs to (-1 for non-stuff).

Rules (why each is there):
- up starts from the cameras (io.dataset.estimate_up: people hold phones level) and is replaced
  by the normal of the largest near-horizontal plane, which is far more precise;
- a plane is *stuff* only if it bounds the scene: almost no surface lies more than ``ghost_m``
  behind it (seen from the cameras). A shelf front or a sofa side is large and vertical but has
  a wall behind it; what lies within ``ghost_m`` behind a boundary is that boundary seen too deep
  (rendered depth puts a ghost layer a few cm under a floor) and takes its label;
- floor: the lowest horizontal boundary plane at least ``floor_below_camera`` under the mean
  camera height (a table top seen from above is a horizontal boundary of its own view cone, but
  it is only ~0.7 m under the eyes); ceiling: the highest one above the cameras; walls: vertical
  boundary planes. No visible floor simply yields no floor;
- a point joins a plane only if its normal agrees with the plane's, so table legs and sofa sides
  that touch the floor or a wall stay things;
- one wall per side: of walls facing the same way the largest is the wall; a smaller one just
  behind it is its ghost, one in front of it is the front of something standing against it (a
  shelf).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cloudstudio.segmentation.fusion import SurfaceCloud

FLOOR, WALL, CEILING = 1, 2, 3


@dataclass(frozen=True)
class StuffConfig:
    """Distances in voxels of the fused cloud unless named *_m (world units)."""

    inlier_voxels: float = 1.5         # RANSAC inlier distance
    assign_voxels: float = 0.6         # a point joins a stuff plane within this (a lamp's 3 cm base
                                       # is not floor; TSDF zero crossings are sub-voxel accurate)
    max_planes: int = 14
    min_plane_m2: float = 0.6          # smaller planes are furniture faces, not room boundaries
    angle_deg: float = 12.0            # horizontal / vertical tolerance
    behind_fraction: float = 0.01      # at most this fraction of all points may lie behind a boundary
    ghost_m: float = 0.0               # ... farther than this (or 3 inlier distances) behind it;
                                       # nearer is the surface itself seen too deep (rendered depth:
                                       # 0.25, see pipeline.rendered_depth_config; exact depth: 0)
    floor_below_camera_m: float = 1.0
    normal_agree: float = 0.5          # |cos| between point normal and plane normal to join it


@dataclass
class Plane:
    """n·x + d = 0 with n unit, oriented towards the cameras (free space); cls FLOOR/WALL/CEILING."""

    normal: np.ndarray
    d: float
    cls: int
    name: str
    area_m2: float


@dataclass
class StuffResult:
    """up (3,); planes; label (N,) uint8 class or 0; plane_index (N,) int (-1 = not stuff);
    outside (N,) bool: points behind a boundary plane (seen through a gap; dropped)."""

    up: np.ndarray
    planes: list[Plane] = field(default_factory=list)
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.uint8))
    plane_index: np.ndarray = field(default_factory=lambda: np.zeros(0, int))
    outside: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def ransac_planes(cloud: SurfaceCloud, cfg: StuffConfig) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """Greedy RANSAC: -> [(unit normal (3,), d, inlier indices)] largest first."""
    from cloudstudio.io.cameras import import_open3d

    o3d = import_open3d()
    thresh = cfg.inlier_voxels * cloud.voxel
    min_pts = max(50, int(cfg.min_plane_m2 / cloud.voxel ** 2 * 0.5))
    remaining = np.arange(len(cloud))
    out = []
    pcd = o3d.geometry.PointCloud()
    for _ in range(cfg.max_planes):
        if len(remaining) < min_pts:
            break
        pcd.points = o3d.utility.Vector3dVector(cloud.points[remaining])
        o3d.utility.random.seed(len(out))  # deterministic labels for the same input
        model, inl = pcd.segment_plane(thresh, 3, 200)
        inl = np.asarray(inl)
        if len(inl) < min_pts:
            break
        n = np.asarray(model[:3], float)
        s = np.linalg.norm(n)
        out.append((n / s, float(model[3]) / s, remaining[inl]))
        remaining = np.delete(remaining, inl)
    return out


def estimate_gravity(cloud: SurfaceCloud, c2w: np.ndarray, planes=None, angle_deg: float = 25.0) -> np.ndarray:
    """Up (3,) unit: the cameras' estimate, refined to the largest plane within ``angle_deg``."""
    from cloudstudio.io.dataset import estimate_up

    up = estimate_up(c2w)
    for n, _, inl in planes or []:
        c = float(n @ up)
        if abs(c) > np.cos(np.radians(angle_deg)) and len(inl) > 0:
            return n * np.sign(c)
    return up


def classify_stuff(cloud: SurfaceCloud, c2w: np.ndarray, cfg: StuffConfig = StuffConfig()) -> StuffResult:
    """Find floor / ceiling / walls in ``cloud`` (see the module docstring for the rules)."""
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    n_pts = len(cloud)
    res = StuffResult(np.zeros(3), [], np.zeros(n_pts, np.uint8), np.full(n_pts, -1), np.zeros(n_pts, bool))
    raw = ransac_planes(cloud, cfg) if n_pts else []
    up = estimate_gravity(cloud, c2w, raw)
    res.up = up
    if not raw:
        return res
    centres = c2w[:, :3, 3]
    cam_h = float(np.mean(centres @ up))
    thresh = cfg.inlier_voxels * cloud.voxel
    cands = []
    for n, d, inl in raw:
        side = np.sign(np.mean(centres @ n + d)) or 1.0
        n, d = n * side, d * side  # towards the cameras
        area = len(inl) * cloud.voxel ** 2
        behind = np.mean(cloud.points @ n + d < -max(3 * thresh, cfg.ghost_m))
        if area < cfg.min_plane_m2 or behind > cfg.behind_fraction:
            continue
        c = float(n @ up)
        h = -d / c if abs(c) > 0.5 else 0.0  # height along up of a horizontal plane: (h up).n = -d
        if c > np.cos(np.radians(cfg.angle_deg)) and cam_h - h >= cfg.floor_below_camera_m:
            cands.append((FLOOR, n, d, area, h))
        elif c < -np.cos(np.radians(cfg.angle_deg)) and h > cam_h:
            cands.append((CEILING, n, d, area, h))
        elif abs(c) < np.sin(np.radians(cfg.angle_deg)):
            cands.append((WALL, n, d, area, 0.0))
    cands = _one_wall_per_side(_one_floor_one_ceiling(cands), max(3 * thresh, cfg.ghost_m), cfg.angle_deg,
                               np.mean(centres, 0))
    best = np.full(n_pts, np.inf)
    thresh = cfg.assign_voxels * cloud.voxel
    for k, (cls, n, d, area, _) in enumerate(cands):
        dist = np.abs(cloud.points @ n + d)
        agree = np.abs(cloud.normals @ n) > cfg.normal_agree
        take = (dist < thresh) & agree & (dist < best)
        res.label[take] = cls
        res.plane_index[take] = k
        best[take] = dist[take]
        res.outside |= cloud.points @ n + d < -thresh
        if cfg.ghost_m > 0:  # the boundary's own surface, seen too deep
            ghost = (cloud.points @ n + d < 0) & (cloud.points @ n + d > -cfg.ghost_m) & (res.label == 0)
            res.label[ghost], res.plane_index[ghost] = cls, k
        name = {FLOOR: "floor", CEILING: "ceiling"}.get(cls, f"wall_{sum(c[0] == WALL for c in cands[:k]) + 1}")
        res.planes.append(Plane(n, d, cls, name, area))
    res.outside &= res.label == 0
    return res


def _one_wall_per_side(cands: list, gap: float, angle_deg: float, eye: np.ndarray) -> list:
    """Of wall candidates facing the same way, the largest is the wall; a smaller one is dropped
    (its points stay for the things) when it lies less than ``gap`` behind it (that wall seen too
    deep: both pass the boundary test, as what lies within the ghost band counts as the boundary)
    or anywhere in front of it: the front of something standing against the wall. Measured on
    room-shelf_wall-0: its shelf's front (0.7-1.3 m2, 0.2-0.36 m out, tilted up to 10 deg by
    rendered depth) had become a wall with a 15-minute field and with full-resolution views of
    the 5-minute one. (A front rising out of a wall that is itself seen, such as a chimney
    breast's, fails the boundary test already: the wall beside it lies behind it.) ``eye`` (3,):
    a point in free space (the cameras' centre); candidates are (cls, n, d, area, _)."""
    walls = sorted((c for c in cands if c[0] == WALL), key=lambda c: -c[3])
    cos = np.cos(np.radians(angle_deg))
    kept: list = []
    for c in walls:
        # (distance of c from the eye) - (of k): > 0 behind k, < 0 in front of it
        if not any(float(c[1] @ k[1]) > cos and float(c[1] @ eye + c[2]) - float(k[1] @ eye + k[2]) < gap
                   for k in kept):
            kept.append(c)
    return [c for c in cands if c[0] != WALL or any(c is k for k in kept)]


def _one_floor_one_ceiling(cands: list) -> list:
    """Keep one floor and one ceiling: the largest candidate (every candidate is already a boundary
    at least ``floor_below_camera_m`` under the eyes, so the others are the same surface seen as a
    second layer, as rendered depth a few cm off in some views gives, or low furniture)."""
    floors = [c for c in cands if c[0] == FLOOR]
    ceils = [c for c in cands if c[0] == CEILING]
    keep = [c for c in cands if c[0] == WALL]
    if floors:
        keep.insert(0, max(floors, key=lambda c: c[3]))
    if ceils:
        keep.insert(1 if floors else 0, max(ceils, key=lambda c: c[3]))
    return keep
