"""bench panoptic-real's view figures: the 3D labels projected into a view (z-buffer), and the
GrabCut cross-check, on hand-made scenes with known answers (no field is trained)."""

from __future__ import annotations

import numpy as np

from cloudstudio.bench.panoptic_real import grabcut_foreground, project_labels, project_rect
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import PanopticScene, Segment

INTR = Intrinsics(width=40, height=30, fx=30.0, fy=30.0, cx=20.0, cy=15.0)
EYE = np.eye(4)  # camera at the origin looking along +z


def scene_of(points, ids, voxel: float = 0.01) -> PanopticScene:
    segs = [Segment(i, 9, f"object_{i}", (i, i, i)) for i in sorted(set(ids))]
    return PanopticScene(LabelField(np.asarray(points, float), np.asarray(ids), voxel), segs)


def test_projected_labels_land_on_their_pixel_and_the_nearer_wins() -> None:
    # (0.15, 0, 1): u = 30 * 0.15 / 1 + 20 = 24.5, v = 15 -> pixel (row 15, column 24); the
    # point of segment 2 on the same ray twice as far, (0.3, 0, 2), is hidden behind it;
    # (-0.25, 0.05, 1): u = 12.5, v = 16.5 -> pixel (16, 12)
    scene = scene_of([[0.15, 0, 1], [0.3, 0, 2], [-0.25, 0.05, 1]], [1, 2, 2])
    out = project_labels(scene, INTR, EYE, splat_voxels=0.0)
    assert out[15, 24] == 1 and out[16, 12] == 2
    assert np.count_nonzero(out) == 2


def test_points_behind_or_beside_the_camera_are_ignored() -> None:
    scene = scene_of([[0, 0, -1], [10, 0, 1]], [1, 1])
    assert not project_labels(scene, INTR, EYE).any()
    assert project_rect(scene.points(1), INTR, EYE) is None


def test_grabcut_finds_a_bright_square_on_a_dark_background() -> None:
    rng = np.random.default_rng(0)
    rgb = (rng.random((30, 40, 3)) * 40).astype(np.uint8)
    rgb[10:20, 15:25] = 220
    fg = grabcut_foreground(rgb, (15, 10, 10, 10))
    truth = np.zeros((30, 40), bool)
    truth[10:20, 15:25] = True
    assert (fg & truth).sum() / (fg | truth).sum() > 0.8
    assert grabcut_foreground(rgb, (0, 0, 40, 30)) is None  # no background left to learn from
