"""Clean-up rules for things found in depth RENDERED from a radiance field.

A briefly trained field leaves bumps and floaters a few centimetres in front of its floor and
walls (the surface is semi-transparent there, or the density has a second mode), often where an
object's shadow or a contact line makes the colour hard to fit. They fuse into small components
that are no stuff plane's inliers, and each becomes a false-positive "object" or "lamp", which
costs a whole class in PQ (measured on five rooms with 5-minute cpu-fast fields: every false
positive lay within 23 cm of the floor or a wall with >= 90 % of its points, every real thing
with <= 69 % of them near one plane).

Rule (``absorb_ghosts``): a thing at least ``min_fraction`` of whose points lie within ``band_m``
of a stuff plane (each point measured to its nearest plane, so a blob in the corner of floor and
wall counts both), and whose mean colour chroma (CIE Lab a, b) is within ``max_delta_e`` of the
surface of its main plane next to it, is stuff seen wrong: each point joins its nearest plane. The colour test keeps a real low object of its own colour (a rug, a box
on the floor) from being swallowed; a floater has the floor's own texture.

A floater where few views look (behind a sofa's end, in the gap to the wall, seen at grazing
angles) stands farther out, but few views vouch for it: a real surface is seen by several of
the views spread round the room. So a thing of which fewer than ``min_confirmed`` of the points
are seen by ``confirm_views`` views or more (the occlusion test of segmentation.split2d) needs
only ``min_fraction_unconfirmed`` of its points in the band (measured on six rooms with 5-minute
fields: the floater behind the sofa of room-touching-1 has 67 % of its points in the band and 30 %
seen twice; every real thing had <= 35 % in the band, and >= 52 % seen twice, a lamp's thin
pole included).

Units: metres (world units of the fused cloud); points (N,3), colours (N,3) in [0,1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CleanupConfig:
    enabled: bool = False           # on for rendered depth (pipeline.rendered_depth_config)
    band_m: float = 0.2             # a ghost lies this close in front of its plane
    min_fraction: float = 0.85      # of the thing's points inside the band
    max_delta_e: float | None = 25.0  # Lab chroma distance to the plane's nearby surface (the rooms'
                                      # confetti floors vary by up to ~20); None: no test
    context_m: float = 0.5          # the plane's surface within this of the thing is its "nearby" colour
    confirm_views: int = 2          # a point is confirmed when this many views see it
    min_confirmed: float = 0.45     # a thing with fewer confirmed points is unconfirmed ...
    min_fraction_unconfirmed: float = 0.5  # ... and needs only this fraction in the band
    visible_voxels: float = 2.0     # occlusion test: view depth within this of the point's z


def _chroma(colors: np.ndarray) -> np.ndarray:
    """(N,3) RGB in [0,1] -> (N,2) CIE Lab (a, b)."""
    import cv2

    c = np.clip(np.asarray(colors, np.float32), 0, 1).reshape(-1, 1, 3)
    return cv2.cvtColor(c, cv2.COLOR_RGB2Lab).reshape(-1, 3)[:, 1:]


def confirmed_fraction(points: np.ndarray, views: list, tol: float, min_views: int) -> float:
    """Share of ``points`` (M,3) world that at least ``min_views`` of ``views`` see (each view
    (rgb, z-depth (H,W) 0 = none, Intrinsics, c2w (4,4)); seen: split2d.seen_pixels within
    ``tol`` world units). 1.0 when there are no views (nothing to judge by)."""
    from cloudstudio.segmentation.split2d import seen_pixels

    if len(points) == 0 or not views:
        return 1.0
    count = np.zeros(len(points), int)
    for _, depth, intr, c2w in views:
        count[seen_pixels(points, depth, intr, c2w, tol)[0]] += 1
    return float(np.mean(count >= min_views))


def ghost_planes(points: np.ndarray, colors: np.ndarray, planes: list[tuple[np.ndarray, float]],
                 plane_points: list[np.ndarray], plane_colors: list[np.ndarray],
                 cfg: CleanupConfig, confirmed: float = 1.0) -> np.ndarray | None:
    """(M,) index of the plane each point of a ghost joins, or None when the thing (``points``
    (M,3), ``colors`` (M,3)) is no ghost: fewer than ``min_fraction`` of its points lie within
    ``band_m`` of some plane (of the nearest one: a blob in the corner of floor and wall counts
    both; ``min_fraction_unconfirmed`` when under ``min_confirmed`` of its points are seen by
    enough views, ``confirmed`` = confirmed_fraction), or its mean chroma differs from the
    surface of its main plane around it.

    ``planes``: [(unit normal (3,) towards free space, d)] with n.x + d = 0; ``plane_points`` /
    ``plane_colors``: each plane's own surface samples (K_i,3)."""
    if len(points) == 0 or not planes:
        return None
    dist = np.stack([np.abs(points @ n + d) for n, d in planes])  # (P, M)
    near = dist.argmin(0)
    need = cfg.min_fraction if confirmed >= cfg.min_confirmed else cfg.min_fraction_unconfirmed
    if np.mean(dist.min(0) < cfg.band_m) < need:
        return None
    main = int(np.bincount(near, minlength=len(planes)).argmax())
    if cfg.max_delta_e is None:
        return near
    pp, pc = plane_points[main], plane_colors[main]
    lo, hi = points.min(0) - cfg.context_m, points.max(0) + cfg.context_m
    around = np.all((pp >= lo) & (pp <= hi), axis=1)
    if around.sum() < 10:
        return near  # nothing of the plane around to compare with: geometry decides
    de = np.linalg.norm(_chroma(colors).mean(0) - _chroma(pc[around]).mean(0))
    return near if de < cfg.max_delta_e else None


def absorb_ghosts(groups: list[np.ndarray], points: np.ndarray, colors: np.ndarray, planes: list,
                  plane_index: np.ndarray, cfg: CleanupConfig, views: list | None = None,
                  voxel: float = 0.0) -> list[np.ndarray | None]:
    """Per thing (``groups``: index arrays into ``points`` / ``colors`` (N,3)): None to keep it,
    or the stuff plane (an index into ``planes``) each of its points joins (ghost_planes).
    ``planes`` are stuff.Plane (normal, d); ``plane_index`` (N,) is each point's stuff plane
    (-1 = none): it gives each plane's own surface samples. ``views`` (the fused views, see
    confirmed_fraction; None: every thing counts as confirmed) and ``voxel`` (world units) give
    each thing's view support."""
    if not cfg.enabled or not planes:
        return [None] * len(groups)
    nd = [(np.asarray(p.normal, float), float(p.d)) for p in planes]
    own = [np.flatnonzero(plane_index == k) for k in range(len(planes))]
    pts, cols = [points[o] for o in own], [colors[o] for o in own]
    tol = cfg.visible_voxels * voxel
    conf = [confirmed_fraction(points[g], views or [], tol, cfg.confirm_views) for g in groups]
    return [ghost_planes(points[g], colors[g], nd, pts, cols, cfg, c) for g, c in zip(groups, conf)]
