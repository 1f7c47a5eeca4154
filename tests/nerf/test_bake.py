"""Baking: back-projection on a known plane, point cloud and TSDF mesh of an analytically rendered
box room (exact ray distances from Open3D's ray caster), the glue to a real TrainedModel
(capture <-> model frame), cancel and progress.

The analytic rooms are tests/helpers/rooms.py's (tests/segmentation/test_export_cli.py uses them too).
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
from cloudstudio.io.cameras import Intrinsics, pixel_rays
from cloudstudio.io.geometry import backproject_distance, distance_to_z
from cloudstudio.nerf.bake import (
    BakeConfig,
    RGBDView,
    bake_point_cloud,
    cloud_from_views,
    mesh_from_views,
    valid_pixels,
)
from cloudstudio.nerf.proxy import quick_cloud_from_views, voxel_average, voxel_average_reference
from helpers.rooms import ROOM_HI, ROOM_LO, box_distance, box_room_views, look_at


# ------------------------------------------------------------------------------ geometry core
def test_backprojected_distance_lies_on_the_plane_and_z_matches() -> None:
    # plane n.x = 2 with n tilted; each ray's distance to it is t = (2 - n.o) / (n.d)
    intr = Intrinsics(40, 30, 35.0, 33.0, 19.3, 15.8)
    c2w = look_at(np.array([0.3, -0.2, 0.1]), np.array([0.5, 0.3, 3.0]))
    n = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    o, d = pixel_rays(intr, c2w, undistort=False)
    t = (2.0 - o @ n) / (d @ n)
    assert (t > 0).all()
    pts = backproject_distance(t.astype(np.float64), intr, c2w)
    assert len(pts) == 40 * 30
    np.testing.assert_allclose(pts @ n, 2.0, atol=1e-9)
    # the z-depth is the point's camera-frame z (distance times the cosine to the optical axis)
    cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]
    np.testing.assert_allclose(distance_to_z(t, intr).reshape(-1), cam[:, 2], rtol=1e-6)
    # float32 distances (what the renderer returns) stay on the plane within 1e-5
    pts32 = backproject_distance(t.astype(np.float32), intr, c2w)
    assert np.abs(pts32 @ n - 2.0).max() < 1e-5


def test_valid_pixels_keep_grazing_planes_and_drop_depth_steps() -> None:
    intr = Intrinsics(40, 30, 20.0, 20.0, 20.0, 15.0)
    c2w = look_at(np.array([0.0, 0.0, 1.0]), np.array([5.0, 0.0, 0.7]))  # floor z = 0 seen at a grazing angle
    o, d = pixel_rays(intr, c2w, undistort=False)
    t = np.where(d[..., 2] < 0, -o[..., 2] / np.minimum(d[..., 2], -1e-12), 0).astype(np.float32)
    acc = (t > 0).astype(np.float32)
    floor = t > 0
    view = RGBDView(np.zeros((30, 40, 3), np.uint8), t, acc, intr, c2w)
    ok = valid_pixels(view, 0.9, 0.1)
    # every floor pixel stays, except the row just below the horizon (its neighbour is a miss)
    first_row = np.argmax(floor.any(1))
    np.testing.assert_array_equal(ok[first_row + 1:], floor[first_row + 1:])
    # a box in front of the floor: a depth step; the pixels on both sides of it go
    t2 = t.copy()
    t2[20:, 10:20] = 0.8
    ok2 = valid_pixels(RGBDView(view.rgb, t2, acc, intr, c2w), 0.9, 0.1)
    assert not ok2[25, 9] and not ok2[25, 10] and not ok2[25, 19] and not ok2[25, 20]
    assert ok2[25, 14] and ok2[25, 5] and ok2[25, 30]  # inside the box's front, and the floor away from it
    # an opacity threshold alone
    np.testing.assert_array_equal(valid_pixels(view, 0.9, 0.0), floor)


# ------------------------------------------------------------------------------ point cloud
def test_point_cloud_of_the_box_room_lies_on_its_walls() -> None:
    views = box_room_views()
    rng = np.random.default_rng(0)
    for v in views[:3]:  # flying pixels: 0.5 % of pixels at a random depth, well inside the room
        k = rng.random(v.distance.shape) < 0.005
        v.distance[k] *= rng.uniform(0.3, 0.7, k.sum())
    cloud = cloud_from_views(views, 0.9, voxel=0.04)
    assert len(cloud) > 2000 and cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8
    dist = box_distance(cloud.points.astype(np.float64))
    # voxel averaging keeps points of one wall on that wall; only voxels across an edge of the
    # room average two walls (off by < a voxel); the flying pixels are gone
    assert np.mean(dist < 1e-5) > 0.9 and dist.max() < 0.04
    np.testing.assert_array_equal(np.unique(cloud.colors, axis=0), [[200, 60, 40]])
    # normals: along the wall's axis and facing into the room (towards the cameras)
    # (away from the room's edges: a normal is fitted to neighbours within 3 voxels)
    p = cloud.points.astype(np.float64)
    wall_d = np.concatenate([p - ROOM_LO, ROOM_HI - p], 1)  # distance to each of the 6 walls
    inward = np.array([1.0, 1, 1, -1, -1, -1])
    wall = np.argmin(wall_d, 1)
    interior = (dist < 1e-5) & (np.sort(wall_d, 1)[:, 1] > 3 * 0.04 + 0.01)
    along = cloud.normals[np.arange(len(p)), wall % 3] * inward[wall]
    assert interior.sum() > 1000 and along[interior].min() > 0.99


def test_point_cloud_keep_filter_and_empty_input() -> None:
    views = box_room_views(32)
    floor = cloud_from_views(views, 0.9, voxel=0.05, keep=lambda p: p[:, 2] < 1e-4)
    assert len(floor) > 100 and np.abs(floor.points[:, 2]).max() < 1e-4  # only the floor is left
    for v in views:
        v.accumulation[:] = 0.0
    empty = cloud_from_views(views, 0.9, voxel=0.05)
    assert len(empty) == 0 and empty.points.shape == (0, 3)


@pytest.mark.parametrize("min_count", [1, 3])
def test_voxel_average_matches_its_reference(min_count) -> None:
    rng = np.random.default_rng(min_count)
    pts = rng.normal(0, 0.3, (600, 3)) - [5.0, 0, 0]  # negative coordinates: floor, not truncation
    cols = rng.integers(0, 256, (600, 3)).astype(np.uint8)
    got_p, got_c = voxel_average(pts, cols, 0.2, min_count)
    ref_p, ref_c = voxel_average_reference(pts, cols, 0.2, min_count)
    assert len(got_p) == len(ref_p) > 10
    np.testing.assert_allclose(got_p, ref_p, atol=1e-6)
    np.testing.assert_array_equal(got_c, ref_c)


def test_voxel_average_known_answer_and_density_filter() -> None:
    pts = np.array([[0.01, 0.01, 0.01], [0.03, 0.05, 0.07], [0.55, 0.0, 0.0], [-0.05, 0.0, 0.0]])
    cols = np.array([[10, 20, 30], [30, 40, 50], [255, 255, 255], [0, 0, 0]], np.uint8)
    p, c = voxel_average(pts, cols, 0.1, min_count=2)  # only voxel (0, 0, 0) holds two points
    np.testing.assert_allclose(p, [[0.02, 0.03, 0.04]], atol=1e-7)
    np.testing.assert_array_equal(c, [[20, 30, 40]])
    assert len(voxel_average(pts, cols, 0.1)[0]) == 3
    assert voxel_average(np.zeros((0, 3)), np.zeros((0, 3), np.uint8), 0.1)[0].shape == (0, 3)


def test_quick_cloud_lies_on_the_walls_and_drops_lone_floaters() -> None:
    views = box_room_views()
    rng = np.random.default_rng(1)
    for v in views[:3]:
        k = rng.random(v.distance.shape) < 0.002  # sparse floaters: alone in their voxel
        v.distance[k] *= rng.uniform(0.3, 0.7, k.sum())
    cloud = quick_cloud_from_views(views, 0.9, voxel=0.04)
    assert len(cloud) > 2000 and cloud.normals is None
    dist = box_distance(cloud.points.astype(np.float64))
    assert np.mean(dist < 1e-5) > 0.85 and np.quantile(dist, 0.999) < 0.04


# ------------------------------------------------------------------------------ mesh
def test_tsdf_mesh_of_the_box_room_is_its_surface_and_closed() -> None:
    voxel = 0.04
    mesh = mesh_from_views(box_room_views(), 0.9, voxel)
    assert len(mesh.faces) > 1000
    # marching cubes puts the surface within a voxel of the walls
    assert box_distance(mesh.vertices).max() < voxel
    assert np.allclose(mesh.vertex_colors, np.array([200, 60, 40]) / 255, atol=2 / 255)
    # every wall was seen, so the surface is closed: manifold3d accepted it; the volume it
    # encloses is the room's 8 m^3 (a shell offset by under half a voxel: 24 m^2 x 0.02 m = 0.5)
    import trimesh

    assert mesh.watertight
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
    assert tm.is_watertight and abs(abs(tm.volume) - 8.0) < 0.5


def test_tsdf_mesh_of_an_open_surface_says_it_is_not_watertight() -> None:
    views = box_room_views()[:1]  # one camera sees one wall: an open patch
    mesh = mesh_from_views(views, 0.9, 0.04)
    assert len(mesh.faces) > 100 and not mesh.watertight
    assert box_distance(mesh.vertices).max() < 0.04
    cfg_no_small = BakeConfig(min_component_fraction=0.5)
    assert len(mesh_from_views(views, 0.9, 0.04, cfg_no_small).faces) <= len(mesh.faces)


@pytest.mark.parametrize("shape", ["open_square", "box_without_lid"])
def test_make_watertight_gives_back_a_non_manifold_mesh_unchanged(shape) -> None:
    """manifold3d 3 returns a status for a non-manifold mesh, 4 raises ManifoldError: either way
    make_watertight returns the input and False (the open surfaces every room scan has)."""
    from cloudstudio.nerf.bake import make_watertight

    if shape == "open_square":  # two triangles: every edge but the diagonal is a boundary
        verts = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
        faces = np.array([[0, 1, 2], [0, 2, 3]], np.int64)
    else:  # a box without its lid: closed but for one square hole
        import trimesh

        box = trimesh.creation.box(extents=(1, 1, 1))
        top = np.asarray(box.triangles_center)[:, 2] > 0.49
        verts, faces = np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64)[~top]
    colors = np.full((len(verts), 3), 0.25)
    v, f, c, closed = make_watertight(verts, faces, colors)
    assert not closed
    assert np.array_equal(v, verts) and np.array_equal(f, faces) and np.array_equal(c, colors)


def test_make_watertight_closes_a_cube() -> None:
    import trimesh
    from cloudstudio.nerf.bake import make_watertight

    box = trimesh.creation.box(extents=(2, 2, 2))
    v, f, c, closed = make_watertight(np.asarray(box.vertices), np.asarray(box.faces, np.int64),
                                      np.full((len(box.vertices), 3), 0.5))
    assert closed and len(f) == 12
    assert abs(trimesh.Trimesh(v, f, process=False).volume - 8.0) < 1e-6
    assert np.allclose(c, 0.5, atol=1e-6)


# ------------------------------------------------------------------------------ a real field
def _tiny_trained_model():
    import torch
    from cloudstudio.nerf.model import NerfactoModel
    from cloudstudio.nerf.render_api import TrainedModel

    from helpers.training import tiny_config

    torch.manual_seed(0)
    cfg = tiny_config().model
    cfg.background_color = "last_sample"
    model = NerfactoModel(cfg, num_images=2).eval()
    to_model = np.diag([0.5, 0.5, 0.5, 1.0])  # capture -> model: scale 0.5, then a shift
    to_model[:3, 3] = [0.1, -0.2, 0.05]
    return TrainedModel(model, to_model)


def test_bake_of_a_real_model_is_in_capture_coordinates() -> None:
    import torch
    from cloudstudio.nerf.data import camera_rays
    from cloudstudio.nerf.model import render_in_chunks

    tm = _tiny_trained_model()
    intr = Intrinsics(32, 24, 30.0, 30.0, 16.0, 12.0)
    c2w = look_at(np.array([0.2, 0.1, 0.3]), np.array([0.0, 1.0, 0.3]))
    calls = []
    cloud = bake_point_cloud(tm, [(intr, c2w)], scale=0.5, min_accumulation=0.0, voxel=1e-6,
                             progress=lambda d, t: calls.append((d, t)),
                             config=BakeConfig(depth_edge=0.0, outlier_neighbours=10 ** 9, normals=False))
    assert calls == [(1, 1)] and len(cloud) == 16 * 12
    # independently: the model's own rays and depth in the MODEL frame, mapped back to capture
    small = intr.scaled(0.5)
    o, d = camera_rays(small, tm.pose_to_model(c2w))
    with torch.no_grad():
        out = render_in_chunks(tm.model, tm.model.make_rays(o, d))
    x_model = (o + d * out.depth.reshape(-1, 1)).double().numpy()
    x_capture = (x_model - tm.to_model[:3, 3]) @ np.linalg.inv(tm.to_model[:3, :3]).T
    got = cloud.points[np.lexsort(cloud.points.T)]
    want = x_capture[np.lexsort(x_capture.T)]
    np.testing.assert_allclose(got, want, atol=2e-5)


def test_bake_cancel_returns_none() -> None:
    tm = _tiny_trained_model()
    intr = Intrinsics(16, 12, 15.0, 15.0, 8.0, 6.0)
    cancel = threading.Event()
    cancel.set()
    assert bake_point_cloud(tm, [(intr, np.eye(4))] * 3, scale=1.0, cancel=cancel) is None
    from cloudstudio.nerf.bake import bake_mesh

    assert bake_mesh(tm, [(intr, np.eye(4))], cancel=cancel) is None
    assert mesh_from_views(box_room_views(16), 0.9, 0.1, cancel=cancel) is None  # during fusion


@pytest.mark.parametrize("scale", [0.25, 1.0])
def test_render_size_follows_scale(scale) -> None:
    from cloudstudio.nerf.bake import render_rgbd

    tm = _tiny_trained_model()
    views = render_rgbd(tm, [(Intrinsics(32, 24, 30.0, 30.0, 16.0, 12.0), np.eye(4))], scale)
    assert views[0].distance.shape == (round(24 * scale), round(32 * scale))
    assert views[0].intr.fx == pytest.approx(30.0 * scale)


# ------------------------------------------------------------------------------ the bench's metrics
def test_export_metrics_of_a_plane_offset_by_one_centimetre() -> None:
    """bench/export.py: reconstruction = the GT square 1 cm higher -> every distance is 1 cm, so
    chamfer = (0.01 + 0.01) / 2 = 0.01; all within 2 cm, none within 0.5 cm."""
    import trimesh
    from cloudstudio.bench.export import evaluate_cloud, evaluate_mesh

    gt = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    g = np.linspace(0.05, 0.95, 10)
    gt_samples = np.stack(np.meshgrid(g, g, [0.0]), -1).reshape(-1, 3)
    visible = np.ones(len(gt_samples), bool)
    rec_v = np.asarray(gt.vertices) + [0, 0, 0.01]
    m = evaluate_mesh(rec_v, np.asarray(gt.faces), gt, gt_samples, visible, 0.02, n=2000)
    assert m["chamfer_m"] == pytest.approx(0.01, abs=1e-6)
    assert m["accuracy"] == 1.0 and m["completeness"] == 1.0
    m = evaluate_mesh(rec_v, np.asarray(gt.faces), gt, gt_samples, visible, 0.005, n=2000)
    assert m["accuracy"] == 0.0 and m["completeness"] == 0.0
    # a point cloud of the same offset plane; half the GT counted as unseen changes nothing here
    c = evaluate_cloud(gt_samples + [0, 0, 0.01], gt, gt_samples, np.arange(len(gt_samples)) % 2 == 0, 0.02)
    assert c["chamfer_m"] == pytest.approx(0.01, abs=1e-6) and c["completeness_all"] == 1.0


def test_visible_samples_are_those_a_view_saw(tmp_path) -> None:
    import json

    from cloudstudio.bench.export import visible_samples

    intr = Intrinsics(20, 10, 10.0, 10.0, 10.0, 5.0)  # sees x/z in [-1, 1], y/z in [-0.5, 0.5]
    (tmp_path / "depth").mkdir()
    np.save(tmp_path / "depth" / "00000.npy", np.full((10, 20), 2.0, np.float32))  # a wall at z = 2
    (tmp_path / "gt.json").write_text(json.dumps({"intrinsics": intr.to_dict(), "c2w": [np.eye(4).tolist()]}))
    samples = np.array([[0.5, 0.2, 2.0],    # on the wall, in view
                        [2.5, 0.0, 2.0],    # on the wall's plane, outside the image (x / z = 1.25)
                        [0.0, 0.0, 2.5],    # behind the wall
                        [0.0, 0.0, 1.5],    # in front of it (free space)
                        [0.0, 0.0, -2.0]])  # behind the camera
    np.testing.assert_array_equal(visible_samples(samples, tmp_path, [0], 0.02), [True, False, False, False, False])
