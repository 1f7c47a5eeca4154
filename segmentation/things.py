"""Things: what is not stuff, as voxel connected components, split and merged by support rules,
then given a class by size and shape rules (no learned model).

Coordinates: heights are along ``up`` measured from the floor height ``floor_h`` (world units,
metres for the synthetic rooms); footprints are in the plane orthogonal to up.

Steps (each rule says why):
1. occupied voxels -> 26-connected components (scipy.ndimage.label on a dense grid of the
   things' bounding box: a room at 3 cm is ~2 M cells, cheap);
2. legs: a component whose top meets another's bottom and whose footprint centre lies inside
   the other's footprint hangs under it (table legs lose contact with the top because the
   underside of a table top is never seen) -> merged;
3. objects on a support: for each large up-facing slab (a table top), the parts above it that
   are low (< ``max_object_h``) and stand inside its footprint become their own instances (a cup
   on a table touches the table in 3D; a chair's back rises too high, a sofa's arms lie on the
   footprint's edge);
4. tiny components are dropped (what stands on a support may be smaller: ``min_piece_voxels``);
5. class by rules measured on the synthetic furniture (io.synthetic_layouts): standing on
   something (and under ``MAX_OBJECT_M`` long) -> object; tall and thin -> lamp; tall -> shelf;
   over a metre and slender (``POLE_MIN_M``, ``POLE_MAX_M``: a pole seen without its top) -> lamp; a top face covering most of the
   footprint's cells -> table; long -> sofa; knee-to-chest high -> chair; else object.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TABLE, CHAIR, SOFA, SHELF, LAMP, OBJECT = 4, 5, 6, 7, 8, 9
# what is lifted off the floor but longer than this is furniture whose legs were not seen (a
# side table parted from the sofa it touches keeps its top, its thin legs went to the sofa);
# the objects standing on tables in io.synthetic_layouts are at most 0.25 m long
MAX_OBJECT_M = 0.45
# a slender thing standing this tall is a lamp's pole even when its top was never seen (the views
# look down: a shade at eye height leaves every frame, room-touching-1's pole is seen to 1.25 m);
# no other furniture of io.synthetic_layouts is both over 1 m high and under 0.3 m across (chair
# backs end below 0.9 m, a chair is >= 0.4 m wide, a shelf 1 m)
POLE_MIN_M, POLE_MAX_M = 1.0, 0.3


@dataclass(frozen=True)
class ThingsConfig:
    """Sizes in world units (metres) unless *_voxels."""

    min_voxels: int = 30
    min_piece_voxels: int | None = None  # for what stands on a support (rule 3); None: min_voxels.
                                 # Rendered depth needs min_voxels 120 against floaters, but a cup
                                 # on a table is ~60-90 voxels and is no floater: it stands inside
                                 # a table's footprint
    min_crumb_points: int = 8    # smaller components are dropped before any rule looks at them
    max_components: int = 400    # and beyond the largest this many (a room has tens of parts)
    min_support_m2: float = 0.2
    max_object_h: float = 0.3
    inside_fraction: float = 0.9
    up_normal: float = 0.9       # cos: a point faces up
    leg_gap_voxels: float = 3.0


@dataclass
class Thing:
    """One instance: indices into the input points, class id, bottom/top heights over the floor."""

    indices: np.ndarray
    cls: int
    bottom: float
    top: float


def up_frame(up: np.ndarray) -> np.ndarray:
    """(3,3) rows = (e1, e2, up): a right-handed frame with up as third axis."""
    a = np.array([1.0, 0, 0]) if abs(up[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(up, a)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(up, e1), up])


def cell_components(cells: np.ndarray) -> np.ndarray:
    """26-connected component label (>= 0) of each integer cell (N,3)."""
    from scipy import ndimage

    if len(cells) == 0:
        return np.zeros(0, int)
    lo = cells.min(0)
    c = cells - lo
    grid = np.zeros(c.max(0) + 1, bool)
    grid[tuple(c.T)] = True
    lab, _ = ndimage.label(grid, structure=np.ones((3, 3, 3), bool))
    return lab[tuple(c.T)] - 1


def segment_things(points: np.ndarray, normals: np.ndarray, up: np.ndarray, floor_h: float,
                   voxel: float, cfg: ThingsConfig = ThingsConfig()) -> list[Thing]:
    """Instances among ``points`` (N,3) world with ``normals`` (N,3); see the module docstring."""
    if len(points) == 0:
        return []
    R = up_frame(np.asarray(up, float))
    local = points @ R.T
    local[:, 2] -= floor_h
    cells = np.floor(local / voxel).astype(np.int64)
    comp = cell_components(cells)
    # crumbs (floaters of a briefly trained field, TSDF specks) go first: _merge_legs compares
    # every pair of components, and thousands of specks would make that minutes instead of ms
    order = np.argsort(comp, kind="stable")
    bounds = np.flatnonzero(np.diff(comp[order])) + 1
    groups = [g for g in np.split(order, bounds) if len(g) >= cfg.min_crumb_points]
    groups = sorted(groups, key=len, reverse=True)[:cfg.max_components]
    groups = _merge_legs(groups, local, voxel, cfg)
    facing_up = normals @ R[2] > cfg.up_normal
    out: list[tuple[np.ndarray, int]] = []
    piece_min = cfg.min_voxels if cfg.min_piece_voxels is None else cfg.min_piece_voxels
    for g in groups:
        parts, feet = _split_on_supports(g, local, facing_up, voxel, cfg)
        out += [(parts[0], cfg.min_voxels, parts[0][:0])] + [(q, piece_min, f) for q, f in zip(parts[1:], feet)]
    things = []
    for g, min_vox, foot in out:
        if len(np.unique(cells[np.concatenate([g, foot])], axis=0)) < min_vox:
            continue
        z = local[g, 2]
        things.append(Thing(g, classify(local[g], facing_up[g], voxel), float(z.min()), float(z.max())))
    return things


def _merge_legs(groups: list[np.ndarray], local: np.ndarray, voxel: float, cfg: ThingsConfig) -> list[np.ndarray]:
    """Union components that belong together though the surface between them was not seen:
    - a leg: its top meets a bigger component's bottom and its footprint centre lies under it;
    - stacked parts (a lamp's base, pole and shade): one footprint centre lies inside the
      other's footprint box and they do not overlap in height (what stands on a table merges
      too, and is split off again by the support rule)."""
    boxes = [(local[g].min(0), local[g].max(0)) for g in groups]
    parent = list(range(len(groups)))

    def root(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    inside = lambda a, b: bool(np.all((boxes[a][0][:2] + boxes[a][1][:2]) / 2 >= boxes[b][0][:2])
                               and np.all((boxes[a][0][:2] + boxes[a][1][:2]) / 2 <= boxes[b][1][:2]))
    gap = cfg.leg_gap_voxels * voxel
    for a in range(len(groups)):
        for b in range(len(groups)):
            if a == b or len(groups[b]) < len(groups[a]):
                continue
            leg = abs(boxes[a][1][2] - boxes[b][0][2]) <= gap and inside(a, b)
            apart = boxes[a][1][2] <= boxes[b][0][2] + gap or boxes[b][1][2] <= boxes[a][0][2] + gap
            coaxial = apart and (inside(a, b) or inside(b, a))
            if leg or coaxial:
                parent[root(a)] = root(b)
    merged: dict[int, list[np.ndarray]] = {}
    for k, g in enumerate(groups):
        merged.setdefault(root(k), []).append(g)
    return [np.concatenate(v) for v in merged.values()]


def _footprint(xy_cells: np.ndarray, lo: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(shape) bool grid of the filled 2D footprint of integer cells (K,2) offset by ``lo``:
    what stands on a table top hides the top, so holes are filled and gaps closed."""
    from scipy import ndimage

    grid = np.zeros(shape, bool)
    c = xy_cells - lo
    ok = np.all((c >= 0) & (c < shape), axis=1)
    grid[tuple(c[ok].T)] = True
    grid = ndimage.binary_closing(grid, np.ones((3, 3), bool), iterations=2, border_value=0)
    return ndimage.binary_fill_holes(grid)


def _split_on_supports(g: np.ndarray, local: np.ndarray, facing_up: np.ndarray, voxel: float,
                       cfg: ThingsConfig) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Split off low parts standing inside a large up-facing slab's footprint (rule 3):
    -> ([rest, piece, ...], [foot of each piece]) (index arrays; the feet stay in rest, see _base)."""
    from scipy import ndimage

    up_pts = g[facing_up[g]]
    if len(up_pts) == 0:
        return [g], []
    bins = np.floor(local[up_pts, 2] / voxel).astype(int)
    cells_xy = np.floor(local[g, :2] / voxel).astype(int)
    lo = cells_xy.min(0) - 3
    shape = tuple(cells_xy.max(0) - lo + 4)
    pieces, feet, rest = [], [], g
    # a slab is two height bins: a top whose height lies at a bin boundary spreads over two
    # (room-touching-0's side table from full-resolution views: 0.13 + 0.07 m2, neither a support);
    # windows start one bin under each bin, so a top within one bin is tested with its top as before
    for b in np.unique(np.concatenate([bins - 1, bins])):
        slab = up_pts[(bins == b) | (bins == b + 1)]
        foot = _footprint(np.floor(local[slab, :2] / voxel).astype(int), lo, shape)
        if foot.sum() * voxel ** 2 < cfg.min_support_m2:
            continue
        core = ndimage.binary_erosion(foot, np.ones((3, 3), bool), iterations=2)
        zs = (b + 2) * voxel
        above = rest[local[rest, 2] > zs + voxel]
        if len(above) == 0:
            continue
        comp = cell_components(np.floor(local[above] / voxel).astype(np.int64))
        taken = []
        for k in range(comp.max() + 1):
            c = above[comp == k]
            if local[c, 2].max() - zs > cfg.max_object_h:
                continue
            xy = np.unique(np.floor(local[c, :2] / voxel).astype(int) - lo, axis=0)
            xy = xy[np.all((xy >= 0) & (xy < shape), axis=1)]
            inside = foot[tuple(xy.T)].mean() if len(xy) else 0.0
            if inside >= cfg.inside_fraction and core[tuple(xy.T)].mean() > 0.5:  # inside, off the edge
                own, ring = _base(c, rest, local, facing_up, zs, voxel)
                c = np.concatenate([c, own])
                pieces.append(c)
                feet.append(ring)
                taken.append(c)
        if taken:
            rest = np.setdiff1d(rest, np.concatenate(taken))
    return [rest] + pieces, feet


def _base(piece: np.ndarray, rest: np.ndarray, local: np.ndarray, facing_up: np.ndarray, zs: float,
          voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """(own, foot): points of ``rest`` in the slab's height band that are not the up-facing support
    itself, under the piece's own footprint cells (its bottom: they join it) and in the ring of
    cells round them (its foot). The foot is the support's surface bent up by the concave corner
    (TSDF; normals tilted ~30 deg from up): given to the piece it was a skirt of the table top
    (room-touching-1's cup: 14 of its 106 points, up to 3 cm beyond its rim, object IoU 0.69 ->
    0.81 without it), but it does show where something stands, so it counts towards the piece's
    size (a cup of 27 voxels at 2.8 cm in room-living-0 meets the 30-voxel minimum with it)."""
    band = rest[(local[rest, 2] > zs - 2 * voxel) & (local[rest, 2] <= zs + voxel) & ~facing_up[rest]]
    if len(band) == 0:
        return band, band
    cells = {tuple(c) for c in np.floor(local[piece, :2] / voxel).astype(int)}
    grown = {(x + dx, y + dy) for x, y in cells for dx in (-1, 0, 1) for dy in (-1, 0, 1)}
    bc = [tuple(c) for c in np.floor(local[band, :2] / voxel).astype(int)]
    own = np.fromiter((c in cells for c in bc), bool, len(bc))
    ring = np.fromiter((c in grown for c in bc), bool, len(bc)) & ~own
    return band[own], band[ring]


def classify(local: np.ndarray, facing_up: np.ndarray, voxel: float) -> int:
    """Class id of one thing from its points in the floor frame (M,3) (see rule 5)."""
    z = local[:, 2]
    bottom, top = np.percentile(z, 1), np.percentile(z, 99.5)
    xy = local[:, :2] - local[:, :2].mean(0)
    ev, vec = np.linalg.eigh(np.cov(xy.T) + 1e-12 * np.eye(2))
    proj = xy @ vec
    ext = np.percentile(proj, 99, axis=0) - np.percentile(proj, 1, axis=0)
    short, long = float(min(ext)), float(max(ext))
    if bottom > 0.3 and long < MAX_OBJECT_M:
        return OBJECT
    if top > 1.3:
        return LAMP if long < 0.6 else SHELF
    if top > POLE_MIN_M and long < POLE_MAX_M:
        return LAMP
    if top < 0.35:
        return OBJECT
    # the top face is sought below the 97th percentile: a few stray points above a table top (a
    # cup's rim left on it, a floater: 1 % of a side table's points in touching-0 at 15 minutes)
    # must not lift the band above the top itself
    face = min(top, float(np.percentile(z, 97)))
    top_up = local[facing_up & (z > face - 2 * voxel)]
    # the top face's share of the footprint's own cells (not of its bounding box: a sliver of a
    # neighbour left on a split-off part would stretch the box and hide the table)
    foot = len({tuple(c) for c in np.floor(local[:, :2] / voxel).astype(int)})
    cover = len({tuple(c) for c in np.floor(top_up[:, :2] / voxel).astype(int)}) / max(foot, 1)
    if cover > 0.5:
        return TABLE
    if long >= 1.3:
        return SOFA
    return CHAIR


def reattach_legs(parts: list[np.ndarray], cluster: list[int], local: np.ndarray, voxel: float,
                  lifted_m: float = 0.2) -> list[np.ndarray]:
    """Parts of one cluster after a 2D-boundary split (index arrays into ``local`` (N,3), the
    floor frame, metres): a part lifted off the floor (1st-percentile height > ``lifted_m``) and
    longer than MAX_OBJECT_M is furniture whose legs went to a neighbour (a side table against a
    sofa: its thin legs carry too few pixels to vote); the neighbour's points under its filled,
    one-cell-eroded footprint and below its bottom are its legs and move to it. Only parts of the
    same ``cluster`` (one id per part) give legs; a part that would be emptied gives none."""
    from scipy import ndimage

    parts = [np.asarray(g) for g in parts]
    for a, g in enumerate(parts):
        if len(g) == 0:
            continue
        bottom = float(np.percentile(local[g, 2], 1))
        xy = local[g, :2] - local[g, :2].mean(0)
        if bottom <= lifted_m or np.ptp(xy, axis=0).max() < MAX_OBJECT_M:
            continue
        cells = np.floor(local[g, :2] / voxel).astype(int)
        lo = cells.min(0) - 3
        shape = tuple(cells.max(0) - lo + 4)
        foot = ndimage.binary_erosion(_footprint(cells, lo, shape), np.ones((3, 3), bool))
        for b, h in enumerate(parts):
            if b == a or cluster[b] != cluster[a] or len(h) == 0:
                continue
            c = np.floor(local[h, :2] / voxel).astype(int) - lo
            inside = np.all((c >= 0) & (c < shape), axis=1)
            take = inside & (local[h, 2] < bottom)
            take[inside] &= foot[tuple(c[inside].T)]
            if take.any() and not take.all():
                parts[a] = np.concatenate([parts[a], h[take]])
                parts[b] = h[~take]
    return [g for g in parts if len(g)]
