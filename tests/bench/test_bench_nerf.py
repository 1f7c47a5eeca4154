"""bench nerf end to end on a tiny synthetic scene: JSON keys and order, step count, curve, PSNR."""

from __future__ import annotations

import argparse
import json
import math
from itertools import pairwise

import pytest
from cloudstudio.bench import nerf as bench_nerf
from cloudstudio.io.errors import InputError


def _args(tmp_path, **kw) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_nerf.add_parser(parser.add_subparsers())
    argv = ["nerf", "--scene", "bench-room", "--preset", "cpu-fast", "--minutes", "5",
            "--max-steps", "12", "--json", str(tmp_path / "r.json"), "--png", str(tmp_path / "c.png"),
            "--work", str(tmp_path / "work")]
    for k, v in kw.items():
        argv[argv.index(f"--{k}") + 1] = v
    return parser.parse_args(argv)


def test_bench_nerf_tiny_scene(tmp_path) -> None:
    args = _args(tmp_path)
    assert args.func is bench_nerf.main
    # 10 views of 48x36, every 5th held out: views 0 and 5 are the test set
    rc = bench_nerf.main(args, scene_overrides={"n_views": 10, "width": 48, "height": 36}, eval_rays=512)
    assert rc == 0
    doc = json.loads((tmp_path / "r.json").read_text())
    assert tuple(doc)[:len(bench_nerf.JSON_KEYS)] == bench_nerf.JSON_KEYS
    assert doc["scene"] == "bench-room" and doc["preset"] == "cpu-fast"
    assert doc["iterations"] == 12 and doc["stop_reason"] == "max_steps"
    assert doc["views"] == {"train": 8, "test": 2} and doc["resolution"] == [48, 36]
    secs = [s for s, _ in doc["curve"]]
    # 12 steps, 20 points wanted -> every ceil(12 / 20) = 1 step: 12 points, the last at step 12
    assert len(secs) == 12
    assert all(b > a for a, b in pairwise(secs)) and secs[0] > 0
    assert abs(secs[-1] - doc["train_seconds"]) < 1e-2
    assert math.isfinite(doc["test_psnr"]) and doc["test_psnr"] > 5.0
    assert all(math.isfinite(p) and p > 5.0 for _, p in doc["curve"])
    assert 0.0 < doc["test_ssim"] <= 1.0
    assert doc["rays_per_s"] > 0
    assert (tmp_path / "c.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a second run reuses the rendered scene only when it is the same one
    with pytest.raises(InputError):
        bench_nerf.main(_args(tmp_path, scene="room-living-3"))


def test_real_scenes_are_a_clear_error_for_now(tmp_path) -> None:
    with pytest.raises(InputError, match="real capture"):
        bench_nerf.main(_args(tmp_path, scene="cup"))
    assert not (tmp_path / "r.json").exists()
