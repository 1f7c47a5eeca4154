"""Object-centred captures (a phone walked round a cup on a table): the main object apart from
what it stands on, in capture units of unknown scale.

The room pipeline (segmentation.pipeline) measures in metres (a floor 1 m under the eyes, 0.6 m^2
walls, 0.3 m objects on tables); a COLMAP or transforms.json capture has an arbitrary scale, so
here every size is relative to the capture itself (ObjectCentricConfig, in capture radii):
- the focus point is the point nearest to every camera's optical axis (least squares); the
  capture radius is the median camera-to-focus distance. Depth beyond ``depth_max_radii`` radii
  is background and is not fused; the voxel is ``voxel_radii`` radii;
- only depth that other views confirm is fused (``consistent_views``: a briefly trained field
  renders plain surfaces as fog at a different depth in every view);
- the support (a table or the floor) is found by RANSAC among the points within
  ``support_reach_radii`` of the focus, with an inlier distance of ``plane_tol_radii`` (rendered
  depth of a briefly trained field is noisy, a voxel is too tight): the plane nearest below the
  focus point, on the cameras' side, within ``angle_deg`` of the up hint (``up_hint``: the normal
  of the ring of cameras), or none; the support's normal becomes up. Every fused point within the
  inlier distance of that plane is support;
- other large planes of the rest of the cloud are stuff: walls (vertical), a floor below the
  support, a ceiling above the cameras (a level plane between the support and the cameras is a
  table top: a thing);
- what lies more than ``lift_radii`` above the support is cut into components of
  ``link_voxels``-sized cells (26-connected, so gaps of noisy depth up to about that many voxels
  are bridged). The main object is the component with the most points near the vertical line
  through the focus point (within ``core_radii``); components inside its footprint (fragments
  of it, such as a handle or a noisy rim) join it; the others are objects too unless they are
  tiny (fewer than ``min_voxels`` cells, or under ``min_object_fraction`` of the main object's
  points), mostly under the support, or farther than ``object_reach_radii`` from the focus' vertical
  line (background): those stay unlabelled.

Output: a PanopticScene (segment 1 "support", stuff class floor; then "main_object" and the
other things, class object) whose label field answers any view like the room pipeline's does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cloudstudio.segmentation.fusion import DepthSource, FusionConfig, SurfaceCloud, fuse
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import PanopticScene, Segment, colour_for
from cloudstudio.segmentation.stuff import CEILING, FLOOR, WALL, StuffConfig, ransac_planes
from cloudstudio.segmentation.things import OBJECT, cell_components, up_frame


@dataclass(frozen=True)
class ObjectCentricConfig:
    """Lengths in capture radii (median camera-to-focus distance), areas in radii squared."""

    voxel_radii: float = 1 / 150
    depth_max_radii: float = 2.5
    angle_deg: float = 45.0              # a level plane is within this of the up hint (a ring
                                         # of cameras is often tilted 30-40 degrees to the table)
    plane_tol_radii: float = 0.012       # RANSAC inlier distance
    support_reach_radii: float = 1.0     # the support is searched among points this near the focus
    min_plane_radii2: float = 0.05       # smallest support plane
    min_stuff_radii2: float = 0.5        # smallest wall / floor / ceiling plane
    agree_rel: float = 0.03              # depth agreement between views (relative)
    min_agree: int = 2                   # a pixel is fused when this many other views agree (at
                                         # most all the others: 1 of 2 views, none of 1)
    lift_radii: float = 0.02             # object points lie higher than this over the support
    link_voxels: float = 6.0             # component cell size, in voxels
    core_radii: float = 0.25             # the main object has most points this near the focus line
    footprint_margin: float = 0.3        # a component within its footprint grown by this joins it
    min_object_fraction: float = 0.03    # of the main object's points; smaller things are dropped
    min_voxels: int = 50                 # cells of voxel size; smaller things are dropped
    object_reach_radii: float = 1.0      # other things lie this near the focus' vertical line
    max_planes: int = 8                  # RANSAC planes tried, near the focus and in the rest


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


def capture_frame(c2w: np.ndarray, depth_hint: float | None = None) -> tuple[np.ndarray, float]:
    """(focus point (3,), capture radius: median camera-to-focus distance) of cameras (V,4,4).
    Where the optical axes are (nearly) parallel (one camera, or a straight dolly) there is no
    such point: the focus is then ``depth_hint`` (capture units, default 1) ahead of the mean
    camera along the mean axis."""
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    axes = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    if cameras_converge(c2w):
        focus = focus_point(c2w)
    else:
        mean_axis = axes.mean(0) / np.linalg.norm(axes.mean(0))
        focus = c2w[:, :3, 3].mean(0) + (depth_hint or 1.0) * mean_axis
    radius = float(np.median(np.linalg.norm(c2w[:, :3, 3] - focus, axis=1)))
    return focus, radius if radius > 1e-9 else float(depth_hint or 1.0)


def cameras_converge(c2w: np.ndarray) -> bool:
    """Whether the optical axes of cameras (V,4,4) are at least a few degrees apart."""
    axes = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    return len(axes) > 1 and float(np.linalg.svd(axes - axes.mean(0), compute_uv=False)[0]) > 0.05


def _median_depth(source: DepthSource) -> float | None:
    """Median positive depth over the source's views (capture units), or None."""
    d = [v[1][v[1] > 0] for v in source.views()]
    d = np.concatenate([x for x in d if len(x)] or [np.zeros(0)])
    return float(np.median(d)) if len(d) else None


def segment_object_centric(source: DepthSource, c2w: np.ndarray,
                           config: ObjectCentricConfig = ObjectCentricConfig()
                           ) -> tuple[PanopticScene, dict[str, float]]:
    """Fuse ``source``'s views and label them -> (PanopticScene, {"fusion", "segment": seconds,
    "voxel", "radius", "depth_max": capture units, "points": fused points}); see the module docstring.
    ``c2w`` (V,4,4): the cameras of the capture (for the focus point and up)."""
    t0 = time.perf_counter()
    focus, radius = capture_frame(c2w)
    if not cameras_converge(c2w):
        focus, radius = capture_frame(c2w, _median_depth(source))
    voxel = radius * config.voxel_radii
    views = list(source.views())
    agree = min(config.min_agree, len(views) - 1)  # two views can only confirm each other once
    if agree > 0:
        views = consistent_views(views, config.agree_rel, agree)
    # depth_max already bounds an object capture (in radii of the camera ring); the room rule's box
    # (FusionConfig.box_margin) is left out so bench panoptic-real's measured settings stand
    cloud = fuse(_Views(views), FusionConfig(voxel=voxel, depth_max=config.depth_max_radii * radius,
                                             box_margin=None))
    t1 = time.perf_counter()
    scene = segment_cloud(cloud, c2w, config)
    return scene, {"fusion": t1 - t0, "segment": time.perf_counter() - t1, "voxel": voxel, "radius": radius,
                   "depth_max": config.depth_max_radii * radius, "points": float(len(cloud))}


class _Views:
    """A DepthSource over a list of views."""

    def __init__(self, views: list) -> None:
        self._views = views

    def views(self):
        return iter(self._views)


def consistent_views(views: list, rel: float = 0.03, min_agree: int = 2) -> list:
    """The views (rgb, z-depth (H,W), Intrinsics, c2w) with depth 0 where fewer than
    ``min_agree`` other views confirm it: the pixel's surface point, projected into another view,
    lands on a pixel whose depth is within ``rel`` (relative) of the point's depth there.

    A briefly trained field's median depth on plain surfaces is fog: each view puts it elsewhere
    (the cup capture after 300 steps: the rendered depth at COLMAP points is a median 12x theirs),
    while a real surface is where every view sees it; fusing only what others confirm is the
    geometric consistency check of multi-view stereo. A view occluded there neither confirms nor
    refutes. Cost: V*(V-1) reprojections of H*W points."""
    from cloudstudio.io.geometry import backproject

    out = []
    for i, (rgb, depth, intr, c2w) in enumerate(views):
        hit = np.flatnonzero(np.asarray(depth).reshape(-1) > 0)
        world = backproject(np.asarray(depth, np.float32), intr, c2w)  # row-major order of ``hit``
        agree = np.zeros(len(hit), np.int32)
        for j, (_, dj, ij, mj) in enumerate(views):
            if j != i:
                agree += _confirmed(world, dj, ij, mj, rel)
        keep = np.zeros(depth.size, bool)
        keep[hit[agree >= min_agree]] = True
        out.append((rgb, np.where(keep.reshape(depth.shape), depth, 0).astype(np.float32), intr, c2w))
    return out


def _confirmed(world: np.ndarray, depth: np.ndarray, intr, c2w: np.ndarray, rel: float) -> np.ndarray:
    """(K,) bool: world points (K,3) whose z-depth in the view (``depth`` (H,W), 0 = none) agrees
    with the view's depth at the pixel they project to, within ``rel``."""
    cam = (world - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[:, 2]
    front = z > 1e-9
    u = np.full(len(z), -1, np.int64)
    v = np.full(len(z), -1, np.int64)
    u[front] = np.floor(intr.fx * cam[front, 0] / z[front] + intr.cx).astype(np.int64)
    v[front] = np.floor(intr.fy * cam[front, 1] / z[front] + intr.cy).astype(np.int64)
    ok = front & (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    out = np.zeros(len(z), bool)
    d = depth[v[ok], u[ok]]
    out[ok] = (d > 0) & (np.abs(d - z[ok]) <= rel * z[ok])
    return out


def segment_cloud(cloud: SurfaceCloud, c2w: np.ndarray,
                  config: ObjectCentricConfig = ObjectCentricConfig()) -> PanopticScene:
    """Label a fused surface ``cloud`` of an object-centred capture with cameras ``c2w`` (V,4,4)
    (see the module docstring); the label field's voxel is ``cloud.voxel``."""
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    focus, radius = capture_frame(c2w, None if cameras_converge(c2w) else cloud.voxel / config.voxel_radii)
    seg = np.zeros(len(cloud), np.int32)
    segments: list[Segment] = []
    up, height = up_hint(c2w, focus), None
    support = find_support(cloud, c2w[:, :3, 3], focus, radius, up, config) if len(cloud) else None
    if support is not None:
        n, d = support
        up, height = n, cloud.points @ n + d
        seg[np.abs(height) <= config.plane_tol_radii * radius] = 1
        segments.append(Segment(1, FLOOR, "support", colour_for(1)))
    _other_stuff(cloud, seg, segments, up, radius, height, c2w[:, :3, 3], config)
    rest = seg == 0
    if height is not None:
        rest &= height > config.lift_radii * radius
    _things(cloud.points, rest, height, focus, up, radius, cloud.voxel, config, seg, segments)
    return PanopticScene(LabelField(cloud.points, seg, cloud.voxel), segments, up)


def up_hint(c2w: np.ndarray, focus: np.ndarray) -> np.ndarray:
    """(3,) unit guess of world up. A phone walked round an object moves on a (tilted) ring above
    it, so the normal of the plane of the camera centres, turned towards the cameras, is up; that
    holds even where the images are stored rotated and the cameras' own down axes (what
    io.dataset.estimate_up reads) are 90 degrees off. Where the centres do not span a plane (a
    line, a few cameras) estimate_up is used, and where the down axes cancel out, the mean
    direction from the focus to the cameras."""
    from cloudstudio.io.dataset import estimate_up

    centres = c2w[:, :3, 3]
    towards = np.mean(centres - focus, axis=0)
    if len(centres) >= 3:
        _, sv, vt = np.linalg.svd(centres - centres.mean(0))
        if sv[1] > 0.25 * sv[0]:
            return vt[2] if vt[2] @ towards >= 0 else -vt[2]
    try:
        return estimate_up(c2w)
    except ValueError:
        n = np.linalg.norm(towards)
        return towards / n if n > 1e-12 else np.array([0.0, 0.0, 1.0])


def _sub_cloud(cloud: SurfaceCloud, idx: np.ndarray) -> SurfaceCloud:
    return SurfaceCloud(cloud.points[idx], cloud.colors[idx], cloud.normals[idx], cloud.voxel)


def _planes(cloud: SurfaceCloud, idx: np.ndarray, radius: float, min_area: float, max_planes: int,
            config: ObjectCentricConfig) -> list[tuple[np.ndarray, float, np.ndarray]]:
    """RANSAC planes among points ``idx`` of ``cloud``: [(unit normal, d, inlier indices into the
    cloud)], largest first; each plane covers at least ``min_area`` (capture units squared)."""
    if len(idx) < 3:
        return []
    cfg = StuffConfig(inlier_voxels=config.plane_tol_radii * radius / cloud.voxel, min_plane_m2=min_area,
                      max_planes=max_planes)
    return [(n, d, idx[inl]) for n, d, inl in ransac_planes(_sub_cloud(cloud, idx), cfg)]


def find_support(cloud: SurfaceCloud, centres: np.ndarray, focus: np.ndarray, radius: float, up: np.ndarray,
                 config: ObjectCentricConfig = ObjectCentricConfig()) -> tuple[np.ndarray, float] | None:
    """(unit normal towards the cameras, d) of the plane the object stands on (n . x + d = height
    over it), or None: the RANSAC plane of the points near the focus nearest below the focus,
    among those within ``angle_deg`` of ``up`` with the focus and the cameras on the same side.
    None rather than a tilted plane: where a briefly trained field shows only the object (the
    floor rendered as distant fog), the planes found are the object's own faces. ``centres``
    (V,3) camera centres."""
    near = np.flatnonzero(np.linalg.norm(cloud.points - focus, axis=1) <= config.support_reach_radii * radius)
    planes = _planes(cloud, near, radius, config.min_plane_radii2 * radius ** 2, config.max_planes, config)
    cands = []
    for n, d, _ in planes:
        side = np.sign(np.mean(centres @ n + d)) or 1.0
        n, d = n * side, d * side
        h = float(focus @ n + d)  # height of the focus point over the plane
        if h > 0 and float(n @ up) >= np.cos(np.radians(config.angle_deg)):
            cands.append((h, (n, d)))
    return min(cands, key=lambda c: c[0])[1] if cands else None


def _other_stuff(cloud: SurfaceCloud, seg: np.ndarray, segments: list[Segment], up: np.ndarray, radius: float,
                 height: np.ndarray | None, centres: np.ndarray, config: ObjectCentricConfig) -> None:
    """Large planes among the unlabelled points: walls (within ``angle_deg`` of vertical), a floor
    below the support, a ceiling above the cameras (``centres`` (V,3)); written into ``seg`` and
    ``segments``. ``height`` (N,): over the support, or None without one."""
    free = np.flatnonzero(seg == 0)
    cam_h = None if height is None else np.median(centres @ up)
    sin_tol, cos_tol = np.sin(np.radians(config.angle_deg)), np.cos(np.radians(config.angle_deg))
    for n, d, inl in _planes(cloud, free, radius, config.min_stuff_radii2 * radius ** 2, config.max_planes, config):
        inl = inl[seg[inl] == 0]
        if abs(n @ up) < sin_tol:
            cls, name = WALL, "wall"
        elif abs(n @ up) >= cos_tol and height is not None and np.median(height[inl]) < -config.lift_radii * radius:
            cls, name = FLOOR, "floor"
        elif abs(n @ up) >= cos_tol and cam_h is not None and np.median(cloud.points[inl] @ up) > cam_h:
            cls, name = CEILING, "ceiling"
        else:
            continue  # slanted, or level between the support and the cameras (a table top): a thing
        sid = len(segments) + 1
        seg[inl] = sid
        segments.append(Segment(sid, cls, f"{name}_{sid}", colour_for(sid)))


def _things(points: np.ndarray, mask: np.ndarray, height: np.ndarray | None, focus: np.ndarray, up: np.ndarray,
            radius: float, voxel: float, config: ObjectCentricConfig, seg: np.ndarray, segments: list[Segment]) -> None:
    """Components of the masked points -> things; see the module docstring for the main object.
    ``height`` (N,): over the support (None without one)."""
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return
    comp = cell_components(np.floor(points[idx] / (config.link_voxels * voxel)).astype(np.int64))
    groups = [idx[comp == k] for k in range(comp.max() + 1)]
    frame = up_frame(up)
    local = (points - focus) @ frame.T  # x, y across the support, z along up; focus at 0
    main_k = main_component(groups, local, config.core_radii * radius)
    parts = [k for k in range(len(groups)) if k == main_k or
             _inside_footprint(local[groups[k]], local[groups[main_k]], config.footprint_margin)]
    main = np.concatenate([groups[k] for k in parts])
    others = [g for k, g in enumerate(groups) if k not in parts]
    min_pts = config.min_object_fraction * len(main)
    others = [g for g in others if len(g) >= min_pts and _n_cells(points[g], voxel) >= config.min_voxels
              and _in_scene(local[g], None if height is None else height[g], config.object_reach_radii * radius)]
    for rank, g in enumerate([main] + sorted(others, key=len, reverse=True)):
        sid = len(segments) + 1
        seg[g] = sid
        segments.append(Segment(sid, OBJECT, "main_object" if rank == 0 else f"object_{rank}", colour_for(sid)))


def main_component(groups: list[np.ndarray], local: np.ndarray, core: float) -> int:
    """Index of the group with the most points within ``core`` of the vertical line through the
    focus (``local`` (N,3): points in the support frame, focus at the origin); when none has
    any, the group whose nearest point is nearest the focus."""
    near = [int(np.sum(np.hypot(local[g, 0], local[g, 1]) <= core)) for g in groups]
    if max(near) > 0:
        return int(np.argmax(near))
    return int(np.argmin([np.min(np.linalg.norm(local[g], axis=1)) for g in groups]))


def _inside_footprint(part: np.ndarray, main: np.ndarray, margin: float) -> bool:
    """Whether most of ``part`` (K,3 support-frame points) lies within the horizontal box of
    ``main`` grown by ``margin`` of its size (a fragment of the main object, not a neighbour)."""
    lo, hi = main[:, :2].min(0), main[:, :2].max(0)
    grow = margin * (hi - lo)
    inside = np.all((part[:, :2] >= lo - grow) & (part[:, :2] <= hi + grow), axis=1)
    top = main[:, 2].max() + margin * (main[:, 2].max() - main[:, 2].min())
    return bool(np.mean(inside & (part[:, 2] <= top)) > 0.5)


def _in_scene(part: np.ndarray, height: np.ndarray | None, reach: float) -> bool:
    """Whether a component (K,3 support-frame points, focus at the origin; ``height`` (K,) over
    the support or None) is a thing of the captured scene: its median point within ``reach`` of
    the focus' vertical line and over the support (one mostly under it is the floor beyond a
    table's edge, one far out is background the cameras only glimpse)."""
    mid = np.median(part, axis=0)
    return bool(np.hypot(mid[0], mid[1]) <= reach and (height is None or np.median(height) > 0))


def _n_cells(points: np.ndarray, voxel: float) -> int:
    return len(np.unique(np.floor(points / voxel).astype(np.int64), axis=0))
