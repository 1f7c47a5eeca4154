"""nerfacto's losses: RGB MSE, the proposal (interlevel) loss and the distortion loss.

Both regularisers are mip-NeRF 360's, as nerfstudio 1.1.5 implements them in
``model_components/losses.py`` (``outer``, ``lossfun_outer``, ``interlevel_loss``,
``lossfun_distortion``, ``distortion_loss``), working on interval edges in the sampler's
normalised spacing s (``RaySamples.spacing_bins``), not in metric distance:

* interlevel: for each proposal histogram (t_env, w_env), the final weights w (detached) must be
  bounded by the envelope w_outer = sum of w_env over the proposal intervals overlapping each
  final interval; loss = mean(max(w - w_outer, 0)^2 / (w + 1e-7)), summed over proposals. Only
  the proposal networks get its gradient.
* distortion: sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (t_{i+1} - t_i), m the mid-points;
  mean over rays.
* depth (depth-nerfacto, DS-NeRF eq. 7 as nerfstudio's ``ds_nerf_depth_loss``): for rays with a
  target depth D > 0, -sum_i log(w_i + 1e-7) exp(-(t_i - D)^2 / (2 sigma)) delta_i (sic: 2 sigma,
  not 2 sigma^2, as nerfstudio), times the mask, mean over all rays of the batch; t_i the
  Euclidean sample mid-points, delta_i their lengths.
Shapes: bins (n_rays, n + 1), weights (n_rays, n).
"""

from __future__ import annotations

from typing import Sequence

import torch

EPS = 1.0e-7


def rgb_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over rays and channels (nerfstudio's MSELoss)."""
    if pred.shape != target.shape:
        raise ValueError(f"pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    return torch.mean((pred - target) ** 2)


def outer(t0_starts: torch.Tensor, t0_ends: torch.Tensor, t1_starts: torch.Tensor, t1_ends: torch.Tensor,
          y1: torch.Tensor) -> torch.Tensor:
    """Sum of y1 over the intervals of (t1) overlapping each interval of (t0): (..., n0)."""
    cy1 = torch.cat([torch.zeros_like(y1[..., :1]), torch.cumsum(y1, dim=-1)], dim=-1)
    idx_lo = torch.searchsorted(t1_starts.contiguous(), t0_starts.contiguous(), side="right") - 1
    idx_lo = torch.clamp(idx_lo, min=0, max=y1.shape[-1] - 1)
    idx_hi = torch.searchsorted(t1_ends.contiguous(), t0_ends.contiguous(), side="right")
    idx_hi = torch.clamp(idx_hi, min=0, max=y1.shape[-1] - 1)
    cy1_lo = torch.take_along_dim(cy1[..., :-1], idx_lo, dim=-1)
    cy1_hi = torch.take_along_dim(cy1[..., 1:], idx_hi, dim=-1)
    return cy1_hi - cy1_lo


def lossfun_outer(t: torch.Tensor, w: torch.Tensor, t_env: torch.Tensor, w_env: torch.Tensor) -> torch.Tensor:
    """Per-interval excess of (t, w) over the envelope (t_env, w_env): (..., n)."""
    w_outer = outer(t[..., :-1], t[..., 1:], t_env[..., :-1], t_env[..., 1:], w_env)
    return torch.clip(w - w_outer, min=0) ** 2 / (w + EPS)


def interlevel_loss(weights_list: Sequence[torch.Tensor], bins_list: Sequence[torch.Tensor]) -> torch.Tensor:
    """Proposal loss; the LAST entries are the final (NeRF) level, the others proposals."""
    if len(weights_list) != len(bins_list) or len(weights_list) < 2:
        raise ValueError("need matching weights/bins lists with at least one proposal and the final level")
    c = bins_list[-1].detach()
    w = weights_list[-1].detach()
    loss = torch.zeros((), dtype=w.dtype, device=w.device)
    for bins, weights in zip(bins_list[:-1], weights_list[:-1]):
        loss = loss + torch.mean(lossfun_outer(c, w, bins, weights))
    return loss


def lossfun_distortion(t: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """Distortion of each ray (...,): inter-interval term + intra-interval term."""
    ut = (t[..., 1:] + t[..., :-1]) / 2
    dut = torch.abs(ut[..., :, None] - ut[..., None, :])
    loss_inter = torch.sum(w * torch.sum(w[..., None, :] * dut, dim=-1), dim=-1)
    loss_intra = torch.sum(w**2 * (t[..., 1:] - t[..., :-1]), dim=-1) / 3
    return loss_inter + loss_intra


def distortion_loss(weights: torch.Tensor, bins: torch.Tensor) -> torch.Tensor:
    """Mean distortion of the final level (nerfstudio passes weights_list[-1], ray_samples_list[-1])."""
    return torch.mean(lossfun_distortion(bins, weights))


def ds_nerf_depth_loss(weights: torch.Tensor, target_depth: torch.Tensor, steps: torch.Tensor,
                       deltas: torch.Tensor, sigma: float) -> torch.Tensor:
    """DS-NeRF depth loss (see module docstring): weights, steps, deltas (n_rays, n); target (n_rays,),
    0 where a ray has no depth target."""
    mask = (target_depth > 0).to(weights.dtype)
    kernel = torch.exp(-((steps - target_depth[:, None]) ** 2) / (2 * sigma))
    per_ray = torch.sum(-torch.log(weights + EPS) * kernel * deltas, dim=-1)
    return torch.mean(per_ray * mask)
