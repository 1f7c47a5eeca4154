"""A tiny cpu-fast training config: a few seconds per run on the CPU, for every test that trains."""

from __future__ import annotations

from cloudstudio.nerf.config import HashGridConfig, ProposalNetConfig
from cloudstudio.nerf.trainer import TrainConfig


def tiny_config(**overrides) -> TrainConfig:
    """cpu-fast with a 6-level 2^12 grid, 32-wide heads, 32/16 + 12 samples and 256 rays per
    batch; no evaluation or saving unless a test asks. ``overrides`` go to TrainConfig.for_preset."""
    cfg = TrainConfig.for_preset("cpu-fast", device="cpu", **overrides)
    m = cfg.model
    m.field.grid = HashGridConfig(num_levels=6, log2_hashmap_size=12, base_res=8, max_res=96)
    m.field.hidden_dim = m.field.hidden_dim_color = 32
    m.field.appearance_embed_dim = 4
    m.proposal_nets = (ProposalNetConfig(num_levels=3, log2_hashmap_size=10, max_res=32, hidden_dim=8),
                       ProposalNetConfig(num_levels=3, log2_hashmap_size=10, max_res=64, hidden_dim=8))
    m.sampler.num_proposal_samples_per_ray = (32, 16)
    m.sampler.num_nerf_samples_per_ray = 12
    m.train_num_rays_per_batch = 256
    m.steps_per_eval_batch = 0  # no evaluation unless a test asks for it
    m.steps_per_save = 0
    cfg.eval_rays = 512
    return cfg
