"""Initial, PDF and proposal samplers: placement, ordering, bounds, degenerate weights."""

from __future__ import annotations

import pytest
import torch

from cloudstudio.nerf.rays import RayBundle
from cloudstudio.nerf.render import render_weights
from cloudstudio.nerf.samplers import ProposalNetworkSampler, initial_samples, pdf_bins, spaced_bins


def _rays(n: int = 5, near: float = 0.05, far: float = 1000.0) -> RayBundle:
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    return RayBundle(torch.zeros(n, 3), d, torch.full((n,), near), torch.full((n,), far), torch.zeros(n, dtype=torch.long))


def test_uniform_bins_eval_are_linspace_and_stratified_stay_sorted() -> None:
    torch.testing.assert_close(spaced_bins(2, 4, stratified=False)[0], torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]))
    b = spaced_bins(100, 16, stratified=True, single_jitter=False, generator=torch.Generator().manual_seed(1))
    assert (b[:, 1:] >= b[:, :-1]).all() and b.min() >= 0 and b.max() <= 1


def test_piecewise_sampler_half_the_samples_within_distance_one() -> None:
    rays = _rays(3, near=0.0, far=1000.0)
    s = initial_samples(rays, 64, "piecewise", stratified=False)
    # g(0) = 0, g(1000) = 1 - 1/2000; edge k has s = k/64 * 0.9995: k = 32 -> 0.49975 -> t = 0.9995,
    # k = 33 -> 0.5154 -> t = 1 / (2 - 2 * 0.5154) = 1.032
    edges = torch.cat([s.starts, s.ends[:, -1:]], -1)
    assert (edges[:, :33] <= 1.0 + 1e-6).all() and (edges[:, 33:] > 1.0).all()
    torch.testing.assert_close(edges[:, 0], torch.zeros(3))
    # 1 / (2 - 2 s) near s = 1 loses float32 digits (as in nerfstudio): 5e-5 relative
    torch.testing.assert_close(edges[:, -1], torch.full((3,), 1000.0), rtol=1e-4, atol=0)
    # linear part is evenly spaced: t = 2 s (2 * 1000/1999 * k / 64 for the k-th edge)
    torch.testing.assert_close(edges[0, 1] - edges[0, 0], edges[0, 2] - edges[0, 1])


def test_uniform_sampler_edges_within_near_far() -> None:
    s = initial_samples(_rays(4, 2.0, 6.0), 8, "uniform", stratified=True, generator=torch.Generator().manual_seed(2))
    assert s.starts.min() >= 2.0 - 1e-6 and s.ends.max() <= 6.0 + 1e-6
    assert (s.deltas >= 0).all()


def test_pdf_of_delta_weight_concentrates_samples() -> None:
    bins = torch.linspace(0, 1, 11).expand(3, -1)
    w = torch.zeros(3, 10)
    w[:, 6] = 1.0  # all mass in [0.6, 0.7]
    new = pdf_bins(bins, w, 64, stratified=False, histogram_padding=0.0)
    mids = 0.5 * (new[:, 1:] + new[:, :-1])
    inside = ((mids >= 0.6) & (mids <= 0.7)).float().mean()
    assert inside > 0.95
    # with nerfacto's padding 0.01 per bin, mass 1 vs 0.1 padding: ~1.01/1.1 = 92 % in the peak bin
    new = pdf_bins(bins, w, 64, stratified=False, histogram_padding=0.01)
    mids = 0.5 * (new[:, 1:] + new[:, :-1])
    assert 0.85 < ((mids >= 0.6) & (mids <= 0.7)).float().mean() < 0.97


def test_pdf_zero_weights_fall_back_to_uniform() -> None:
    bins = torch.linspace(0, 1, 9).expand(2, -1)
    new = pdf_bins(bins, torch.zeros(2, 8), 4, stratified=False, histogram_padding=0.0)
    # uniform CDF, u at bin centres of 5 edges: (k + 0.5) / 5
    torch.testing.assert_close(new, torch.tensor([0.1, 0.3, 0.5, 0.7, 0.9]).expand(2, -1))


def test_pdf_bins_sorted_within_range_and_deterministic_in_eval() -> None:
    g = torch.Generator().manual_seed(3)
    bins = torch.sort(torch.rand(6, 33, generator=g), -1).values
    w = torch.rand(6, 32, generator=g) ** 4
    a = pdf_bins(bins, w, 48, stratified=True, generator=g)
    assert (a[:, 1:] >= a[:, :-1]).all()
    assert (a >= bins[:, :1]).all() and (a <= bins[:, -1:]).all()
    torch.testing.assert_close(pdf_bins(bins, w, 48, stratified=False), pdf_bins(bins, w, 48, stratified=False))
    with pytest.raises(ValueError):
        pdf_bins(bins, w[:, :-1], 8, stratified=False)


def test_proposal_sampler_finds_a_wall() -> None:
    # A slab of high density at distance 3..3.2: after two proposal levels the final samples
    # must crowd there, and every weights list entry matches its samples.
    rays = _rays(8, 0.05, 1000.0)

    def wall(pos: torch.Tensor) -> torch.Tensor:
        r = pos.norm(dim=-1)
        return torch.where((r > 3.0) & (r < 3.2), torch.tensor(50.0), torch.tensor(0.0))

    sampler = ProposalNetworkSampler((256, 96), 48, "piecewise")
    sampler.training = False
    samples, wl, sl = sampler(rays, [wall, wall])
    assert [w.shape for w in wl] == [(8, 256), (8, 96)] and samples.starts.shape == (8, 48)
    for w, s in zip(wl, sl):
        torch.testing.assert_close(w, render_weights(wall(s.positions()), s.deltas))
    mids = samples.midpoints
    frac = ((mids > 2.9) & (mids < 3.3)).float().mean()
    assert frac > 0.5
    assert (samples.starts[:, 1:] >= samples.starts[:, :-1]).all()
    assert samples.starts.min() >= 0.05 - 1e-5 and samples.ends.max() <= 1000.0 * (1 + 1e-5)


def test_proposal_update_schedule_matches_nerfstudio() -> None:
    s = ProposalNetworkSampler((8,), 4, update_every=5, warmup=5000)
    # clip(interp(step, [0, 5000], [0, 5]), 1, 5)
    assert [s.update_schedule(k) for k in (0, 1000, 2500, 5000, 9000)] == [1.0, 1.0, 2.5, 5.0, 5.0]
