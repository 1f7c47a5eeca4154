"""depth-nerfacto: the DS-NeRF loss (known answers), sparse depth targets from SfM points (against
a synthetic scene's ground-truth depth) and a training step with the depth term."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.dataset import load_transforms_json
from cloudstudio.nerf.config import DEPTH_NERFACTO_LOSS_MULT, HashGridConfig, ProposalNetConfig
from cloudstudio.nerf.data import RayDataset, model_similarity, sparse_depth_pixels
from cloudstudio.nerf.losses import ds_nerf_depth_loss
from cloudstudio.nerf.trainer import TrainConfig, Trainer


def test_ds_nerf_loss_known_answer_and_mask() -> None:
    w = torch.tensor([[0.5, 0.5], [0.9, 0.1]], dtype=torch.float64)
    steps = torch.tensor([[1.0, 2.0], [1.0, 2.0]], dtype=torch.float64)
    deltas = torch.full((2, 2), 0.5, dtype=torch.float64)
    target = torch.tensor([0.0, 1.0], dtype=torch.float64)  # ray 0 has no target: masked out
    got = ds_nerf_depth_loss(w, target, steps, deltas, sigma=0.01)
    # ray 1: -ln(0.9) * exp(0) * 0.5 + -ln(0.1) * exp(-1 / 0.02) * 0.5 = 0.0526803 + 1e-22;
    # the mean over both rays halves it
    assert math.isclose(float(got), -math.log(0.9 + 1e-7) * 0.5 / 2, rel_tol=1e-9)
    # weight concentrated at the target depth scores lower than weight elsewhere
    good = ds_nerf_depth_loss(torch.tensor([[0.99, 0.01]]), torch.tensor([1.0]), steps[:1].float(), deltas[:1].float(), 0.01)
    bad = ds_nerf_depth_loss(torch.tensor([[0.01, 0.99]]), torch.tensor([1.0]), steps[:1].float(), deltas[:1].float(), 0.01)
    assert float(good) < float(bad)


def test_sparse_depth_keeps_the_nearest_visible_point() -> None:
    intr = Intrinsics(width=40, height=30, fx=20.0, fy=20.0, cx=20.0, cy=15.0)
    c2w = np.eye(4)  # at the origin looking along +z
    pts = np.array([[0.0, 0, 2], [0.0, 0, 4], [1.0, 0, 2], [5.0, 0, 4.01], [0, 0, -1]])
    pix, dist = sparse_depth_pixels(pts, intr, c2w)
    # (0,0,2) -> pixel (20, 15), distance 2; (0,0,4) is behind it in the same pixel: dropped;
    # (1,0,2) -> u = 20 * 0.5 + 20 = 30, distance sqrt(5); (5,0,4.01) -> u = 44.9: outside; z < 0: behind
    assert pix.tolist() == [15 * 40 + 20, 15 * 40 + 30]
    np.testing.assert_allclose(dist, [2.0, math.sqrt(5.0)])
    # a farther point in a neighbouring 4x4 bin of a near one counts as occluded (10 % rule)
    pix2, _ = sparse_depth_pixels(np.array([[0.0, 0, 2], [0.45, 0, 4]]), intr, c2w)  # u = 20, 22.25
    assert pix2.tolist() == [15 * 40 + 20]


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    return write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=10, width=64, height=48).transforms.parent


@pytest.mark.slow
def test_sparse_targets_match_ground_truth_depth(scene_dir: Path) -> None:
    scene = load_transforms_json(scene_dir / "transforms.json")
    data = RayDataset(scene, scene.train_indices, model_similarity(scene))
    n = data.attach_sparse_depth()
    assert n > 0.1 * data.num_pixels  # measured 23 % on bench-room at 320x240
    errs = []
    for k, i in enumerate(data.indices):
        z = np.load(scene_dir / "depth" / f"{i:05d}.npy")  # z-depth, capture units
        intr = data.intrinsics[k]
        vv, uu = np.mgrid[0:intr.height, 0:intr.width]
        ray = np.sqrt(((uu + 0.5 - intr.cx) / intr.fx) ** 2 + ((vv + 0.5 - intr.cy) / intr.fy) ** 2 + 1)
        gt = (z * ray * data.scale).reshape(-1)  # distance along the ray, model units
        got = data.depth[int(data.offsets[k]):int(data.offsets[k + 1])].numpy()
        has = (got > 0) & (gt > 0)
        errs.append(np.abs(got[has] - gt[has]) / gt[has])
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.01 and np.percentile(errs, 90) < 0.05, (np.median(errs), np.percentile(errs, 90))


@pytest.mark.slow
def test_a_depth_nerfacto_step_adds_a_finite_depth_term(scene_dir: Path) -> None:
    cfg = TrainConfig.for_preset("cpu-fast", method="depth-nerfacto", device="cpu", max_steps=3)
    m = cfg.model
    assert m.losses.depth_loss_mult == DEPTH_NERFACTO_LOSS_MULT
    m.field.grid = HashGridConfig(num_levels=4, log2_hashmap_size=10, base_res=8, max_res=32)
    m.proposal_nets = (ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=16, hidden_dim=8),) * 2
    m.sampler.num_proposal_samples_per_ray, m.sampler.num_nerf_samples_per_ray = (16, 8), 8
    m.train_num_rays_per_batch, m.steps_per_eval_batch, m.steps_per_save = 128, 0, 0
    cfg.eval_rays = 64
    scene = load_transforms_json(scene_dir / "transforms.json")
    data = RayDataset(scene, scene.train_indices, model_similarity(scene))
    t = Trainer(cfg, data)
    assert t.train_data.depth is not None
    seen = []
    real = t.model.losses

    def spy(out, rgb, depth=None):
        terms = real(out, rgb, depth)
        seen.append(terms)
        return terms
    t.model.losses = spy
    t.run()
    assert len(seen) >= 3 and all(s.depth is not None and math.isfinite(float(s.depth.detach())) and float(s.depth.detach()) > 0
                                  for s in seen)
    assert TrainConfig.from_json(cfg.to_json()).method == "depth-nerfacto"
