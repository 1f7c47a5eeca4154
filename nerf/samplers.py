"""Sample placement along rays: spaced initial samplers, PDF resampling, the proposal sampler.

Spacing (nerfstudio's SpacedSampler): bins are drawn in a normalised s in [0, 1] and mapped to
distance by t = g^{-1}(s * g(far) + (1 - s) * g(near)):
  * uniform:   g(t) = t;
  * piecewise (UniformLinDispPiecewiseSampler, nerfacto's initial sampler): g(t) = t/2 for
    t < 1, 1 - 1/(2t) beyond, i.e. linear up to distance 1 and linear in disparity after it,
    so half the samples cover the unit region and half the unbounded rest.
PDF resampling (``pdf_bins``) inverts the CDF of the previous level's weights (padded by
``histogram_padding``, then a tiny eps so an all-zero ray becomes uniform), stratified with one
jitter per ray in training, at bin centres (deterministic) in eval. Bins are detached.
``ProposalNetworkSampler`` chains them: initial -> proposal density fn -> PDF -> ... -> final
samples, returning the weights of every proposal level for the interlevel loss.
Shapes: bins (n_rays, n_samples + 1), weights (n_rays, n_samples).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch

from cloudstudio.nerf import raykernels
from cloudstudio.nerf.rays import RayBundle, RaySamples
from cloudstudio.nerf.render import render_weights


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def _piecewise(t: torch.Tensor) -> torch.Tensor:
    return torch.where(t < 1, t / 2, 1 - 1 / (2 * torch.clamp(t, min=1.0)))


def _piecewise_inv(s: torch.Tensor) -> torch.Tensor:
    return torch.where(s < 0.5, 2 * s, 1 / torch.clamp(2 - 2 * s, min=1e-30))


SPACINGS = {"uniform": (_identity, _identity), "piecewise": (_piecewise, _piecewise_inv)}


def spaced_bins(n_rays: int, num_samples: int, stratified: bool, single_jitter: bool = True,
                device=None, generator: torch.Generator | None = None) -> torch.Tensor:
    """Normalised bin edges (n_rays, num_samples + 1) in [0, 1], sorted; jittered if stratified."""
    bins = torch.linspace(0.0, 1.0, num_samples + 1, device=device).expand(n_rays, -1)
    if not stratified:
        return bins.contiguous()
    shape = (n_rays, 1) if single_jitter else (n_rays, num_samples + 1)
    u = torch.rand(shape, device=device, generator=generator)
    centers = 0.5 * (bins[:, 1:] + bins[:, :-1])
    upper = torch.cat([centers, bins[:, -1:]], -1)
    lower = torch.cat([bins[:, :1], centers], -1)
    return lower + (upper - lower) * u


def samples_from_spacing(rays: RayBundle, bins: torch.Tensor, spacing: str) -> RaySamples:
    """Turn normalised bins (n_rays, n+1) into RaySamples with the given spacing function."""
    fn, inv = SPACINGS[spacing]
    s_near, s_far = fn(rays.nears)[:, None], fn(rays.fars)[:, None]

    def to_euclidean(s: torch.Tensor) -> torch.Tensor:
        return inv(s * s_far + (1 - s) * s_near)

    t = to_euclidean(bins)
    return RaySamples(rays, t[:, :-1], t[:, 1:], bins[:, :-1], bins[:, 1:], to_euclidean)


def initial_samples(rays: RayBundle, num_samples: int, spacing: str, stratified: bool,
                    single_jitter: bool = True, generator: torch.Generator | None = None) -> RaySamples:
    bins = spaced_bins(len(rays), num_samples, stratified, single_jitter, rays.origins.device, generator)
    return samples_from_spacing(rays, bins, spacing)


def pdf_bins(bins: torch.Tensor, weights: torch.Tensor, num_samples: int, stratified: bool,
             single_jitter: bool = True, histogram_padding: float = 0.01, eps: float = 1e-5,
             generator: torch.Generator | None = None) -> torch.Tensor:
    """Resample (n_rays, num_samples + 1) sorted bin edges from the histogram (bins, weights)."""
    if bins.shape[:-1] != weights.shape[:-1] or bins.shape[-1] != weights.shape[-1] + 1:
        raise ValueError(f"bins {tuple(bins.shape)} must be weights {tuple(weights.shape)} + 1 edge")
    n_bins = num_samples + 1
    lead = weights.shape[:-1]
    u = torch.linspace(0.0, 1.0 - 1.0 / n_bins, n_bins, device=bins.device, dtype=bins.dtype).expand(*lead, n_bins)
    if stratified:
        shape = (*lead, 1) if single_jitter else (*lead, n_bins)
        u = u + torch.rand(shape, device=bins.device, generator=generator).to(bins.dtype) / n_bins
    else:
        u = u + 0.5 / n_bins
    u = u.contiguous()
    bins, weights = bins.detach(), weights.detach()
    if bins.ndim == 2 and raykernels.usable(bins, weights, u):
        return raykernels.invert_cdf(bins, weights, u, histogram_padding, eps)
    return invert_cdf_torch(bins, weights, u, histogram_padding, eps)


def invert_cdf_torch(bins: torch.Tensor, weights: torch.Tensor, u: torch.Tensor, histogram_padding: float,
                     eps: float) -> torch.Tensor:
    """The torch reference of pdf_bins' resampling at u (..., B): sorted bins (..., B)."""
    w = torch.clamp(weights, min=0.0) + histogram_padding
    total = w.sum(-1, keepdim=True)
    pad = torch.relu(eps - total)  # an all-zero, unpadded ray becomes uniform
    w = w + pad / w.shape[-1]
    pdf = w / (total + pad)
    cdf = torch.clamp(torch.cumsum(pdf, -1), max=1.0)
    cdf = torch.cat([torch.zeros_like(cdf[..., :1]), cdf], -1)
    inds = torch.searchsorted(cdf.contiguous(), u, side="right")
    below = torch.clamp(inds - 1, 0, bins.shape[-1] - 1)
    above = torch.clamp(inds, 0, bins.shape[-1] - 1)
    cdf0, cdf1 = torch.gather(cdf, -1, below), torch.gather(cdf, -1, above)
    b0, b1 = torch.gather(bins, -1, below), torch.gather(bins, -1, above)
    t = torch.clip(torch.nan_to_num((u - cdf0) / (cdf1 - cdf0), 0.0), 0.0, 1.0)
    out = b0 + t * (b1 - b0)
    return torch.sort(out, dim=-1).values.detach()  # sort guards rounding at equal cdf values


def pdf_samples(prev: RaySamples, weights: torch.Tensor, num_samples: int, stratified: bool,
                single_jitter: bool = True, histogram_padding: float = 0.01,
                generator: torch.Generator | None = None) -> RaySamples:
    bins = pdf_bins(prev.spacing_bins, weights, num_samples, stratified, single_jitter, histogram_padding,
                    generator=generator)
    t = prev.spacing_to_euclidean(bins)
    return RaySamples(prev.rays, t[:, :-1], t[:, 1:], bins[:, :-1], bins[:, 1:], prev.spacing_to_euclidean)


DensityFn = Callable[[torch.Tensor], torch.Tensor]  # positions (n_rays, n, 3) -> densities (n_rays, n)


class ProposalNetworkSampler:
    """Initial sampler -> proposal density fns with PDF resampling -> final samples.

    ``anneal`` (set by ``set_anneal``) raises proposal weights to that power before resampling;
    proposal densities are evaluated with gradients only every ``update_every(step)`` steps
    (nerfstudio's update schedule), always for the first 10 steps. ``step_cb(step)`` must be
    called after each training step. ``training`` selects stratified vs deterministic samples.
    """

    def __init__(self, num_proposal_samples: Sequence[int], num_nerf_samples: int, initial_sampler: str = "piecewise",
                 single_jitter: bool = True, histogram_padding: float = 0.01, update_every: int = 5,
                 warmup: int = 5000) -> None:
        if len(num_proposal_samples) < 1:
            raise ValueError("need at least one proposal level")
        if initial_sampler not in SPACINGS:
            raise ValueError(f"initial sampler must be one of {sorted(SPACINGS)}, got {initial_sampler!r}")
        self.num_proposal_samples = tuple(num_proposal_samples)
        self.num_nerf_samples = num_nerf_samples
        self.initial_sampler = initial_sampler
        self.single_jitter = single_jitter
        self.histogram_padding = histogram_padding
        self.update_every, self.warmup = update_every, warmup
        self.training = True
        self.anneal = 1.0
        self._step = 0
        self._steps_since_update = 0

    def set_anneal(self, anneal: float) -> None:
        self.anneal = float(anneal)

    def update_schedule(self, step: int) -> float:
        return float(np.clip(np.interp(step, [0, self.warmup], [0, self.update_every]), 1, self.update_every))

    def step_cb(self, step: int) -> None:
        self._step = step
        self._steps_since_update += 1

    def __call__(self, rays: RayBundle, density_fns: Sequence[DensityFn],
                 generator: torch.Generator | None = None, num_samples: tuple[tuple[int, ...], int] | None = None
                 ) -> tuple[RaySamples, list[torch.Tensor], list[RaySamples]]:
        """Returns (final samples, weights per proposal level, samples per proposal level).
        ``num_samples`` (proposal counts, final count) overrides the configured counts for this
        call only (the preview render quality)."""
        props, final = num_samples if num_samples is not None else (self.num_proposal_samples, self.num_nerf_samples)
        n_prop = len(self.num_proposal_samples)
        if len(props) != n_prop:
            raise ValueError(f"{len(props)} proposal sample counts for {n_prop} proposal levels")
        if len(density_fns) != n_prop:
            raise ValueError(f"{len(density_fns)} density functions for {n_prop} proposal levels")
        strat = self.training
        updated = self._steps_since_update > self.update_schedule(self._step) or self._step < 10
        weights_list: list[torch.Tensor] = []
        samples_list: list[RaySamples] = []
        samples = initial_samples(rays, props[0], self.initial_sampler, strat, self.single_jitter, generator)
        for level in range(n_prop + 1):
            if level > 0:
                n = props[level] if level < n_prop else final
                annealed = weights_list[-1] if self.anneal == 1.0 else torch.pow(weights_list[-1], self.anneal)
                samples = pdf_samples(samples, annealed, n, strat, self.single_jitter, self.histogram_padding,
                                      generator)
            if level < n_prop:
                with torch.set_grad_enabled(updated and torch.is_grad_enabled()):
                    density = density_fns[level](samples.positions())
                weights_list.append(render_weights(density, samples.deltas))
                samples_list.append(samples)
        if updated and self.training:
            self._steps_since_update = 0
        return samples, weights_list, samples_list
