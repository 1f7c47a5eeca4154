"""Is a capture a room walked through, or one object walked round? (``segment --kind auto``)

The editor's Segment button and ``cloudstudio segment`` (default ``--kind auto``) pick the room
pipeline (segmentation.pipeline: floor, walls, furniture in metres) or the object-centred one
(segmentation.object_centric: the main object apart from its support) with this rule, so a user
never has to know which is which:

- the cameras must converge: their optical axes pass near one focus point (the least-squares
  point of object_centric.focus_point), the median angle between a camera's axis and its ray to
  the focus under ``max_axis_deg``, with the focus in front of at least ``min_in_front`` of them.
  A walkthrough (cameras looking outward or along a corridor) fails this and is a room;
- what the cameras see must lie inside their ring: under ``max_beyond`` of the scene points are
  farther from the focus than the median camera. Around a cup on a table the background beyond
  the ring is a small part of what SfM reconstructs; in a room the floor and walls surround the
  cameras.

Measured with the SfM points of the projects here (fraction beyond the ring / median axis angle):
cup 0.02 / 5.0 deg, beer 0.11 / 4.7, mouse 0.001 / 4.4; the synthetic rooms, whose cameras all
look at the room's centre, 0.42-0.45 / 0.9-12.8. The thresholds sit between the two groups.

Points: the scene's SfM points. A project without them (a transforms.json capture such as the
figurine) is a room unless the user says otherwise (``--kind object``, or the editor's choice
beside its Segment button). Depth rendered from the field does not tell the two apart: around a
cup in a living room the field renders the whole living room too, so 69-78 % of the rendered
points of beer and figurine lie beyond the camera ring, more than in the synthetic rooms (43-45 %),
and the centre of a synthetic room's views hits its furniture as the centre of an object
capture hits the object (a throwaway probe of 6 views at 80x60 on last session's fields).
Pure numpy; any thread.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

MAX_AXIS_DEG = 20.0
MIN_IN_FRONT = 0.9
MAX_BEYOND = 0.25
MIN_POINTS = 50


@dataclass(frozen=True)
class KindDecision:
    """kind "room" or "object"; reason: one sentence for the log and the user; figures: the
    measured axis angle (degrees), the fraction in front, the fraction of points beyond the ring
    (None where a test stopped before it)."""

    kind: str
    reason: str
    axis_deg: float | None = None
    in_front: float | None = None
    beyond: float | None = None


def decide(c2w: np.ndarray, points: np.ndarray | None) -> KindDecision:
    """cameras (V,4,4) camera-to-world, +z forward; points (N,3) in the same frame or None."""
    from cloudstudio.segmentation.object_centric import cameras_converge, focus_point

    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    if len(c2w) < 3 or not cameras_converge(c2w):
        return KindDecision("room", "fewer than three cameras, or their axes are parallel: not a walk round an object")
    focus = focus_point(c2w)
    centres = c2w[:, :3, 3]
    axes = c2w[:, :3, 2] / np.linalg.norm(c2w[:, :3, 2], axis=1, keepdims=True)
    to_focus = focus - centres
    dist = np.linalg.norm(to_focus, axis=1)
    cos = np.einsum("ij,ij->i", to_focus, axes) / np.maximum(dist, 1e-12)
    axis_deg = float(np.degrees(np.median(np.arccos(np.clip(cos, -1.0, 1.0)))))
    in_front = float(np.mean(cos > 0))
    if axis_deg > MAX_AXIS_DEG or in_front < MIN_IN_FRONT:
        return KindDecision("room", f"the cameras do not look at one point (median {axis_deg:.0f} deg off it, "
                            f"{in_front:.0%} face it)", axis_deg, in_front)
    pts = None if points is None else np.asarray(points, np.float64).reshape(-1, 3)
    if pts is None or len(pts) < MIN_POINTS:
        return KindDecision("room", "too few scene points to tell; labelled as a room", axis_deg, in_front)
    ring = float(np.median(dist))
    beyond = float(np.mean(np.linalg.norm(pts - focus, axis=1) > ring))
    if beyond >= MAX_BEYOND:
        return KindDecision("room", f"the cameras look at one point, but {beyond:.0%} of the scene lies beyond "
                            "them (walls and floor around the cameras)", axis_deg, in_front, beyond)
    return KindDecision("object", f"the cameras circle one point ({axis_deg:.0f} deg) and {1 - beyond:.0%} of the "
                        "scene lies inside their ring", axis_deg, in_front, beyond)


def decide_for_project(project) -> KindDecision:
    """The decision for a project folder from its cameras and SfM points (a room where it has none)."""
    from cloudstudio.nerf.data import load_project_scene

    scene = load_project_scene(project)
    c2w = np.asarray(scene.c2w, np.float64)
    return decide(c2w[scene.train_indices or list(range(len(c2w)))], scene.points)
