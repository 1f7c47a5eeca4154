"""nerf.model.appearance_of / nearest_training_image: render with a training image's exposure."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from cloudstudio.nerf.config import HashGridConfig, NerfactoConfig, ProposalNetConfig
from cloudstudio.nerf.model import NerfactoModel, appearance_of, nearest_training_image, render_in_chunks


def _model(appearance: bool = True) -> NerfactoModel:
    cfg = NerfactoConfig()
    cfg.field.grid = HashGridConfig(num_levels=4, log2_hashmap_size=10, base_res=4, max_res=32)
    cfg.field.hidden_dim = cfg.field.hidden_dim_color = 16
    cfg.field.appearance_embed_dim = 4
    cfg.field.use_appearance_embedding = appearance
    cfg.proposal_nets = (ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=16, hidden_dim=8),
                         ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=32, hidden_dim=8))
    cfg.sampler.num_proposal_samples_per_ray = (32, 16)
    cfg.sampler.num_nerf_samples_per_ray = 8
    torch.manual_seed(0)
    m = NerfactoModel(cfg, num_images=3)
    if appearance:
        with torch.no_grad():
            m.field.embedding_appearance.weight.normal_(0, 3)  # three clearly different exposures
    return m.eval()


def _colour(model, cams=None):
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(32, 3, generator=g), dim=-1)
    geo = torch.randn(32, model.cfg.field.geo_feat_dim, generator=g)
    with torch.no_grad():
        return model.field.color(d, geo, cams)


def test_an_eval_render_takes_the_chosen_images_appearance_then_the_average_again():
    m = _model()
    average = _colour(m)
    m.train()
    own = [_colour(m, torch.full((32,), k)) for k in range(3)]  # what training renders image k with
    m.eval()
    for k in range(3):
        with appearance_of(m, k):
            assert torch.equal(_colour(m), own[k])
        assert torch.equal(_colour(m), average)
    assert not torch.allclose(own[0], average)
    rays = m.make_rays(torch.zeros(16, 3), torch.nn.functional.normalize(torch.ones(16, 3), dim=-1))
    with torch.no_grad(), appearance_of(m, 2):
        a = render_in_chunks(m, rays).rgb
    with torch.no_grad():
        b = render_in_chunks(m, rays).rgb
    assert not torch.allclose(a, b)
    with pytest.raises(ValueError, match="not a training image"):
        with appearance_of(m, 3):
            pass


def test_without_the_embedding_nothing_changes():
    m = _model(appearance=False)
    base = _colour(m)
    with appearance_of(m, 1):
        assert torch.equal(_colour(m), base)


def _cam(centre, forward):
    c2w = np.eye(4)
    z = np.asarray(forward, float) / np.linalg.norm(forward)
    x = np.cross([0.0, 0.0, 1.0], z)
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, np.cross(z, x), z, centre
    return c2w


def test_the_nearest_training_camera_weighs_place_and_direction():
    train = np.stack([_cam([0, 0, 0], [1, 0, 0]), _cam([1, 0, 0], [1, 0, 0]), _cam([1.05, 0, 0], [-1, 0, 0])])
    assert nearest_training_image(train, _cam([0.1, 0, 0], [1, 0, 0])) == 0
    assert nearest_training_image(train, _cam([0.95, 0, 0], [1, 0.1, 0])) == 1
    assert nearest_training_image(train, _cam([1.0, 0, 0], [-1, 0, 0])) == 2  # same place, looking back
