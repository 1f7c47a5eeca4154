"""NerfactoModel end to end on the CPU: outputs, losses, and a short training smoke test."""

from __future__ import annotations

import math

import pytest
import torch

from cloudstudio.nerf.config import HashGridConfig, NerfactoConfig, ProposalNetConfig
from cloudstudio.nerf.model import NerfactoModel, anneal_value, render_in_chunks


def _tiny_cfg() -> NerfactoConfig:
    cfg = NerfactoConfig()
    cfg.field.grid = HashGridConfig(num_levels=4, log2_hashmap_size=10, base_res=4, max_res=32)
    cfg.field.hidden_dim = cfg.field.hidden_dim_color = 16
    cfg.field.appearance_embed_dim = 4
    cfg.proposal_nets = (ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=16, hidden_dim=8),
                         ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=32, hidden_dim=8))
    cfg.sampler.num_proposal_samples_per_ray = (32, 16)
    cfg.sampler.num_nerf_samples_per_ray = 8
    cfg.near_plane, cfg.far_plane = 0.05, 10.0
    return cfg


def _rays(model: NerfactoModel, n: int = 64):
    g = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1)
    return model.make_rays(torch.zeros(n, 3), d, torch.randint(0, 2, (n,), generator=g))


def test_anneal_matches_nerfstudio_formula() -> None:
    # step 100 of 1000, slope 10: x = 0.1 -> 10 * 0.1 / (9 * 0.1 + 1) = 1 / 1.9
    assert math.isclose(anneal_value(100, 10.0, 1000), 1 / 1.9)
    assert anneal_value(0, 10.0, 1000) == 0.0 and anneal_value(5000, 10.0, 1000) == 1.0


def test_forward_outputs_and_loss_terms() -> None:
    torch.manual_seed(0)
    model = NerfactoModel(_tiny_cfg(), num_images=2)
    rays = _rays(model)
    out = model(rays)
    assert out.rgb.shape == (64, 3) and out.depth.shape == (64,)
    assert (out.rgb >= 0).all() and (out.rgb <= 1).all()
    assert (out.accumulation >= 0).all() and (out.accumulation <= 1 + 1e-6).all()
    assert (out.depth >= 0.05 - 1e-4).all() and (out.depth <= 10.0 + 1e-3).all()
    assert [w.shape[-1] for w in out.weights_list] == [32, 16, 8]
    terms = model.losses(out, torch.full((64, 3), 0.5))
    for t in (terms.rgb, terms.interlevel, terms.distortion, terms.camera):
        assert torch.isfinite(t) and t >= 0
    model.eval()
    with torch.no_grad():
        a, b = model(rays), model(rays)
    torch.testing.assert_close(a.rgb, b.rgb)  # eval sampling is deterministic
    assert a.weights_list == []


def test_two_training_steps_on_64_rays_reduce_the_loss() -> None:
    torch.manual_seed(1)
    cfg = _tiny_cfg()
    model = NerfactoModel(cfg, num_images=2)
    rays = _rays(model)
    # toy target: a colour that depends on the ray direction (sky-like gradient)
    target = torch.stack([0.5 + 0.4 * rays.directions[:, 2], torch.full((64,), 0.2), torch.full((64,), 0.8)], -1)
    groups = model.param_groups()
    assert set(groups) == {"fields", "proposal_networks", "camera_opt"}
    opt = torch.optim.Adam([{"params": p} for p in groups.values()], lr=cfg.optim.fields.lr, eps=cfg.optim.fields.eps)

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            value = model.losses(model(rays), target).rgb.item()
        model.train()
        return value

    before = eval_loss()
    for step in range(2):
        model.before_step(step)
        opt.zero_grad()
        terms = model.losses(model(rays, generator=torch.Generator().manual_seed(step)), target)
        assert torch.isfinite(terms.total)
        terms.total.backward()
        opt.step()
        model.after_step(step)
    after = eval_loss()
    assert after < 0.9 * before


def test_chunked_render_equals_one_call() -> None:
    torch.manual_seed(3)
    model = NerfactoModel(_tiny_cfg(), num_images=2)
    rays = _rays(model, 50)
    whole = render_in_chunks(model, rays, chunk=1000)
    parts = render_in_chunks(model, rays, chunk=7)  # 7 does not divide 50: a ragged last chunk
    assert model.training  # mode restored
    for a, b in ((whole.rgb, parts.rgb), (whole.depth, parts.depth), (whole.accumulation, parts.accumulation),
                 (whole.expected_depth, parts.expected_depth)):
        torch.testing.assert_close(a, b)
    assert whole.rgb.shape == (50, 3)


def test_random_background_is_refused_not_silently_replaced() -> None:
    cfg = _tiny_cfg()
    cfg.background_color = "random"
    with pytest.raises(ValueError, match="random"):
        NerfactoModel(cfg, num_images=1)


def test_preview_sample_counts_are_the_configured_fraction() -> None:
    from cloudstudio.nerf.config import preset
    model = NerfactoModel(preset("cpu-fast"), num_images=1)
    assert model.sample_counts("full") == ((64, 32), 24)
    assert model.sample_counts("preview") == ((32, 16), 12)  # 0.5 of each level
    model.cfg.sampler.preview_sample_fraction = 0.01
    assert model.sample_counts("preview") == ((4, 4), 4)  # never below 4 samples
    with pytest.raises(ValueError, match="quality"):
        model.sample_counts("draft")


def test_preview_render_is_the_full_render_of_a_model_configured_with_its_samples() -> None:
    # the preview path changes only the sample counts: a model whose config already has the
    # preview's counts renders the same pixels at quality "full" (same weights, same rays)
    torch.manual_seed(4)
    model = NerfactoModel(_tiny_cfg(), num_images=2)
    cfg_small = _tiny_cfg()
    cfg_small.sampler.num_proposal_samples_per_ray, cfg_small.sampler.num_nerf_samples_per_ray = (16, 8), 4
    small = NerfactoModel(cfg_small, num_images=2)
    small.load_state_dict(model.state_dict())
    rays = _rays(model, 40)
    preview = render_in_chunks(model, rays, chunk=16, quality="preview")
    full_small = render_in_chunks(small, rays, chunk=16)
    for a, b in ((preview.rgb, full_small.rgb), (preview.depth, full_small.depth),
                 (preview.accumulation, full_small.accumulation)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    full = render_in_chunks(model, rays, chunk=16)
    assert not torch.equal(full.rgb, preview.rgb)  # the full render really uses more samples
