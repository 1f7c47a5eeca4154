"""Fields on the CPU with a tiny config: ranges, gradients, a short fit, eval embedding."""

from __future__ import annotations

import torch

from cloudstudio.nerf.config import FieldConfig, HashGridConfig, ProposalNetConfig
from cloudstudio.nerf.fields import NerfactoField, ProposalDensityField, mlp


def _tiny() -> FieldConfig:
    return FieldConfig(grid=HashGridConfig(num_levels=4, log2_hashmap_size=10, base_res=4, max_res=32),
                       hidden_dim=16, hidden_dim_color=16, appearance_embed_dim=4)


def test_mlp_layer_count_is_tcnns() -> None:
    # nerfacto density MLP: num_layers=2 -> Linear(32, 64), ReLU, Linear(64, 16)
    m = mlp(32, 16, 64, 2)
    shapes = [tuple(l.weight.shape) for l in m if isinstance(l, torch.nn.Linear)]
    assert shapes == [(64, 32), (16, 64)]
    assert len([l for l in mlp(47, 3, 64, 3) if isinstance(l, torch.nn.Linear)]) == 3


def test_field_outputs_ranges_and_gradients() -> None:
    torch.manual_seed(0)
    f = NerfactoField(_tiny(), num_images=3)
    pos = torch.randn(8, 5, 3) * 3
    pos[0, 0] = torch.tensor([1e30, -1e30, 0.0])
    d = torch.nn.functional.normalize(torch.randn(8, 5, 3), dim=-1)
    cams = torch.arange(8).remainder(3)[:, None]
    sigma, rgb = f(pos, d, cams)
    assert sigma.shape == (8, 5) and rgb.shape == (8, 5, 3)
    assert (sigma >= 0).all() and torch.isfinite(sigma).all()
    assert (rgb >= 0).all() and (rgb <= 1).all()
    # fresh field: raw density ~ 0 -> sigma ~ average_init_density = 0.01
    assert 0.001 < sigma[1:].median().item() < 0.1
    (sigma.sum() + rgb.sum()).backward()
    grads = [p.grad for p in f.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert f.encoding.table.grad.abs().sum() > 0


def test_two_adam_steps_reduce_a_toy_loss() -> None:
    torch.manual_seed(1)
    f = NerfactoField(_tiny(), num_images=2)
    prop = ProposalDensityField(ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=16, hidden_dim=8))
    opt = torch.optim.Adam(list(f.parameters()) + list(prop.parameters()), lr=1e-2, eps=1e-15)
    pos = torch.rand(64, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    cams = torch.zeros(64, dtype=torch.long)
    target_rgb = torch.tensor([0.9, 0.2, 0.1]).expand(64, 3)
    target_sigma = torch.full((64,), 0.5)

    def loss_fn() -> torch.Tensor:
        sigma, rgb = f(pos, d, cams)
        return ((rgb - target_rgb) ** 2).mean() + ((sigma - target_sigma) ** 2).mean() + ((prop(pos) - target_sigma) ** 2).mean()

    losses = []
    for _ in range(3):
        opt.zero_grad()
        loss = loss_fn()
        losses.append(loss.item())
        loss.backward()
        opt.step()
    assert losses[2] < losses[1] < losses[0]


def test_eval_uses_average_appearance_embedding() -> None:
    torch.manual_seed(2)
    f = NerfactoField(_tiny(), num_images=4).eval()
    pos = torch.rand(6, 3) - 0.5
    d = torch.nn.functional.normalize(torch.randn(6, 3), dim=-1)
    with torch.no_grad():
        _, rgb_eval = f(pos, d, None)
        # the same as training mode with a (virtual) image whose embedding is the mean
        sigma, geo = f.density(pos)
        mean = f.embedding_appearance.weight.mean(0)
        from cloudstudio.nerf.encodings import sh_encode
        x = torch.cat([sh_encode(d), geo, mean.expand(6, -1)], -1)
        torch.testing.assert_close(rgb_eval, torch.sigmoid(f.mlp_head(x)))


def test_positions_outside_aabb_have_zero_density_without_contraction() -> None:
    f = NerfactoField(_tiny(), num_images=1, contraction="none", aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]))
    sigma, _ = f.density(torch.tensor([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0]]))
    assert sigma[0] > 0 and sigma[1] == 0


def test_bf16_mlp_heads_match_float32_within_1e_2() -> None:
    """FieldConfig.mlp_bf16: the heads under CPU bf16 autocast give float32 outputs within bf16's
    rounding of the float32 ones (relative error measured ~3e-3; bound 1e-2), first-layer weight
    gradients within 3e-2 (1.2e-2 measured: the backward goes through both bf16 layers)."""
    import dataclasses

    from cloudstudio.nerf.fields import run_mlp
    torch.manual_seed(3)
    m = mlp(31, 3, 64, 3)
    x = torch.randn(512, 31)
    for grad in (False, True):
        with torch.set_grad_enabled(grad):
            a, b = run_mlp(m, x), run_mlp(m, x, bf16=True)
        assert b.dtype == torch.float32 and b.shape == a.shape
        assert float((a - b).detach().norm() / a.detach().norm()) < 1e-2
    f32 = NerfactoField(_tiny(), num_images=2)
    f16 = NerfactoField(dataclasses.replace(_tiny(), mlp_bf16=("density", "color")), num_images=2)
    f16.load_state_dict(f32.state_dict())
    with torch.no_grad():  # a table far from its tiny init, so the heads see real inputs
        for f in (f32, f16):
            f.encoding.table.copy_(torch.randn_like(f.encoding.table, generator=torch.Generator().manual_seed(0)))
    pos = torch.rand(16, 8, 3) * 2 - 1
    d = torch.nn.functional.normalize(torch.randn(16, 8, 3), dim=-1)
    cams = torch.arange(16).remainder(2)[:, None]
    outs = []
    for f in (f32, f16):
        sigma, rgb = f(pos, d, cams)
        assert sigma.dtype == rgb.dtype == torch.float32
        (sigma.log().sum() + rgb.sum()).backward()
        outs.append((sigma, rgb, f.mlp_base[0].weight.grad, f.mlp_head[0].weight.grad))
    for (a, b), tol in zip(zip(*outs), (1e-2, 1e-2, 3e-2, 3e-2)):  # weight gradients: 1.2e-2 measured
        assert float((a - b).detach().norm() / a.detach().norm()) < tol


def test_bf16_switch_is_ignored_off_the_cpu_and_checked() -> None:
    import dataclasses

    import pytest

    from cloudstudio.nerf.fields import bf16_usable, run_mlp
    m = mlp(8, 3, 16, 2).to("meta")
    x = torch.empty(4, 8, device="meta")
    assert not bf16_usable(x)
    y = run_mlp(m, x, bf16=True)  # runs the float32 path: no CPU autocast on a meta/CUDA tensor
    assert y.dtype == torch.float32 and y.shape == (4, 3) and y.device.type == "meta"
    if torch.cuda.is_available():
        mc, xc = mlp(8, 3, 16, 2).cuda(), torch.randn(4, 8, device="cuda")
        assert torch.equal(run_mlp(mc, xc, bf16=True), run_mlp(mc, xc))
    with pytest.raises(ValueError, match="mlp_bf16"):
        NerfactoField(dataclasses.replace(_tiny(), mlp_bf16=("proposal",)), num_images=1)
