"""io.geometry: ray distance <-> z-depth, back-projection against io.cameras.project, the normal
flip, the default voxel, pose interpolation and the camera to render: known answers and round
trips."""

from __future__ import annotations

import json

import numpy as np
import pytest
from cloudstudio.io.cameras import Intrinsics, pixel_rays, project, rotation_error_deg
from cloudstudio.io.geometry import (
    backproject,
    backproject_distance,
    default_voxel,
    distance_to_z,
    face_cameras,
    interpolate_poses,
    pixel_points,
    poses_at,
    read_pose_file,
    render_camera,
    slerp_rotations,
    z_to_distance,
)
from scipy.spatial.transform import Rotation

INTR = Intrinsics(40, 30, 35.0, 33.0, 19.3, 15.8)


def _pose(rotvec, centre) -> np.ndarray:
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    c2w[:3, 3] = centre
    return c2w


C2W = _pose([0.2, -0.4, 0.1], [0.3, -0.2, 0.1])


def test_distance_to_z_known_answers() -> None:
    # fx = fy = 2, cx = 2, cy = 0.5: pixel (col 3, row 0) has x_n = (3.5 - 2) / 2 = 0.75, y_n = 0,
    # cos = 1 / sqrt(1 + 0.75^2) = 0.8, so a distance of 5 along its ray is 4 along +z
    intr = Intrinsics(4, 1, 2.0, 2.0, 2.0, 0.5)
    z = distance_to_z(np.full((1, 4), 5.0, np.float32), intr)
    assert z.dtype == np.float32
    assert z[0, 3] == pytest.approx(4.0, rel=1e-6)
    # col 1: x_n = -0.25, cos = 1 / sqrt(1.0625)
    assert z[0, 1] == pytest.approx(5.0 / np.sqrt(1.0625), rel=1e-6)
    # pixel (0, 0) of a 4x2 image, cx = 2, cy = 1: x_n = -0.75, y_n = -0.25: |(x, y, 1)| = sqrt(1.625)
    z = distance_to_z(np.full((2, 4), 3.0, np.float32), Intrinsics(4, 2, 2.0, 2.0, 2.0, 1.0))
    assert z[0, 0] == pytest.approx(3.0 / np.sqrt(1.625), rel=1e-6)


def test_distance_to_z_checks_the_shape() -> None:
    with pytest.raises(ValueError):
        distance_to_z(np.zeros((2, 4)), Intrinsics(4, 1, 2.0, 2.0, 2.0, 0.5))
    with pytest.raises(ValueError):
        z_to_distance(np.zeros((4, 2)), Intrinsics(4, 2, 2.0, 2.0, 2.0, 1.0))


def test_z_to_distance_to_z_round_trip() -> None:
    rng = np.random.default_rng(0)
    z = rng.uniform(0.1, 20.0, (INTR.height, INTR.width)).astype(np.float32)
    z[3, 4] = 0.0  # no hit stays no hit
    back = distance_to_z(z_to_distance(z, INTR), INTR)
    np.testing.assert_allclose(back, z, rtol=1e-6)
    assert back[3, 4] == 0.0


def test_backproject_then_project_gives_the_pixel_and_depth_back() -> None:
    rng = np.random.default_rng(1)
    z = rng.uniform(0.5, 4.0, (INTR.height, INTR.width))
    z[::7, ::5] = 0.0  # holes: not back-projected
    pts = backproject(z, INTR, C2W)
    hit = np.nonzero(z > 0)
    assert len(pts) == len(hit[0])
    uv, depth = project(pts, C2W, INTR)
    np.testing.assert_allclose(uv, np.stack([hit[1] + 0.5, hit[0] + 0.5], 1), atol=1e-9)
    np.testing.assert_allclose(depth, z[hit], rtol=1e-12)


def test_backproject_stride_samples_the_grid_centres() -> None:
    z = np.full((INTR.height, INTR.width), 2.0)
    pts = backproject(z, INTR, C2W, stride=4)
    # rows 2, 6, ..., 26 (7) and columns 2, 6, ..., 38 (10), row-major
    assert len(pts) == 7 * 10
    uv, _ = project(pts, C2W, INTR)
    np.testing.assert_allclose(uv[:2], [[2.5, 2.5], [6.5, 2.5]], atol=1e-9)
    np.testing.assert_allclose(uv[10], [2.5, 6.5], atol=1e-9)


def test_ray_distance_and_z_depth_backprojections_agree() -> None:
    # a distance t along each unit ray and its z-depth name the same point
    o, d = pixel_rays(INTR, C2W, undistort=False)
    t = np.random.default_rng(2).uniform(0.5, 5.0, (INTR.height, INTR.width))
    from_t = backproject_distance(t, INTR, C2W)
    np.testing.assert_allclose(from_t, (o + d * t[..., None]).reshape(-1, 3), atol=1e-12)
    from_z = backproject(distance_to_z(t, INTR).astype(np.float64), INTR, C2W)
    np.testing.assert_allclose(from_z, from_t, atol=1e-5)  # float32 z


def test_pixel_points_known_answer_and_both_depth_kinds() -> None:
    # fx = fy = 2, cx = 2, cy = 0.5, identity camera: pixel (col 3, row 0) is x_n = 0.75, y_n = 0;
    # z-depth 4 -> (3, 0, 4); a ray distance of 5 is the same point (|(0.75, 0, 1)| = 1.25)
    intr = Intrinsics(4, 1, 2.0, 2.0, 2.0, 0.5)
    np.testing.assert_allclose(pixel_points([3], [0], [4.0], intr, np.eye(4)), [[3, 0, 4]], atol=1e-15)
    np.testing.assert_allclose(pixel_points([3], [0], [5.0], intr, np.eye(4), ray_distance=True),
                               [[3, 0, 4]], atol=1e-15)
    # every pixel: the same points as backproject (z-depth) and backproject_distance (ray distance)
    rng = np.random.default_rng(3)
    t = rng.uniform(0.5, 5.0, (INTR.height, INTR.width))
    rows, cols = np.nonzero(t > 0)
    np.testing.assert_array_equal(pixel_points(cols, rows, t[rows, cols], INTR, C2W), backproject(t, INTR, C2W))
    np.testing.assert_allclose(pixel_points(cols, rows, t[rows, cols], INTR, C2W, ray_distance=True),
                               backproject_distance(t, INTR, C2W), atol=1e-12)


def test_face_cameras_turns_normals_towards_the_nearest_camera() -> None:
    points = np.array([[0.0, 0, 0], [10.0, 0, 0]])
    centres = np.array([[0.0, 0, 1], [10.0, 0, -1]])
    normals = np.array([[0.0, 0, -1], [0.0, 0, -1]])
    out = face_cameras(points, normals, centres)
    np.testing.assert_array_equal(out, [[0, 0, 1], [0, 0, -1]])  # the first flips, the second not
    np.testing.assert_array_equal(normals, [[0, 0, -1], [0, 0, -1]])  # the input is left alone


def test_default_voxel_is_a_fraction_of_the_robust_extent() -> None:
    # 0..4 m along x, 0..1 along y, z = 0: the 1-99 % box is 3.92 x 0.98, fraction 1/100 -> 3.92 cm
    g = np.stack(np.meshgrid(np.linspace(0, 4, 101), np.linspace(0, 1, 101), [0.0]), -1).reshape(-1, 3)
    assert default_voxel(g, 0.01) == pytest.approx(0.0392)
    assert default_voxel(g[:1], 0.01) == 1e-3  # too few points
    assert default_voxel(np.zeros((5, 3)), 0.01) == 1e-6  # a point set without extent


def test_slerp_and_poses_at_known_answer() -> None:
    # keys at t = 0 and t = 2: identity at (0,0,0) and 90 degrees about z at (2,0,0)
    keys = np.stack([_pose([0, 0, 0], [0, 0, 0]), _pose([0, 0, np.pi / 2], [2, 0, 0])])
    out = poses_at([0.0, 2.0], keys, [0.0, 0.5, 1.0, 2.0])
    np.testing.assert_allclose(out[:, :3, 3], [[0, 0, 0], [0.5, 0, 0], [1, 0, 0], [2, 0, 0]], atol=1e-12)
    np.testing.assert_allclose(rotation_error_deg(np.eye(3), out[:, :3, :3]), [0, 22.5, 45, 90], atol=1e-9)
    np.testing.assert_allclose(slerp_rotations([0.0, 2.0], keys[:, :3, :3], [1.0])[0], out[2, :3, :3])


def test_interpolate_poses_passes_the_keys_and_matches_pairwise_slerp() -> None:
    keys = np.stack([_pose([0, 0, 0], [0, 0, 0]), _pose([0.3, 0.1, 0.8], [1, 0, 0]),
                     _pose([0.2, -0.5, 1.4], [1, 2, 0.5])])
    for mode in ("linear", "catmull-rom"):
        out = interpolate_poses(keys, 4, mode)
        assert out.shape == (9, 4, 4)
        np.testing.assert_array_equal(out[::4], keys)  # the keys, bit for bit
    # linear centres: the per-segment reference (slerp of each neighbouring pair, lerp of centres)
    out = interpolate_poses(keys, 4, "linear")
    for k in range(2):
        for j in range(4):
            s = j / 4
            ref_r = slerp_rotations([0.0, 1.0], keys[k:k + 2, :3, :3], [s])[0]
            ref_c = (1 - s) * keys[k, :3, 3] + s * keys[k + 1, :3, 3]
            np.testing.assert_allclose(out[4 * k + j, :3, :3], ref_r, atol=1e-12)
            np.testing.assert_allclose(out[4 * k + j, :3, 3], ref_c, atol=1e-12)
    with pytest.raises(ValueError):
        interpolate_poses(np.zeros((0, 4, 4)), 4)
    with pytest.raises(ValueError):
        interpolate_poses(keys, 4, "cubic")


def _scene(n: int = 3):
    from cloudstudio.io.dataset import SceneData
    return SceneData([f"{i}.png" for i in range(n)], [INTR.scaled(1 + i) for i in range(n)],
                     np.stack([_pose([0, 0, 0.1 * i], [i, 0, 0]) for i in range(n)]))


def test_render_camera_is_a_scene_camera_or_a_pose_file(tmp_path) -> None:
    from cloudstudio.io.errors import InputError
    scene = _scene()
    intr, c2w = render_camera(scene, 2)
    assert intr == scene.intrinsics[2]
    np.testing.assert_array_equal(c2w, scene.c2w[2])
    for bad in (3, -1):
        with pytest.raises(InputError, match=f"--view {bad} does not exist"):
            render_camera(scene, bad)
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"c2w": C2W.tolist(), "intrinsics": INTR.scaled(0.5).to_dict()}))
    intr, c2w = render_camera(scene, None, pose)
    assert intr == INTR.scaled(0.5)
    np.testing.assert_array_equal(c2w, C2W)  # JSON keeps float64 bit for bit
    pose.write_text(json.dumps({"c2w": C2W.reshape(-1).tolist()}))  # flat, no intrinsics: camera 0's
    intr, c2w = render_camera(scene, None, pose)
    assert intr == scene.intrinsics[0]
    np.testing.assert_array_equal(c2w, C2W)


def test_read_pose_file_refuses_what_it_cannot_read(tmp_path) -> None:
    from cloudstudio.io.errors import InputError
    pose = tmp_path / "pose.json"
    for text in ('{"c2w": [1, 2]}', '{"intrinsics": {}}', "not json", '{"c2w": "x"}',
                 json.dumps({"c2w": np.eye(4).tolist(), "intrinsics": {"width": 3}})):
        pose.write_text(text)
        with pytest.raises(InputError, match="Cannot read the pose file"):
            read_pose_file(pose, INTR)
    with pytest.raises(InputError, match="Cannot read the pose file"):
        read_pose_file(tmp_path / "missing.json", INTR)
