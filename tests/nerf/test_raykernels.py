"""Fused CPU kernels (nerf/raykernels.py) and the fused MLP against their torch references.

Skips, saying why, when this machine cannot build the extension (as test_hashgrid_cpp.py).
"""

from __future__ import annotations

import pytest
import torch

from cloudstudio.nerf import fields, hashgrid_cpp, kernels, raykernels, render, samplers
from cloudstudio.nerf.config import preset
from cloudstudio.nerf.model import NerfactoModel, render_in_chunks


@pytest.fixture(scope="module", autouse=True)
def ext():
    reason = hashgrid_cpp.missing_tools()
    if reason is not None:
        pytest.skip(f"C++ kernels not buildable here: {reason}")
    if hashgrid_cpp.load_extension() is None:
        pytest.fail(f"compiler present but the build failed: {hashgrid_cpp.load_error()}")


def _weights(r: int, s: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    w = torch.rand(r, s, generator=g) ** 4
    w[:4] = 0.0  # all-zero rays: padding makes them uniform
    w[4:8] = 0.0
    w[4:8, 3] = 1.0  # one-hot rays: many equal CDF values
    w[8:10] = -0.5  # negative weights are clamped
    return w


@pytest.mark.parametrize("stratified", [False, True])
@pytest.mark.parametrize("padding", [0.01, 0.0])
def test_pdf_bins_kernel_matches_torch(stratified, padding, monkeypatch) -> None:
    g = torch.Generator().manual_seed(3)
    bins = torch.sort(torch.rand(300, 65, generator=g), -1).values
    w = _weights(300, 64, 4)
    fast = samplers.pdf_bins(bins, w, 31, stratified, histogram_padding=padding,
                             generator=torch.Generator().manual_seed(5))
    with kernels.using("reference"):  # the one switch (nerf/kernels.py): the torch references
        ref = samplers.pdf_bins(bins, w, 31, stratified, histogram_padding=padding,
                                generator=torch.Generator().manual_seed(5))
    assert fast.shape == ref.shape == (300, 32)
    assert (fast[:, 1:] >= fast[:, :-1]).all()
    # CDF sums: torch's cascade float sum vs a double sum, both rounded to float32 (~1e-7 per
    # step); the inverse at a steep CDF amplifies that by 1 / pdf (measured 8e-6 on [0, 1] bins)
    torch.testing.assert_close(fast, ref, rtol=0, atol=2e-5)


def test_pdf_bins_known_answer_uniform() -> None:
    # all-zero weights, no padding: eps makes the histogram uniform, so deterministic u at bin
    # centres (k + 0.5) / 5 over edges 0..1 returns exactly those positions
    bins = torch.linspace(0, 1, 5).expand(3, 5).contiguous()
    out = samplers.pdf_bins(bins, torch.zeros(3, 4), 4, stratified=False, histogram_padding=0.0)
    torch.testing.assert_close(out, torch.tensor([0.1, 0.3, 0.5, 0.7, 0.9]).expand(3, 5), atol=1e-6, rtol=0)


def test_render_weights_kernel_matches_torch() -> None:
    g = torch.Generator().manual_seed(6)
    d = torch.rand(200, 48, generator=g) * 80
    dl = torch.rand(200, 48, generator=g) * 0.05
    d[0, 5], d[1, :] = 1e10, 0.0  # an opaque sample, an empty ray
    d[2, 7], dl[3, 2] = -3.0, -1.0  # negatives are clamped
    fast = render.render_weights(d, dl)
    ref = render.weights_and_transmittance(d, dl)[0]
    torch.testing.assert_close(fast, ref, rtol=1e-6, atol=1e-7)
    assert float(fast.sum(-1).max()) <= 1 + 1e-6


def test_render_weights_with_gradients_stay_on_torch() -> None:
    d = torch.rand(4, 8, requires_grad=True)
    assert not raykernels.usable(d, torch.rand(4, 8))
    render.render_weights(d, torch.rand(4, 8)).sum().backward()
    assert d.grad is not None
    with torch.no_grad():
        assert raykernels.usable(d, torch.rand(4, 8))
    assert not raykernels.usable(torch.rand(2, 3).half())


@pytest.mark.parametrize("contraction", ["linf", "l2", "none"])
def test_spatial_kernel_matches_torch(contraction, monkeypatch) -> None:
    g = torch.Generator().manual_seed(7)
    p = torch.randn(500, 3, generator=g) * 3
    p[0], p[1], p[2] = torch.tensor([0.0, 0, 0]), torch.tensor([1e30, -2.0, 0.5]), torch.tensor([1.0, 1.0, -1.0])
    p[3] = torch.tensor([float("nan"), 0.0, 0.0])
    aabb = torch.tensor([[-1.0, -2.0, -0.5], [2.0, 1.0, 0.5]]) if contraction == "none" else None
    sp = fields._Spatial(contraction, aabb)
    x, inside = sp(p)
    with kernels.using("reference"):
        xr, ir = sp(p)
    torch.testing.assert_close(x, xr, rtol=1e-6, atol=1e-7, equal_nan=True)
    assert torch.equal(inside, ir) and inside.dtype == torch.bool
    assert not bool(inside[3]) and torch.isnan(x[3]).any()  # NaN stays NaN (x * inside, as torch)


def test_fused_mlp_equals_module() -> None:
    if not fields._FUSED_LINEAR:
        pytest.skip("this torch has no oneDNN linear_pointwise")
    torch.manual_seed(0)
    net = fields.mlp(31, 3, 64, 3)
    x = torch.randn(1000, 31)
    with torch.no_grad():
        torch.testing.assert_close(fields.run_mlp(net, x), net(x), rtol=1e-5, atol=1e-6)
        one = torch.nn.Linear(10, 1)
        torch.testing.assert_close(fields.run_mlp(one, x[:, :10]), one(x[:, :10]), rtol=1e-5, atol=1e-6)
        assert fields.run_mlp(net, x[:0]).shape == (0, 3)
    y = fields.run_mlp(net, x)  # grad enabled: the module path, differentiable
    y.sum().backward()
    assert net[0].weight.grad is not None


def _tiny_model() -> NerfactoModel:
    cfg = preset("cpu-fast")
    cfg.field.grid.log2_hashmap_size = 12
    cfg.field.mlp_bf16 = ()  # float32 kernels vs torch: bf16 rounding would hide (or fake) a mismatch
    torch.manual_seed(0)
    model = NerfactoModel(cfg, num_images=3)
    for p in model.parameters():  # a non-trivial field: densities well above the init
        p.data.uniform_(-0.5, 0.5)
    return model.eval()


def test_full_render_with_kernels_matches_torch_path(monkeypatch) -> None:
    model = _tiny_model()
    g = torch.Generator().manual_seed(8)
    o = torch.rand(300, 3, generator=g) * 0.2
    d = torch.nn.functional.normalize(torch.randn(300, 3, generator=g), dim=-1)
    rays = model.make_rays(o, d)
    fast = render_in_chunks(model, rays, 128)
    with kernels.using("reference"):  # ray kernels, fused Linear and the compiled hash grid all off
        assert not raykernels.usable(rays.origins)
        ref = render_in_chunks(model, rays, 128)
    # sample placement moves by float rounding (pdf_bins above); colours follow to ~1e-5
    torch.testing.assert_close(fast.rgb, ref.rgb, rtol=0, atol=2e-4)
    torch.testing.assert_close(fast.accumulation, ref.accumulation, rtol=0, atol=2e-4)
