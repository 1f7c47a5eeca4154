"""The SfM benchmark's own arithmetic: alignment-invariant pose errors, trajectory segments."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cloudstudio.bench.sfm import pose_errors, read_strecha_camera, reference_segments, segment_errors


def _trajectory(n: int = 20, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    c2w = np.tile(np.eye(4), (n, 1, 1))
    c2w[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    c2w[:, :3, 3] = np.cumsum(rng.normal(size=(n, 3)), axis=0)
    return c2w


def test_pose_errors_are_zero_under_a_similarity_and_see_a_rotation() -> None:
    ref = _trajectory()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T[:3, 3] = [5, -2, 1]
    est = T @ ref
    est[:, :3, 3] *= 3.0  # scale: c2w centres scale, rotations do not
    rot, cen = pose_errors(est, ref)
    assert rot < 1e-9 and cen < 1e-9
    bad = est.copy()
    bad[:, :3, :3] = bad[:, :3, :3] @ Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    rot, _ = pose_errors(bad, ref)
    assert abs(rot - 2.0) < 1e-6  # every camera turned 2 deg about its own axis


def test_reference_segments_known_answer() -> None:
    # steps 1, 1, 20, 1: median 1, the 20-unit jump (> 5x) splits [0, 1, 2] from [3, 4]
    centres = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [22, 0, 0], [23, 0, 0]], float)
    assert [s.tolist() for s in reference_segments(centres)] == [[0, 1, 2], [3, 4]]


def test_segment_errors_align_each_segment_on_its_own() -> None:
    ref = _trajectory(12)
    est = ref.copy()
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    est[6:] = T @ est[6:]  # second half folded by 90 deg: one alignment cannot fit both halves
    rot_whole, _ = pose_errors(est, ref)
    rot, cen = segment_errors(est, ref, [np.arange(6), np.arange(6, 12)])
    assert rot_whole > 10 and rot < 1e-9 and cen < 1e-9


def test_read_strecha_camera(tmp_path) -> None:
    text = ("2759.48 0 1520.69\n0 2764.16 1006.81\n0 0 1\n0 0 0\n"
            "0.450927 -0.0945642 -0.887537\n-0.892535 -0.0401974 -0.449183\n"
            "0.00679989 0.994707 -0.102528\n-7.28137 -7.57667 0.204446\n3072 2048\n")
    path = tmp_path / "0000.jpg.camera"
    path.write_text(text)
    c2w = read_strecha_camera(path)
    assert np.allclose(c2w[:3, 3], [-7.28137, -7.57667, 0.204446])
    assert abs(np.linalg.det(c2w[:3, :3]) - 1) < 1e-4  # a rotation (camera -> world)
