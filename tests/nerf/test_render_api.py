"""Rendering a trained model: chunking, frames, progressive passes, cancel, checkpoints, the CLI."""

from __future__ import annotations

import argparse
import os
import threading

import numpy as np
import pytest
import torch
from cloudstudio.io.dataset import load_transforms_json
from cloudstudio.nerf.cli_commands import add_parsers
from cloudstudio.nerf.data import RayDataset, model_similarity
from cloudstudio.nerf.model import render_in_chunks
from cloudstudio.nerf.render_api import (
    TrainedModel,
    progressive_render,
    progressive_sizes,
    render_view,
)
from cloudstudio.nerf.trainer import Trainer
from helpers.training import tiny_config
from PIL import Image


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(scene folder, scene, trainer after 8 steps saved to scene/model)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    files = write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=12, width=64, height=48)
    scene = load_transforms_json(files.transforms)
    train = RayDataset(scene, scene.train_indices, model_similarity(scene))
    t = Trainer(tiny_config(max_steps=8), train, None, files.root / "model")
    t.run()
    return files.root, scene, t


def test_render_at_two_chunk_sizes_is_identical(trained) -> None:
    _root, scene, t = trained
    tm = TrainedModel.from_trainer(t)
    i = scene.test_indices[0]
    a = render_view(tm, scene.intrinsics[i], scene.c2w[i], chunk=97)  # 97 does not divide 3072
    b = render_view(tm, scene.intrinsics[i], scene.c2w[i], chunk=1 << 15)
    # equal up to float32 rounding: the matmul kernels block differently for other batch sizes
    # (measured: 19 of 9216 values differ, by at most 3e-8)
    for x, y in ((a.rgb, b.rgb), (a.depth, b.depth), (a.accumulation, b.accumulation)):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert a.rgb.shape == (48, 64, 3) and a.depth.shape == (48, 64)
    assert a.rgb.std() > 0.01  # not a blank image


def test_capture_pose_renders_what_the_dataset_rays_render(trained) -> None:
    _root, scene, t = trained
    tm = TrainedModel.from_trainer(t)
    k = 2
    i = t.train_data.indices[k]
    view = render_view(tm, scene.intrinsics[i], scene.c2w[i])
    b = t.train_data.image_rays(k)
    ref = render_in_chunks(tm.model, tm.model.make_rays(b.origins, b.directions, None))
    np.testing.assert_allclose(view.rgb, ref.rgb.reshape(48, 64, 3).numpy(), atol=2e-5)
    # depth is reported in capture units: model depth / s
    np.testing.assert_allclose(view.depth * tm.scale, ref.depth.reshape(48, 64).numpy(), rtol=1e-4, atol=1e-5)


def test_checkpoint_loads_to_the_same_renders(trained) -> None:
    root, scene, t = trained
    loaded = TrainedModel.load(root / "model", "cpu")
    live = TrainedModel.from_trainer(t)
    assert loaded.step == 8 and np.allclose(loaded.to_model, live.to_model)
    i = scene.test_indices[1]
    a = render_view(loaded, scene.intrinsics[i].scaled(0.25), scene.c2w[i])
    b = render_view(live, scene.intrinsics[i].scaled(0.25), scene.c2w[i])
    np.testing.assert_array_equal(a.rgb, b.rgb)


def test_progressive_passes_have_the_right_sizes_and_end_at_the_full_render(trained) -> None:
    _root, scene, t = trained
    tm = TrainedModel.from_trainer(t)
    intr, c2w = scene.intrinsics[0], scene.c2w[0]
    passes = list(progressive_render(tm, intr, c2w))
    # 64x48 at 1/8, 1/4, 1/2, 1 -> 8x6, 16x12, 32x24, 64x48
    assert [(v.rgb.shape[1], v.rgb.shape[0]) for _f, v in passes] == [(8, 6), (16, 12), (32, 24), (64, 48)]
    assert [f for f, _v in passes] == [0.125, 0.25, 0.5, 1.0]
    np.testing.assert_array_equal(passes[-1][1].rgb, render_view(tm, intr, c2w).rgb)
    assert progressive_sizes(scene.intrinsics[0].scaled(5.0)) == [(40, 30), (80, 60), (160, 120), (320, 240)]


def test_cancel_stops_the_progressive_render(trained) -> None:
    _root, scene, t = trained
    tm = TrainedModel.from_trainer(t)
    cancel = threading.Event()
    got = []
    for f, _v in progressive_render(tm, scene.intrinsics[0], scene.c2w[0], cancel=cancel):
        got.append(f)
        cancel.set()  # the camera moved after the first pass
    assert got == [0.125]
    assert render_view(tm, scene.intrinsics[0], scene.c2w[0], cancel=cancel) is None


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="cloudstudio")
    add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_render_writes_the_rendered_pixels(trained, tmp_path) -> None:
    root, scene, t = trained
    out = tmp_path / "v3.png"
    assert _cli(["render", str(root), "--view", "3", "-o", str(out), "--scale", "0.5", "--device", "cpu"]) == 0
    img = np.asarray(Image.open(out))
    ref = render_view(TrainedModel.from_trainer(t), scene.intrinsics[3].scaled(0.5), scene.c2w[3])
    assert img.shape == (24, 32, 3)
    np.testing.assert_array_equal(img, np.round(ref.rgb * 255).astype(np.uint8))
    dep = tmp_path / "d.npy"
    assert _cli(["render", str(root), "--view", "3", "-o", str(dep), "--what", "depth", "--scale", "0.5"]) == 0
    np.testing.assert_allclose(np.load(dep), ref.depth, rtol=1e-6)
    png = tmp_path / "d.png"
    assert _cli(["render", str(root), "--view", "3", "-o", str(png), "--what", "depth", "--scale", "0.5"]) == 0
    np.testing.assert_array_equal(np.asarray(Image.open(png)), np.clip(np.round(ref.depth * 1000), 0, 65535))


def test_cli_render_pose_file_equals_the_view_it_copies(trained, tmp_path) -> None:
    import json

    from cloudstudio.io.errors import InputError
    root, scene, _t = trained
    pose = tmp_path / "pose.json"
    doc = {"c2w": scene.c2w[5].tolist(), "intrinsics": scene.intrinsics[5].scaled(0.25).to_dict()}
    pose.write_text(json.dumps(doc))
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    assert _cli(["render", str(root), "--pose", str(pose), "-o", str(a), "--what", "accumulation"]) == 0
    assert _cli(["render", str(root), "--view", "5", "--scale", "0.25", "-o", str(b), "--what", "accumulation"]) == 0
    assert np.asarray(Image.open(a)).shape == (12, 16)
    np.testing.assert_array_equal(np.asarray(Image.open(a)), np.asarray(Image.open(b)))
    with pytest.raises(InputError, match="already exists"):  # a's PNG stays (no --force)
        _cli(["render", str(root), "--view", "5", "-o", str(a)])
    assert _cli(["render", str(root), "--view", "5", "--scale", "0.25", "-o", str(a), "--force"]) == 0
    c = tmp_path / "c.png"
    pose.write_text('{"c2w": [1, 2]}')
    with pytest.raises(InputError, match="pose file"):
        _cli(["render", str(root), "--pose", str(pose), "-o", str(c)])
    with pytest.raises(InputError, match="--view 99"):
        _cli(["render", str(root), "--view", "99", "-o", str(c)])
    with pytest.raises(InputError, match="at most 4"):
        _cli(["render", str(root), "--view", "5", "--scale", "30", "-o", str(c)])
    assert not c.exists()


def test_cli_train_resumes_a_project_records_the_stage_and_refuses_another_preset(trained, tmp_path) -> None:
    import json

    from cloudstudio.io.errors import InputError, ProjectError
    from cloudstudio.io.importer import import_dataset
    from cloudstudio.nerf.training import build_trainer
    root, _scene, _t = trained
    proj = import_dataset(root / "transforms.json", tmp_path / "p")
    build_trainer(proj, tiny_config(max_steps=3)).run()  # a tiny model, as if a run had been killed
    assert _cli(["train", str(proj), "--max-steps", "5", "-q", "--device", "cpu"]) == 0  # resumes, its config
    assert torch.load(proj / "model" / "checkpoint.pt", weights_only=True)["step"] == 5
    stage = json.loads((proj / "project.json").read_text())["stages"]["train"]
    assert stage["ok"] and stage["steps"] == 5 and stage["preset"] == "cpu-fast"
    assert "train: " in (proj / "logs" / "cloudstudio.log").read_text()
    # --pixels may change on resume: the error map starts then and is saved with the checkpoint
    assert _cli(["train", str(proj), "--max-steps", "7", "-q", "--device", "cpu", "--pixels", "error"]) == 0
    state = torch.load(proj / "model" / "checkpoint.pt", weights_only=True)
    assert state["step"] == 7 and state["error_map"]["started"]
    assert json.loads((proj / "model" / "config.json").read_text())["model"]["pixel_sampling"]["mode"] == "error"
    with pytest.raises(InputError, match="cpu-fast"):
        _cli(["train", str(proj), "--preset", "nerfacto", "-q"])
    # the fixture's model was trained on the scene's own 9-view split, the project has 10 train views
    with pytest.raises(ProjectError, match="other cameras"):
        Trainer(tiny_config(), build_trainer(proj, tiny_config()).train_data, None, root / "model").resume()


def test_preview_quality_renders_a_frame_and_equals_full_at_fraction_one(trained) -> None:
    _root, scene, t = trained
    tm = TrainedModel.from_trainer(t)
    i = scene.test_indices[0]
    full = render_view(tm, scene.intrinsics[i], scene.c2w[i])
    preview = render_view(tm, scene.intrinsics[i], scene.c2w[i], quality="preview")
    assert preview.rgb.shape == full.rgb.shape and np.isfinite(preview.rgb).all()
    tm.model.cfg.sampler.preview_sample_fraction = 1.0  # the preview's only change is the sample count
    same = render_view(tm, scene.intrinsics[i], scene.c2w[i], quality="preview")
    np.testing.assert_array_equal(same.rgb, full.rgb)
