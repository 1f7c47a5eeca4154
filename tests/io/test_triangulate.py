"""Sparse points triangulated from a dataset's known cameras (io/triangulate.py via io/importer.py).

The scene: bench-room, 12 views at 160x120, its transforms.json stripped of ply_file_path, so
the import has poses and no points. Ground truth: the scene's own points3D.ply (surface samples
back-projected from the rendered depth) and its depth/ images (z-depth in metres).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cloudstudio.io.cameras import Intrinsics, intrinsics_to_colmap, opencv_to_opengl, project
from cloudstudio.io.errors import InputError
from cloudstudio.io.importer import import_dataset, load_any
from cloudstudio.io.ply import read_points_ply
from cloudstudio.io.project import Project
from cloudstudio.io.scenefile import load_scene
from helpers.rooms import ring_c2w
from cloudstudio.io.triangulate import TooFewPointsError, TriangulationConfig, _runs, _subset, triangulate


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> Path:
    """bench-room's folder; transforms-nopoints.json is its transforms.json without points."""
    from cloudstudio.io.synthetic import write_scene
    root = write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=12, width=160,
                       height=120).root
    doc = json.loads((root / "transforms.json").read_text())
    del doc["ply_file_path"]
    (root / "transforms-nopoints.json").write_text(json.dumps(doc))
    return root


@pytest.fixture(scope="module")
def imported(room, tmp_path_factory):
    """(project folder, progress calls, seconds) of the import of the point-less dataset."""
    calls = []
    t0 = time.perf_counter()
    out = import_dataset(room / "transforms-nopoints.json", tmp_path_factory.mktemp("p") / "proj",
                         progress=lambda *a: calls.append(a))
    return out, calls, time.perf_counter() - t0


def _depth_errors(points: np.ndarray, room: Path, scene) -> np.ndarray:
    """|z - z_gt| / z_gt of every point in every view that sees it on a ground-truth surface."""
    rel = []
    for k, intr in enumerate(scene.intrinsics):
        uv, z = project(points, scene.c2w[k], intr)
        ok = (z > 0) & np.all(uv >= 0, axis=1) & (uv[:, 0] < intr.width) & (uv[:, 1] < intr.height)
        gt = np.load(room / "depth" / f"{k:05d}.npy")[uv[ok, 1].astype(int), uv[ok, 0].astype(int)]
        hit = gt > 0
        rel.append(np.abs(z[ok][hit] - gt[hit]) / gt[hit])
    return np.concatenate(rel)


def test_import_without_points_triangulates_them_on_the_surfaces(room, imported) -> None:
    from scipy.spatial import cKDTree
    out, calls, seconds = imported
    scene = load_scene(out)
    gt, _ = read_points_ply(room / "points3D.ply")
    size = float(np.ptp(gt, axis=0).max())  # the room's longest side, metres
    dist, _ = cKDTree(gt).query(scene.points)
    rel = _depth_errors(scene.points.astype(np.float64), room, scene)
    print(f"\ntriangulated {len(scene.points)} points in {seconds:.1f} s (whole import); nearest "
          f"ground-truth point: median {100 * np.median(dist) / size:.2f} % of the {size:.2f} m room "
          f"({np.median(dist) * 100:.1f} cm); z-depth error median {100 * np.median(rel):.2f} %, "
          f"{100 * np.mean(rel < 0.05):.0f} % within 5 %")
    assert len(scene.points) >= 300
    assert np.median(dist) < 0.02 * size
    # the triangulation's reprojection error is the imported cameras' pose quality (scenefit)
    stats = scene.metadata["stats"]
    assert stats["reprojection_error_px"] == pytest.approx(stats["triangulation"]["reprojection_error_px"], abs=1e-3)
    assert 0 < stats["reprojection_error_px"] < 1.0
    assert np.median(rel) < 0.02
    assert scene.point_colors.shape == (len(scene.points), 3) and scene.point_colors.max() > 0
    stage = Project.open(out).doc["stages"]["import"]
    assert stage["ok"] and stage["points_from"] == "triangulated" and stage["points"] == len(scene.points)
    assert stage["triangulation"]["matching"] == "exhaustive"
    assert [c for c in calls if c[1] == c[2]][-3:] == [("features", 12, 12), ("matching", 1, 1),
                                                       ("triangulation", 1, 1)]
    assert not (out / "sfm" / "triangulation.db").exists()


def test_the_given_cameras_are_kept_bit_for_bit(room, imported) -> None:
    import pycolmap
    out, _calls, _s = imported
    given = load_any(room / "transforms-nopoints.json")
    stored = load_scene(out)
    assert np.array_equal(stored.c2w, given.c2w)  # exact: not one bit moved
    assert stored.intrinsics == given.intrinsics and np.array_equal(stored.up, given.up)
    rec = pycolmap.Reconstruction(str(out / "sfm" / "sparse" / "0"))  # the COLMAP model agrees
    for k, name in enumerate(p.name for p in stored.image_paths):
        np.testing.assert_allclose(rec.find_image_with_name(name).projection_center(),
                                   given.c2w[k, :3, 3], rtol=0, atol=1e-12)
    assert rec.num_points3D() == len(stored.points)


def test_sequential_matching_also_triangulates(room, tmp_path) -> None:
    scene = load_any(room / "transforms-nopoints.json")
    tri = triangulate(scene.image_paths, scene.intrinsics, scene.c2w, tmp_path,
                      TriangulationConfig(matching="sequential", overlap=3))
    assert tri.matching == "sequential" and len(tri.points) >= 100
    assert np.median(_depth_errors(tri.points.astype(np.float64), room, scene)) < 0.02
    assert (tmp_path / "sparse" / "0" / "points3D.bin").is_file()


def test_a_subset_of_frames_is_triangulated_and_the_model_holds_every_camera(room, tmp_path) -> None:
    import pycolmap
    scene = load_any(room / "transforms-nopoints.json")
    tri = triangulate(scene.image_paths, scene.intrinsics, scene.c2w, tmp_path,
                      TriangulationConfig(max_images=7))  # frames 0 2 4 5 7 9 11
    assert len(tri.points) >= 100
    assert np.median(_depth_errors(tri.points.astype(np.float64), room, scene)) < 0.02
    rec = pycolmap.Reconstruction(str(tri.model_dir))
    assert rec.num_reg_images() == 12 and rec.num_cameras() == 1
    for k, p in enumerate(scene.image_paths):
        np.testing.assert_allclose(rec.find_image_with_name(p.name).projection_center(),
                                   scene.c2w[k, :3, 3], rtol=0, atol=1e-12)
    assert _subset(5, 3) == [0, 2, 4] and _subset(3, 5) == [0, 1, 2]


def test_a_colmap_model_with_empty_points3d_gets_points(room, tmp_path) -> None:
    from cloudstudio.io.cameras import c2w_to_colmap
    given = load_any(room / "transforms-nopoints.json")
    sparse = room / "sparse" / "0"  # the images are then looked for in room/images
    sparse.mkdir(parents=True, exist_ok=True)
    i0 = given.intrinsics[0]
    (sparse / "cameras.txt").write_text(f"1 PINHOLE {i0.width} {i0.height} {i0.fx!r} {i0.fy!r} {i0.cx!r} {i0.cy!r}\n")
    q, t = c2w_to_colmap(given.c2w)
    (sparse / "images.txt").write_text("".join(
        f"{k + 1} {' '.join(map(repr, q[k].tolist() + t[k].tolist()))} 1 {p.name}\n\n"
        for k, p in enumerate(given.image_paths)))
    (sparse / "points3D.txt").write_text("")
    loaded = load_any(sparse)
    assert loaded.points is None or len(loaded.points) == 0
    out = import_dataset(sparse, tmp_path / "p", triangulate=True)
    stored = load_scene(out)
    assert np.array_equal(stored.c2w, loaded.c2w) and len(stored.points) >= 300
    assert np.median(_depth_errors(stored.points.astype(np.float64), room, stored)) < 0.02


def test_a_dataset_with_points_keeps_its_own(room, tmp_path) -> None:
    out = import_dataset(room / "transforms.json", tmp_path / "p")
    assert Project.open(out).doc["stages"]["import"]["points_from"] == "dataset"
    assert len(load_scene(out).points) == len(read_points_ply(room / "points3D.ply")[0])
    assert not (out / "sfm" / "sparse").exists()


def _blank_dataset(root: Path, n: int = 4) -> Path:
    """n grey 64x48 images on a ring of cameras looking at the origin: nothing to match."""
    frames = []
    for k, c2w in enumerate(ring_c2w(n)):
        (root / "images").mkdir(parents=True, exist_ok=True)
        Image.new("RGB", (64, 48), (120, 120, 120)).save(root / "images" / f"{k}.png")
        frames.append({"file_path": f"images/{k}.png", "transform_matrix": opencv_to_opengl(c2w).tolist()})
    path = root / "transforms.json"
    path.write_text(json.dumps({"fl_x": 50.0, "fl_y": 50.0, "cx": 32.0, "cy": 24.0, "w": 64, "h": 48,
                                "frames": frames}))
    return path


def test_images_that_share_no_features(tmp_path) -> None:
    src = _blank_dataset(tmp_path / "ds")
    with pytest.raises(TooFewPointsError, match="Only 0 3D points") as info:
        import_dataset(src, tmp_path / "strict", triangulate=True)
    assert isinstance(info.value, InputError) and "triangulate=False" in info.value.fix
    assert not (tmp_path / "strict").exists()
    # the default: the project is made without points, and says why
    out = import_dataset(src, tmp_path / "lenient")
    stage = Project.open(out).doc["stages"]["import"]
    assert stage["points"] == 0 and stage["points_from"] == "none"
    assert "Only 0 3D points" in stage["triangulation"]["skipped"]
    assert not (out / "sfm" / "sparse").exists() and len(load_scene(out).points) == 0
    off = import_dataset(src, tmp_path / "off", triangulate=False)
    assert "triangulation" not in Project.open(off).doc["stages"]["import"]


def test_intrinsics_to_colmap_round_trips_through_pycolmap() -> None:
    import pycolmap

    from cloudstudio.io.sfm import intrinsics_from_colmap
    for intr in (Intrinsics(64, 48, 50.0, 51.0, 32.5, 23.5),
                 Intrinsics(64, 48, 50.0, 51.0, 32.5, 23.5, k1=0.1, k2=-0.01, p1=1e-3, p2=-2e-3),
                 Intrinsics(64, 48, 50.0, 51.0, 32.5, 23.5, k1=0.1, k2=-0.01, p1=1e-3, p2=-2e-3, k3=0.004)):
        model, params = intrinsics_to_colmap(intr)
        cam = pycolmap.Camera(model=model, width=intr.width, height=intr.height, params=params)
        assert intrinsics_from_colmap(cam) == intr


def test_runs_of_equal_intrinsics() -> None:
    a, b = Intrinsics(4, 4, 1.0, 1.0, 2.0, 2.0), Intrinsics(4, 4, 2.0, 2.0, 2.0, 2.0)
    # a a a b a with batch 2 -> [0, 2) [2, 3) [3, 4) [4, 5)
    assert _runs([a, a, a, b, a], 2) == [(0, 2), (2, 3), (3, 4), (4, 5)]
