"""TSDF fusion of a known plane, the voxel-size rule, and gravity refined by the dominant plane."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.segmentation.fusion import FusionConfig, SurfaceCloud, fuse, voxel_for_extent
from cloudstudio.segmentation.stuff import estimate_gravity


class PlaneSource:
    """Two cameras at the origin region looking +z at a wall z = 2 (depth 2 everywhere)."""

    def views(self):
        intr = Intrinsics(80, 60, 60.0, 60.0, 40.0, 30.0)
        for dx in (0.0, 0.1):
            c2w = np.eye(4)
            c2w[0, 3] = dx
            yield np.full((60, 80, 3), 128, np.uint8), np.full((60, 80), 2.0, np.float32), intr, c2w


def test_fused_plane_lies_at_its_depth_with_normals_to_the_camera() -> None:
    cloud = fuse(PlaneSource(), FusionConfig(voxel=0.02))
    assert len(cloud) > 1000
    # the wall is at z = 2; the TSDF zero crossing is interpolated, well within half a voxel
    assert np.abs(cloud.points[:, 2] - 2.0).max() < 0.01
    assert np.mean(cloud.normals[:, 2] < -0.95) > 0.95  # into free space, towards the cameras
    np.testing.assert_allclose(cloud.colors.mean(0), 128 / 255, atol=0.01)


def test_voxel_follows_extent() -> None:
    assert voxel_for_extent(5.0) == pytest.approx(0.025)  # 5 m / 200
    assert voxel_for_extent(0.1) == 0.01 and voxel_for_extent(100.0) == 0.08  # clamped


def test_gravity_refined_by_dominant_plane() -> None:
    # cameras tilted by 10 deg about x (their -y axes lean), floor exactly z = 0 (normal +z)
    a = np.radians(10)
    R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    c2w = np.eye(4)
    c2w[:3, :3] = R @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # level camera looking +y, tilted
    floor = (np.array([0.0, 0.0, 1.0]), 0.0, np.arange(100))
    cloud = SurfaceCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), 0.02)
    cam_up = estimate_gravity(cloud, c2w[None], [])
    assert np.degrees(np.arccos(cam_up @ [0, 0, 1])) == pytest.approx(10, abs=1e-6)
    np.testing.assert_allclose(estimate_gravity(cloud, c2w[None], [floor]), [0, 0, 1])


def test_despeckle_drops_lone_pixels_and_keeps_thin_poles() -> None:
    from cloudstudio.segmentation.fusion import despeckle

    d = np.full((9, 9), 3.0, np.float32)
    d[4, 4] = 0.7      # a floater: none of its 8 neighbours is within 5 % of 0.7
    d[:, 7] = 1.0      # a 1-pixel-wide pole in front of the wall: 2 neighbours along it agree
    d[0, 0] = 0.0      # no hit stays no hit
    out = despeckle(d, 0.05)
    assert out[4, 4] == 0 and out[0, 0] == 0
    # the pole keeps its inner pixels; its two end pixels have one neighbour along it (the image
    # border is no hit) and go
    assert np.all(out[1:8, 7] == 1.0) and out[0, 7] == 0 and out[8, 7] == 0 and out[4, 3] == 3.0
    # the wall pixels round the floater still have 7 agreeing neighbours
    wall = out[2:7, 1:6].copy()
    wall[2, 3] = 3.0  # (4, 4): the floater
    assert np.all(wall == 3.0)


def _grid_plane(origin, u, v, nu, nv, normal, step):
    """Points on origin + i*step*u + j*step*v (i < nu, j < nv) with one normal."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    p = np.asarray(origin, float) + (i.reshape(-1, 1) * step) * np.asarray(u, float) + (j.reshape(-1, 1) * step) * np.asarray(v, float)
    return p, np.tile(np.asarray(normal, float), (len(p), 1))


def _room_with_a_front(out_m: float, top_m: float = 1.4):
    """A 4 x 4 x 2.5 m room (voxel 2.5 cm) with a 1 m wide front rising to ``top_m``, ``out_m``
    before the wall y = 2 (the wall behind it unseen); four level cameras in the middle."""
    from cloudstudio.segmentation.stuff import StuffConfig, classify_stuff

    s = 0.025
    parts = [_grid_plane((-2, -2, 0), (1, 0, 0), (0, 1, 0), 160, 160, (0, 0, 1), s)]        # floor
    for x, nx in ((-2, 1), (2, -1)):
        parts.append(_grid_plane((x, -2, 0), (0, 1, 0), (0, 0, 1), 160, 100, (nx, 0, 0), s))
    parts.append(_grid_plane((-2, -2, 0), (1, 0, 0), (0, 0, 1), 160, 100, (0, 1, 0), s))   # wall y = -2
    back, bn = _grid_plane((-2, 2, 0), (1, 0, 0), (0, 0, 1), 160, 100, (0, -1, 0), s)      # wall y = 2
    hidden = (np.abs(back[:, 0]) < 0.5) & (back[:, 2] < top_m)
    parts.append((back[~hidden], bn[~hidden]))
    front = _grid_plane((-0.5, 2 - out_m, 0.0), (1, 0, 0), (0, 0, 1), 40, round(top_m / s), (0, -1, 0), s)
    parts.append(front)
    pts = np.concatenate([p for p, _ in parts])
    nrm = np.concatenate([n for _, n in parts])
    cloud = SurfaceCloud(pts, np.full_like(pts, 0.5), nrm, s)
    c2w = np.tile(np.eye(4), (4, 1, 1))
    c2w[:, :3, 3] = [(0.3, 0, 1.5), (-0.3, 0, 1.5), (0, 0.3, 1.5), (0, -0.3, 1.5)]
    c2w[:, :3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # level, looking +y
    cfg = StuffConfig(behind_fraction=0.05, assign_voxels=2.0, ghost_m=0.25)  # rendered depth's
    return classify_stuff(cloud, c2w, cfg), len(front[0])


def test_a_shelf_front_against_a_wall_is_no_second_wall() -> None:
    """A shelf's 1 x 1.4 m front 0.2 m before a wall (inside rendered depth's 0.25 m ghost band)
    passes the boundary test, as the wall does; only the larger one is a wall."""
    from cloudstudio.segmentation.stuff import WALL

    st, n_front = _room_with_a_front(0.2)
    walls = [p for p in st.planes if p.cls == WALL]
    assert len(walls) == 4
    assert min(abs(p.d) for p in walls) > 1.9  # no wall nearer than the room's
    assert np.mean(st.label[-n_front:] == 0) > 0.95  # the shelf's front is left to the things


def test_one_wall_per_side_rules() -> None:
    """Same-facing walls: the largest stays; a smaller one in front of it (any distance) or just
    behind it (within the gap) goes; one farther behind, or facing another way, stays."""
    from cloudstudio.segmentation.stuff import WALL, _one_wall_per_side

    n = np.array([0.0, -1.0, 0.0])  # facing the eye at the origin from y = +2
    wall = (WALL, n, 2.0, 8.0, 0.0)
    front_far = (WALL, n, 1.5, 1.3, 0.0)       # 0.5 m in front
    ghost = (WALL, n, 2.2, 1.0, 0.0)           # 0.2 m behind
    alcove = (WALL, n, 2.6, 1.0, 0.0)          # 0.6 m behind
    tilted = (WALL, np.array([0.0, -0.98, 0.17]) / np.linalg.norm([0.0, -0.98, 0.17]), 1.9, 1.2, 0.0)
    side = (WALL, np.array([-1.0, 0.0, 0.0]), 2.0, 1.0, 0.0)
    kept = _one_wall_per_side([front_far, ghost, alcove, tilted, side, wall], 0.25, 12.0, np.zeros(3))
    assert [c[3] for c in kept] == [1.0, 1.0, 8.0] and kept[0] is alcove and kept[1] is side


class FarPixelSource(PlaneSource):
    """The wall of PlaneSource, with a 6 x 6 patch seen through to 150 m (a field's far background)."""

    def views(self):
        for rgb, depth, intr, c2w in super().views():
            depth = depth.copy()
            depth[20:26, 30:36] = 150.0
            yield rgb, depth, intr, c2w


def test_depth_far_outside_the_views_box_is_not_fused() -> None:
    kept = fuse(FarPixelSource(), FusionConfig(voxel=0.02, depth_max=1000.0))
    assert len(kept) > 1000 and kept.points[:, 2].max() < 2.1  # only the wall
    raw = fuse(FarPixelSource(), FusionConfig(voxel=0.02, depth_max=1000.0, box_margin=None))
    assert raw.points[:, 2].max() > 100  # without the box the far patch becomes surface
