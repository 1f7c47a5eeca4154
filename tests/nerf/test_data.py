"""Ray batches from a SceneData: frames, pixel centres, colours, sampling, scaling, undistortion."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from cloudstudio.io.cameras import Intrinsics, pixel_rays, project, undistort_image
from cloudstudio.io.dataset import SceneData, load_transforms_json
from cloudstudio.io.errors import InputError
from cloudstudio.nerf.data import (
    RayDataset,
    camera_rays,
    load_project_scene,
    model_similarity,
)
from PIL import Image


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> SceneData:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    files = write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=12, width=64, height=48)
    return load_transforms_json(files.transforms)


def test_model_frame_holds_the_cameras_and_rays_match_pixel_rays(scene: SceneData) -> None:
    T = model_similarity(scene)
    data = RayDataset(scene, scene.train_indices, T)
    assert np.abs(data.c2w[:, :3, 3]).max() <= 1.0 + 1e-9  # the field sees cameras in [-1, 1]^3
    k = 3
    o_ref, d_ref = pixel_rays(data.intrinsics[k], data.c2w[k])
    b = data.image_rays(k)
    torch.testing.assert_close(b.directions, torch.as_tensor(d_ref.reshape(-1, 3), dtype=torch.float32))
    torch.testing.assert_close(b.origins, torch.as_tensor(o_ref.reshape(-1, 3), dtype=torch.float32))
    assert (b.camera_indices == k).all()
    img = np.asarray(Image.open(scene.image_paths[scene.train_indices[k]]).convert("RGB"))
    torch.testing.assert_close(b.rgb, torch.as_tensor(img.reshape(-1, 3) / 255.0, dtype=torch.float32))


def test_a_point_on_a_model_ray_projects_back_to_its_pixel_in_the_capture_frame(scene: SceneData) -> None:
    T = model_similarity(scene)
    data = RayDataset(scene, scene.train_indices, T)
    # pixels (0, 0) and (7, 10) of image 0, (63, 47) of image 2
    flat = torch.tensor([0, 64 * 10 + 7, int(data.offsets[2]) + 64 * 47 + 63])
    b = data.rays_of_pixels(flat)
    p_model = (b.origins + 0.7 * b.directions).double().numpy()
    p_cap = p_model @ data.to_capture[:3, :3].T + data.to_capture[:3, 3]
    expected = [(0.5, 0.5, 0), (7.5, 10.5, 0), (63.5, 47.5, 2)]
    for p, (u, v, k) in zip(p_cap, expected):
        i = scene.train_indices[k]
        uv, depth = project(p[None], scene.c2w[i], scene.intrinsics[i])
        np.testing.assert_allclose(uv[0], [u, v], atol=1e-4)
        assert depth[0] > 0
    # distances scale by s: 0.7 model units = 0.7 / s capture units from the camera centre
    i0 = scene.train_indices[0]
    assert np.isclose(np.linalg.norm(p_cap[0] - scene.c2w[i0][:3, 3]), 0.7 / data.scale)


def test_sampling_is_reproducible_and_covers_all_images(scene: SceneData) -> None:
    data = RayDataset(scene, scene.train_indices, model_similarity(scene))
    a = data.sample(4000, torch.Generator().manual_seed(5))
    b = data.sample(4000, torch.Generator().manual_seed(5))
    torch.testing.assert_close(a.directions, b.directions)
    counts = torch.bincount(a.camera_indices, minlength=len(data)).float()
    # equal-size images: ~4000/9 = 444 each; 5 sigma of a binomial is ~100
    assert (counts - 4000 / len(data)).abs().max() < 110


def test_image_scale_resizes_images_and_intrinsics(scene: SceneData) -> None:
    data = RayDataset(scene, scene.test_indices, model_similarity(scene), image_scale=0.5)
    k = data.intrinsics[0]
    full = scene.intrinsics[scene.test_indices[0]]
    assert (k.width, k.height) == (32, 24) and np.isclose(k.fx, full.fx / 2)
    assert data.image(0).shape == (24, 32, 3) and data.num_pixels == 3 * 32 * 24


def test_distorted_images_are_undistorted_at_load(tmp_path) -> None:
    intr = Intrinsics(40, 30, 35.0, 35.0, 20.0, 15.0, k1=-0.2, k2=0.05)
    img = (np.random.default_rng(0).random((30, 40, 3)) * 255).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "a.png")
    scene = SceneData([tmp_path / "a.png"], [intr], np.eye(4)[None])
    data = RayDataset(scene, [0], np.eye(4))
    expected, ideal = undistort_image(img, intr)
    assert not data.intrinsics[0].has_distortion and data.intrinsics[0] == ideal
    np.testing.assert_allclose(data.image(0), expected / 255.0, atol=1e-7)
    _o, d = camera_rays(ideal, np.eye(4))
    # pixel (0,0) centre: ((0.5 - 20) / 35, (0.5 - 15) / 35, 1) normalised
    ref = np.array([-19.5 / 35, -14.5 / 35, 1.0])
    np.testing.assert_allclose(d[0].numpy(), ref / np.linalg.norm(ref), atol=1e-6)


def test_a_folder_without_cameras_is_a_user_error(tmp_path) -> None:
    with pytest.raises(InputError, match="no cameras"):
        load_project_scene(tmp_path)
    with pytest.raises(InputError, match="no images"):
        RayDataset(SceneData([tmp_path / "a.png"], [Intrinsics(4, 3, 3.0, 3.0, 2.0, 1.5)], np.eye(4)[None]),
                   [], np.eye(4))


def test_a_16_bit_png_trains_as_its_grey_not_as_white(tmp_path) -> None:
    """PIL's convert("RGB") clips 16-bit values at 255; the loader scales them to 8 bits."""
    from PIL import Image
    from cloudstudio.nerf.data import _read_rgb

    grey16 = np.full((6, 8), 32768, np.uint16)  # mid-grey in 16 bits
    grey16[0, 0], grey16[0, 1] = 0, 65535
    Image.fromarray(grey16).save(tmp_path / "g16.png")
    with Image.open(tmp_path / "g16.png") as im:
        assert im.mode.startswith("I")  # the case this guards: PIL opens it as 16/32-bit integers
    rgb = _read_rgb(tmp_path / "g16.png", None)
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    assert rgb[3, 3].tolist() == [128, 128, 128] and rgb[0, 0].tolist() == [0, 0, 0]
    assert rgb[0, 1].tolist() == [255, 255, 255]
