"""Pins nerfacto's defaults: every value below is nerfstudio 1.1.5's, read from its own files
(models/nerfacto.py NerfactoModelConfig, fields/nerfacto_field.py NerfactoField,
fields/density_fields.py HashMLPDensityField, cameras/camera_optimizers.py CameraOptimizerConfig,
configs/method_configs.py method_configs["nerfacto"] and ["nerfacto-big"]).
"""

from __future__ import annotations

import dataclasses
import json

import pytest

from cloudstudio.io.errors import InputError
from cloudstudio.nerf.config import PRESET_NAMES, NerfactoConfig, preset


def test_nerfacto_defaults_are_nerfstudios() -> None:
    c = preset("nerfacto")
    assert c == NerfactoConfig()
    g = c.field.grid
    assert (g.num_levels, g.features_per_level, g.log2_hashmap_size, g.base_res, g.max_res) == (16, 2, 19, 16, 2048)
    f = c.field
    assert (f.num_layers, f.hidden_dim, f.geo_feat_dim) == (2, 64, 15)
    assert (f.num_layers_color, f.hidden_dim_color, f.sh_degree) == (3, 64, 4)
    assert (f.use_appearance_embedding, f.appearance_embed_dim, f.use_average_appearance_embedding) == (True, 32, True)
    assert f.average_init_density == 0.01
    assert len(c.proposal_nets) == 2
    for p, max_res in zip(c.proposal_nets, (128, 256)):
        assert (p.num_levels, p.log2_hashmap_size, p.hidden_dim, p.max_res) == (5, 17, 16, max_res)
        assert (p.base_res, p.features_per_level, p.num_layers, p.use_linear) == (16, 2, 2, False)
    s = c.sampler
    assert s.num_proposal_samples_per_ray == (256, 96) and s.num_nerf_samples_per_ray == 48
    assert (s.num_proposal_iterations, s.use_same_proposal_network, s.initial_sampler) == (2, False, "piecewise")
    assert (s.use_single_jitter, s.histogram_padding) == (True, 0.01)
    assert (s.proposal_update_every, s.proposal_warmup) == (5, 5000)
    assert (s.use_proposal_weight_anneal, s.proposal_weights_anneal_slope,
            s.proposal_weights_anneal_max_num_iters) == (True, 10.0, 1000)
    assert (c.losses.interlevel_loss_mult, c.losses.distortion_loss_mult) == (1.0, 0.002)
    for grp in (c.optim.fields, c.optim.proposal_networks):
        assert (grp.optimizer, grp.lr, grp.eps, grp.lr_final, grp.max_steps) == ("adam", 1e-2, 1e-15, 1e-4, 200000)
    cam = c.optim.camera_opt
    assert (cam.optimizer, cam.lr, cam.eps, cam.lr_final, cam.max_steps) == ("adam", 1e-3, 1e-15, 1e-4, 5000)
    assert (c.camera_opt.mode, c.camera_opt.trans_l2_penalty, c.camera_opt.rot_l2_penalty) == ("SO3xR3", 1e-2, 1e-3)
    assert (c.near_plane, c.far_plane, c.background_color, c.scene_contraction) == (0.05, 1000.0, "last_sample", "linf")
    assert (c.train_num_rays_per_batch, c.eval_num_rays_per_batch, c.eval_num_rays_per_chunk) == (4096, 4096, 32768)
    assert (c.max_num_iterations, c.steps_per_eval_batch, c.steps_per_save, c.mixed_precision) == (30000, 500, 2000, True)


def test_big_changes_only_what_nerfacto_big_changes() -> None:
    big, base = preset("big"), preset("nerfacto")
    assert big.max_num_iterations == 100000 and big.train_num_rays_per_batch == 8192
    assert big.sampler.num_nerf_samples_per_ray == 128 and big.sampler.num_proposal_samples_per_ray == (512, 256)
    assert big.sampler.proposal_weights_anneal_max_num_iters == 5000
    assert (big.field.hidden_dim, big.field.hidden_dim_color, big.field.appearance_embed_dim) == (128, 128, 128)
    assert (big.field.grid.max_res, big.field.grid.log2_hashmap_size) == (4096, 21)
    assert big.optim.proposal_networks.optimizer == "radam" and big.optim.proposal_networks.lr_final is None
    assert (big.optim.fields.optimizer, big.optim.fields.lr_final, big.optim.fields.max_steps) == ("radam", 1e-4, 50000)
    assert big.proposal_nets == base.proposal_nets and big.losses == base.losses and big.near_plane == base.near_plane


def test_presets_are_fresh_copies() -> None:
    a = preset("nerfacto")
    a.field.grid.max_res = 7
    assert preset("nerfacto").field.grid.max_res == 2048
    assert set(PRESET_NAMES) == {"nerfacto", "cpu-fast", "big"}
    assert preset("cpu-fast").train_num_rays_per_batch < a.train_num_rays_per_batch


@pytest.mark.parametrize("name", ["nerfacto", "cpu-fast", "big"])
def test_json_round_trip(name: str) -> None:
    c = preset(name)
    back = NerfactoConfig.from_json(c.to_json())
    assert back == c
    assert isinstance(back.proposal_nets, tuple) and isinstance(back.sampler.num_proposal_samples_per_ray, tuple)


def test_from_json_rejects_unknown_keys_and_bad_json() -> None:
    d = dataclasses.asdict(NerfactoConfig())
    d["field"]["hiden_dim"] = 3
    with pytest.raises(InputError, match="hiden_dim"):
        NerfactoConfig.from_json(json.dumps(d))
    with pytest.raises(InputError, match="not valid JSON"):
        NerfactoConfig.from_json("{", source="model/config.json")
    with pytest.raises(InputError, match="unknown preset"):
        preset("fast")
    # a partial file keeps the defaults for what it omits; ints become floats where floats are due
    c = NerfactoConfig.from_json('{"near_plane": 1, "sampler": {"num_nerf_samples_per_ray": 32}}')
    assert c.near_plane == 1.0 and isinstance(c.near_plane, float) and c.sampler.num_nerf_samples_per_ray == 32
    assert c.sampler.num_proposal_samples_per_ray == (256, 96)


def test_train_defaults_to_cpu_fast_on_a_cpu_and_nerfacto_with_cuda() -> None:
    import torch
    from cloudstudio.nerf.training import default_preset
    assert default_preset("cpu") == "cpu-fast"
    assert default_preset("auto") == ("nerfacto" if torch.cuda.is_available() else "cpu-fast")
    c = preset("cpu-fast")  # the measured choice (config docstring): only the needs-based switches
    assert (c.fit.bounds, c.fit.appearance, c.fit.pose_refinement, c.occupancy.enabled) == ("contract", "auto", "auto", False)
    assert (NerfactoConfig().fit.appearance, NerfactoConfig().fit.pose_refinement) == ("on", "on")  # nerfacto's
