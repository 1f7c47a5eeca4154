"""Feet: the low base of a thing standing on the floor, taken back from the floor.

A floor lamp stands on a disc 3 cm high and 32 cm across (io.synthetic_room); a rendered floor
is noisy enough that stuff must take points up to 2 voxels (~5 cm) off the floor plane
(pipeline.rendered_depth_config), so the disc becomes floor. It is ~40 % of a lamp's pixels in
the test views of the synthetic rooms, and with it the lamp misses the IoU > 0.5 a match needs.

Rule (``grow_feet``): a floor point is *raised* when it lies more than ``k_sigma`` robust
standard deviations (1.4826 MAD of all floor points' heights) above the floor's median height;
raised points facing up (``up_normal``) that connect (within ``link_voxels``) through other raised points to the bottom
(below ``contact_m``) of a thing standing on the floor join that thing; a raised point reached
from several things joins the nearest one's bottom. Raised floor that touches no thing (a rug,
a bump of the field) stays floor. Measured on room-shelf_wall-0 (a 5-minute field, views at full
resolution): floor sigma 0.95 cm, the disc's points at 3.0-4.4 cm (10th-90th percentile).

Footprint (``fill``): the raise alone leaves much of a rendered base to the floor. On
room-shelf_wall-0's quiet 5-minute field (floor sigma 0.87 cm) the raised part of the 32 cm disc
is ~24 cm across, and 90 of the 228 fused points within its radius stay floor at 1.2-3.3 cm: the
TSDF rounds the 3 cm step down over about two voxels, and noise sinks patches of the top. A base
covers the floor under it, so floor points inside the 2D convex hull (along ``up``) of a foot's
connected part, or within ``fill_margin_voxels`` of it, join the foot too, if they lie more than
``fill_k_sigma`` sigmas above the floor (exact depth, flat floor: nothing round the base moves).
There the lamp's IoU in the test views rose from 0.51 to 0.62 (PQ^scene 0.886 -> 0.908); no
other room of the bench moved by more than 0.001 (session 8 note).

Why by hand: this is a rule on our own labels (a radius graph from scipy's cKDTree,
connected components from scipy.sparse.csgraph and scipy's Delaunay hull do the work).

Units: world (metres for the rooms); heights along ``up`` (3,) unit from ``floor_h``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FeetConfig:
    enabled: bool = True
    k_sigma: float = 3.0        # raised: this many robust sigmas above the floor's median
    min_raise_voxels: float = 0.25  # and at least this high (exact depth: sigma ~ 0)
    contact_m: float = 0.1      # a thing's points this low are where it stands
    up_normal: float = 0.9      # a raised point faces up (cos): a base's top does, the skirt the
                                # TSDF bends up round every leg (normals ~30 deg off) does not
    link_voxels: float = 1.5    # neighbours on the fused surface lie about a voxel apart
    fill: bool = True           # floor points inside a foot's footprint join it too
    fill_min_points: int = 10   # a foot this small has no footprint to speak of
    fill_margin_voxels: float = 2.0  # and floor points this near the foot: the fused base's rim
                                     # slopes down into the floor over ~2 voxels
    fill_k_sigma: float = 1.0   # what a footprint takes lies this many sigmas above the floor


def grow_feet(points: np.ndarray, normals: np.ndarray, floor_idx: np.ndarray, thing_idx: list[np.ndarray],
              up: np.ndarray, floor_h: float, voxel: float, cfg: FeetConfig = FeetConfig()) -> list[np.ndarray]:
    """Per thing, the indices (into ``points`` (N,3), unit ``normals`` (N,3)) of the floor points
    ``floor_idx`` (M,) that join it (see the module docstring); ``thing_idx``: each thing's point
    indices."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    empty = [np.zeros(0, np.int64) for _ in thing_idx]
    if not cfg.enabled or len(floor_idx) < 10 or not thing_idx:
        return empty
    up = np.asarray(up, float)
    h = points[floor_idx] @ up - floor_h
    med = float(np.median(h))
    sigma = 1.4826 * float(np.median(np.abs(h - med)))
    raised = floor_idx[(h - med > max(cfg.k_sigma * sigma, cfg.min_raise_voxels * voxel))
                       & (normals[floor_idx] @ up > cfg.up_normal)]
    bottoms = [t[points[t] @ up - floor_h < cfg.contact_m] for t in thing_idx]
    owner = np.concatenate([np.full(len(b), k) for k, b in enumerate(bottoms)] + [np.zeros(0, int)])
    seeds = np.concatenate(bottoms + [np.zeros(0, np.int64)])
    if len(raised) == 0 or len(seeds) == 0:
        return empty
    nodes = np.concatenate([raised, seeds])
    xyz = points[nodes]
    pairs = cKDTree(xyz).query_pairs(cfg.link_voxels * voxel, output_type="ndarray")
    n = len(nodes)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, comp = connected_components(graph, directed=False)
    comp_r, comp_s = comp[:len(raised)], comp[len(raised):]
    reached = np.flatnonzero(np.isin(comp_r, comp_s))
    if len(reached) == 0:
        return empty
    # a raised point joins the thing whose bottom is nearest (within its own component, where
    # one thing's bottom is all there is, that thing)
    owners_of = {}
    for c, o in zip(comp_s, owner):
        owners_of.setdefault(int(c), set()).add(int(o))
    who = np.empty(len(reached), np.int64)
    single = np.array([len(owners_of[int(c)]) == 1 for c in comp_r[reached]])
    who[single] = [next(iter(owners_of[int(c)])) for c in comp_r[reached[single]]]
    if (~single).any():
        _, nearest = cKDTree(points[seeds]).query(points[raised[reached[~single]]])
        who[~single] = owner[nearest]
    low = floor_idx[h - med > max(cfg.fill_k_sigma * sigma, cfg.min_raise_voxels * voxel)]  # fill candidates
    out = []
    for k in range(len(thing_idx)):
        mine = reached[who == k]
        foot = raised[mine]
        if cfg.fill and len(foot):
            foot = np.union1d(foot, _footprint_fill(points, foot, comp_r[mine], low, up, cfg, voxel))
        out.append(foot)
    return out


def _footprint_fill(points: np.ndarray, foot: np.ndarray, comp: np.ndarray, candidates: np.ndarray,
                    up: np.ndarray, cfg: FeetConfig, voxel: float) -> np.ndarray:
    """Floor points inside the footprint (2D convex hull along ``up``) of each connected part of
    ``foot`` (K,) (component labels ``comp`` (K,)): a base covers the floor under it, so what was
    fused there at the floor's height is the base's own low rim seen through noise."""
    from scipy.spatial import Delaunay, QhullError, cKDTree

    from cloudstudio.segmentation.things import up_frame

    across = up_frame(up)[:2].T  # (3,2): the two floor-plane axes
    fxy = points[candidates] @ across
    take = np.zeros(len(candidates), bool)
    for c in np.unique(comp):
        part = foot[comp == c]
        if len(part) < cfg.fill_min_points:
            continue
        try:
            hull = Delaunay(points[part] @ across)
        except QhullError:  # collinear
            continue
        take |= hull.find_simplex(fxy) >= 0
        if cfg.fill_margin_voxels > 0:
            d, _ = cKDTree(points[part]).query(points[candidates], distance_upper_bound=cfg.fill_margin_voxels * voxel)
            take |= np.isfinite(d)
    return candidates[take]
