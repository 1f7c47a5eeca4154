"""`cloudstudio export` and one-object exports: the errors a user meets (no model, no labels,
unknown id) and `--object` on a small fixture: a box standing in a closed room, its labels made
from the exact geometry, the views ray-cast exactly (tests/helpers/rooms.py) in place of a
trained field, so every exported point can be checked against the box."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from cloudstudio.io.errors import InputError
from cloudstudio.io.export import read_mesh, read_point_cloud
from cloudstudio.segmentation import export_cli
from helpers.rooms import look_at, raycast_views, room_box


BOX_LO, BOX_HI = np.array([0.2, -0.3, 0.0]), np.array([0.6, 0.1, 0.4])  # stands on the floor
BOX_COLOUR = (40, 90, 220)


def box_distance(p: np.ndarray) -> np.ndarray:
    """Distance (N,) to the surface of the box (points outside or on it)."""
    outside = np.maximum(np.maximum(BOX_LO - p, p - BOX_HI), 0)
    inside = np.minimum(p - BOX_LO, BOX_HI - p).min(1)
    return np.where((outside > 0).any(1), np.linalg.norm(outside, axis=1), inside)


def _cameras():
    from cloudstudio.io.cameras import Intrinsics

    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    centre = (BOX_LO + BOX_HI) / 2
    ring = [centre + [0.8 * np.cos(a), 0.8 * np.sin(a), 0.6] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    cams = [(intr, look_at(np.asarray(c), centre)) for c in ring]
    cams.append((intr, look_at(np.array([-0.8, 0.8, 1.5]), np.array([-1.0, 1.0, 2.0]))))  # sees no box
    return cams


@pytest.fixture()
def project(tmp_path, monkeypatch):
    """A project with a (stand-in) model, labels {1 room (wall), 2 box (object)}, and the
    field's renders replaced by exact ray casts of the room and the box."""
    import trimesh
    from cloudstudio.nerf import bake, export
    from cloudstudio.segmentation.label_field import LabelField
    from cloudstudio.segmentation.scene import PanopticScene, Segment

    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "checkpoint.pt").write_bytes(b"stand-in")
    box = trimesh.creation.box(bounds=np.stack([BOX_LO, BOX_HI]))
    room_pts, _ = trimesh.sample.sample_surface(room_box(), 30000, seed=1)
    box_pts, _ = trimesh.sample.sample_surface(box, 4000, seed=2)
    field = LabelField(np.concatenate([room_pts, box_pts]),
                       np.concatenate([np.full(len(room_pts), 1), np.full(len(box_pts), 2)]), 0.05)
    PanopticScene(field, [Segment(1, 2, "room", (200, 60, 40)), Segment(2, 9, "box", BOX_COLOUR)]).save(tmp_path)
    rendered = []

    def fake_render(tm, cams, scale, cancel=None, progress=None):
        rendered.append(len(cams))
        views = raycast_views([room_box(), box], cams, [(200, 60, 40), BOX_COLOUR])
        for k in range(len(views)):
            if progress:
                progress(k + 1, len(views))
        return views

    monkeypatch.setattr(export, "load_trained", lambda project, device="auto": object())
    monkeypatch.setattr(export, "project_cameras", lambda project, views=None: _cameras())
    monkeypatch.setattr(bake, "render_rgbd", fake_render)
    return tmp_path, rendered


def _run(*argv) -> int:
    parser = argparse.ArgumentParser()
    export_cli.add_parsers(parser.add_subparsers())
    args = parser.parse_args(["export", *map(str, argv)])
    return args.func(args)


def test_object_point_cloud_holds_only_the_box(project) -> None:
    root, rendered = project
    assert _run(root, "--object", 2, "--what", "pointcloud", "--voxel", 0.01, "-q") == 0
    out = read_point_cloud(root / "exports" / "object-2-pointcloud.ply")
    p = out["points"].astype(np.float64)
    # a probe of 5 views at 1/8 scale (the render scale the voxel needs), then the 8 views that
    # see the box: the camera that cannot see it was not rendered
    assert rendered == [5, 8]
    # points on the box (within a voxel: voxel averaging across its edges); the only others are
    # floor points hugging its base whose nearest label sample is a box one (the labels are
    # samples ~3 cm apart), so none lies further than that from the box
    d = box_distance(p)
    assert len(p) > 500 and np.mean(d < 0.01) > 0.98 and d.max() < 0.03
    np.testing.assert_array_equal(np.unique(out["colors"][d < 1e-4], axis=0), [BOX_COLOUR])
    assert np.mean((out["colors"] == BOX_COLOUR).all(1)) > 0.98
    # all five visible faces are there: the top and the four sides (the bottom rests on the floor)
    on = box_distance(p) < 1e-4
    top = on & (np.abs(p[:, 2] - BOX_HI[2]) < 1e-4)
    sides = [on & (np.abs(p[:, a] - b[a]) < 1e-4) for a in (0, 1) for b in (BOX_LO, BOX_HI)]
    assert top.sum() > 50 and min(s.sum() for s in sides) > 50
    assert not (on & (p[:, 2] < 1e-4) & (np.abs(p[:, :2] - (BOX_LO + BOX_HI)[:2] / 2) < 0.15).all(1)).any()


def test_object_mesh_is_the_box_surface(project, tmp_path) -> None:
    root, _ = project
    out = tmp_path / "box.glb"
    assert _run(root, "--object", 2, "--what", "mesh", "-o", out, "--voxel", 0.02, "-q") == 0
    mesh = read_mesh(out)
    assert len(mesh.faces) > 200
    # marching cubes: within a voxel of the box; the unseen underside is left open
    assert box_distance(np.asarray(mesh.vertices)).max() < 0.02
    assert not mesh.is_watertight
    lo, hi = mesh.bounds
    np.testing.assert_allclose(hi, BOX_HI, atol=0.02)
    np.testing.assert_allclose(lo[:2], BOX_LO[:2], atol=0.02)


def test_unknown_object_lists_the_valid_ids_with_names(project) -> None:
    root, _ = project
    with pytest.raises(InputError) as info:
        _run(root, "--object", 7, "-q")
    assert "no object 7" in info.value.what
    assert "1 room (wall)" in info.value.fix and "2 box (object)" in info.value.fix


def test_no_labels_says_to_segment_first(project) -> None:
    root, _ = project
    for f in (root / "labels").iterdir():
        f.unlink()
    with pytest.raises(InputError, match="no object labels") as info:
        _run(root, "--object", 2, "-q")
    assert f"cloudstudio segment {root}" in info.value.fix


def test_no_model_says_to_train_first(tmp_path) -> None:
    for extra in ((), ("--object", "2")):
        with pytest.raises(InputError, match="has no trained model") as info:
            _run(tmp_path, "--what", "mesh", *extra)
        assert f"cloudstudio train {tmp_path}" in info.value.fix


def test_format_follows_the_output_suffix_and_bad_pairs_fail_before_work(tmp_path) -> None:
    # no model either: the format error must come first (it is free to check)
    with pytest.raises(InputError, match="cannot be written as OBJ"):
        _run(tmp_path, "--what", "pointcloud", "-o", tmp_path / "x.obj")
    with pytest.raises(InputError, match="Unknown export format 'stl'"):
        _run(tmp_path, "--what", "mesh", "-o", tmp_path / "x.stl")


def test_several_scene_exports_render_the_views_once(project) -> None:
    from cloudstudio.io.export import read_mesh
    from cloudstudio.nerf.export import export_scenes
    root, rendered = project
    paths = export_scenes(root, [("pointcloud", "ply"), ("mesh", "obj"), ("mesh", "glb")])
    assert rendered == [5, len(_cameras())]  # the scale probe, then one rendering pass for the three files
    assert [p.name for p in paths] == ["scene-pointcloud.ply", "scene-mesh.obj", "scene-mesh.glb"]
    assert len(read_point_cloud(paths[0])["points"]) > 1000
    obj, glb = read_mesh(paths[1]), read_mesh(paths[2])
    assert len(obj.faces) == len(glb.faces) > 100


@pytest.mark.parametrize("flags,what", [(["--scale", "0"], "--scale"), (["--scale", "30"], "--scale"),
                                        (["--voxel", "-1"], "--voxel"), (["--views", "-3"], "--views")])
def test_out_of_range_export_settings_are_refused_before_any_work(project, flags, what) -> None:
    root, rendered = project
    with pytest.raises(InputError, match=what):
        _run(root, *flags, "-q")
    assert rendered == [] and not (root / "exports").exists()


def test_an_existing_output_file_needs_force_and_the_project_is_never_written(project) -> None:
    root, rendered = project
    mine = root.parent / "mine.ply"
    mine.write_bytes(b"the user's scan")
    with pytest.raises(InputError, match="--force"):
        _run(root, "-o", mine, "-q")
    with pytest.raises(InputError, match="project's own"):
        _run(root, "-o", root / "labels" / "points.ply", "--force", "-q")
    assert mine.read_bytes() == b"the user's scan" and rendered == []
