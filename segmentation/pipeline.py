"""The geometry-first panoptic pipeline: depth source -> TSDF surface -> stuff -> things -> 2D-boundary
split -> scene.

``segment(source, c2w, config)`` runs DESIGN §5 steps 1-4 and returns a PanopticScene whose label
field gives the panoptic mask of any view. ``c2w`` (N,4,4) are the cameras used for gravity and for
deciding which side of a plane is free space (the source's own views are the natural choice).
The source's views are read once and kept (fusion and the split both use them): a ground-truth
source (segmentation.fusion) or rendered depth (segmentation.nerf_source) alike.
Things come from voxel components (segmentation.things) and are then split where 2D segment
boundaries agree across views (segmentation.split2d: two touching pieces of furniture), each
part classified anew; a standing thing's low base (a lamp's 3 cm disc) is taken back from the
floor (segmentation.feet). Segment ids: stuff planes first (floor, ceiling, walls), then things by
decreasing size. Sizes are metric (rooms); object-centred captures of unknown scale use
segmentation.object_centric instead."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cloudstudio.segmentation.cleanup import CleanupConfig, absorb_ghosts
from cloudstudio.segmentation.feet import FeetConfig, grow_feet
from cloudstudio.segmentation.fusion import DepthSource, FusionConfig, View, fuse
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import CLASS_NAMES, PanopticScene, Segment, colour_for
from cloudstudio.segmentation.split2d import Split2DConfig, split_by_2d_boundaries
from cloudstudio.segmentation.stuff import FLOOR, StuffConfig, classify_stuff
from cloudstudio.segmentation.things import Thing, ThingsConfig, classify, reattach_legs, segment_things, up_frame


@dataclass(frozen=True)
class SegmentConfig:
    fusion: FusionConfig = field(default_factory=FusionConfig)
    stuff: StuffConfig = field(default_factory=StuffConfig)
    things: ThingsConfig = field(default_factory=ThingsConfig)
    split: Split2DConfig = field(default_factory=Split2DConfig)
    cleanup: CleanupConfig = field(default_factory=CleanupConfig)
    feet: FeetConfig = field(default_factory=FeetConfig)


def rendered_depth_config() -> SegmentConfig:
    """The settings for depth rendered from a radiance field (measured on room-touching-0 with a
    14-minute cpu-fast field): its floor has a ghost layer up to ~20 cm too deep and floaters, so
    what lies within 25 cm behind a boundary is that boundary, up to 5 % of the points may lie
    farther behind it, stuff takes points within 2 voxels, and a thing needs 120 voxels
    (floaters are smaller) unless it stands on a support (a cup on a table: 30 voxels). Things
    lying (>= 85 %) within 20 cm of the floor or a wall in the surface's own colour are floaters
    and join the stuff (segmentation.cleanup; measured on five rooms with 5-minute fields). A
    2D-boundary part may be 2 % of its cluster (a side table beside a sofa: its rendered top and
    sides are only ~5 % of the sofa's surface)."""
    return SegmentConfig(stuff=StuffConfig(behind_fraction=0.05, assign_voxels=2.0, ghost_m=0.25),
                         things=ThingsConfig(min_voxels=120, min_piece_voxels=30), cleanup=CleanupConfig(enabled=True),
                         split=Split2DConfig(min_part_fraction=0.02))


class _Views:
    """The views of a source, read once (fusion and the 2D-boundary split both walk them)."""

    def __init__(self, views: list[View]) -> None:
        self._views = views

    def views(self):
        return iter(self._views)


def segment(source: DepthSource, c2w: np.ndarray, config: SegmentConfig | None = None, proposer=None
            ) -> tuple[PanopticScene, dict[str, float]]:
    """-> (PanopticScene, {stage: seconds}) for the views of ``source``. ``config`` None: the
    defaults, or ``rendered_depth_config()`` for a source that says ``rendered_depth = True``.
    ``proposer``: a user's 2D region model for the split (segmentation.proposals; None: OpenCV
    graph segmentation)."""
    if config is None:
        config = rendered_depth_config() if getattr(source, "rendered_depth", False) else SegmentConfig()
    t = {"start": time.perf_counter()}
    views = list(source.views())
    cloud = fuse(_Views(views), config.fusion)
    t["fusion"] = time.perf_counter()
    st = classify_stuff(cloud, c2w, config.stuff)
    t["stuff"] = time.perf_counter()
    floor = [p for p in st.planes if p.cls == FLOOR]
    # without a visible floor, heights start at the lowest surface seen
    floor_h = float(-floor[0].d) if floor else float(np.min(cloud.points @ st.up, initial=0.0))
    rest = np.flatnonzero((st.label == 0) & ~st.outside)
    things = segment_things(cloud.points[rest], cloud.normals[rest], st.up, floor_h, cloud.voxel, config.things)
    t["things"] = time.perf_counter()
    things = _split_things(things, cloud, rest, st.up, floor_h, views, config, proposer)
    ghost = absorb_ghosts([rest[th.indices] for th in things], cloud.points, cloud.colors, st.planes,
                          st.plane_index, config.cleanup, views, cloud.voxel)
    for th, k in zip(things, ghost):
        if k is not None:  # stuff seen wrong (a floater at the floor): its points join the planes
            st.plane_index[rest[th.indices]] = k
    things = [th for th, k in zip(things, ghost) if k is None]
    floor_k = [k for k, p in enumerate(st.planes) if p.cls == FLOOR]
    feet = grow_feet(cloud.points, cloud.normals, np.flatnonzero(st.plane_index == floor_k[0]) if floor_k else np.zeros(0, int),
                     [rest[th.indices] for th in things], st.up, floor_h, cloud.voxel, config.feet)
    t["split2d"] = time.perf_counter()
    seg = np.zeros(len(cloud), np.int32)
    segments = []
    for k, p in enumerate(st.planes):
        sid = len(segments) + 1
        seg[st.plane_index == k] = sid
        segments.append(Segment(sid, p.cls, p.name, colour_for(sid)))
    counts: dict[int, int] = {}
    for th, foot in sorted(zip(things, feet), key=lambda tf: -len(tf[0].indices)):
        sid = len(segments) + 1
        seg[rest[th.indices]] = sid
        seg[foot] = sid  # its base, taken back from the floor (segmentation.feet)
        counts[th.cls] = counts.get(th.cls, 0) + 1
        segments.append(Segment(sid, th.cls, f"{CLASS_NAMES[th.cls]}_{counts[th.cls]}", colour_for(sid)))
    scene = PanopticScene(LabelField(cloud.points, seg, cloud.voxel), segments, st.up)
    times = {"fusion": t["fusion"] - t["start"], "stuff": t["stuff"] - t["fusion"],
             "things": t["things"] - t["stuff"], "split2d": t["split2d"] - t["things"]}
    return scene, times


def _split_things(things: list[Thing], cloud, rest: np.ndarray, up: np.ndarray, floor_h: float,
                  views: list[View], config: SegmentConfig, proposer=None) -> list[Thing]:
    """Things split where 2D boundaries agree across views (split2d), each part classified anew."""
    if not config.split.enabled or not things:
        return things
    parts = split_by_2d_boundaries([th.indices for th in things], cloud.points[rest], cloud.colors[rest],
                                   views, cloud.voxel, config.split, proposer)
    if len(parts) == len(things):
        return things
    R = up_frame(np.asarray(up, float))
    local = cloud.points[rest] @ R.T
    local[:, 2] -= floor_h
    facing_up = cloud.normals[rest] @ R[2] > config.things.up_normal
    owner = np.full(len(rest), -1)
    for k, th in enumerate(things):
        owner[th.indices] = k
    parts = reattach_legs(parts, [int(owner[g[0]]) for g in parts], local, cloud.voxel)
    out = []
    for g in parts:
        z = local[g, 2]
        out.append(Thing(g, classify(local[g], facing_up[g], cloud.voxel), float(z.min()), float(z.max())))
    return out
