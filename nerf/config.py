"""Typed configuration of the nerfacto model, with its defaults in exactly one place.

The dataclass defaults below ARE nerfstudio 1.1.5's ``nerfacto`` method (the values of
``NerfactoModelConfig``, ``NerfactoField``, ``HashMLPDensityField``, ``CameraOptimizerConfig`` and
``method_configs["nerfacto"]``); ``tests/nerf/test_config.py`` pins every one of them. Presets
are functions that return a copy with a few values changed (``preset("big")`` lists only what
nerfacto-big changes), so no default is written twice.

Units: ``near``/``far`` are distances along unit ray directions in model units (the normalised
frame of ``SceneData.normalization()``); learning rates are per Adam step.
Configs round-trip through JSON (``to_json``/``from_json``); an unknown or mistyped key in a
user file raises ``InputError`` rather than being ignored.
"""

from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass
from dataclasses import field as _field
from typing import Literal

from cloudstudio.io.errors import InputError


@dataclass
class HashGridConfig:
    """Multi-resolution hash grid (instant-ngp) of the main field."""

    num_levels: int = 16
    features_per_level: int = 2
    log2_hashmap_size: int = 19
    base_res: int = 16
    max_res: int = 2048


@dataclass
class FieldConfig:
    """NerfactoField: hash grid -> density MLP (+ geo features) -> colour MLP."""

    grid: HashGridConfig = _field(default_factory=HashGridConfig)
    num_layers: int = 2  # density MLP layers (tcnn n_hidden_layers = num_layers - 1)
    hidden_dim: int = 64
    geo_feat_dim: int = 15
    num_layers_color: int = 3
    hidden_dim_color: int = 64
    sh_degree: int = 4  # 16 SH coefficients ("degree" as tcnn counts it: bands 0..3)
    use_appearance_embedding: bool = True
    appearance_embed_dim: int = 32
    use_average_appearance_embedding: bool = True
    average_init_density: float = 0.01


@dataclass
class ProposalNetConfig:
    """HashMLPDensityField: a small hash grid + MLP giving density only."""

    num_levels: int = 5
    features_per_level: int = 2
    log2_hashmap_size: int = 17
    base_res: int = 16
    max_res: int = 128
    num_layers: int = 2
    hidden_dim: int = 16
    use_linear: bool = False


def _default_proposal_nets() -> tuple[ProposalNetConfig, ...]:
    return (ProposalNetConfig(max_res=128), ProposalNetConfig(max_res=256))


@dataclass
class SamplerConfig:
    """Proposal sampling: initial sampler -> PDF resampling per proposal level -> final samples."""

    num_proposal_samples_per_ray: tuple[int, ...] = (256, 96)
    num_nerf_samples_per_ray: int = 48
    num_proposal_iterations: int = 2
    use_same_proposal_network: bool = False
    initial_sampler: Literal["piecewise", "uniform"] = "piecewise"
    use_single_jitter: bool = True
    histogram_padding: float = 0.01
    proposal_update_every: int = 5
    proposal_warmup: int = 5000
    use_proposal_weight_anneal: bool = True
    proposal_weights_anneal_slope: float = 10.0
    proposal_weights_anneal_max_num_iters: int = 1000


@dataclass
class LossConfig:
    """Loss multipliers (the RGB loss is plain MSE with weight 1)."""

    interlevel_loss_mult: float = 1.0
    distortion_loss_mult: float = 0.002


@dataclass
class OptimizerGroupConfig:
    """One parameter group: optimiser + optional exponential decay (nerfstudio's scheduler)."""

    optimizer: Literal["adam", "radam"] = "adam"
    lr: float = 1e-2
    eps: float = 1e-15
    lr_final: float | None = 1e-4  # None = constant learning rate
    max_steps: int = 200000
    weight_decay: float = 0.0


def _camera_opt_group() -> OptimizerGroupConfig:
    return OptimizerGroupConfig(lr=1e-3, eps=1e-15, lr_final=1e-4, max_steps=5000)


@dataclass
class OptimConfig:
    fields: OptimizerGroupConfig = _field(default_factory=OptimizerGroupConfig)
    proposal_networks: OptimizerGroupConfig = _field(default_factory=OptimizerGroupConfig)
    camera_opt: OptimizerGroupConfig = _field(default_factory=_camera_opt_group)


@dataclass
class CameraOptConfig:
    mode: Literal["off", "SO3xR3", "SE3"] = "SO3xR3"
    trans_l2_penalty: float = 1e-2
    rot_l2_penalty: float = 1e-3


@dataclass
class NerfactoConfig:
    """Everything the nerfacto model and its trainer need; JSON-serialisable."""

    field: FieldConfig = _field(default_factory=FieldConfig)
    proposal_nets: tuple[ProposalNetConfig, ...] = _field(default_factory=_default_proposal_nets)
    sampler: SamplerConfig = _field(default_factory=SamplerConfig)
    losses: LossConfig = _field(default_factory=LossConfig)
    optim: OptimConfig = _field(default_factory=OptimConfig)
    camera_opt: CameraOptConfig = _field(default_factory=CameraOptConfig)
    near_plane: float = 0.05
    far_plane: float = 1000.0
    background_color: Literal["last_sample", "black", "white", "random"] = "last_sample"
    scene_contraction: Literal["linf", "l2", "none"] = "linf"
    train_num_rays_per_batch: int = 4096
    eval_num_rays_per_batch: int = 4096
    eval_num_rays_per_chunk: int = 1 << 15
    max_num_iterations: int = 30000
    steps_per_eval_batch: int = 500
    steps_per_save: int = 2000
    mixed_precision: bool = True

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "config JSON") -> "NerfactoConfig":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"{source} is not valid JSON ({exc})", "fix or delete the file") from exc
        return _from_dict(cls, data, source)


def config_from_dict(cls, data, where: str = "config"):
    """Build config dataclass ``cls`` from a parsed JSON dict with the checks of ``from_json``
    (for configs that embed a NerfactoConfig, such as the trainer's)."""
    return _from_dict(cls, data, where)


def _from_dict(cls, data, where: str):
    """Build dataclass ``cls`` from a JSON dict, checking keys (nested dataclasses, tuples)."""
    if not isinstance(data, dict):
        raise InputError(f"{where}: expected an object for {cls.__name__}", "fix the config file")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{where}: unknown key(s) {unknown} in {cls.__name__}",
                         f"remove them; valid keys are {sorted(names)}")
    kwargs = {k: _convert(hints[k], v, f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def _convert(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value, where)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if not isinstance(value, list):
            raise InputError(f"{where}: expected a list", "fix the config file")
        return tuple(_convert(item_tp, v, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _big() -> NerfactoConfig:
    """nerfacto-big as nerfstudio 1.1.5 defines it (method_configs["nerfacto-big"])."""
    cfg = NerfactoConfig()
    cfg.max_num_iterations = 100000
    cfg.train_num_rays_per_batch = 8192
    cfg.sampler.num_nerf_samples_per_ray = 128
    cfg.sampler.num_proposal_samples_per_ray = (512, 256)
    cfg.sampler.proposal_weights_anneal_max_num_iters = 5000
    cfg.field.hidden_dim = 128
    cfg.field.hidden_dim_color = 128
    cfg.field.appearance_embed_dim = 128
    cfg.field.grid.max_res = 4096
    cfg.field.grid.log2_hashmap_size = 21
    cfg.optim.proposal_networks = OptimizerGroupConfig(optimizer="radam", lr_final=None)
    cfg.optim.fields = OptimizerGroupConfig(optimizer="radam", lr_final=1e-4, max_steps=50000)
    return cfg


def _cpu_fast() -> NerfactoConfig:
    """PLACEHOLDER values, TO BE CHOSEN BY MEASUREMENT (bench nerf on this CPU); not tuned yet."""
    cfg = NerfactoConfig()
    cfg.train_num_rays_per_batch = 1024
    cfg.sampler.num_proposal_samples_per_ray = (64, 32)
    cfg.sampler.num_nerf_samples_per_ray = 24
    cfg.field.grid.log2_hashmap_size = 17
    cfg.field.grid.max_res = 1024
    cfg.mixed_precision = False
    return cfg


_PRESETS = {"nerfacto": NerfactoConfig, "cpu-fast": _cpu_fast, "big": _big}
PRESET_NAMES = tuple(_PRESETS)


def preset(name: str) -> NerfactoConfig:
    """A fresh config for preset ``name`` (one of PRESET_NAMES)."""
    try:
        return _PRESETS[name]()
    except KeyError:
        raise InputError(f"unknown preset {name!r}", f"use one of {', '.join(PRESET_NAMES)}") from None
