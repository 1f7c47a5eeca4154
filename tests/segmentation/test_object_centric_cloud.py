"""segment_cloud on synthetic surface point sets with known answers (no fusion, no field): a
table plane with a cylinder standing on it, seen by a ring of cameras 2 units from the focus."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.io.synthetic import look_at
from cloudstudio.segmentation.fusion import SurfaceCloud
from cloudstudio.segmentation.object_centric import (ObjectCentricConfig, capture_frame, segment_cloud,
                                                     up_hint)
from cloudstudio.segmentation.stuff import FLOOR

RADIUS = 2.0                     # camera ring: 2 units from the focus (0, 0, 0.15)
VOXEL = RADIUS / 150             # the default voxel_radii: 0.0133 units
FOCUS = np.array([0.0, 0.0, 0.15])


def ring(n: int = 12, elevation_deg: float = 35.0) -> np.ndarray:
    """(n,4,4) cameras on a circle RADIUS from FOCUS, looking at it."""
    e = np.radians(elevation_deg)
    eyes = [FOCUS + RADIUS * np.array([np.cos(a) * np.cos(e), np.sin(a) * np.cos(e), np.sin(e)])
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]
    return np.stack([look_at(p, FOCUS) for p in eyes])


def disc(r: float, z: float = 0.0, step: float = VOXEL) -> np.ndarray:
    g = np.arange(-r, r + step / 2, step)
    x, y = np.meshgrid(g, g)
    keep = np.hypot(x, y) <= r
    return np.stack([x[keep], y[keep], np.full(keep.sum(), z)], 1)


def cylinder(r: float, h: float, centre=(0.0, 0.0), z0: float = 0.0, step: float = VOXEL) -> np.ndarray:
    """Side and top surface samples of an upright cylinder standing at height z0."""
    a = np.arange(0, 2 * np.pi, step / r)
    z = np.arange(z0, z0 + h, step)
    A, Z = np.meshgrid(a, z)
    side = np.stack([r * np.cos(A).ravel(), r * np.sin(A).ravel(), Z.ravel()], 1)
    top = disc(r, z0 + h, step)
    return np.concatenate([side, top]) + np.array([*centre, 0.0])


def cloud_of(*parts: np.ndarray) -> tuple[SurfaceCloud, np.ndarray]:
    """(SurfaceCloud of the parts, (N,) part index of each point)."""
    pts = np.concatenate(parts)
    part = np.concatenate([np.full(len(p), k) for k, p in enumerate(parts)])
    return SurfaceCloud(pts, np.full_like(pts, 0.5), np.tile([0.0, 0.0, 1.0], (len(pts), 1)), VOXEL), part


def labels(scene, name: str) -> np.ndarray:
    sid = next(s.id for s in scene.segments.values() if s.name == name)
    return scene.field.segment == sid


def test_capture_frame_of_a_ring() -> None:
    focus, radius = capture_frame(ring())
    np.testing.assert_allclose(focus, FOCUS, atol=1e-9)
    assert radius == pytest.approx(RADIUS)


def test_plane_and_cylinder_give_support_and_one_object() -> None:
    cloud, part = cloud_of(disc(1.2), cylinder(0.15, 0.3))
    scene = segment_cloud(cloud, ring())
    assert [s.name for s in scene.things()] == ["main_object"]
    assert scene.segment(1).name == "support" and scene.segment(1).cls == FLOOR
    np.testing.assert_allclose(abs(scene.up @ [0, 0, 1]), 1.0, atol=1e-3)
    main = labels(scene, "main_object")
    # the lowest lift_radii (0.02 * 2 = 0.04 units) of the 0.3-tall side is not the object: at
    # most 0.04 / 0.3 = 13 % of the side (the top disc is all in): recall > 0.85, precision 1
    assert main[part == 1].mean() > 0.85 and not main[part == 0].any()
    assert labels(scene, "support")[part == 0].mean() > 0.99


def test_neighbour_on_the_table_is_a_second_object() -> None:
    cloud, part = cloud_of(disc(1.2), cylinder(0.15, 0.3), cylinder(0.1, 0.2, centre=(0.7, 0.0)))
    scene = segment_cloud(cloud, ring())
    assert [s.name for s in scene.things()] == ["main_object", "object_1"]
    assert labels(scene, "main_object")[part == 1].mean() > 0.85
    # its lowest 0.04 of 0.2 is under the lift: 1 - 0.025 / 0.157 of its area = 0.84 (fewer
    # samples on the side than on the top: 0.78 measured)
    assert labels(scene, "object_1")[part == 2].mean() > 0.7


def test_fragments_join_the_main_object_and_specks_are_dropped() -> None:
    # the cylinder's top floats 4 voxels above its side (a gap of noisy depth: over link_voxels)
    # and a 9-point speck hangs in the air far from everything
    top = disc(0.15, 0.3 + 4 * VOXEL)
    speck = np.array([0.8, 0.8, 0.8]) + VOXEL * np.stack(np.meshgrid(*[np.arange(3)] * 3), -1).reshape(-1, 3)
    cloud, part = cloud_of(disc(1.2), cylinder(0.15, 0.3)[:-len(disc(0.15))], top, speck)
    scene = segment_cloud(cloud, ring())
    assert [s.name for s in scene.things()] == ["main_object"]
    main = labels(scene, "main_object")
    assert main[part == 2].all() and not scene.field.segment[part == 3].any()


def test_level_planes_are_preferred_over_a_nearer_wall() -> None:
    # a wall 0.4 behind the object: nearer to the focus than the table is, but vertical
    g = np.arange(-1.0, 1.0, VOXEL)
    y, z = np.meshgrid(g, np.arange(0.0, 1.0, VOXEL))
    wall = np.stack([np.full(y.size, -0.4), y.ravel(), z.ravel()], 1)
    cloud, part = cloud_of(disc(1.2)[disc(1.2)[:, 0] > -0.4 + 2 * VOXEL], cylinder(0.15, 0.3), wall)
    scene = segment_cloud(cloud, ring())
    assert labels(scene, "support")[part == 0].mean() > 0.99
    assert labels(scene, "main_object")[part == 1].mean() > 0.85


@pytest.mark.parametrize("n_points", [0, 5, 200])
def test_hard_cases_give_a_scene(n_points: int) -> None:
    rng = np.random.default_rng(0)
    pts = FOCUS + 0.3 * rng.standard_normal((n_points, 3))
    cloud = SurfaceCloud(pts, np.zeros((n_points, 3)), np.zeros((n_points, 3)), VOXEL)
    scene = segment_cloud(cloud, ring(3))
    assert len(scene.field.segment) == n_points and len(scene.things()) <= 1


def test_object_without_a_support_is_still_the_main_object() -> None:
    cloud, part = cloud_of(cylinder(0.15, 0.3))
    scene = segment_cloud(cloud, ring())
    assert "main_object" in [s.name for s in scene.things()]
    assert labels(scene, "main_object").mean() > 0.7  # a plane may be taken for its top


def test_one_camera_or_parallel_cameras_do_not_crash() -> None:
    one = ring(1)
    focus, radius = capture_frame(one, depth_hint=RADIUS)
    np.testing.assert_allclose(focus, FOCUS, atol=1e-9)
    cloud, _ = cloud_of(disc(1.2), cylinder(0.15, 0.3))
    scene = segment_cloud(cloud, one)
    assert len(scene.things()) >= 1


def test_up_hint_when_the_down_axes_cancel() -> None:
    c2w = np.concatenate([ring(1), ring(1)])
    c2w[1, :3, :2] *= -1  # the same camera rolled half a turn: the down axes cancel
    up = up_hint(c2w, FOCUS)
    # the focus-to-camera direction instead: 35 degrees elevation, sin 35 = 0.57 up
    assert up @ [0, 0, 1] == pytest.approx(np.sin(np.radians(35.0)))


def plane_depth(c2w: np.ndarray, intr) -> np.ndarray:
    """(H,W) exact z-depth of the plane z = 0 seen by camera ``c2w`` (0 where it is not hit)."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    d_cam = np.stack([(u + 0.5 - intr.cx) / intr.fx, (v + 0.5 - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    d_world = d_cam @ c2w[:3, :3].T
    t = -c2w[2, 3] / d_world[..., 2]  # ray parameter where the ray meets z = 0 (z-depth, as d_cam.z = 1)
    return np.where(t > 0, t, 0).astype(np.float32)


def test_consistent_views_drop_what_other_views_do_not_confirm() -> None:
    from cloudstudio.io.cameras import Intrinsics
    from cloudstudio.segmentation.object_centric import consistent_views

    intr = Intrinsics(width=80, height=60, fx=60.0, fy=60.0, cx=40.0, cy=30.0)
    cams = ring(3, elevation_deg=60.0)
    views = [(np.zeros((60, 80, 3), np.uint8), plane_depth(c, intr), intr, c) for c in cams]
    fog = views[0][1].copy()
    fog[20:40, 30:50] *= 3.0  # a patch of fog: three times too deep, where no other view sees it
    views[0] = (views[0][0], fog, intr, cams[0])
    out = consistent_views(views, rel=0.03, min_agree=1)
    assert not out[0][1][20:40, 30:50].any()
    # the rest of view 0: kept where another view sees the same floor (most of it: the views
    # look at one point from 60 degrees up, 120 degrees apart)
    rest = np.ones((60, 80), bool)
    rest[20:40, 30:50] = False
    assert (out[0][1][rest] > 0).mean() > 0.5
    np.testing.assert_array_equal(out[0][1][out[0][1] > 0], fog[out[0][1] > 0])  # kept as it was


def test_background_far_from_the_focus_is_not_an_object() -> None:
    # a cylinder 2.5 units out: beyond object_reach_radii (1.0 * RADIUS = 2 units) of the focus line
    cloud, part = cloud_of(disc(1.2), cylinder(0.15, 0.3), cylinder(0.15, 0.3, centre=(2.5, 0.0)))
    scene = segment_cloud(cloud, ring())
    assert [s.name for s in scene.things()] == ["main_object"]
    # its foot lies in the support's plane (support); the rest of it is unlabelled
    assert set(np.unique(scene.field.segment[part == 2])) <= {0, 1}
