"""Split 3D clusters where 2D segment boundaries agree across views (DESIGN §5 step 3).

Two pieces of furniture that touch (a side table against a sofa's arm) are one voxel component;
geometry alone cannot part them, but they differ in colour, and a 2D segmentation of every view
draws a boundary between them IN THE SAME 3D PLACE in every view, while boundaries inside one
object (texture, shading, a segmentation's whims) move from view to view.

Method:
1. each view's colour image (captured or rendered) is median-filtered (procedural confetti and
   small print are not object boundaries) and cut into regions by OpenCV's graph segmentation
   (Felzenszwalb-Huttenlocher, ``cv2.ximgproc.segmentation``), or by a user's own 2D model
   plugged in as a *proposer* (segmentation.proposals);
2. every 3D surface point of a thing is projected into each view; it is *seen* there when the
   view's depth at that pixel agrees with its z within ``visible_voxels`` (occlusion test) and
   then carries that view's region id;
3. neighbouring points (within ``neighbour_voxels``) are linked when at least ``min_views`` views
   see both ends and fewer than ``cut_fraction`` of those put them in different regions (a link
   no view vouches for, such as the hidden contact between two pieces of furniture, links
   nothing: it would leak one part into the other);
4. the connected components of the links are the seeds of the parts; the points the links left
   out join a neighbouring part by colour (seeded region growing over the neighbour links);
   parts smaller than ``min_part_voxels`` / ``min_part_fraction`` go to the neighbouring part
   they share most links with; two large parts whose mean colours (CIE Lab of the fused surface)
   differ by less than ``min_delta_e``, or share one hue (``max_hue_deg``), are joined again
   (same material: a split there would be texture or shading, not two objects).

Inputs: points (N,3) world, colours (N,3) in [0,1], the cluster index arrays, views
(rgb uint8 (H,W,3), z-depth (H,W) float32 0 = none, Intrinsics, c2w (4,4) OpenCV axes). Output: a
list of index arrays (each part of each cluster). Hand-written glue: OpenCV segments the images,
scipy links and labels the points; what is specific here is the multi-view vote.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Split2DConfig:
    enabled: bool = True
    max_views: int = 16
    median: int = 5                 # median filter size (px at 320x240; scaled with the image)
    sigma: float = 0.8              # graph segmentation: Gaussian pre-smoothing
    k: float = 100.0                # graph segmentation: larger = bigger regions
    min_region_fraction: float = 0.004  # of the image's pixels (300 px at 320x240)
    visible_voxels: float = 2.0
    neighbour_voxels: float = 1.8
    min_views: int = 2
    cut_fraction: float = 0.6
    erode_ratio: float = 0.7
    min_seed_voxels: int = 60
    min_part_voxels: int = 150
    min_part_fraction: float = 0.08
    min_delta_e: float = 14.0      # Lab chroma distance (a, b) between two objects' mean colours
    max_hue_deg: float = 8.0       # ... or their hue angles differ by less (same_material)
    min_chroma: float = 10.0       # ... when both are this saturated
    boundary_px: int = 1            # pixels this close to a region boundary count as "different"


BOUNDARY = -2  # region id of boundary pixels; -1 = not seen


def region_labels(rgb: np.ndarray, cfg: Split2DConfig) -> np.ndarray:
    """(H,W) int32 graph-segmentation region id of each pixel of one view."""
    import cv2

    h, w = rgb.shape[:2]
    m = max(3, int(round(cfg.median * w / 320)) | 1)
    img = cv2.medianBlur(np.ascontiguousarray(rgb), m)
    seg = cv2.ximgproc.segmentation.createGraphSegmentation(
        cfg.sigma, cfg.k, max(20, int(cfg.min_region_fraction * h * w)))
    lab = seg.processImage(img).astype(np.int32)
    if cfg.boundary_px > 0:  # a boundary pixel belongs to neither side: see the module docstring
        edge = np.zeros(lab.shape, bool)
        edge[:, 1:] |= lab[:, 1:] != lab[:, :-1]
        edge[1:] |= lab[1:] != lab[:-1]
        k = 2 * cfg.boundary_px + 1
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        lab[edge] = BOUNDARY
    return lab


def view_labels(points: np.ndarray, views: list, voxel: float, cfg: Split2DConfig,
                proposer=None) -> np.ndarray:
    """(V,N) int32 region id of each point in each view, -1 where the view does not see it.
    ``proposer`` (segmentation.proposals): rgb (H,W,3) uint8 -> (H,W) region ids; None: the
    graph segmentation (region_labels)."""
    from cloudstudio.segmentation.proposals import check_regions, proposer_name

    out = np.full((len(views), len(points)), -1, np.int32)
    for k, (rgb, depth, intr, c2w) in enumerate(views):
        if proposer is None:
            regions = region_labels(rgb, cfg)
        else:
            regions = check_regions(proposer(rgb), rgb, proposer_name(proposer))
        seen, u, v = seen_pixels(points, depth, intr, c2w, cfg.visible_voxels * voxel)
        out[k, seen] = regions[v, u]
    return out


def seen_pixels(points: np.ndarray, depth: np.ndarray, intr, c2w: np.ndarray, tol: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The points (N,3) world one view sees: (indices (K,), u (K,), v (K,) their pixels). A point
    is seen where it projects inside the image and the view's z-depth ``depth`` (H,W) (0 = none)
    there agrees with its own z within ``tol`` (world units): the occlusion test."""
    R, t = np.asarray(c2w)[:3, :3], np.asarray(c2w)[:3, 3]
    cam = (points - t) @ R
    z = cam[:, 2]
    front = z > 1e-6
    u = np.full(len(points), -1, np.int64)
    v = np.full(len(points), -1, np.int64)
    u[front] = np.floor(cam[front, 0] / z[front] * intr.fx + intr.cx).astype(np.int64)
    v[front] = np.floor(cam[front, 1] / z[front] * intr.fy + intr.cy).astype(np.int64)
    inside = front & (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    idx = np.flatnonzero(inside)
    d = depth[v[idx], u[idx]]
    ok = (d > 0) & (np.abs(d - z[idx]) < tol)
    return idx[ok], u[idx[ok]], v[idx[ok]]


def _lab(colors: np.ndarray) -> np.ndarray:
    import cv2

    c = np.clip(np.asarray(colors, np.float32), 0, 1).reshape(-1, 1, 3)
    return cv2.cvtColor(c, cv2.COLOR_RGB2Lab).reshape(-1, 3)


def split_cluster(idx: np.ndarray, points: np.ndarray, lab: np.ndarray, labels: np.ndarray, voxel: float,
                  cfg: Split2DConfig) -> list[np.ndarray]:
    """Parts of one cluster ``idx`` (indices into points / lab (N,3) / labels (V,N))."""
    from scipy.spatial import cKDTree

    if len(idx) < 2 * cfg.min_part_voxels:
        return [idx]
    p = points[idx]
    pairs = cKDTree(p).query_pairs(cfg.neighbour_voxels * voxel, output_type="ndarray")
    if len(pairs) == 0:
        return [idx]
    la, lb = labels[:, idx[pairs[:, 0]]], labels[:, idx[pairs[:, 1]]]
    both = (la != -1) & (lb != -1)
    n_both = both.sum(0)
    n_diff = (both & ((la != lb) | (la == BOUNDARY))).sum(0)
    # only links the views vouch for join points: a link that too few views see (the hidden
    # contact between two pieces of furniture) would otherwise leak one part into the other
    linked = (n_both >= cfg.min_views) & (n_diff < cfg.cut_fraction * n_both)
    # erosion: a point most of whose links were cut lies on a boundary; dropping it closes the
    # narrow bridges a few ambiguous pixels at a contact line leave between two objects
    deg = np.bincount(pairs.ravel(), minlength=len(p))
    ok = np.bincount(pairs[linked].ravel(), minlength=len(p)) >= cfg.erode_ratio * deg
    comp = _components(len(p), pairs[linked & ok[pairs[:, 0]] & ok[pairs[:, 1]]])
    seeds = np.flatnonzero(np.bincount(comp) >= cfg.min_seed_voxels)
    if len(seeds) < 2:
        return [idx]
    rep = _join_similar(seeds, comp, lab[idx], cfg.min_delta_e, cfg.max_hue_deg, cfg.min_chroma)
    part = np.full(len(p), -1)
    for k, r in rep.items():
        part[comp == k] = r
    part = _grow(part, pairs, p, lab[idx, 1:])
    part = _absorb_small(part, pairs, max(cfg.min_part_voxels, cfg.min_part_fraction * len(p)))
    final = np.unique(part)
    rep = _join_similar(final, part, lab[idx], cfg.min_delta_e, cfg.max_hue_deg, cfg.min_chroma)  # the grown parts, once more
    part = np.vectorize(rep.get)(part) if len(final) > 1 else part
    groups = np.unique(part)
    return [idx] if len(groups) < 2 else [idx[part == r] for r in groups]


def _grow(part: np.ndarray, pairs: np.ndarray, p: np.ndarray, chroma: np.ndarray) -> np.ndarray:
    """Every unassigned point (-1) joins a part by seeded region growing (Adams & Bischof 1994)
    over the neighbour links ``pairs`` (E,2) (across a gap in 3D, not through the air): of all
    the unassigned points next to a part, the one whose chroma ``chroma`` (N,2) (Lab a, b) is
    nearest that part's mean joins it first. Growing by distance alone hands an object that the
    2D boundaries eroded to a small seed (a side table with a checker top: 60 % of its pixels are
    boundaries) to its neighbour up to half-way; its own colour keeps the neighbour out (the
    neighbour's frontier stalls where the colour changes). Points linked to no part: nearest in
    space."""
    import heapq

    out = part.copy()
    ids = np.unique(part[part >= 0])
    if len(ids) == 0:
        return out
    cost = np.stack([np.linalg.norm(chroma - chroma[part == r].mean(0), axis=1) for r in ids], 1)  # (N,R)
    col = {int(r): k for k, r in enumerate(ids)}
    from scipy.sparse import coo_matrix

    n = len(p)
    adj = coo_matrix((np.ones(2 * len(pairs)), (np.r_[pairs[:, 0], pairs[:, 1]], np.r_[pairs[:, 1], pairs[:, 0]])),
                     shape=(n, n)).tocsr()
    heap: list[tuple[float, int, int]] = []

    def push_neighbours(i: int, r: int) -> None:
        for j in adj.indices[adj.indptr[i]:adj.indptr[i + 1]]:
            if out[j] < 0:
                heapq.heappush(heap, (float(cost[j, col[r]]), int(j), r))

    frontier = np.unique(pairs[(part[pairs[:, 0]] >= 0) != (part[pairs[:, 1]] >= 0)])
    for i in frontier[part[frontier] >= 0]:
        push_neighbours(int(i), int(part[i]))
    while heap:
        _, j, r = heapq.heappop(heap)
        if out[j] >= 0:
            continue
        out[j] = r
        push_neighbours(j, r)
    if (out < 0).any():  # not linked to any part at all (a loose crumb): nearest in space
        from scipy.spatial import cKDTree

        _, near = cKDTree(p[out >= 0]).query(p[out < 0])
        out[out < 0] = out[out >= 0][near]
    return out


def _absorb_small(part: np.ndarray, pairs: np.ndarray, min_size: float) -> np.ndarray:
    """Parts smaller than ``min_size`` join the part they share most links with (smallest first)."""
    part = part.copy()
    while True:
        groups, count = np.unique(part, return_counts=True)
        if len(groups) < 2 or count.min() >= min_size:
            return part
        g = groups[count.argmin()]
        a, b = part[pairs[:, 0]], part[pairs[:, 1]]
        other = np.concatenate([b[(a == g) & (b != g)], a[(b == g) & (a != g)]])
        if len(other) == 0:
            others = groups[groups != g]
            part[part == g] = others[np.argmax(count[groups != g])]
        else:
            part[part == g] = np.bincount(other).argmax()


def _components(n: int, edges: np.ndarray) -> np.ndarray:
    """Connected component (N,) of n nodes linked by ``edges`` (E,2)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def same_material(a: np.ndarray, b: np.ndarray, min_delta_e: float, max_hue_deg: float, min_chroma: float) -> bool:
    """Two mean chromas (Lab a, b) (2,) of one material: nearer than ``min_delta_e``, or of one hue
    (angles within ``max_hue_deg``) when both are saturated enough (> ``min_chroma``) to have one.
    Shading and the paint of an object's parts change the chroma's length, not its angle: the
    base of room-touching-0's lamp (chroma 40) and its pole (24) differ by 17 in (a, b) but by
    4 deg in hue; a sofa and the side table touching it differ by 170 deg."""
    if np.linalg.norm(a - b) < min_delta_e:
        return True
    if min(np.linalg.norm(a), np.linalg.norm(b)) <= min_chroma:
        return False
    turn = np.degrees(np.arctan2(a[1], a[0]) - np.arctan2(b[1], b[0]))
    return abs((turn + 180) % 360 - 180) < max_hue_deg


def _join_similar(big: np.ndarray, comp: np.ndarray, lab: np.ndarray, min_delta_e: float,
                  max_hue_deg: float = 0.0, min_chroma: float = np.inf) -> dict[int, int]:
    """{component: representative}: parts of one material (same_material of their mean chromas,
    Lab a, b: shading changes L, not the material's hue) are one part (greedy, largest first)."""
    means = {int(k): lab[comp == k, 1:].mean(0) for k in big}
    order = sorted(means, key=lambda k: -(comp == k).sum())
    rep: dict[int, int] = {}
    reps: list[int] = []
    for k in order:
        near = [r for r in reps if same_material(means[k], means[r], min_delta_e, max_hue_deg, min_chroma)]
        rep[k] = near[0] if near else k
        if not near:
            reps.append(k)
    return rep


def split_by_2d_boundaries(clusters: list[np.ndarray], points: np.ndarray, colors: np.ndarray, views: list,
                           voxel: float, cfg: Split2DConfig = Split2DConfig(), proposer=None) -> list[np.ndarray]:
    """Every cluster (index array into ``points``) split into its parts (see the module docstring);
    ``proposer``: the 2D regions of each view (segmentation.proposals; None: graph segmentation)."""
    if not cfg.enabled or not clusters or not views:
        return list(clusters)
    if len(views) > cfg.max_views:
        views = [views[k] for k in np.linspace(0, len(views) - 1, cfg.max_views).round().astype(int)]
    allidx = np.unique(np.concatenate(clusters))
    sub = np.full(len(points), -1)
    sub[allidx] = np.arange(len(allidx))
    labels = view_labels(points[allidx], views, voxel, cfg, proposer)
    lab = _lab(colors[allidx])
    out = []
    for c in clusters:
        out += [allidx[part] for part in split_cluster(sub[c], points[allidx], lab, labels, voxel, cfg)]
    return out
