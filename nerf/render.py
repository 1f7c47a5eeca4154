"""Volume rendering along rays: densities -> weights -> rgb, depth, accumulation.

Quadrature (NeRF, Max 1995): with optical thickness tau_i = sigma_i * delta_i,

    alpha_i = 1 - exp(-tau_i)                 (computed as -expm1(-tau_i): exact for tiny tau)
    T_i     = exp(-sum_{j<i} tau_j)           (EXCLUSIVE cumulative sum: T_0 = 1)
    w_i     = alpha_i * T_i

Shapes: densities and deltas (n_rays, n_samples); rgb (n_rays, n_samples, 3); weights
(n_rays, n_samples); outputs per ray (n_rays, 3) or (n_rays,). Any leading batch shape works as
long as the sample axis is the last (second to last for rgb).

Numerics (DESIGN section 4): negative densities/deltas are clamped to 0; tau is clamped to
TAU_MAX = 1e4 (exp(-1e4) is exactly 0 in float32 and float64 alike, so nothing visible changes,
but sums of sigma up to 1e10 times deltas up to 1e3 can never overflow to inf and never give
inf * 0 = NaN gradients). Sum of weights = 1 - T_n <= 1 up to rounding (tested to 1e-6).
Hand-written: nerfacc has this for CUDA, but it is a few lines and must run on a bare CPU torch.
"""

from __future__ import annotations

import torch

from cloudstudio.nerf import raykernels

TAU_MAX = 1e4


def _check(densities: torch.Tensor, deltas: torch.Tensor) -> None:
    if densities.shape != deltas.shape:
        raise ValueError(f"densities {tuple(densities.shape)} and deltas {tuple(deltas.shape)} differ")
    if densities.ndim < 1 or densities.shape[-1] < 1:
        raise ValueError("need at least one sample per ray")


def weights_and_transmittance(densities: torch.Tensor, deltas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Weights w and exclusive transmittance T, both (n_rays, n_samples)."""
    _check(densities, deltas)
    tau = torch.clamp(torch.clamp(densities, min=0.0) * torch.clamp(deltas, min=0.0), max=TAU_MAX)
    alpha = -torch.expm1(-tau)
    # shift the inclusive sum rather than subtract tau: cumsum - tau cancels catastrophically
    # after a thick sample (found by Hypothesis: weights summed to 1 + 1e-6)
    inclusive = torch.cumsum(tau, dim=-1)
    exclusive = torch.cat([torch.zeros_like(inclusive[..., :1]), inclusive[..., :-1]], dim=-1)
    transmittance = torch.exp(-exclusive)
    return alpha * transmittance, transmittance


def render_weights(densities: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Rendering weights (n_rays, n_samples) from densities and step lengths.

    Without gradients on CPU float tensors this is one fused pass (nerf/raykernels.py, the same
    arithmetic to float rounding, tested); otherwise ``weights_and_transmittance``."""
    if raykernels.usable(densities, deltas):
        _check(densities, deltas)
        return raykernels.render_weights(densities, deltas, TAU_MAX)
    return weights_and_transmittance(densities, deltas)[0]


def render_accumulation(weights: torch.Tensor) -> torch.Tensor:
    """Opacity of each ray (n_rays,): sum of weights."""
    return weights.sum(dim=-1)


def render_rgb(rgb: torch.Tensor, weights: torch.Tensor, background: str | torch.Tensor = "last_sample") -> torch.Tensor:
    """Composite colours (n_rays, 3) over a background.

    background: "last_sample" (nerfacto: the colour of the farthest sample fills what the
    weights leave), "black", "white", or a tensor broadcastable to (n_rays, 3).
    """
    if rgb.shape[:-1] != weights.shape or rgb.shape[-1] != 3:
        raise ValueError(f"rgb {tuple(rgb.shape)} does not match weights {tuple(weights.shape)} + (3,)")
    comp = torch.sum(weights[..., None] * rgb, dim=-2)
    if isinstance(background, str):
        if background == "last_sample":
            bg = rgb[..., -1, :]
        elif background == "black":
            bg = torch.zeros_like(comp)
        elif background == "white":
            bg = torch.ones_like(comp)
        else:
            raise ValueError(f"unknown background {background!r}")
    else:
        bg = background.to(comp)
    return comp + bg * (1.0 - render_accumulation(weights))[..., None]


def render_expected_depth(weights: torch.Tensor, steps: torch.Tensor, eps: float = 1e-10) -> torch.Tensor:
    """Expected termination distance (n_rays,), clipped to the sampled range.

    steps: (n_rays, n_samples) sample mid-points along the ray. Normalised by the ray's opacity
    (nerfstudio's "expected" DepthRenderer); an empty ray returns a value inside [min, max].
    """
    depth = torch.sum(weights * steps, dim=-1) / (render_accumulation(weights) + eps)
    return torch.clamp(depth, steps.amin(dim=-1), steps.amax(dim=-1))


def render_median_depth(weights: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """Median termination distance (n_rays,): first sample where cumulative weight reaches 0.5."""
    cum = torch.cumsum(weights, dim=-1)
    half = torch.full_like(cum[..., :1], 0.5)
    idx = torch.searchsorted(cum.contiguous(), half, side="left")
    idx = torch.clamp(idx, 0, steps.shape[-1] - 1)
    return torch.gather(steps, -1, idx)[..., 0]
