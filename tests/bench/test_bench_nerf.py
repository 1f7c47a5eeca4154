"""bench nerf: the tiny end-to-end run (JSON keys and types), the real-scene loaders, the
nerfstudio dataset writer (split and pose convention), the fixed rays both sides evaluate, the
PSNR measurement of nerfstudio's predictions, and the time-to-PSNR ratio. nerfstudio itself is
never needed (CI does not install it)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import math
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
import torch
from cloudstudio.bench import nerf as bench_nerf
from cloudstudio.bench import nerfstudio as bench_ns
from cloudstudio.bench.data import data_dir
from cloudstudio.io.errors import InputError

DATA = data_dir()
needs_data = pytest.mark.skipif(not (DATA / "cup").is_dir(), reason="shared data folder not present")


def _args(tmp_path, *extra, **kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_nerf.add_parser(parser.add_subparsers())
    argv = ["nerf", "--scene", "bench-room", "--preset", "cpu-fast", "--minutes", "5",
            "--max-steps", "12", "--json", str(tmp_path / "r.json"), "--png", str(tmp_path / "c.png"),
            "--work", str(tmp_path / "work"), "--no-render-times", *extra]
    for k, v in kw.items():
        argv[argv.index(f"--{k}") + 1] = v
    return parser.parse_args(argv)


@pytest.mark.slow  # ~15 s on an idle machine (warm-up + 12 steps + full evaluation), minutes under load
def test_bench_nerf_tiny_scene(tmp_path) -> None:
    from cloudstudio.nerf.config import preset

    args = _args(tmp_path, "--set", "near_plane=0.04")
    assert args.func is bench_nerf.main
    # 10 views of 48x36, every 5th held out: views 0 and 5 are the test set
    rc = bench_nerf.main(args, scene_overrides={"n_views": 10, "width": 48, "height": 36}, eval_rays=512)
    assert rc == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    assert tuple(doc)[:len(bench_nerf.JSON_KEYS)] == bench_nerf.JSON_KEYS
    assert doc["scene"] == "bench-room" and doc["preset"] == "cpu-fast"
    # the warm-up step ran on a throwaway trainer: exactly 12 counted steps
    assert doc["iterations"] == 12 and doc["stop_reason"] == "max_steps"
    assert isinstance(doc["warmup_seconds"], float) and doc["warmup_seconds"] > 0
    assert doc["views"] == {"train": 8, "test": 2, "test_scored": 2} and doc["resolution"] == [48, 36] and doc["image_scale"] == 1.0
    secs = [s for s, _ in doc["curve"]]
    # 12 steps, 20 points wanted -> every ceil(12 / 20) = 1 step: 12 points, the last at step 12
    assert len(secs) == 12 and [n for n, _, _ in doc["curve_steps"]] == list(range(1, 13))
    assert [[s, p] for _, s, p in doc["curve_steps"]] == doc["curve"]
    assert all(b > a for a, b in pairwise(secs)) and secs[0] > 0
    assert abs(secs[-1] - doc["train_seconds"]) < 1e-2
    assert 0 < doc["train_cpu_seconds"] and [p for _, p in doc["curve_cpu"]] == [p for _, p in doc["curve"]]
    assert doc["curve_cpu"][-1][0] == pytest.approx(doc["train_cpu_seconds"], abs=1e-2)
    assert math.isfinite(doc["test_psnr"]) and doc["test_psnr"] > 5.0
    assert all(math.isfinite(p) and p > 5.0 for _, p in doc["curve"])
    assert 0.0 < doc["test_ssim"] <= 1.0
    assert isinstance(doc["rays_per_s"], float) and doc["rays_per_s"] > 0
    assert isinstance(doc["peak_rss_mb"], float) and doc["peak_rss_mb"] > 50
    want = dataclasses.asdict(preset("cpu-fast"))
    want["steps_per_eval_batch"] = 0  # the bench evaluates the curve itself
    want["near_plane"] = 0.04  # --set
    assert doc["preset_config"] == json.loads(json.dumps(want)) and doc["overrides"] == ["near_plane=0.04"]
    assert doc["scene_fit"]["bounds"] == "contract" and "pose_refinement" in doc["scene_fit"]["reasons"]
    # the exposure-matched PSNR can only be at least as good (the gain 1 is one of its choices)
    assert doc["test_psnr_exposure_fit"] >= doc["test_psnr"] - 1e-6 and len(doc["test_exposure_gains"]) == 2
    align = doc["train_view_alignment"]  # the first three training views against their photos
    assert len(align["psnr"]) == len(align["shift_px"]) == 3 and align["max_shift_px"] >= 0
    assert len(doc["nerf_source_sha256"]) == 12 and doc["eval_rays"] == 512 and "render_ms" not in doc
    assert "vs" not in doc and "nerfstudio" not in doc
    # a synthetic scene scores its rendered depth against the ground truth too
    assert doc["method"] == "nerfacto" and doc["depth_loss_mult"] == 0.0
    assert 0 < doc["depth_abs_rel_median"] < math.inf and 0 <= doc["depth_within_5pct"] <= 1  # 12 steps: far off
    assert doc["depth_pixels"] > 0.5 * 2 * 48 * 36
    assert doc["machine"]["cores"] >= 1 and doc["compute"] == "auto" and "mlp_bf16" in doc["compute_plan"]
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run reuses the rendered scene only when it is the same one
    with pytest.raises(InputError):
        bench_nerf.main(_args(tmp_path, scene="room-living-3"))


def test_a_missing_real_capture_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(InputError, match="real capture"):
        bench_nerf.main(_args(tmp_path, "--data", str(tmp_path / "nowhere"), scene="cup"))
    assert not (tmp_path / "r.json").exists()


@pytest.fixture(scope="module")
def cup():
    """cup at 1/20 scale (40x30): scene, split, and both RayDatasets."""
    scene, train_idx, test_idx, _ = bench_nerf.load_scene("cup", Path("."), DATA, {})
    train, held = bench_nerf.build_datasets(scene, train_idx, test_idx, 0.05)
    return scene, train_idx, test_idx, train, held


@needs_data
def test_real_scene_splits() -> None:
    # cup: 77 registered photos sorted by name, every 8th held out: 0, 8, ..., 72 -> 10 test
    scene, train_idx, test_idx, split = bench_nerf.load_scene("cup", Path("."), DATA, {})
    assert len(scene) == 77 and test_idx == list(range(0, 77, 8)) and len(train_idx) == 67
    assert "8th" in split
    # figurine: its own transforms_train (88) / transforms_test (22) files
    scene, train_idx, test_idx, _ = bench_nerf.load_scene("figurine", Path("."), DATA, {})
    assert (len(train_idx), len(test_idx)) == (88, 22) and len(scene) == 110
    assert scene.intrinsics[0].has_distortion  # removed by RayDataset at load


@pytest.mark.slow  # warm-up + 3 cpu-fast steps + renders: ~10 s idle, a minute under load
@needs_data
def test_cup_trains_a_few_steps(cup, monkeypatch) -> None:
    scene, _train_idx, test_idx, train, held = cup
    assert (held.intrinsics[0].width, held.intrinsics[0].height) == (40, 30)  # 800x600 * 0.05
    trainer, summary, points, warm = bench_nerf.train_ours("cpu-fast", train, held, None, 3, "cpu", 0.05, 256)
    assert summary.steps == 3 and [n for n, _, _, _ in points] == [1, 2, 3] and warm > 0
    assert all(math.isfinite(p) and p > 3.0 for _, _, p, _ in points)
    assert points[-1][3] == pytest.approx(sum(trainer.step_cpu_seconds), abs=1e-3)
    monkeypatch.setattr(bench_nerf, "RENDER_SIZES", ((8, 6), (16, 12)))
    ms = bench_nerf.render_times(trainer, scene, test_idx)
    assert list(ms) == ["8x6", "16x12"] and all(v > 0 for v in ms.values())


@needs_data
def test_fixed_pixels_are_the_trainers_eval_rays(cup) -> None:
    from cloudstudio.nerf.trainer import TrainConfig, Trainer

    _scene, _tr, _te, train, held = cup
    cfg = TrainConfig.for_preset("cpu-fast", device="cpu", eval_rays=300, seed=3)
    batch = Trainer(cfg, train, held, None)._eval_batch
    pix, rgb = bench_ns.fixed_pixels(held, 300, 3)
    torch.testing.assert_close(rgb, batch.rgb, rtol=0, atol=0)
    # the same pixels: view k, row v, column u -> flat index offsets[k] + v * width + u
    flat = held.offsets[pix[:, 0]] + pix[:, 1] * held.widths[pix[:, 0]] + pix[:, 2]
    torch.testing.assert_close(held.rays_of_pixels(flat).directions, batch.directions, rtol=0, atol=0)
    assert int(pix[:, 1].max()) < 30 and int(pix[:, 2].max()) < 40


def _two_view_scene(tmp_path):
    """Two 16x12 images; view 0 has the identity OpenCV pose, view 1 is turned 90 degrees about z
    and moved to (1, 2, 3)."""
    from cloudstudio.io.cameras import Intrinsics
    from cloudstudio.io.dataset import SceneData
    from cloudstudio.nerf.data import RayDataset
    from PIL import Image

    rng = np.random.default_rng(0)
    paths = []
    for k in range(2):
        paths.append(tmp_path / f"src{k}.png")
        Image.fromarray(rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)).save(paths[-1])
    c2w = np.stack([np.eye(4), np.eye(4)])
    c2w[1, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    c2w[1, :3, 3] = [1, 2, 3]
    intr = Intrinsics(16, 12, 20.0, 24.0, 8.0, 6.0)
    scene = SceneData(paths, [intr, intr], c2w, up=np.array([0.0, -1.0, 0.0]), train_indices=[1], test_indices=[0])
    to_model = np.eye(4)
    return scene, RayDataset(scene, [1], to_model), RayDataset(scene, [0], to_model)


def test_nerfstudio_dataset_writer(tmp_path) -> None:
    from cloudstudio.io.dataset import load_transforms_json
    from PIL import Image

    scene, train, held = _two_view_scene(tmp_path)
    path = bench_ns.write_dataset(train, held, scene, [1], [0], tmp_path / "ns")
    doc = json.loads(path.read_text())
    # nerfstudio 1.1.5's nerfstudio-data parser takes these explicit lists (and needs "val" too)
    assert doc["train_filenames"] == ["images/train_000.png"]
    assert doc["test_filenames"] == doc["val_filenames"] == ["images/test_000.png"]
    assert [f["file_path"] for f in doc["frames"]] == ["images/train_000.png", "images/test_000.png"]
    assert (doc["w"], doc["h"], doc["fl_x"], doc["fl_y"], doc["cx"], doc["cy"]) == (16, 12, 20.0, 24.0, 8.0, 6.0)
    # OpenCV -> nerfstudio's OpenGL axes: y and z columns flip. The identity camera (looking
    # down +z) becomes diag(1, -1, -1, 1); the turned one has columns x=(0,1,0), -y=(1,0,0), -z.
    gl_test = np.asarray(doc["frames"][1]["transform_matrix"])
    np.testing.assert_array_equal(gl_test, np.diag([1.0, -1.0, -1.0, 1.0]))
    gl_train = np.asarray(doc["frames"][0]["transform_matrix"])
    np.testing.assert_array_equal(gl_train, [[0, 1, 0, 1], [1, 0, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]])
    # round trip through our own loader: the same poses, split and pixels
    back = load_transforms_json(path)
    np.testing.assert_allclose(back.c2w, scene.c2w[[1, 0]], atol=1e-12)
    assert back.train_indices == [0] and back.test_indices == [1]
    np.testing.assert_array_equal(np.asarray(Image.open(back.image_paths[1])), (held.image(0) * 255).round())


def test_nerfstudio_predictions_are_measured_with_our_psnr(tmp_path) -> None:
    _scene, _train, held = _two_view_scene(tmp_path)
    _pix, rgb = bench_ns.fixed_pixels(held, 10, 0)
    # predictions off by exactly 0.1 everywhere: MSE 0.01 -> PSNR = -10 log10(0.01) = 20 dB
    np.save(tmp_path / "p.npy", rgb.numpy() + 0.1)
    np.save(tmp_path / "f.npy", held.image(0) + 0.1)
    raw = {"points": [[6, 1.5, str(tmp_path / "p.npy")]], "full": [str(tmp_path / "f.npy")], "steps": 6,
           "seconds": 1.5, "cpu_seconds": 2.5, "points_cpu": [2.5]}
    ns = bench_ns._measure(raw, held, rgb)
    assert ns["curve_cpu"] == [[2.5, pytest.approx(20.0, abs=1e-5)]]
    assert ns["curve"] == [[1.5, pytest.approx(20.0, abs=1e-5)]] and ns["curve_steps"][0][0] == 6
    assert ns["test_psnr"] == pytest.approx(20.0, abs=1e-5)
    # the first of 6 iterations is the untimed warm-up: 1.5 s / 5, 2.5 CPU s / 5
    assert ns["s_per_iter"] == pytest.approx(0.3) and ns["cpu_s_per_iter"] == pytest.approx(0.5)


def test_time_to_reach_and_ratio() -> None:
    curve = [[10.0, 20.0], [20.0, 24.0], [30.0, 26.0]]
    # 25 dB lies halfway between (20 s, 24 dB) and (30 s, 26 dB): 25 s
    assert bench_ns.time_to_reach(curve, 25.0) == pytest.approx(25.0)
    assert bench_ns.time_to_reach(curve, 24.0) == pytest.approx(20.0)
    assert bench_ns.time_to_reach(curve, 19.0) == 10.0  # reached at the first point already
    vs = bench_ns.compare(curve, 25.0, 100.0)
    assert vs["time_to_nerfstudio_psnr_ratio"] == pytest.approx(0.25)  # 25 s / 100 s
    assert (vs["nerfstudio_psnr"], vs["nerfstudio_seconds"]) == (25.0, 100.0) and "reason" not in vs
    never = bench_ns.compare(curve, 27.0, 100.0)
    assert never["time_to_nerfstudio_psnr_ratio"] is None and "26.00" in never["reason"]
    json.dumps(never, allow_nan=False)  # JSON-safe: null, not NaN


def test_worker_half_imports_only_the_standard_library() -> None:
    # the file also runs as a script in nerfstudio's venv, where cloudstudio is not installed
    tree = ast.parse(Path(bench_ns.__file__).read_text())
    top = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
    names = {(n.module if isinstance(n, ast.ImportFrom) else n.names[0].name).split(".")[0] for n in top}
    assert names <= {"__future__", "json", "math", "os", "resource", "subprocess", "sys", "time", "pathlib"}


def test_missing_nerfstudio_env_says_how_to_install(tmp_path) -> None:
    with pytest.raises(InputError, match="install_nerfstudio.sh"):
        bench_ns.run(tmp_path / "transforms.json", tmp_path / "w", torch.zeros((1, 3), dtype=torch.int64),
                     1.0, None, 1.0, 1, 0, env=str(tmp_path / "no-env"))


def test_report_at_parsing() -> None:
    assert bench_nerf.parse_report_at(None) == [] and bench_nerf.parse_report_at("") == []
    assert bench_nerf.parse_report_at("15, 5") == [5.0, 15.0]
    for bad in ("five", "0,5", "-1"):
        with pytest.raises(InputError):
            bench_nerf.parse_report_at(bad)


def test_report_at_fires_once_per_mark_when_train_seconds_pass_it() -> None:
    """A fake trainer whose steps take 50 s: marks at 1 and 2.5 minutes fire after the steps that
    first reach 60 s (step 2) and 150 s (step 3), once each; the curve is unaffected."""

    class FakeTrainer:
        def __init__(self) -> None:
            self.step_count, self.train_seconds, self.step_cpu_seconds = 0, 0.0, []

        def evaluate(self) -> float:
            return 20.0 + self.step_count

        def run(self, on_progress):
            for _ in range(5):
                self.step_count += 1
                self.train_seconds += 50.0
                self.step_cpu_seconds.append(1.0)
                on_progress(None)
            return "summary"

    fired: list[tuple[float, int]] = []
    t = FakeTrainer()
    summary, points = bench_nerf._train_with_curve(t, math.inf, math.inf, set(), [1.0, 2.5],
                                                   lambda m: fired.append((m, t.step_count)))
    assert summary == "summary" and fired == [(1.0, 2), (2.5, 3)]
    assert [p[0] for p in points] == [5]  # only the final curve point: dt and dn are infinite
