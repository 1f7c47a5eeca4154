"""Viewport <-> capture camera conversions, checked against an independent look-at matrix."""

from __future__ import annotations

import numpy as np
import pytest
from cloudstudio.editor.ui import view_camera as vc
from cloudstudio.io.cameras import Intrinsics


def gl_look_at(eye, center, up) -> np.ndarray:
    """The classic gluLookAt view matrix (world -> camera, OpenGL axes), written out."""
    f = np.asarray(center, float) - eye
    f /= np.linalg.norm(f)
    s = np.cross(f, up)
    s /= np.linalg.norm(s)
    u = np.cross(s, f)
    m = np.eye(4)
    m[0, :3], m[1, :3], m[2, :3] = s, u, -f
    m[:3, 3] = -m[:3, :3] @ eye
    return m


def test_view_matrix_to_c2w_known_answer() -> None:
    # Camera at (1, 2, 3) looking along +x with world up +z: OpenCV axes are
    # +z (forward) = +x world, +x (right) = -y world, +y (down) = -z world.
    view = gl_look_at(np.array([1.0, 2.0, 3.0]), np.array([2.0, 2.0, 3.0]), np.array([0.0, 0.0, 1.0]))
    c2w = vc.c2w_from_view_matrix(view)
    np.testing.assert_allclose(c2w[:3, 3], [1, 2, 3], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 0], [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(c2w[:3, 1], [0, 0, -1], atol=1e-12)


def test_look_at_round_trip() -> None:
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation
    for _ in range(5):
        c2w = np.eye(4)
        c2w[:3, :3] = Rotation.random(random_state=rng).as_matrix()
        c2w[:3, 3] = rng.normal(size=3)
        center, eye, up = vc.look_at_from_c2w(c2w, 2.5)
        back = vc.c2w_from_view_matrix(gl_look_at(eye, center, up))
        np.testing.assert_allclose(back, c2w, atol=1e-9)
        np.testing.assert_allclose(vc.view_matrix_from_c2w(c2w), gl_look_at(eye, center, up), atol=1e-9)


def test_intrinsics_from_projection_and_fov() -> None:
    # OpenGL perspective with vertical fov 60 deg, aspect 4:3: P[1,1] = 1/tan(30 deg),
    # P[0,0] = P[1,1] / aspect -> fy = H/2 / tan(30 deg) = 240 / 0.57735 = 415.69 for H = 480.
    t = np.tan(np.radians(30))
    P = np.diag([1 / t / (640 / 480), 1 / t, -1.0, 0.0])
    intr = vc.intrinsics_from_projection(P, 640, 480)
    assert intr.fx == pytest.approx(415.692, abs=1e-3) and intr.fy == pytest.approx(415.692, abs=1e-3)
    assert (intr.cx, intr.cy) == (320.0, 240.0)
    assert vc.fov_y_deg(intr) == pytest.approx(60.0)
    same = vc.intrinsics_from_fov(640, 480, 60.0)
    assert same.fy == pytest.approx(intr.fy)


def test_rung_sizes_follow_the_cap() -> None:
    intr = Intrinsics(960, 600, 500.0, 500.0, 480.0, 300.0)
    # cap 320 on the long side: scale 1/3 -> full 320x200, 1/8 of that = 40x25
    assert (vc.scaled_for_divisor(intr, 1, 320).width, vc.scaled_for_divisor(intr, 1, 320).height) == (320, 200)
    small = vc.scaled_for_divisor(intr, 8, 320)
    assert (small.width, small.height) == (40, 25)
    assert small.fx == pytest.approx(500.0 * 40 / 960)
    assert vc.scaled_for_divisor(intr, 2, None).width == 480


def test_orbit_keeps_distance_and_turns_about_up() -> None:
    c2w = np.eye(4)
    c2w[:3, 3] = [2.0, 0.0, 0.0]
    out = vc.orbit(c2w, np.zeros(3), np.pi / 2, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(out[:3, 3], [0.0, 2.0, 0.0], atol=1e-12)  # +x turned 90 deg to +y
    np.testing.assert_allclose(out[:3, :3] @ c2w[:3, :3].T, [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)


def test_a_float32_view_matrix_gives_a_pose_the_checks_accept() -> None:
    # Open3D hands out float32 view matrices; a general inverse left ~3e-8 in the last row and
    # the session's pose check rejected it (seen as an internal error while hosting)
    from cloudstudio.editor.ui.viewpoints import check_pose
    rng = np.random.default_rng(3)
    for _ in range(50):
        eye = rng.uniform(-5, 5, 3)
        view = gl_look_at(eye, eye + rng.normal(size=3), np.array([0.0, 0.0, 1.0])).astype(np.float32)
        view[3] = [1.1e-9, 1.7e-9, 3.3e-8, 0.99999998]  # the bottom row of one seen in the editor
        c2w = vc.c2w_from_view_matrix(view)
        np.testing.assert_array_equal(c2w[3], [0, 0, 0, 1])
        check_pose(c2w)
        np.testing.assert_allclose(c2w[:3, 3], eye, atol=1e-5)
