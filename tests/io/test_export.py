"""Export writers: meshes (OBJ / PLY / GLB) and point clouds (PLY) round-trip, are checked and
atomic, and refuse formats that cannot hold what is asked."""

from __future__ import annotations

import os

import numpy as np
import pytest
from cloudstudio.io import export as ex
from cloudstudio.io.errors import InputError


def unit_cube():
    """manifold3d's unit cube [0, 1]^3: 8 vertices, 12 triangles, volume 1."""
    import manifold3d

    m = manifold3d.Manifold.cube([1.0, 1.0, 1.0]).to_mesh()
    return np.asarray(m.vert_properties, np.float64)[:, :3], np.asarray(m.tri_verts, np.int64)


@pytest.mark.parametrize("fmt", ["obj", "ply", "glb"])
def test_unit_cube_round_trips_with_volume_and_colours(tmp_path, fmt) -> None:
    v, f = unit_cube()
    colours = np.linspace(0, 1, 24).reshape(8, 3)
    path = ex.write_mesh(tmp_path / f"cube.{fmt}", v, f, colours)
    back = ex.read_mesh(path)
    assert len(back.vertices) == 8 and len(back.faces) == 12
    assert back.is_watertight
    assert abs(back.volume - 1.0) < 1e-6
    np.testing.assert_allclose(back.vertices, v, atol=1e-7)  # same order: nothing merged or moved
    # colours are stored as 8-bit: within half a step of the float value
    got = np.asarray(back.visual.vertex_colors)[:, :3] / 255.0
    np.testing.assert_allclose(got, colours, atol=0.5 / 255 + 1e-9)


def test_mesh_without_colours_and_format_from_the_argument(tmp_path) -> None:
    v, f = unit_cube()
    path = ex.write_mesh(tmp_path / "cube.bin", v, f, None, fmt="ply")
    assert path.read_bytes().startswith(b"ply\n")
    assert len(ex.load_mesh_bytes(path.read_bytes(), "ply").faces) == 12


def test_point_cloud_round_trips_exactly_with_normals(tmp_path) -> None:
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    nrm = rng.normal(size=(500, 3)).astype(np.float32)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    col = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    path = ex.write_point_cloud(tmp_path / "cloud.ply", pts, col, nrm)
    back = ex.read_point_cloud(path)
    np.testing.assert_array_equal(back["points"], pts)
    np.testing.assert_array_equal(back["normals"], nrm)
    np.testing.assert_array_equal(back["colors"], col)
    # 3 float32 + 3 float32 + 3 uint8 = 27 bytes per point after the header
    header = path.read_bytes().index(b"end_header\n") + len(b"end_header\n")
    assert path.stat().st_size - header == 500 * 27
    # another tool's reader sees the same points and colours
    import trimesh

    other = trimesh.load(path, process=False)
    np.testing.assert_array_equal(np.asarray(other.vertices, np.float32), pts)
    np.testing.assert_array_equal(np.asarray(other.colors)[:, :3], col)


def test_point_cloud_without_optional_fields_and_foreign_ply(tmp_path) -> None:
    pts = np.array([[0, 0, 0], [1, 2, 3]], np.float32)
    back = ex.read_point_cloud(ex.write_point_cloud(tmp_path / "p.ply", pts))
    assert set(back) == {"points"}
    np.testing.assert_array_equal(back["points"], pts)
    import trimesh  # an ASCII PLY from another tool goes through trimesh

    (tmp_path / "a.ply").write_bytes(trimesh.PointCloud(pts).export(file_type="ply", encoding="ascii"))
    np.testing.assert_allclose(ex.read_point_cloud(tmp_path / "a.ply")["points"], pts)


@pytest.mark.parametrize("what, fmt, words", [
    ("pointcloud", "obj", "cannot be written as OBJ"),
    ("pointcloud", "glb", "cannot be written as GLB"),
    ("mesh", "stl", "Unknown export format 'stl'"),
    ("voxels", "ply", "Unknown export 'voxels'"),
])
def test_unknown_what_or_format_is_a_clear_input_error(what, fmt, words) -> None:
    with pytest.raises(InputError, match=words) as info:
        ex.check_export(what, fmt)
    assert info.value.fix  # says what to do


def test_point_cloud_to_an_obj_path_is_refused(tmp_path) -> None:
    with pytest.raises(InputError):
        ex.write_point_cloud(tmp_path / "p.obj", np.zeros((3, 3)))
    assert not (tmp_path / "p.obj").exists()


def test_a_failed_check_leaves_the_old_file_untouched(tmp_path, monkeypatch) -> None:
    v, f = unit_cube()
    path = ex.write_mesh(tmp_path / "cube.obj", v, f)
    before = path.read_bytes()
    real = ex.load_mesh_bytes
    monkeypatch.setattr(ex, "load_mesh_bytes", lambda data, fmt: real(data, fmt).submesh([[0]], append=True))
    with pytest.raises(RuntimeError, match="reads back"):
        ex.write_mesh(path, v * 2, f)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["cube.obj"]  # no temporary file left behind


def test_mismatched_colours_are_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="colors has 2 rows for 3 points"):
        ex.write_point_cloud(tmp_path / "p.ply", np.zeros((3, 3)), np.zeros((2, 3)))


def test_glb_carries_the_rotation_that_stands_the_scene_upright(tmp_path) -> None:
    import trimesh
    from cloudstudio.io.export import up_to_y, write_mesh
    # a triangle whose apex points along the scene's up (+z here, as in the synthetic rooms)
    verts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 0, 2]])
    faces = np.array([[0, 1, 2]])
    path = write_mesh(tmp_path / "t.glb", verts, faces, up=np.array([0.0, 0.0, 1.0]))
    scene = trimesh.load(path, file_type="glb", process=False)
    (name,) = scene.graph.nodes_geometry
    T, geom = scene.graph[name]
    np.testing.assert_allclose(scene.geometry[geom].vertices, verts, atol=1e-6)  # data in capture coords
    # +z goes to +y (glTF up): the apex (0, 0, 2) -> (0, 2, 0); +x stays +x (rotation about x)
    np.testing.assert_allclose(T[:3, :3] @ verts[2], [0, 2, 0], atol=1e-6)
    np.testing.assert_allclose(T[:3, :3] @ verts[1], [1, 0, 0], atol=1e-6)
    for up in ([0, 1, 0], [0, -1, 0], [0.3, -0.2, 0.9]):
        R = up_to_y(np.array(up, float))[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(R @ (np.array(up) / np.linalg.norm(up)), [0, 1, 0], atol=1e-12)
