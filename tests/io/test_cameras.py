"""Tests for cloudstudio.io.cameras: every conversion both ways, against the libraries' own code."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cloudstudio.io import cameras as C

# A 90 degree rotation about z, written out by hand: x -> y, y -> -x.
RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
S2 = math.sqrt(0.5)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    return C.qvec_to_rotmat(q / np.linalg.norm(q))


def random_c2w(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    out = np.zeros((n or 1, 4, 4))
    for T in out:
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = rng.normal(scale=3.0, size=3)
        T[3, 3] = 1.0
    return out if n else out[0]


def look_at(eye, target, down_hint=(0.0, 0.0, -1.0)) -> np.ndarray:
    """c2w (OpenCV axes) of a camera at eye looking at target, with image 'down' near down_hint."""
    z = np.subtract(target, eye, dtype=float)
    z /= np.linalg.norm(z)
    x = np.cross(down_hint, z)  # y = z cross x must lean towards down_hint
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    T[:3, 3] = eye
    return T


def axis_angle(axis, angle) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * angle).as_matrix()


INTR = C.Intrinsics(160, 120, 150.0, 140.0, 70.3, 66.8)


# ---------------------------------------------------------------------------- Intrinsics
def test_intrinsics_matrix_scaling_and_dict_round_trip():
    intr = C.Intrinsics(800.0, 600, 500, 510, 401.5, 299.25, k1=-0.1, p2=0.003)
    assert isinstance(intr.width, int) and intr.width == 800
    np.testing.assert_array_equal(intr.K, [[500, 0, 401.5], [0, 510, 299.25], [0, 0, 1]])
    np.testing.assert_array_equal(intr.dist, [-0.1, 0, 0, 0.003, 0])
    assert intr.has_distortion and not intr.without_distortion().has_distortion
    half = intr.scaled(0.5)
    # Corner origin: every coordinate halves, cx 401.5 -> 200.75; distortion is unit-free.
    assert (half.width, half.height, half.fx, half.fy, half.cx, half.cy) == (
        400, 300, 250.0, 255.0, 200.75, 149.625)
    assert half.dist.tolist() == intr.dist.tolist()
    assert intr.scaled(2.0, 0.5).height == 300 and intr.scaled(2.0, 0.5).fx == 1000.0
    back = C.Intrinsics.from_dict(json.loads(json.dumps(intr.to_dict())))
    assert back == intr
    with pytest.raises(ValueError, match="fx"):
        C.Intrinsics.from_dict({"width": 4, "height": 4})
    with pytest.raises(ValueError):
        C.Intrinsics(0, 10, 1.0, 1.0, 0.0, 0.0)


# ---------------------------------------------------------------------------- OpenGL
def test_opencv_opengl_known_answer_and_round_trip():
    np.testing.assert_array_equal(C.opencv_to_opengl(np.eye(4)), np.diag([1.0, -1, -1, 1]))
    T = np.eye(4)
    T[:3, :3] = RZ90
    T[:3, 3] = [1, 2, 3]
    # Camera y and z columns negate; the centre stays.
    expect = np.array([[0, 1, 0, 1], [1, 0, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]], float)
    np.testing.assert_array_equal(C.opencv_to_opengl(T), expect)
    np.testing.assert_array_equal(C.opengl_to_opencv(expect), T)
    batch = random_c2w(np.random.default_rng(0), 5)
    np.testing.assert_allclose(C.opengl_to_opencv(C.opencv_to_opengl(batch)), batch, atol=1e-12)
    with pytest.raises(ValueError):
        C.opencv_to_opengl(np.eye(3))


# ---------------------------------------------------------------------------- quaternions
def test_qvec_known_answers():
    np.testing.assert_allclose(C.qvec_to_rotmat([1, 0, 0, 0]), np.eye(3), atol=1e-15)
    # 90 deg about z: q = (cos 45, 0, 0, sin 45).
    np.testing.assert_allclose(C.qvec_to_rotmat([S2, 0, 0, S2]), RZ90, atol=1e-15)
    np.testing.assert_allclose(C.rotmat_to_qvec(RZ90), [S2, 0, 0, S2], atol=1e-15)
    # 180 deg about x: q = (0, 1, 0, 0), R = diag(1, -1, -1).
    np.testing.assert_allclose(np.abs(C.rotmat_to_qvec(np.diag([1.0, -1, -1]))), [0, 1, 0, 0],
                               atol=1e-15)
    # The sign is COLMAP's: w >= 0, even when the input quaternion had w < 0.
    q = C.rotmat_to_qvec(C.qvec_to_rotmat([-0.5, 0.5, 0.5, 0.5]))
    np.testing.assert_allclose(q, [0.5, -0.5, -0.5, -0.5], atol=1e-15)


unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=300, deadline=None)
@given(ax=unit, ay=unit, az=unit,
       angle=st.one_of(st.floats(0.0, math.pi), st.floats(math.pi - 1e-6, math.pi),
                       st.floats(0.0, 1e-6)))
def test_qvec_round_trip_stable_everywhere(ax, ay, az, angle):
    axis = np.array([ax, ay, az])
    if np.linalg.norm(axis) < 1e-3:
        axis = np.array([0.3, -0.2, 0.9])
    R = axis_angle(axis, angle)
    q = C.rotmat_to_qvec(R)
    assert abs(np.linalg.norm(q) - 1.0) < 1e-12 and q[0] >= 0
    np.testing.assert_allclose(C.qvec_to_rotmat(q), R, atol=1e-12)
    # The quaternion's vector part is sin(angle/2) * axis: accurate near 180 deg as well.
    u = axis / np.linalg.norm(axis)
    vec = q[1:] * (1.0 if q[1:] @ u >= 0 else -1.0)
    np.testing.assert_allclose(vec, math.sin(angle / 2) * u, atol=1e-12)
    assert C.rotation_error_deg(R, C.qvec_to_rotmat(q)) < 1e-9


def test_qvec_batched():
    rng = np.random.default_rng(1)
    Rs = np.stack([random_rotation(rng) for _ in range(7)])
    qs = C.rotmat_to_qvec(Rs)
    assert qs.shape == (7, 4)
    np.testing.assert_allclose(C.qvec_to_rotmat(qs), Rs, atol=1e-12)
    np.testing.assert_allclose(qs[3], C.rotmat_to_qvec(Rs[3]), atol=0)


# ---------------------------------------------------------------------------- COLMAP
def test_colmap_known_answers():
    q, t = C.c2w_to_colmap(np.eye(4))
    np.testing.assert_allclose(q, [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(t, [0, 0, 0], atol=1e-15)
    T = np.eye(4)
    T[:3, :3] = RZ90
    T[:3, 3] = [1, 2, 3]
    q, t = C.c2w_to_colmap(T)
    # w2c rotation is Rz(-90): q = (cos45, 0, 0, -sin45); t = -Rz(-90) C, Rz(-90)(1,2,3) = (2,-1,3).
    np.testing.assert_allclose(q, [S2, 0, 0, -S2], atol=1e-15)
    np.testing.assert_allclose(t, [-2, 1, -3], atol=1e-14)
    np.testing.assert_allclose(C.colmap_to_c2w(q, t), T, atol=1e-14)


def test_colmap_round_trip_and_pycolmap_agrees():
    import pycolmap

    c2w = random_c2w(np.random.default_rng(2), 6)
    q, t = C.c2w_to_colmap(c2w)
    np.testing.assert_allclose(C.colmap_to_c2w(q, t), c2w, atol=1e-12)
    qq, tt = C.c2w_to_colmap(C.colmap_to_c2w(q[0], t[0]))
    np.testing.assert_allclose(qq, q[0], atol=1e-12)
    np.testing.assert_allclose(tt, t[0], atol=1e-12)
    for i in range(6):
        rig = pycolmap.Rigid3d(pycolmap.Rotation3d(q[i][[1, 2, 3, 0]]), t[i])
        np.testing.assert_allclose(rig.inverse().matrix(), c2w[i, :3], atol=1e-12)


# ---------------------------------------------------------------------------- Open3D
def test_open3d_extrinsic_known_answer_and_round_trip():
    T = np.eye(4)
    T[:3, 3] = [1, 2, 3]
    np.testing.assert_allclose(C.c2w_to_open3d_extrinsic(T)[:3, 3], [-1, -2, -3], atol=0)
    c2w = random_c2w(np.random.default_rng(3), 4)
    E = C.c2w_to_open3d_extrinsic(c2w)
    np.testing.assert_allclose(E @ c2w, np.broadcast_to(np.eye(4), (4, 4, 4)), atol=1e-12)
    np.testing.assert_allclose(C.open3d_extrinsic_to_c2w(E), c2w, atol=1e-12)


def test_open3d_intrinsics_half_pixel_and_parameter_file_round_trip(tmp_path):
    o3d = C.import_open3d()

    o = C.intrinsics_to_open3d(INTR)
    np.testing.assert_allclose(o.intrinsic_matrix, [[150, 0, 69.8], [0, 140, 66.3], [0, 0, 1]])
    assert C.intrinsics_from_open3d(o) == INTR
    with pytest.raises(ValueError, match="distortion"):
        C.intrinsics_to_open3d(C.Intrinsics(10, 10, 5, 5, 5, 5, k1=0.1))
    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    params = o3d.camera.PinholeCameraParameters()
    params.intrinsic = o
    params.extrinsic = C.c2w_to_open3d_extrinsic(c2w)
    path = str(tmp_path / "cam.json")
    assert o3d.io.write_pinhole_camera_parameters(path, params)
    back = o3d.io.read_pinhole_camera_parameters(path)
    assert C.intrinsics_from_open3d(back.intrinsic) == INTR
    np.testing.assert_allclose(C.open3d_extrinsic_to_c2w(back.extrinsic), c2w, atol=1e-12)


def test_open3d_unprojection_lands_on_pixel_centre():
    """Open3D's create_from_depth_image puts pixel (col 41, row 13) at depth 2 on a world point
    that project() must send to the pixel's centre (41.5, 13.5)."""
    o3d = C.import_open3d()

    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    depth = np.zeros((INTR.height, INTR.width), np.float32)
    depth[13, 41] = 2.0
    depth[100, 7] = 3.5
    pc = o3d.geometry.PointCloud.create_from_depth_image(
        o3d.geometry.Image(depth), C.intrinsics_to_open3d(INTR), C.c2w_to_open3d_extrinsic(c2w),
        depth_scale=1.0, depth_trunc=100.0)
    pts = np.asarray(pc.points)
    uv, z = C.project(pts, c2w, INTR)
    order = np.argsort(z)
    np.testing.assert_allclose(uv[order], [[41.5, 13.5], [7.5, 100.5]], atol=1e-6)
    np.testing.assert_allclose(z[order], [2.0, 3.5], atol=1e-6)


def test_open3d_projection_picks_the_pixel_containing_uv():
    o3d = C.import_open3d()
    o3c = o3d.core

    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    origins, dirs = C.pixel_rays(INTR, c2w)
    K = o3c.Tensor(C.intrinsics_to_open3d(INTR).intrinsic_matrix)
    E = o3c.Tensor(C.c2w_to_open3d_extrinsic(c2w))
    for du, dv in [(0.1, 0.2), (0.45, 0.9), (0.8, 0.55), (-0.3, -0.45)]:
        # A point that projects to (30.5 + du, 50.5 + dv): inside pixel floor() of that.
        u, v = 30.5 + du, 50.5 + dv
        x, y = (u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy
        p = c2w[:3, :3] @ (np.array([x, y, 1.0]) * 2.5) + c2w[:3, 3]
        np.testing.assert_allclose(C.project(p[None], c2w, INTR)[0][0], [u, v], atol=1e-9)
        pc = o3d.t.geometry.PointCloud(o3c.Tensor(p[None].astype(np.float32)))
        img = pc.project_to_depth_image(INTR.width, INTR.height, K, E, depth_scale=1.0,
                                        depth_max=10.0)
        hits = np.argwhere(np.asarray(img.to_legacy()) > 0)
        assert hits.tolist() == [[math.floor(v), math.floor(u)]]


# ---------------------------------------------------------------------------- pyrender
def _render(intr, c2w, mesh):
    """-> (grey (H, W) float in [0, 1], depth (H, W)) of an unlit white mesh on black."""
    pyrender = C.import_pyrender()
    try:
        renderer = pyrender.OffscreenRenderer(intr.width, intr.height)
    except Exception as exc:  # no EGL device/driver here: nothing this test could check
        pytest.skip(f"pyrender offscreen (EGL) unavailable: {exc!r}")
    try:
        scene = pyrender.Scene(bg_color=[0, 0, 0, 0], ambient_light=[1, 1, 1])
        scene.add(pyrender.Mesh.from_trimesh(mesh, smooth=False))
        scene.add(C.pyrender_camera(intr, 0.05, 50.0), pose=C.c2w_to_pyrender_pose(c2w))
        colour, depth = renderer.render(scene, flags=pyrender.RenderFlags.FLAT)
        return colour[..., 0] / 255.0, depth
    finally:
        renderer.delete()


def test_pyrender_pose_round_trip_and_rejects_distortion():
    c2w = random_c2w(np.random.default_rng(4), 3)
    np.testing.assert_allclose(C.pyrender_pose_to_c2w(C.c2w_to_pyrender_pose(c2w)), c2w,
                               atol=1e-12)
    # OpenGL camera looks down its -z: the pose's z column is minus the OpenCV forward axis.
    np.testing.assert_array_equal(C.c2w_to_pyrender_pose(c2w)[:, :3, 2], -c2w[:, :3, 2])
    cam = C.pyrender_camera(INTR, 0.1, 10.0)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.znear, cam.zfar) == (150, 140, 70.3, 66.8, .1, 10)
    with pytest.raises(ValueError, match="distortion"):
        C.pyrender_camera(C.Intrinsics(10, 10, 5, 5, 5, 5, k2=0.1))


def test_pyrender_render_lands_where_project_predicts():
    """Render a tilted white quad off-centre; the coverage-weighted centroid and the area of the
    rendered image must match the quadrilateral project() gives (a half-pixel or axis-flip error
    would move it by >= 0.5 px; measured agreement is ~0.015 px).

    pyrender renders with 4x MSAA: colour is the average of the 4 samples (so its centroid is
    exact), but its depth buffer is resolved by copying ONE sample, offset from the pixel centre
    (here the depth mask sits ~(+0.1, -0.36) px off) -- so the depth mask is only checked to 0.5 px.
    """
    import trimesh

    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    centre = c2w[:3, :3] @ [0.35, -0.2, 3.0] + c2w[:3, 3]  # up-right of the image centre
    a = c2w[:3, :3] @ axis_angle([1, 1, 0], 0.5) @ [0.3, 0, 0]
    b = c2w[:3, :3] @ axis_angle([1, 1, 0], 0.5) @ [0, 0.22, 0]
    corners = np.array([centre - a - b, centre + a - b, centre + a + b, centre - a + b])
    faces = [[0, 1, 2], [0, 2, 3], [0, 2, 1], [0, 3, 2]]  # both windings: no culling surprises
    quad = trimesh.Trimesh(corners, faces, process=False,
                           vertex_colors=np.full((4, 4), 255, np.uint8))
    grey, depth = _render(INTR, c2w, quad)
    uv, _ = C.project(corners, c2w, INTR)
    x, y = uv[:, 0], uv[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y  # shoelace terms
    area = cross.sum() / 2
    cen = [((x + np.roll(x, -1)) * cross).sum() / (6 * area),
           ((y + np.roll(y, -1)) * cross).sum() / (6 * area)]
    jj, ii = np.mgrid[0:INTR.height, 0:INTR.width] + 0.5  # pixel centres
    assert area > 500 and abs(grey.sum() / area - 1) < 0.01
    np.testing.assert_allclose([(grey * ii).sum() / grey.sum(), (grey * jj).sum() / grey.sum()],
                               cen, atol=0.05)
    rows, cols = np.nonzero(depth > 0)
    np.testing.assert_allclose([cols.mean() + 0.5, rows.mean() + 0.5], cen, atol=0.5)
    # The rendered depth is camera z: at the pixel holding the centre, within the quad's slope.
    u0, v0 = C.project(centre[None], c2w, INTR)[0][0]
    assert abs(depth[int(v0), int(u0)] - 3.0) < 0.02


# ---------------------------------------------------------------------------- projection
def test_project_known_answer_and_behind_camera():
    intr = C.Intrinsics(100, 80, 50.0, 40.0, 50.0, 40.0)
    T = np.eye(4)
    T[:3, 3] = [0, 0, -2]  # camera 2 m behind the origin, looking along +z
    uv, z = C.project(np.array([[0, 0, 0], [1, 0.5, 0], [0, 0, -3.0]]), T, intr)
    # (1, 0.5) at depth 2: x = 0.5, y = 0.25 -> (50 + 25, 40 + 10).
    np.testing.assert_allclose(uv[:2], [[50, 40], [75, 50]], atol=1e-12)
    np.testing.assert_allclose(z, [2, 2, -1], atol=1e-12)
    assert np.isnan(uv[2]).all()


def test_project_distortion_matches_cv2():
    import cv2

    intr = C.Intrinsics(640, 480, 500.0, 505.0, 317.3, 243.6, -0.21, 0.05, 0.001, -0.002, 0.01)
    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    rng = np.random.default_rng(5)
    pts = c2w[:3, :3] @ np.c_[rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)].T * 3
    pts = pts.T + c2w[:3, 3]
    uv, _ = C.project(pts, c2w, intr)
    E = C.c2w_to_open3d_extrinsic(c2w)
    ref, _ = cv2.projectPoints(pts, cv2.Rodrigues(E[:3, :3])[0], E[:3, 3], intr.K, intr.dist)
    np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-9)
    plain, _ = C.project(pts, c2w, intr.without_distortion())
    assert np.abs(plain - uv).max() > 5  # distortion is really applied


def test_pixel_rays_known_answer_and_distorted_round_trip():
    intr = C.Intrinsics(5, 3, 2.0, 4.0, 2.5, 1.5)
    T = np.eye(4)
    T[:3, :3] = RZ90
    T[:3, 3] = [1, 2, 3]
    o, d = C.pixel_rays(intr, T)
    np.testing.assert_array_equal(o[2, 4], [1, 2, 3])
    np.testing.assert_allclose(d[1, 2], [0, 0, 1], atol=1e-15)  # centre pixel: the optical axis
    # Pixel (0,0): camera dir ((0.5-2.5)/2, (0.5-1.5)/4, 1) = (-1, -0.25, 1); Rz90 -> (0.25, -1, 1).
    np.testing.assert_allclose(d[0, 0], np.array([0.25, -1, 1]) / math.sqrt(2.0625), atol=1e-15)

    dist = C.Intrinsics(64, 48, 40.0, 42.0, 31.7, 24.9, -0.3, 0.08, 0.002, -0.001, 0.0)
    c2w = look_at([0.4, -2.0, 1.0], [0.1, 0.2, 0.3])
    o, d = C.pixel_rays(dist, c2w)
    np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, atol=1e-12)
    uv, _ = C.project((o + 2.0 * d).reshape(-1, 3), c2w, dist)
    jj, ii = np.mgrid[0:48, 0:64]
    np.testing.assert_allclose(uv, np.c_[ii.ravel() + 0.5, jj.ravel() + 0.5], atol=1e-6)
    _, d_plain = C.pixel_rays(dist, c2w, undistort=False)
    uv_plain, _ = C.project((o + 2.0 * d_plain).reshape(-1, 3), c2w, dist.without_distortion())
    np.testing.assert_allclose(uv_plain, uv, atol=1e-9)
    assert np.degrees(np.arccos(np.clip((d * d_plain).sum(-1), -1, 1))).max() > 1.0


def _checker_values(u, v, x0=120.0, y0=100.0, sq=40.0, nx=10, ny=7):
    """Ideal board: squares of sq px from (x0, y0) in a white margin; u, v corner-origin."""
    i, j = np.floor((u - x0) / sq), np.floor((v - y0) / sq)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    return np.where(inside & ((i + j) % 2 == 0), 0.0, 255.0)


def _corners(img, pattern=(9, 6)):
    import cv2

    ok, c = cv2.findChessboardCorners(img, pattern)
    assert ok
    c = cv2.cornerSubPix(img, c, (5, 5), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-4))
    pts = c.reshape(-1, 2).astype(float) + 0.5  # OpenCV centres pixels on integers
    # Order-independent comparison: sort by row then column of the (rounded) grid.
    return pts[np.lexsort((np.round(pts[:, 0] / 20), np.round(pts[:, 1] / 20)))]


def test_undistort_image_returns_checker_corners_home():
    intr = C.Intrinsics(640, 480, 500.0, 500.0, 317.3, 243.6, k1=-0.2)
    # Render the distorted photo analytically: each distorted sub-pixel sample looks up the
    # ideal board at its undistorted position (3x3 supersampling for sub-pixel corners).
    s = (np.arange(3) + 0.5) / 3
    jj, ii, sy, sx = np.meshgrid(np.arange(480), np.arange(640), s, s, indexing="ij")
    uv = np.c_[(ii + sx).ravel(), (jj + sy).ravel()]
    xy = C._undistort_normalised(uv, intr)
    ideal_uv = xy * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    img = _checker_values(ideal_uv[:, 0], ideal_uv[:, 1]).reshape(480, 640, 9).mean(-1)
    distorted = np.round(img).astype(np.uint8)

    gx, gy = np.meshgrid(120.0 + 40 * np.arange(1, 10), 100.0 + 40 * np.arange(1, 7))
    ideal = np.c_[gx.ravel(), gy.ravel()]  # already sorted by row then column
    # Where the distorted corners should be: ideal pixel -> normalised -> project's distortion.
    xy_ideal = (ideal - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
    expected_distorted = C._distort(xy_ideal, intr) * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    found = _corners(distorted)
    assert np.abs(found - ideal).max() > 3.0  # the distortion is large enough to matter
    np.testing.assert_allclose(found, expected_distorted, atol=0.5)

    out, new_intr = C.undistort_image(distorted, intr)
    assert new_intr == intr.without_distortion() and out.shape == distorted.shape
    np.testing.assert_allclose(_corners(out), ideal, atol=0.5)
    colour = np.dstack([distorted] * 3)
    np.testing.assert_array_equal(C.undistort_image(colour, intr)[0][..., 1], out)
    with pytest.raises(ValueError, match="shape"):
        C.undistort_image(distorted[:-1], intr)


# ---------------------------------------------------------------------------- alignment
def test_similarity_align_recovers_known_transform():
    rng = np.random.default_rng(6)
    for _ in range(5):
        s, R, t = rng.uniform(0.1, 10), random_rotation(rng), rng.normal(scale=5, size=3)
        src = rng.normal(size=(30, 3))
        dst = s * src @ R.T + t
        s2, R2, t2 = C.similarity_align(src, dst)
        assert abs(s2 - s) < 1e-9 * s
        np.testing.assert_allclose(R2, R, atol=1e-9)
        np.testing.assert_allclose(t2, t, atol=1e-9)
        assert abs(np.linalg.det(R2) - 1) < 1e-12
    # A mirrored target still yields a proper rotation (det +1), not a reflection.
    src = rng.normal(size=(20, 3))
    _, R3, _ = C.similarity_align(src, src * [1, 1, -1])
    assert abs(np.linalg.det(R3) - 1) < 1e-12
    with pytest.raises(ValueError, match="collinear"):
        line = np.outer(np.arange(5.0), [1, 2, 3])
        C.similarity_align(line, line)
    with pytest.raises(ValueError):
        C.similarity_align(np.zeros((2, 3)), np.zeros((2, 3)))


def test_rotation_error_deg_accurate_at_both_ends():
    assert abs(C.rotation_error_deg(np.eye(3), RZ90) - 90.0) < 1e-12
    R = random_rotation(np.random.default_rng(7))
    for angle in [1e-9, 1e-4, 1.0, math.pi - 1e-7, math.pi]:
        err = C.rotation_error_deg(R, R @ axis_angle([0.2, -0.5, 0.8], angle))
        assert abs(err - math.degrees(angle)) < 1e-9 * max(1.0, math.degrees(angle))
    batch = C.rotation_error_deg(np.stack([np.eye(3)] * 2), np.stack([RZ90, RZ90.T]))
    np.testing.assert_allclose(batch, [90, 90], atol=1e-12)
