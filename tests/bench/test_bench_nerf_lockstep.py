"""bench nerf-lockstep, without nerfstudio: its config, the weight mapping and the jitter protocol.

(The worker itself needs nerfstudio's venv; the figures come from the shipped command.)
"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from cloudstudio.bench.nerf_lockstep import JITTER_SEED, draw_batches, load_nerfstudio_init, lockstep_config
from cloudstudio.nerf.model import NerfactoModel


def _model() -> NerfactoModel:
    torch.manual_seed(0)
    return NerfactoModel(lockstep_config(0.5).model, num_images=3)


def _nerfstudio_state(model: NerfactoModel, gen: torch.Generator) -> dict:
    """A state dict under nerfstudio 1.1.5's names with random values of our model's shapes."""
    def rnd(t: torch.Tensor) -> torch.Tensor:
        return torch.randn(t.shape, generator=gen)

    f, s = model.field, {}
    s["field.mlp_base.model.0.hash_table"] = rnd(f.encoding.table)
    s["field.embedding_appearance.embedding.weight"] = rnd(f.embedding_appearance.weight)
    for prefix, mlp in (("field.mlp_base.model.1.layers", f.mlp_base), ("field.mlp_head.layers", f.mlp_head)):
        for i, lin in enumerate(m for m in mlp.modules() if isinstance(m, nn.Linear)):
            s[f"{prefix}.{i}.weight"], s[f"{prefix}.{i}.bias"] = rnd(lin.weight), rnd(lin.bias)
    for k, net in enumerate(model.proposal_networks):
        s[f"proposal_networks.{k}.mlp_base.0.hash_table"] = rnd(net.encoding.table)
        for i, lin in enumerate(m for m in net.net.modules() if isinstance(m, nn.Linear)):
            s[f"proposal_networks.{k}.mlp_base.1.layers.{i}.weight"] = rnd(lin.weight)
            s[f"proposal_networks.{k}.mlp_base.1.layers.{i}.bias"] = rnd(lin.bias)
    return s


def test_lockstep_config_is_nerfacto_with_nerfstudios_torch_layouts() -> None:
    cfg = lockstep_config(0.5)
    m = cfg.model
    assert cfg.preset == "nerfacto" and m.camera_opt.mode == "off" and m.field.sh_input == "nerfstudio-torch"
    assert not m.field.grid.dense_coarse_levels and all(not p.dense_coarse_levels for p in m.proposal_nets)
    assert m.train_num_rays_per_batch == 4096 and m.sampler.num_proposal_samples_per_ray == (256, 96)
    model = _model()
    # nerfstudio's torch tables: every level a full 2^log2 block
    assert model.field.encoding.table.shape == (16 * 2**19, 2)
    assert [n.encoding.table.shape[0] for n in model.proposal_networks] == [5 * 2**17] * 2


def test_nerfstudio_weights_land_in_the_right_places() -> None:
    model = _model()
    state = _nerfstudio_state(model, torch.Generator().manual_seed(1))
    load_nerfstudio_init(model, state)
    f = model.field
    assert torch.equal(f.encoding.table, state["field.mlp_base.model.0.hash_table"])
    head = [m for m in f.mlp_head.modules() if isinstance(m, nn.Linear)]
    assert torch.equal(head[2].bias, state["field.mlp_head.layers.2.bias"])
    assert torch.equal(model.proposal_networks[1].encoding.table, state["proposal_networks.1.mlp_base.0.hash_table"])
    # a field that differs from nerfstudio's in shape is refused, not half loaded
    state["field.mlp_head.layers.0.weight"] = torch.zeros(64, 60)
    with pytest.raises(ValueError, match="field.mlp_head.layers.0.weight"):
        load_nerfstudio_init(model, state)


def test_batches_are_the_trainers_own_draw() -> None:
    class Data:  # the RayDataset.sample contract: n rays from a generator
        def sample(self, n, g):
            return torch.randint(0, 1000, (n,), generator=g)

    cfg = lockstep_config(0.5)
    g = torch.Generator().manual_seed(cfg.seed)
    trainer_draws = [Data().sample(cfg.model.train_num_rays_per_batch, g) for _ in range(3)]
    assert all(torch.equal(a, b) for a, b in zip(draw_batches(Data(), cfg, 3), trainer_draws))


def test_jitter_is_reproducible_per_step() -> None:
    """Reseeding with JITTER_SEED + step makes a training forward deterministic (the protocol both
    sides follow), and two different steps jitter differently."""
    model = _model()
    model.train()
    o = torch.zeros(64, 3)
    d = nn.functional.normalize(torch.randn(64, 3, generator=torch.Generator().manual_seed(2)), dim=-1)
    rays = model.make_rays(o, d, torch.zeros(64, dtype=torch.long))

    def depth(step: int) -> torch.Tensor:
        with torch.no_grad():
            return model(rays, generator=torch.Generator().manual_seed(JITTER_SEED + step)).expected_depth

    assert torch.equal(depth(5), depth(5))
    assert not torch.equal(depth(5), depth(6))
