"""io.ply: project point clouds round-trip exactly, empty clouds included (figurine has no points)."""

from __future__ import annotations

import numpy as np
from cloudstudio.io.ply import read_points_ply, write_points_ply


def test_points_round_trip_exactly(tmp_path) -> None:
    rng = np.random.default_rng(0)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    write_points_ply(tmp_path / "p.ply", xyz, rgb)
    got_xyz, got_rgb = read_points_ply(tmp_path / "p.ply")
    np.testing.assert_array_equal(got_xyz, xyz)
    np.testing.assert_array_equal(got_rgb, rgb)


def test_an_empty_cloud_reads_back_empty(tmp_path) -> None:
    write_points_ply(tmp_path / "ours.ply", np.zeros((0, 3)), np.zeros((0, 3)))
    (tmp_path / "ascii.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    for name in ("ours.ply", "ascii.ply"):
        xyz, rgb = read_points_ply(tmp_path / name)
        assert xyz.shape == (0, 3) and rgb.shape == (0, 3)


def test_a_foreign_ascii_ply_without_colours_reads_grey(tmp_path) -> None:
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                    "property float y\nproperty float z\nend_header\n1 2 3\n4 5 6\n")
    xyz, rgb = read_points_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(xyz, [[1, 2, 3], [4, 5, 6]])
    assert (rgb == 128).all()
