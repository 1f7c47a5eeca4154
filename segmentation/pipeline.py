"""The geometry-first panoptic pipeline: depth source -> TSDF surface -> stuff -> things -> scene.

``segment(source, c2w, config)`` runs DESIGN §5 steps 1-4 and returns a PanopticScene whose label
field gives the panoptic mask of any view. ``c2w`` (N,4,4) are the cameras used for gravity and for
deciding which side of a plane is free space (the source's own views are the natural choice).
Segment ids: stuff planes first (floor, ceiling, walls), then things by decreasing size.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from cloudstudio.segmentation.fusion import DepthSource, FusionConfig, fuse
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import CLASS_NAMES, PanopticScene, Segment, colour_for
from cloudstudio.segmentation.stuff import FLOOR, StuffConfig, classify_stuff
from cloudstudio.segmentation.things import ThingsConfig, segment_things


@dataclass(frozen=True)
class SegmentConfig:
    fusion: FusionConfig = field(default_factory=FusionConfig)
    stuff: StuffConfig = field(default_factory=StuffConfig)
    things: ThingsConfig = field(default_factory=ThingsConfig)


def segment(source: DepthSource, c2w: np.ndarray, config: SegmentConfig = SegmentConfig()
            ) -> tuple[PanopticScene, dict[str, float]]:
    """-> (PanopticScene, {stage: seconds}) for the views of ``source``."""
    t = {"start": time.perf_counter()}
    cloud = fuse(source, config.fusion)
    t["fusion"] = time.perf_counter()
    st = classify_stuff(cloud, c2w, config.stuff)
    t["stuff"] = time.perf_counter()
    floor = [p for p in st.planes if p.cls == FLOOR]
    # without a visible floor, heights start at the lowest surface seen
    floor_h = float(-floor[0].d) if floor else float(np.min(cloud.points @ st.up, initial=0.0))
    rest = np.flatnonzero((st.label == 0) & ~st.outside)
    things = segment_things(cloud.points[rest], cloud.normals[rest], st.up, floor_h, cloud.voxel, config.things)
    t["things"] = time.perf_counter()
    seg = np.zeros(len(cloud), np.int32)
    segments = []
    for k, p in enumerate(st.planes):
        sid = len(segments) + 1
        seg[st.plane_index == k] = sid
        segments.append(Segment(sid, p.cls, p.name, colour_for(sid)))
    counts: dict[int, int] = {}
    for th in sorted(things, key=lambda th: -len(th.indices)):
        sid = len(segments) + 1
        seg[rest[th.indices]] = sid
        counts[th.cls] = counts.get(th.cls, 0) + 1
        segments.append(Segment(sid, th.cls, f"{CLASS_NAMES[th.cls]}_{counts[th.cls]}", colour_for(sid)))
    scene = PanopticScene(LabelField(cloud.points, seg, cloud.voxel), segments, st.up)
    times = {"fusion": t["fusion"] - t["start"], "stuff": t["stuff"] - t["fusion"], "things": t["things"] - t["stuff"]}
    return scene, times
