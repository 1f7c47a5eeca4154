"""Per-view targets of a DELETE edit: which pixels change, the depth and colour they get.

All geometry is in CAPTURE coordinates (the project's cameras, io.cameras conventions: c2w
(4, 4) float64, OpenCV axes, pixel-corner origin); depths returned are DISTANCES ALONG THE UNIT
PIXEL-CENTRE RAY in capture units (what nerf.render_api renders; the trainer's model units are
this times ``RayDataset.scale``).

For every training view k in whose image the object's box projects:
1. mask: the pixels whose surface (the field's depth, ``depth_of``) is the object (the labels'
   ``labels_at`` gives ``object_id``), or lies inside the object's box where no label is (floaters
   round its edges) and off every plane; grown by ``grow_px`` so contact shadows go with it;
2. edited depth (the surface behind): the room's fused surface without the object
   (``DeleteRegion.surface``, the label field's other samples) z-buffered into the view where it
   lands in the mask ("other views saw it"; where that surface lies on a plane, the ray's exact
   hit with the plane), else the nearest hit of the pixel's ray with the support and stuff planes
   (floor, walls, a table top within its extent) extended under the hole;
3. edited colour: each masked pixel's edited surface point is projected into every other
   training view; where that view sees the point (its z-buffer of all labelled samples, object
   included, agrees within a depth tolerance) and not through its own mask, its training pixel is
   taken; the per-pixel median over those views is the target. Only pixels no view saw are filled
   with OpenCV's inpainting (Telea) of the training image.

Thread affinity: any one thread. Cost: one render of each object-seeing view's box rectangle
(``depth_of``), a z-buffer of the labelled samples per view (numpy), no training.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from cloudstudio.io.cameras import Intrinsics, project

DEPTH_NONE, DEPTH_SURFACE, DEPTH_PLANE = 0, 1, 2
COLOUR_REPROJECTED, COLOUR_INPAINTED = 1, 2


@dataclass(frozen=True)
class Plane:
    """The plane n . x + d = 0 (capture frame); ``normal`` (3,) unit, pointing to the free side
    (where the cameras are). ``extent`` (2, 3) [min, max]: hits outside this box are ignored
    (a table top); None: unbounded (floor, walls, ceiling of a room seen from inside)."""

    normal: np.ndarray
    offset: float
    extent: np.ndarray | None = None
    name: str = ""

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance (K,) of points (K, 3), positive on the free side."""
        return np.asarray(points, np.float64) @ self.normal + self.offset


@dataclass
class DeleteRegion:
    """What is deleted, as plain data. ``box`` (2, 3) capture AABB [min, max] of the object;
    ``object_id`` its label; ``labels_at(points (K, 3)) -> (K,) int`` the label of world points
    (0 = none; the labels' nearest-sample lookup); ``surface`` (M, 3) the room's fused surface
    without the object; ``everything`` (N, 3) all labelled samples, object included (the
    visibility z-buffers); ``planes`` the support/stuff planes; ``voxel`` the samples' spacing;
    ``object_points`` (K, 3) the object's samples, projected into each view to catch thin parts
    (legs) the field's depth misses."""

    box: np.ndarray
    object_id: int
    labels_at: Callable[[np.ndarray], np.ndarray]
    surface: np.ndarray
    everything: np.ndarray
    planes: list[Plane] = field(default_factory=list)
    voxel: float = 0.02
    object_points: np.ndarray | None = None  # (K, 3) the object's own labelled samples


@dataclass
class ViewTargets:
    """Targets of training view ``view``: mask (H, W) bool changed pixels; depth (H, W) float32
    ray distance, capture units, 0 = no depth target; rgb (H, W, 3) float32 [0, 1] (the
    training image outside the mask); depth_source / colour_source (H, W) uint8 (DEPTH_* and
    COLOUR_* codes) for reports and tests."""

    view: int
    mask: np.ndarray
    depth: np.ndarray
    rgb: np.ndarray
    depth_source: np.ndarray
    colour_source: np.ndarray


def _box_corners(box: np.ndarray) -> np.ndarray:
    lo, hi = np.asarray(box, np.float64)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def box_rectangle(box: np.ndarray, intr: Intrinsics, c2w: np.ndarray, margin: int) -> tuple[int, int, int, int] | None:
    """(row0, row1, col0, col1) of the image rectangle the box projects into (grown by ``margin``
    px, clipped), the whole image when a corner is behind the camera, None when it is not seen."""
    uv, z = project(_box_corners(box), c2w, intr.without_distortion())
    if (z <= 0).all():
        return None
    if (z <= 0).any():
        return 0, intr.height, 0, intr.width
    c0, r0 = np.floor(uv.min(0)).astype(int) - margin
    c1, r1 = np.ceil(uv.max(0)).astype(int) + margin
    r0, r1, c0, c1 = max(r0, 0), min(r1, intr.height), max(c0, 0), min(c1, intr.width)
    return None if r0 >= r1 or c0 >= c1 else (r0, r1, c0, c1)


def ray_directions(intr: Intrinsics, c2w: np.ndarray) -> np.ndarray:
    """Unit pixel-centre ray directions (H, W, 3) float64, world frame."""
    from cloudstudio.io.cameras import pixel_rays

    return pixel_rays(intr.without_distortion(), c2w, undistort=False)[1]


def zbuffer(points: np.ndarray, intr: Intrinsics, c2w: np.ndarray, fill: int = 2) -> np.ndarray:
    """(H, W) float32 z-depth of the nearest of ``points`` (K, 3) per pixel, inf where none. The
    samples are splatted to one pixel each, then holes up to ``fill`` px wide are closed with a
    3x3 minimum and pixels lying more than 5 % behind their 3x3 minimum (background seen between
    foreground samples) take that minimum."""
    from scipy.ndimage import minimum_filter

    h, w = intr.height, intr.width
    zb = np.full(h * w, np.inf, np.float32)
    if len(points):
        uv, z = project(points, c2w, intr.without_distortion())
        ok = (z > 0) & np.isfinite(uv).all(1)
        uv, z = uv[ok], z[ok]
        c, r = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < h)
        idx, z = r[ok] * w + c[ok], z[ok]
        order = np.argsort(-z, kind="stable")  # nearest written last: it wins
        zb[idx[order]] = z[order]
    zb = zb.reshape(h, w)
    for _ in range(fill):
        zb = np.where(np.isinf(zb), minimum_filter(zb, 3, mode="nearest"), zb)
    low = minimum_filter(zb, 3, mode="nearest")
    return np.where(zb > low * 1.05, low, zb).astype(np.float32)


def plane_depth(origin: np.ndarray, dirs: np.ndarray, planes: Sequence[Plane], tol: float) -> np.ndarray:
    """(P,) float64 distance along unit rays (origin (3,), dirs (P, 3)) to the nearest plane they
    reach from its free side (within its extent, ``tol`` slack); inf when none."""
    best = np.full(len(dirs), np.inf)
    for pl in planes:
        denom = dirs @ pl.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -(origin @ pl.normal + pl.offset) / denom
        ok = (denom < -1e-9) & (t > 0)
        if pl.extent is not None:
            hit = origin + dirs * np.where(ok, t, 0)[:, None]
            ok &= ((hit >= pl.extent[0] - tol) & (hit <= pl.extent[1] + tol)).all(1)
        best = np.where(ok & (t < best), t, best)
    return best


def object_mask(region: DeleteRegion, points: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(K,) bool: which surface points (K, 3) are the object (see the module docstring)."""
    ids = np.asarray(region.labels_at(points))
    lo, hi = np.asarray(region.box) - region.voxel, np.asarray(region.box)[1] + region.voxel
    inside = ((points >= lo[0]) & (points <= hi)).all(1)
    off_planes = np.ones(len(points), bool)
    for pl in region.planes:
        off_planes &= np.abs(pl.distance(points)) > 1.5 * region.voxel
    return valid & ((ids == region.object_id) | (inside & (ids == 0) & off_planes))


def _grow(mask: np.ndarray, px: int) -> np.ndarray:
    import cv2

    if px <= 0 or not mask.any():
        return mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return cv2.dilate(mask.astype(np.uint8), kernel) > 0


def _unoccluded_samples(region: DeleteRegion, intr: Intrinsics, c2w: np.ndarray, rows: np.ndarray,
                        cols: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(H, W) bool: pixels where one of the object's samples projects in front of (or on) the
    field's surface ``t`` (ray distances at rows, cols); the labels projected into the view."""
    from cloudstudio.io.geometry import ray_lengths

    out = np.zeros((intr.height, intr.width), bool)
    if region.object_points is None or not len(region.object_points):
        return out
    z_field = np.full((intr.height, intr.width), -np.inf)
    z_field[rows, cols] = t / ray_lengths(intr)[rows, cols]
    zb = zbuffer(region.object_points, intr, c2w, fill=1)
    return np.isfinite(zb) & (zb <= z_field * 1.03 + 2 * region.voxel)


def view_masks(region: DeleteRegion, cameras: Sequence[tuple[Intrinsics, np.ndarray]],
               depth_of: Callable[[int, np.ndarray, np.ndarray], np.ndarray], grow_px: int
               ) -> dict[int, np.ndarray]:
    """{view: (H, W) bool grown mask} of the views whose mask is not empty. ``depth_of(view,
    rows (K,), cols (K,)) -> (K,) ray distance`` renders the field at those pixels."""
    masks = {}
    for k, (intr, c2w) in enumerate(cameras):
        rect = box_rectangle(region.box, intr, c2w, margin=grow_px + 2)
        if rect is None:
            continue
        r0, r1, c0, c1 = rect
        rows, cols = np.mgrid[r0:r1, c0:c1]
        rows, cols = rows.ravel(), cols.ravel()
        t = np.asarray(depth_of(k, rows, cols), np.float64)
        dirs = ray_directions(intr, c2w)[rows, cols]
        valid = np.isfinite(t) & (t > 0)
        pts = c2w[:3, 3] + dirs * np.where(valid, t, 0)[:, None]
        hit = object_mask(region, pts, valid)
        m = np.zeros((intr.height, intr.width), bool)
        m[rows[hit], cols[hit]] = True
        m |= _unoccluded_samples(region, intr, c2w, rows, cols, np.where(valid, t, np.inf))
        if not m.any():
            continue
        masks[k] = _grow(m, grow_px)
    return masks


def edited_depth(region: DeleteRegion, intr: Intrinsics, c2w: np.ndarray, mask: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(depth (H, W) float32 ray distance, 0 = none; source (H, W) uint8 DEPTH_*) inside ``mask``:
    the fused surface without the object where it lands there, else the planes."""
    from cloudstudio.io.geometry import ray_lengths

    rows, cols = np.nonzero(mask)
    zb = zbuffer(region.surface, intr, c2w)
    t_surf = (zb * ray_lengths(intr))[rows, cols]
    dirs = ray_directions(intr, c2w)[rows, cols]
    t_plane = plane_depth(c2w[:3, 3], dirs, region.planes, 2 * region.voxel)
    # a surface sample beyond the plane was seen through a gap; one on it (within the splat's
    # error) is the plane: the ray's exact hit with it is kept. Only a surface clearly in front
    # of every plane (another object behind the deleted one) keeps its own depth.
    tol = 2 * region.voxel + 0.03 * np.where(np.isfinite(t_plane), t_plane, 0)
    seen = np.isfinite(t_surf)
    use_surf = seen & ~(t_surf > t_plane - tol)
    t = np.where(use_surf, t_surf, t_plane)
    depth = np.zeros(mask.shape, np.float32)
    source = np.zeros(mask.shape, np.uint8)
    ok = np.isfinite(t)
    depth[rows[ok], cols[ok]] = t[ok]
    source[rows[ok], cols[ok]] = np.where(seen[ok], DEPTH_SURFACE, DEPTH_PLANE)
    return depth, source


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Colours (K, 3) of ``image`` (H, W, 3) at pixel positions uv (K, 2) (corner origin)."""
    h, w = image.shape[:2]
    x = np.clip(uv[:, 0] - 0.5, 0, w - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, h - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


class _Visibility:
    """Per view, lazily: the z-buffer of every labelled sample (what the capture saw there)."""

    def __init__(self, region: DeleteRegion, cameras) -> None:
        self.region, self.cameras, self.cache = region, cameras, {}

    def __call__(self, j: int) -> np.ndarray:
        if j not in self.cache:
            intr, c2w = self.cameras[j]
            self.cache[j] = zbuffer(self.region.everything, intr, c2w)
        return self.cache[j]


def reprojected_colour(points: np.ndarray, view: int, cameras, images, masks: dict[int, np.ndarray],
                       visible: _Visibility, tol: float) -> np.ndarray:
    """(P, 3) float32 median colour of world points (P, 3) over the other views that see them
    (module docstring, step 3); NaN where none does."""
    samples = []
    for j, (intr, c2w) in enumerate(cameras):
        if j == view:
            continue
        uv, z = project(points, c2w, intr.without_distortion())
        ok = (z > 0) & np.isfinite(uv).all(1)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < intr.width) & (uv[:, 1] >= 0) & (uv[:, 1] < intr.height)
        if not ok.any():
            continue
        uv = np.where(ok[:, None], uv, 0.0)
        c = np.clip(np.floor(uv[:, 0]).astype(int), 0, intr.width - 1)
        r = np.clip(np.floor(uv[:, 1]).astype(int), 0, intr.height - 1)
        zb = visible(j)[r, c]
        ok &= np.abs(zb - z) < tol + 0.02 * z
        if j in masks:
            ok &= ~masks[j][r, c]
        if not ok.any():
            continue
        col = np.full((len(points), 3), np.nan, np.float32)
        col[ok] = _bilinear(images[j], uv[ok])
        samples.append(col)
    if not samples:
        return np.full((len(points), 3), np.nan, np.float32)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices stay NaN
        return np.nanmedian(np.stack(samples), axis=0).astype(np.float32)


def inpaint(image: np.ndarray, holes: np.ndarray, radius: int = 3) -> np.ndarray:
    """``image`` (H, W, 3) float32 [0, 1] with ``holes`` (H, W) bool filled by cv2.inpaint (Telea)."""
    import cv2

    if not holes.any():
        return image
    u8 = np.clip(np.round(image * 255), 0, 255).astype(np.uint8)
    out = cv2.inpaint(u8, holes.astype(np.uint8), radius, cv2.INPAINT_TELEA)
    return np.where(holes[..., None], out.astype(np.float32) / 255.0, image).astype(np.float32)


def delete_targets(region: DeleteRegion, cameras: Sequence[tuple[Intrinsics, np.ndarray]],
                   images: Sequence[np.ndarray], depth_of: Callable[[int, np.ndarray, np.ndarray], np.ndarray],
                   grow_px: int | None = None, progress: Callable[[int, int], None] | None = None
                   ) -> list[ViewTargets]:
    """ViewTargets of every training view the deletion changes (module docstring).

    ``cameras`` [(Intrinsics, c2w (4, 4))] and ``images`` [(H, W, 3) float32 [0, 1]] are the
    training views (capture frame); ``depth_of(view, rows, cols)`` the field's ray distances
    there; ``grow_px`` the mask growth (default 1 % of the larger image side, at least 2 px);
    ``progress(done, total)`` after each view."""
    box = np.asarray(region.box, np.float64)
    if box.shape != (2, 3) or not np.isfinite(box).all() or (box[1] < box[0]).any():
        raise ValueError(f"the object's box must be a finite (2, 3) [min, max], got {box.tolist()}")
    if len(cameras) != len(images):
        raise ValueError(f"{len(cameras)} cameras but {len(images)} images")
    if grow_px is None:
        grow_px = max(2, round(0.01 * max(cameras[0][0].width, cameras[0][0].height))) if cameras else 2
    masks = view_masks(region, cameras, depth_of, grow_px)
    visible = _Visibility(region, cameras)
    out = []
    for n, (k, mask) in enumerate(sorted(masks.items())):
        intr, c2w = cameras[k]
        depth, dsrc = edited_depth(region, intr, c2w, mask)
        rgb = np.array(images[k], np.float32, copy=True)
        csrc = np.zeros(mask.shape, np.uint8)
        with_depth = mask & (depth > 0)
        rows, cols = np.nonzero(with_depth)
        pts = c2w[:3, 3] + ray_directions(intr, c2w)[rows, cols] * depth[rows, cols, None]
        col = reprojected_colour(pts, k, cameras, images, masks, visible, 2 * region.voxel)
        seen = np.isfinite(col).all(1)
        rgb[rows[seen], cols[seen]] = col[seen]
        csrc[rows[seen], cols[seen]] = COLOUR_REPROJECTED
        holes = mask & (csrc == 0)
        rgb = inpaint(rgb, holes)
        csrc[holes] = COLOUR_INPAINTED
        out.append(ViewTargets(k, mask, depth, rgb, dsrc, csrc))
        if progress is not None:
            progress(n + 1, len(masks))
    return out
