"""NerfactoModel: field + proposal sampler + renderer + losses for a RayBundle (no trainer here).

One forward pass (nerfstudio's NerfactoModel.get_outputs): in training the rays are corrected
by the per-camera pose refinement; the ProposalNetworkSampler places samples with the proposal
density fields; the field gives density and colour; weights are rendered into rgb (n_rays, 3),
accumulation (n_rays,), median depth (nerfacto's "depth") and expected depth (n_rays,).
``losses`` returns the terms nerfacto optimises: rgb MSE, interlevel_loss_mult * interlevel,
distortion_loss_mult * distortion (training only), and the camera regulariser.
Training callbacks (nerfstudio's, without a callback framework): call ``before_step(step)``
(sets the proposal weight annealing, mip-NeRF 360 eq. 18) and ``after_step(step)`` (proposal
update schedule) around each optimisation step. ``param_groups`` names the groups the
optimiser config uses ("fields", "proposal_networks", "camera_opt").
Depths are distances along unit ray directions in model units.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from cloudstudio.nerf.config import NerfactoConfig
from cloudstudio.nerf.fields import NerfactoField, ProposalDensityField
from cloudstudio.nerf.losses import distortion_loss, interlevel_loss, rgb_loss
from cloudstudio.nerf.rays import RayBundle
from cloudstudio.nerf.render import (render_accumulation, render_expected_depth, render_median_depth, render_rgb,
                                     render_weights)
from cloudstudio.nerf.samplers import ProposalNetworkSampler
from cloudstudio.nerf.so3 import PoseRefinement


@dataclass
class RenderOutputs:
    """Per-ray results; weights/bins lists (proposals..., final) are kept for the losses."""

    rgb: torch.Tensor
    accumulation: torch.Tensor
    depth: torch.Tensor
    expected_depth: torch.Tensor
    weights_list: list[torch.Tensor] = field(default_factory=list)
    bins_list: list[torch.Tensor] = field(default_factory=list)


@dataclass
class LossTerms:
    rgb: torch.Tensor
    interlevel: torch.Tensor
    distortion: torch.Tensor
    camera: torch.Tensor

    @property
    def total(self) -> torch.Tensor:
        return self.rgb + self.interlevel + self.distortion + self.camera


def anneal_value(step: int, slope: float, max_iters: int) -> float:
    """nerfstudio's proposal weight anneal: bias(clip(step / N, 0, 1), slope), bias(x, b) = bx / ((b-1)x + 1)."""
    x = float(np.clip(step / max_iters, 0.0, 1.0))
    return slope * x / ((slope - 1) * x + 1)


class NerfactoModel(nn.Module):
    def __init__(self, cfg: NerfactoConfig, num_images: int, aabb: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        s = cfg.sampler
        if cfg.background_color == "random":  # needs images with alpha; none of our inputs have it yet
            raise ValueError("background_color 'random' is not implemented; use last_sample, black or white")
        if len(s.num_proposal_samples_per_ray) != s.num_proposal_iterations:
            raise ValueError("num_proposal_samples_per_ray needs one entry per proposal iteration")
        self.field = NerfactoField(cfg.field, num_images, cfg.scene_contraction, aabb)
        n_nets = 1 if s.use_same_proposal_network else s.num_proposal_iterations
        self.proposal_networks = nn.ModuleList(
            ProposalDensityField(cfg.proposal_nets[min(i, len(cfg.proposal_nets) - 1)], cfg.field.average_init_density,
                                 cfg.scene_contraction, aabb) for i in range(n_nets))
        self.sampler = ProposalNetworkSampler(s.num_proposal_samples_per_ray, s.num_nerf_samples_per_ray,
                                              s.initial_sampler, s.use_single_jitter, s.histogram_padding,
                                              s.proposal_update_every, s.proposal_warmup)
        self.camera_opt = PoseRefinement(num_images, cfg.camera_opt.mode, cfg.camera_opt.trans_l2_penalty,
                                         cfg.camera_opt.rot_l2_penalty)

    def train(self, mode: bool = True) -> "NerfactoModel":
        super().train(mode)
        self.sampler.training = mode
        return self

    def get_extra_state(self) -> dict:
        """The sampler's schedule counters (not parameters), kept in the state dict so a resumed
        run places its samples exactly as an uninterrupted one (plain ints/floats: weights_only)."""
        s = self.sampler
        return {"sampler_step": int(s._step), "steps_since_update": int(s._steps_since_update),
                "anneal": float(s.anneal)}

    def set_extra_state(self, state: dict) -> None:
        s = self.sampler
        s._step, s._steps_since_update = int(state["sampler_step"]), int(state["steps_since_update"])
        s.anneal = float(state["anneal"])

    def density_fns(self) -> list:
        nets = self.proposal_networks
        return [nets[min(i, len(nets) - 1)] for i in range(self.cfg.sampler.num_proposal_iterations)]

    def param_groups(self) -> dict[str, list[nn.Parameter]]:
        groups = {"fields": list(self.field.parameters()), "proposal_networks": list(self.proposal_networks.parameters())}
        if self.camera_opt.mode != "off":
            groups["camera_opt"] = [self.camera_opt.pose_adjustment]
        return groups

    def before_step(self, step: int) -> None:
        s = self.cfg.sampler
        if s.use_proposal_weight_anneal:
            self.sampler.set_anneal(anneal_value(step, s.proposal_weights_anneal_slope,
                                                 s.proposal_weights_anneal_max_num_iters))

    def after_step(self, step: int) -> None:
        self.sampler.step_cb(step)

    def make_rays(self, origins: torch.Tensor, directions: torch.Tensor,
                  camera_indices: torch.Tensor | None = None) -> RayBundle:
        """A RayBundle with the config's near/far planes (nerfstudio's NearFarCollider)."""
        n = origins.shape[0]
        return RayBundle(origins, directions, torch.full((n,), self.cfg.near_plane, device=origins.device),
                         torch.full((n,), self.cfg.far_plane, device=origins.device), camera_indices)

    def forward(self, rays: RayBundle, generator: torch.Generator | None = None) -> RenderOutputs:
        if self.training and rays.camera_indices is not None and self.camera_opt.mode != "off":
            o, d = self.camera_opt.apply_to_rays(rays.origins, rays.directions, rays.camera_indices)
            rays = RayBundle(o, d, rays.nears, rays.fars, rays.camera_indices)
        samples, weights_list, samples_list = self.sampler(rays, self.density_fns(), generator)
        cams = None if rays.camera_indices is None else rays.camera_indices[:, None]
        sigma, rgb = self.field(samples.positions(), samples.directions(), cams)
        weights = render_weights(sigma, samples.deltas)
        out = RenderOutputs(
            rgb=render_rgb(rgb, weights, self.cfg.background_color),
            accumulation=render_accumulation(weights),
            depth=render_median_depth(weights, samples.midpoints),
            expected_depth=render_expected_depth(weights, samples.midpoints))
        if self.training:
            out.weights_list = weights_list + [weights]
            out.bins_list = [s.spacing_bins for s in samples_list] + [samples.spacing_bins]
        return out

    def losses(self, out: RenderOutputs, target_rgb: torch.Tensor) -> LossTerms:
        zero = torch.zeros((), device=target_rgb.device)
        l_rgb = rgb_loss(out.rgb, target_rgb)
        if not out.weights_list:  # eval: only the photometric term exists
            return LossTerms(l_rgb, zero, zero, zero)
        lc = self.cfg.losses
        inter = lc.interlevel_loss_mult * interlevel_loss(out.weights_list, out.bins_list)
        dist = lc.distortion_loss_mult * distortion_loss(out.weights_list[-1], out.bins_list[-1])
        cam = self.camera_opt.regularizer() if self.camera_opt.mode != "off" else zero
        return LossTerms(l_rgb, inter, dist, cam)


@torch.no_grad()
def render_in_chunks(model: NerfactoModel, rays: RayBundle, chunk: int | None = None) -> RenderOutputs:
    """Eval-mode render of any number of rays, ``chunk`` rays at a time (default: the config's
    eval_num_rays_per_chunk) so memory stays bounded; identical to one big call (tested).
    The caller's train/eval mode is restored afterwards."""
    chunk = chunk or model.cfg.eval_num_rays_per_chunk
    was_training = model.training
    model.eval()
    try:
        parts = [model(rays[i:i + chunk]) for i in range(0, len(rays), chunk)]
    finally:
        model.train(was_training)
    return RenderOutputs(rgb=torch.cat([p.rgb for p in parts]), accumulation=torch.cat([p.accumulation for p in parts]),
                         depth=torch.cat([p.depth for p in parts]),
                         expected_depth=torch.cat([p.expected_depth for p in parts]))
