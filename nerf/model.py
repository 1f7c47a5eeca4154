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
Bounded scenes (scene_contraction "none", from the scene fit's AABB): ``make_rays`` clips every
ray to the box (``ray_box_interval``) instead of the near/far planes. With ``cfg.occupancy.enabled``
an OccupancyGrid (nerf/occupancy.py), updated in ``after_step``, makes the proposal and field
evaluations skip samples in empty cells (density and colour exactly 0 there) once it has been
updated, in training and rendering alike. ``losses(out, rgb, depth)`` adds depth-nerfacto's DS-NeRF
term when ``cfg.losses.depth_loss_mult`` > 0 and depth targets are given.
Depths are distances along unit ray directions in model units.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from cloudstudio.nerf.config import NerfactoConfig
from cloudstudio.nerf.fields import NerfactoField, ProposalDensityField
from cloudstudio.nerf.losses import distortion_loss, ds_nerf_depth_loss, interlevel_loss, rgb_loss
from cloudstudio.nerf.occupancy import OccupancyGrid, masked_eval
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
    samples_list: list = field(default_factory=list)  # RaySamples per level (depth loss)


@dataclass
class LossTerms:
    rgb: torch.Tensor
    interlevel: torch.Tensor
    distortion: torch.Tensor
    camera: torch.Tensor
    depth: torch.Tensor | None = None  # depth-nerfacto only

    @property
    def total(self) -> torch.Tensor:
        total = self.rgb + self.interlevel + self.distortion + self.camera
        return total if self.depth is None else total + self.depth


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
        self.occupancy = OccupancyGrid(cfg.occupancy) if cfg.occupancy.enabled else None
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
        fns = [nets[min(i, len(nets) - 1)] for i in range(self.cfg.sampler.num_proposal_iterations)]
        if not self._skipping():
            return fns
        return [self._skip_empty(fn) for fn in fns]

    def _skipping(self) -> bool:
        return self.occupancy is not None and int(self.occupancy.updates) > 0

    def _keep(self, flat_positions: torch.Tensor) -> torch.Tensor:
        x, inside = self.field.spatial(flat_positions)
        return self.occupancy.occupied(x) & inside

    def _skip_empty(self, fn):
        """fn evaluated only at occupied positions; density 0 elsewhere."""
        def masked(positions: torch.Tensor) -> torch.Tensor:
            flat = positions.reshape(-1, 3)
            return masked_eval(self._keep(flat), fn, flat).reshape(positions.shape[:-1])
        return masked

    def _field(self, positions: torch.Tensor, directions: torch.Tensor, cams: torch.Tensor | None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """(density (n_rays, n), rgb (n_rays, n, 3)), skipping empty cells when the grid is on."""
        if not self._skipping():
            return self.field(positions, directions, cams)
        lead = positions.shape[:-1]
        flat, dirs = positions.reshape(-1, 3), directions.reshape(-1, 3)
        if cams is None:
            sigma, rgb = masked_eval(self._keep(flat), self.field, flat, dirs)
        else:
            sigma, rgb = masked_eval(self._keep(flat), self.field, flat, dirs, cams.expand(lead).reshape(-1))
        return sigma.reshape(lead), rgb.reshape(*lead, 3)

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
        if self.occupancy is not None and self.occupancy.due(step):
            self.occupancy.update(self.field.density_unit, step)

    def make_rays(self, origins: torch.Tensor, directions: torch.Tensor,
                  camera_indices: torch.Tensor | None = None) -> RayBundle:
        """A RayBundle with the config's near/far planes (nerfstudio's NearFarCollider)."""
        n = origins.shape[0]
        if self.cfg.scene_contraction == "none":  # bounded: sample only inside the field's box
            near, far = ray_box_interval(origins, directions, self.field.spatial.aabb, self.cfg.near_plane)
            return RayBundle(origins, directions, near, far, camera_indices)
        return RayBundle(origins, directions, torch.full((n,), self.cfg.near_plane, device=origins.device),
                         torch.full((n,), self.cfg.far_plane, device=origins.device), camera_indices)

    def sample_counts(self, quality: str = "full") -> tuple[tuple[int, ...], int]:
        """(proposal samples per level, final samples) per ray for render quality "full" (the
        config's) or "preview" (each times ``sampler.preview_sample_fraction``, at least 4)."""
        s = self.cfg.sampler
        if quality == "full":
            return tuple(s.num_proposal_samples_per_ray), s.num_nerf_samples_per_ray
        if quality != "preview":
            raise ValueError(f"render quality must be 'full' or 'preview', got {quality!r}")
        f = s.preview_sample_fraction
        scale = lambda n: max(4, round(n * f))  # noqa: E731
        return tuple(scale(n) for n in s.num_proposal_samples_per_ray), scale(s.num_nerf_samples_per_ray)

    def forward(self, rays: RayBundle, generator: torch.Generator | None = None,
                num_samples: tuple[tuple[int, ...], int] | None = None) -> RenderOutputs:
        """Render ``rays``; ``num_samples`` (from ``sample_counts``) overrides the sample counts."""
        if self.training and rays.camera_indices is not None and self.camera_opt.mode != "off":
            o, d = self.camera_opt.apply_to_rays(rays.origins, rays.directions, rays.camera_indices)
            rays = RayBundle(o, d, rays.nears, rays.fars, rays.camera_indices)
        samples, weights_list, samples_list = self.sampler(rays, self.density_fns(), generator, num_samples)
        cams = None if rays.camera_indices is None else rays.camera_indices[:, None]
        sigma, rgb = self._field(samples.positions(), samples.directions(), cams)
        weights = render_weights(sigma, samples.deltas)
        out = RenderOutputs(
            rgb=render_rgb(rgb, weights, self.cfg.background_color),
            accumulation=render_accumulation(weights),
            depth=render_median_depth(weights, samples.midpoints),
            expected_depth=render_expected_depth(weights, samples.midpoints))
        if self.training:
            out.weights_list = weights_list + [weights]
            out.bins_list = [s.spacing_bins for s in samples_list] + [samples.spacing_bins]
            out.samples_list = samples_list + [samples]
        return out

    def losses(self, out: RenderOutputs, target_rgb: torch.Tensor, target_depth: torch.Tensor | None = None
               ) -> LossTerms:
        """Loss terms; ``target_depth`` (n_rays,) model units, 0 = none, adds depth-nerfacto's term
        (the mean over levels of the DS-NeRF loss, times depth_loss_mult) when that is > 0."""
        terms = self._nerfacto_losses(out, target_rgb)
        mult = self.cfg.losses.depth_loss_mult
        if target_depth is not None and mult > 0 and out.samples_list:
            levels = [ds_nerf_depth_loss(w, target_depth, s.midpoints, s.deltas, self.cfg.losses.depth_sigma)
                      for w, s in zip(out.weights_list, out.samples_list)]
            terms.depth = mult * torch.stack(levels).mean()
        return terms

    def _nerfacto_losses(self, out: RenderOutputs, target_rgb: torch.Tensor) -> LossTerms:
        zero = torch.zeros((), device=target_rgb.device)
        l_rgb = rgb_loss(out.rgb, target_rgb)
        if not out.weights_list:  # eval: only the photometric term exists
            return LossTerms(l_rgb, zero, zero, zero)
        lc = self.cfg.losses
        inter = lc.interlevel_loss_mult * interlevel_loss(out.weights_list, out.bins_list)
        dist = lc.distortion_loss_mult * distortion_loss(out.weights_list[-1], out.bins_list[-1])
        cam = self.camera_opt.regularizer() if self.camera_opt.mode != "off" else zero
        return LossTerms(l_rgb, inter, dist, cam)


def ray_box_interval(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor, near_plane: float
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """(near, far) (n,) of rays (n, 3) through the box aabb (2, 3) (slab method), near >= near_plane;
    a ray that misses the box gets a short interval at near_plane (its samples fall outside the
    box, where the field's density is 0). A zero direction component is nudged to 1e-9 so no
    0 * inf = NaN appears."""
    d = torch.where(directions.abs() < 1e-9, torch.full_like(directions, 1e-9), directions)
    inv = 1.0 / d
    t0, t1 = (aabb[0] - origins) * inv, (aabb[1] - origins) * inv
    tmin = torch.minimum(t0, t1).amax(dim=-1)
    tmax = torch.maximum(t0, t1).amin(dim=-1)
    near = torch.clamp(tmin, min=near_plane)
    far = torch.maximum(tmax, near + 1e-3)
    return near, far


@torch.no_grad()
def render_in_chunks(model: NerfactoModel, rays: RayBundle, chunk: int | None = None,
                     quality: str = "full") -> RenderOutputs:
    """Eval-mode render of any number of rays, ``chunk`` rays at a time (default: the config's
    eval_num_rays_per_chunk) so memory stays bounded; identical to one big call (tested).
    ``quality`` "preview" uses fewer samples (``NerfactoModel.sample_counts``).
    The caller's train/eval mode is restored afterwards."""
    chunk = chunk or model.cfg.eval_num_rays_per_chunk
    counts = model.sample_counts(quality)
    was_training = model.training
    model.eval()
    try:
        parts = [model(rays[i:i + chunk], num_samples=counts) for i in range(0, len(rays), chunk)]
    finally:
        model.train(was_training)
    return RenderOutputs(rgb=torch.cat([p.rgb for p in parts]), accumulation=torch.cat([p.accumulation for p in parts]),
                         depth=torch.cat([p.depth for p in parts]),
                         expected_depth=torch.cat([p.expected_depth for p in parts]))


@contextlib.contextmanager
def appearance_of(model: NerfactoModel, image: int | None):
    """Within the block, eval renders use training image ``image``'s appearance embedding (its
    exposure and white balance) instead of the average; None, or a field without the embedding,
    changes nothing. Training forwards always use their own rays' images. Thread affinity: the
    thread that renders with ``model``."""
    f = model.field
    if image is None or getattr(f, "embedding_appearance", None) is None:
        yield
        return
    if not 0 <= int(image) < f.embedding_appearance.num_embeddings:
        raise ValueError(f"image {image} is not a training image (0..{f.embedding_appearance.num_embeddings - 1})")
    before = f.eval_appearance_index
    f.eval_appearance_index = int(image)
    try:
        yield
    finally:
        f.eval_appearance_index = before


def nearest_training_image(train_c2w: np.ndarray, c2w: np.ndarray) -> int:
    """Index of the training camera (train_c2w (N, 4, 4)) nearest to the camera c2w (4, 4): the
    smallest centre distance plus the extent-scaled angle between viewing directions (a video's
    neighbouring frame: its exposure is the likeliest for this view)."""
    centres, dirs = train_c2w[:, :3, 3], train_c2w[:, :3, 2]
    extent = float(np.ptp(centres, axis=0).max()) or 1.0
    dist = np.linalg.norm(centres - c2w[:3, 3], axis=1) / extent
    angle = np.arccos(np.clip(dirs @ c2w[:3, 2], -1.0, 1.0))
    return int(np.argmin(dist + angle / np.pi))
