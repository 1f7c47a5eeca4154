"""Tests for cloudstudio.io.dataset on the real captures in shared/data and on synthetic rings."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cloudstudio.bench.data import data_dir
from cloudstudio.io import cameras as C
from cloudstudio.io import dataset as D
from cloudstudio.io.errors import InputError

DATA = data_dir()
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason="shared data folder not present")


def ring(n=12, radius=2.0, centre=(0.0, 0.0, 0.0), pitch_deg=20.0, world=np.eye(3)):
    """c2w of n cameras on a horizontal ring (world up +z before ``world`` rotates everything),
    each looking at the ring centre, tilted down by pitch_deg."""
    out = []
    for k in range(n):
        a = 2 * math.pi * k / n
        eye = np.array([radius * math.cos(a), radius * math.sin(a), 0.0])
        p = math.radians(pitch_deg)
        z = -eye / radius * math.cos(p) - np.array([0, 0, math.sin(p)])  # forward, pitched down
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, :3] = world @ np.stack([x, np.cross(z, x), z], axis=1)
        T[:3, 3] = world @ eye + centre
        out.append(T)
    return np.stack(out)


def make_images(folder: Path, names, size=(64, 48)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        Image.new("RGB", size, (90, 120, 30)).save(folder / name)


def write_json(path: Path, data) -> Path:
    path.write_text(json.dumps(data))
    return path


GL_EYE = np.eye(4).tolist()


# ---------------------------------------------------------------------------- figurine
@needs_data
def test_figurine_trio_loads_with_distortion_and_suffixless_paths():
    scene = D.load_transforms_json(DATA / "figurine")
    assert (len(scene), len(scene.train_indices), len(scene.test_indices)) == (110, 88, 22)
    assert scene.image_paths[0] == DATA / "figurine/train/0002.png"  # "./train/0002" + .png
    assert all(p.is_file() and p.suffix == ".png" for p in scene.image_paths)
    assert scene.image_paths[scene.test_indices[0]].name == "0001.png"
    intr = scene.intrinsics[0]
    assert intr == C.Intrinsics(800, 800, 838.67, 827.336, 380.216, 434.467,
                                k1=-0.00102027, k2=-0.0164208, p1=0.000125091, p2=0.00124399)
    assert len({id(i) for i in scene.intrinsics}) == 1  # one shared object
    meta = json.loads((DATA / "figurine/transforms_train.json").read_text())
    gl = np.array(meta["frames"][0]["transform_matrix"])
    # OpenGL -> OpenCV: camera y and z columns negate, the centre stays.
    np.testing.assert_array_equal(scene.c2w[0], gl * [1, -1, -1, 1])
    R = scene.c2w[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)  # the file's rotations are orthonormal to ~5e-6
    # instant-ngp's colmap2nerf rotated the mean camera up onto +z, so estimate_up finds +z.
    np.testing.assert_allclose(scene.up, [0, 0, 1], atol=1e-6)
    assert scene.metadata["extra"] == {"aabb_scale": 16}
    # Naming one file of the trio loads the trio.
    same = D.load_transforms_json(DATA / "figurine/transforms_test.json")
    np.testing.assert_array_equal(same.c2w, scene.c2w)


@needs_data
def test_transforms_round_trip_figurine(tmp_path):
    scene = D.load_transforms_json(DATA / "figurine")
    out = D.save_transforms_json(scene, tmp_path)
    assert out == tmp_path / "transforms.json"
    with pytest.raises(InputError, match="climbs out"):  # it names images in shared/data
        D.load_transforms_json(out)
    back = D.load_transforms_json(out, confined=False)
    assert back.image_paths == scene.image_paths
    np.testing.assert_allclose(back.c2w, scene.c2w, atol=1e-9)
    assert back.intrinsics == scene.intrinsics and back.intrinsics[0].has_distortion
    assert (back.train_indices, back.test_indices) == (scene.train_indices, scene.test_indices)
    np.testing.assert_allclose(back.up, scene.up, atol=1e-15)
    assert back.metadata["extra"] == {"aabb_scale": 16}
    written = json.loads(out.read_text())
    assert written["fl_x"] == 838.67 and written["frames"][0]["file_path"].endswith("0002.png")


@needs_data
def test_transforms_round_trip_per_frame_intrinsics_and_points(tmp_path):
    mouse = D.load_colmap_model(DATA / "mouse/sparse/0", DATA / "mouse/images")
    back = D.load_transforms_json(D.save_transforms_json(mouse, tmp_path / "t.json"),
                                  confined=False)
    assert back.intrinsics == mouse.intrinsics  # 56 different cameras, written per frame
    np.testing.assert_allclose(back.c2w, mouse.c2w, atol=1e-9)
    np.testing.assert_array_equal(back.points, mouse.points)
    np.testing.assert_array_equal(back.point_colors, mouse.point_colors)
    assert back.test_indices == mouse.test_indices


# ---------------------------------------------------------------------------- bad inputs
def test_missing_listed_file_is_skipped_with_warning(tmp_path):
    make_images(tmp_path / "images", ["a.png", "b.jpg"])
    frames = [{"file_path": "images/a", "transform_matrix": GL_EYE},
              {"file_path": "images/gone.png", "transform_matrix": GL_EYE},
              {"file_path": "images/b", "transform_matrix": GL_EYE}]
    path = write_json(tmp_path / "transforms.json",
                      {"fl_x": 50.0, "w": 64, "h": 48, "frames": frames})
    with pytest.warns(D.MissingImageWarning, match=r"1 of 3 .*gone\.png"):
        scene = D.load_transforms_json(path)
    assert [p.name for p in scene.image_paths] == ["a.png", "b.jpg"]
    # No cx/cy/fl_y given: centred principal point (corner origin) and square pixels.
    assert scene.intrinsics[0] == C.Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    np.testing.assert_array_equal(scene.c2w[0], np.diag([1.0, -1, -1, 1]))

    write_json(path, {"fl_x": 50.0, "w": 64, "h": 48, "frames": frames[1:2]})
    with pytest.warns(D.MissingImageWarning), pytest.raises(InputError, match="None of the 1"):
        D.load_transforms_json(path)


def test_camera_angle_and_per_frame_intrinsics(tmp_path):
    make_images(tmp_path, ["0.png", "1.png"])
    frames = [{"file_path": "0.png", "transform_matrix": GL_EYE},
              {"file_path": "1.png", "transform_matrix": GL_EYE, "fl_x": 70.0, "k1": 0.1}]
    # No w/h: read from the image (64x48). angle_x = 2 atan(0.5) -> fl = (64/2)/0.5 = 64.
    path = write_json(tmp_path / "transforms.json",
                      {"camera_angle_x": 2 * math.atan(0.5), "frames": frames})
    scene = D.load_transforms_json(tmp_path)
    i0, i1 = scene.intrinsics
    assert (i0.width, i0.height, i0.cx, i0.cy) == (64, 48, 32.0, 24.0) and not i0.has_distortion
    assert i0.fx == pytest.approx(64.0, abs=1e-12) and i0.fy == i0.fx
    # The frame's fl_x overrides the top's camera_angle_x; fl_y follows it (square pixels).
    assert (i1.fx, i1.fy, i1.k1) == (70.0, 70.0, 0.1)
    write_json(path, {"fl_x": 50.0, "camera_model": "OPENCV_FISHEYE", "frames": frames})
    with pytest.raises(InputError, match="OPENCV_FISHEYE"):
        D.load_transforms_json(path)
    write_json(path, {"frames": frames})
    with pytest.raises(InputError, match="focal"):
        D.load_transforms_json(path)


def test_bad_json_raises_input_error(tmp_path):
    with pytest.raises(InputError, match="nope.json does not exist"):
        D.load_transforms_json(tmp_path / "nope.json")
    bad = tmp_path / "transforms.json"
    bad.write_text('{"frames": [')
    with pytest.raises(InputError, match="not valid JSON") as info:
        D.load_transforms_json(bad)
    assert "transforms.json" in info.value.what and info.value.fix
    write_json(bad, {"fl_x": 1.0})
    with pytest.raises(InputError, match="no 'frames'"):
        D.load_transforms_json(bad)
    make_images(tmp_path, ["0.png"])
    write_json(bad, {"fl_x": 9.0, "frames": [{"file_path": "0.png", "transform_matrix": [1, 2]}]})
    with pytest.raises(InputError, match="transform_matrix"):
        D.load_transforms_json(bad)
    with pytest.raises(InputError, match="no transforms.json"):
        D.load_transforms_json(tmp_path / "..")


# ---------------------------------------------------------------------------- COLMAP
def mean_reprojection_error(scene: D.SceneData, sparse_dir: Path) -> float:
    """Reproject every COLMAP observation with project() and check it against pycolmap's own
    projection (1e-6 px) and the keypoints COLMAP measured: an independent check of pose, pixel
    origin and distortion conventions. -> mean error over observations in pixels."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(sparse_dir))
    by_name = {im.name: im for im in rec.images.values()}
    errs = []
    for k, name in enumerate(scene.metadata["image_names"]):
        image = by_name[name]
        obs = [(p.xy, rec.points3D[p.point3D_id].xyz) for p in image.points2D
               if p.has_point3D()]
        xyz = np.array([o[1] for o in obs])
        uv, _ = C.project(xyz, scene.c2w[k], scene.intrinsics[k])
        ref = np.array([image.project_point(x).ravel() for x in xyz[:20]])
        np.testing.assert_allclose(uv[:20], ref, atol=1e-6)
        errs.append(np.linalg.norm(uv - np.array([o[0] for o in obs]), axis=1))
    return float(np.concatenate(errs).mean())


@needs_data
@pytest.mark.parametrize("name, n", [("cup", 77), ("beer", 71)])
def test_colmap_models_load_and_reproject(name, n):
    import pycolmap

    sparse = DATA / name / "sparse/0"
    scene = D.load_colmap_model(sparse, DATA / name / "images")
    rec = pycolmap.Reconstruction(str(sparse))
    names = scene.metadata["image_names"]
    assert len(scene) == n and names == sorted(names)
    assert scene.points.dtype == np.float32 and scene.point_colors.dtype == np.uint8
    assert len(scene.points) == rec.num_points3D()
    centres = [rec.find_image_with_name(nm).projection_center()
               for nm in scene.metadata["image_names"]]
    np.testing.assert_allclose(scene.centres, centres, atol=1e-9)
    # COLMAP reports 0.59 (cup) and 0.75 px (beer) mean per point; per observation here it is
    # 0.63 / 0.79 px. A half-pixel or axis error would add >= 0.5 px.
    err = mean_reprojection_error(scene, sparse)
    assert err < rec.compute_mean_reprojection_error() + 0.1
    # the model's own pose quality is kept for nerf/scenefit.py (mean of the points' errors)
    stated = np.mean([p.error for p in rec.points3D.values()])
    assert scene.metadata["stats"]["reprojection_error_px"] == pytest.approx(stated, abs=1e-3)
    if name == "beer":  # SIMPLE_RADIAL: the k of each camera is carried as k1
        assert all(i.k1 != 0 and i.k2 == 0 for i in scene.intrinsics)
    assert scene.test_indices == list(range(0, n, 8))


@needs_data
def test_mouse_pinhole_camera_per_image():
    scene = D.load_colmap_model(DATA / "mouse/sparse/0", DATA / "mouse/images")
    assert len(scene) == 56 and len(set(scene.intrinsics)) == 56
    assert all(not i.has_distortion and i.fx != i.fy for i in scene.intrinsics)
    sizes = {(i.width, i.height) for i in scene.intrinsics}
    assert {(1440, 1920), (1920, 1440)} <= sizes  # portrait and landscape
    for p, i in zip(scene.image_paths[:5], scene.intrinsics):
        with Image.open(p) as im:  # raw pixel size; these files carry no EXIF rotation
            assert im.size == (i.width, i.height)
    assert mean_reprojection_error(scene, DATA / "mouse/sparse/0") < 2.0


@needs_data
def test_colmap_missing_images_and_bad_dir(tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    for nm in ["1.jpg", "2.jpg", "3.jpg"]:  # copies: a symlink out of images/ is refused
        (images / nm).write_bytes((DATA / "cup/images" / nm).read_bytes())
    with pytest.warns(D.MissingImageWarning, match="74 of 77"):
        scene = D.load_colmap_model(DATA / "cup/sparse/0", images)
    assert [p.name for p in scene.image_paths] == ["1.jpg", "2.jpg", "3.jpg"]
    with pytest.raises(InputError, match="no COLMAP model"):
        D.load_colmap_model(tmp_path, images)
    (tmp_path / "images.bin").write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="no cameras.bin"):
        D.load_colmap_model(tmp_path, images)
    (tmp_path / "cameras.bin").write_bytes(b"\x00garbage")
    with pytest.raises(InputError, match="could not be read"):
        D.load_colmap_model(tmp_path, images)


# ---------------------------------------------------------------------------- LLFF
@needs_data
@pytest.mark.parametrize("name", ["cup", "beer"])
def test_llff_agrees_with_colmap(name):
    colmap = D.load_colmap_model(DATA / name / "sparse/0", DATA / name / "images")
    llff = D.load_llff(DATA / name / "poses_bounds.npy", DATA / name / "images")
    assert len(llff) == len(colmap)
    index = {p.name: k for k, p in enumerate(llff.image_paths)}
    order = [index[nm] for nm in colmap.metadata["image_names"]]
    src, dst = llff.centres[order], colmap.centres
    s, R, t = C.similarity_align(src, dst)
    extent = np.linalg.norm(dst - dst.mean(0), axis=1).max()
    assert np.linalg.norm(s * src @ R.T + t - dst, axis=1).max() < 1e-4 * extent
    rot_err = C.rotation_error_deg(R @ llff.c2w[order, :3, :3], colmap.c2w[:, :3, :3])
    assert rot_err.max() < 0.01
    hwf = np.load(DATA / name / "poses_bounds.npy")[0, :15].reshape(3, 5)[:, 4]
    intr = llff.intrinsics[0]
    assert (intr.height, intr.width, intr.fx, intr.fy) == (hwf[0], hwf[1], hwf[2], hwf[2])
    assert (intr.cx, intr.cy) == (hwf[1] / 2, hwf[0] / 2)
    near_far = np.asarray(llff.metadata["near_far"])
    assert near_far.shape == (len(llff), 2) and (near_far[:, 0] < near_far[:, 1]).all()


def test_llff_bad_inputs(tmp_path):
    make_images(tmp_path / "images", ["a.png", "b.png"], size=(40, 30))
    pb = np.zeros((2, 17))
    pb[:, :15] = np.c_[np.eye(3)[[1, 0, 2]] * [[1], [1], [-1]], np.zeros(3), [60, 80, 50]].ravel()
    pb[:, 15:] = [1.0, 5.0]
    np.save(tmp_path / "pb.npy", pb)
    scene = D.load_llff(tmp_path / "pb.npy", tmp_path / "images")
    # LLFF (down, right, back) = (y, x, -z) of OpenCV, so this row is the identity pose;
    # hwf (60, 80, 50) for images at half size (30, 40): f 25, centre (20, 15).
    np.testing.assert_array_equal(scene.c2w[0], np.eye(4))
    assert scene.intrinsics[0] == C.Intrinsics(40, 30, 25.0, 25.0, 20.0, 15.0)
    np.save(tmp_path / "short.npy", pb[:1])
    with pytest.raises(InputError, match="1 poses but"):
        D.load_llff(tmp_path / "short.npy", tmp_path / "images")
    np.save(tmp_path / "shape.npy", pb[:, :15])
    with pytest.raises(InputError, match=r"\(N, 17\)"):
        D.load_llff(tmp_path / "shape.npy", tmp_path / "images")
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match="cannot be read"):
        D.load_llff(tmp_path / "obj.npy", tmp_path / "images")


# ---------------------------------------------------------------------------- scene geometry
def test_estimate_up_on_rings():
    np.testing.assert_allclose(D.estimate_up(ring()), [0, 0, 1], atol=1e-12)
    world = C.qvec_to_rotmat(np.array([0.8, 0.1, -0.5, 0.3]) / np.linalg.norm([0.8, .1, -.5, .3]))
    np.testing.assert_allclose(D.estimate_up(ring(world=world, pitch_deg=35)), world[:, 2],
                               atol=1e-12)
    # Hand-held roll noise of a few degrees moves the estimate by about a degree at most.
    rng = np.random.default_rng(0)
    noisy = ring(n=40)
    for T in noisy:
        T[:3, :3] = T[:3, :3] @ C.qvec_to_rotmat(np.r_[1.0, rng.normal(scale=0.03, size=3)])
    assert math.degrees(math.acos(D.estimate_up(noisy) @ [0, 0, 1])) < 1.0
    flat = ring(n=2, pitch_deg=0)
    flat[1, :3, 1] *= -1  # one camera upside down: the down axes cancel
    with pytest.raises(ValueError, match="up"):
        D.estimate_up(flat)


def synthetic_scene(n=12, **kw) -> D.SceneData:
    intr = C.Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    rng = np.random.default_rng(1)
    pts = np.r_[rng.uniform(-0.5, 0.5, (500, 3)), [[100.0, 100.0, 100.0]]]  # one far outlier
    c2w = ring(n=n, **kw)
    world = kw.get("world", np.eye(3))
    centre = kw.get("centre", np.zeros(3))
    return D.SceneData([Path(f"{i}.png") for i in range(n)], [intr] * n, c2w,
                       pts @ world.T + centre, np.zeros((501, 3), np.uint8))


def test_bounds_ignore_outliers_and_include_cameras():
    scene = synthetic_scene()
    b = scene.bounds(percentile=1.0)
    # 12 cameras on a radius-2 ring every 30 deg: x = +-2 at 0/180 deg, y = +-2 at 90/270 deg.
    np.testing.assert_allclose(b[:, :2], [[-2, -2], [2, 2]], atol=1e-9)
    assert -0.5 <= b[0, 2] < -0.45 and 0.45 < b[1, 2] <= 0.5  # 1..99 % of uniform(-0.5, 0.5)
    assert scene.bounds(percentile=0.0)[1, 2] == pytest.approx(100.0)  # outlier kept at 0 %
    assert D.SceneData(scene.image_paths, scene.intrinsics, scene.c2w).bounds()[1, 2] == 0.0


def test_normalization_known_answer_on_rotated_ring():
    world = C.qvec_to_rotmat(np.array([0.6, -0.3, 0.5, 0.5]) / np.linalg.norm([.6, -.3, .5, .5]))
    scene = synthetic_scene(world=world, centre=np.array([5.0, -3.0, 2.0]))
    np.testing.assert_allclose(scene.up, world[:, 2], atol=1e-12)
    T = scene.normalization()
    model = scene.transformed(T)
    np.testing.assert_allclose(model.up, [0, 0, 1], atol=1e-12)
    c = model.centres
    # The ring about (5,-3,2) lands centred in a horizontal plane (z ~ 0: the points' 1-99 %
    # box, not quite symmetric, sets the z centre); its box (cameras, any yaw) is scaled to a
    # half-side of 1, so the radius is between 1 and 1 / cos(15 deg) (12-gon).
    np.testing.assert_allclose(c[:, :2].mean(0), 0.0, atol=1e-9)
    np.testing.assert_allclose(c[:, 2], c[0, 2], atol=1e-9)
    assert abs(c[0, 2]) < 0.01
    r = np.linalg.norm(c[:, :2], axis=1)
    np.testing.assert_allclose(r, r[0], atol=1e-9)
    assert 1.0 <= r[0] <= 1 / math.cos(math.radians(15)) + 1e-9
    assert np.isclose(np.abs(c).max(), 1.0, atol=1e-12)
    R = model.c2w[:, :3, :3]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)  # poses stay rigid
    # A similarity does not move pixels: every point projects where it did before, at s x depth.
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    for k in (0, 5):
        uv0, d0 = C.project(scene.points[:50], scene.c2w[k], scene.intrinsics[k])
        uv1, d1 = C.project(model.points[:50], model.c2w[k], model.intrinsics[k])
        np.testing.assert_allclose(uv1, uv0, atol=1e-3)  # float32 points
        np.testing.assert_allclose(d1, d0 * scale, rtol=1e-5)
    np.testing.assert_allclose(model.metadata["applied_similarity"], T, atol=0)


@needs_data
@pytest.mark.parametrize("loader", ["colmap", "llff", "transforms"])
def test_normalization_on_real_captures(loader):
    if loader == "colmap":
        scene = D.load_colmap_model(DATA / "cup/sparse/0", DATA / "cup/images")
    elif loader == "llff":
        scene = D.load_llff(DATA / "beer/poses_bounds.npy", DATA / "beer/images")
    else:
        scene = D.load_transforms_json(DATA / "figurine")
    model = scene.transformed(scene.normalization())
    np.testing.assert_allclose(model.up, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(D.estimate_up(model.c2w), [0, 0, 1], atol=1e-9)
    c = model.centres
    assert np.abs(c).max() <= 1.0 + 1e-9
    if scene.points is not None:
        inside = (np.abs(model.points) <= 1 + 1e-6).all(axis=1).mean()
        assert inside > 0.95
    lo, hi = model.bounds()
    assert np.isclose((hi - lo).max(), 2.0, atol=1e-6)  # fitted tightly, not merely inside


def test_split_is_deterministic():
    scene = synthetic_scene(n=20)
    assert scene.train_indices == list(range(20)) and scene.test_indices == []
    train, test = scene.split(8)
    assert test == [0, 8, 16] and train == [i for i in range(20) if i % 8]
    assert (scene.train_indices, scene.test_indices) == (train, test)
    assert scene.split(8) == (train, test)
    assert scene.split(0) == (list(range(20)), [])
    with pytest.raises(ValueError):
        scene.split(1)


def test_scene_validates_lengths():
    with pytest.raises(ValueError, match="2 images"):
        D.SceneData([Path("a"), Path("b")], [C.Intrinsics(4, 4, 1, 1, 2, 2)], np.eye(4)[None])
