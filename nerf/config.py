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
import types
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
    # False: every level hashed, as nerfstudio's torch HashEncoding (bench nerf-lockstep needs
    # its exact table layout); True: coarse levels that fit the table are indexed densely
    dense_coarse_levels: bool = True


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
    # not nerfstudio's (tcnn runs its MLPs in fp16 on a GPU): the MLP heads named here ("density",
    # "color") run under CPU bf16 autocast (oneDNN/AMX GEMMs; inputs cast to bf16, outputs back to
    # float32 for the renderer; hash grid, SH and proposal MLPs stay float32). CPU only: other
    # devices ignore it. Off in every preset: it is what a run uses without a compute plan; with
    # one (every product entry point: nerf/compute.py) the machine's calibrated plan decides.
    mlp_bf16: tuple[Literal["density", "color"], ...] = ()
    # "unit": SH of the unit view direction (tcnn's basis, what nerfacto means). "nerfstudio-torch":
    # what nerfstudio 1.1.5's torch implementation computes instead, SH of (d + 1) / 2 (the shift
    # tcnn undoes internally, the torch path does not) in a basis whose odd components have the
    # opposite sign; only for bench nerf-lockstep, which must reproduce that path exactly
    sh_input: Literal["unit", "nerfstudio-torch"] = "unit"


MLP_BF16_HEADS = ("density", "color")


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
    dense_coarse_levels: bool = True  # as HashGridConfig's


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
    # not nerfstudio's: a render with quality "preview" (render_api.render_view) uses this fraction
    # of every level's samples (cpu-fast 80x60 on bench-room: 0.5 -> -0.19 dB against the photos,
    # 40 dB against the full render; bench/nerf.py render_ms "80x60_preview")
    preview_sample_fraction: float = 0.5


@dataclass
class LossConfig:
    """Loss multipliers (the RGB loss is plain MSE with weight 1).

    The depth terms are depth-nerfacto's (nerfstudio 1.1.5 DepthNerfactoModelConfig: DS-NeRF loss
    on every level's weights against sparse SfM depth); ``depth_loss_mult`` 0 is plain nerfacto,
    ``method="depth-nerfacto"`` sets it to DEPTH_NERFACTO_LOSS_MULT (measured: not nerfstudio's
    1e-3, see the constant). ``depth_sigma`` is in model
    units (nerfstudio's, whose scenes are normalised like ours)."""

    interlevel_loss_mult: float = 1.0
    distortion_loss_mult: float = 0.002
    depth_loss_mult: float = 0.0
    depth_sigma: float = 0.01


# nerfstudio's depth-nerfacto uses 1e-3; 1e-2 was best at a 600-step cpu-fast budget on two rooms
# (`cloudstudio bench nerf --scene S --max-steps 600 --method depth-nerfacto --depth-loss-mult M`;
# bench/results/nerf-depth-sweep-*-600steps.json), 0 / 1e-3 / 1e-2 / 1e-1, held-out PSNR dB,
# depth median abs rel %, depth within 5 % of the truth:
#   bench-room     23.49 1.17 77.2 | 26.04 0.67 94.3 | 26.52 0.60 97.8 | 25.21 0.87 93.4
#   room-living-1  23.51 1.09 82.5 | 25.97 0.53 97.3 | 25.94 0.58 97.2 | 25.03 0.90 93.2
DEPTH_NERFACTO_LOSS_MULT = 1e-2
METHODS = ("nerfacto", "depth-nerfacto")


@dataclass
class SceneFitConfig:
    """Model only what the scene needs (DESIGN section 4), decided per scene by nerf/scenefit.py.

    The defaults are nerfacto's own behaviour (contraction, fixed resolution, appearance embedding
    and pose refinement on), so ``preset("nerfacto")`` stays nerfstudio's; "auto" decides from the
    data and the decision (with its reason) is recorded in the checkpoint and its summary.
    bounds: "contract" (nerfacto: L-inf contraction, near/far planes), "aabb" (the grid spans the
    scene's box from SfM points and cameras, padded by ``aabb_padding`` of its size on each side;
    no contraction; rays clipped to the box), "auto" (aabb when the cameras lie inside the box of
    the points: an inside-out capture such as a room; else contract).
    max_res: "fixed" (the grid config's), "footprint" (finest cell = the pixel footprint at the
    median camera-to-point distance, clipped to [4 * base_res, field.grid.max_res]).
    appearance / pose_refinement: "auto" turns them on when the capture needs them (exposure
    varies between images / the SfM residual is high or unknown); see nerf/scenefit.py.
    """

    bounds: Literal["contract", "aabb", "auto"] = "contract"
    aabb_padding: float = 0.05
    max_res: Literal["fixed", "footprint"] = "fixed"
    appearance: Literal["on", "off", "auto"] = "on"
    pose_refinement: Literal["on", "off", "auto"] = "on"


@dataclass
class OccupancyConfig:
    """Occupancy grid over the field's unit cube (nerf/occupancy.py): samples in cells whose
    density stays below ``threshold`` (per model unit) are skipped in training and rendering.
    Updated every ``update_every`` steps after ``warmup_steps`` (density of one jittered point in
    ``cells_per_update`` random cells, max with the decayed old value)."""

    enabled: bool = False
    resolution: int = 64
    threshold: float = 0.01
    decay: float = 0.95
    update_every: int = 16
    warmup_steps: int = 256
    cells_per_update: int = 1 << 16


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
class PixelSamplingConfig:
    """Which training pixels a step draws (nerf/pixel_sampler.py). "uniform" is nerfstudio's;
    "error" draws ``fraction`` of each batch in proportion to a running per-block RGB error
    (instant-ngp's error map; blocks of ``block_px`` pixels of one row, ``ema`` the weight of
    a batch in a block's running mean)."""

    mode: Literal["uniform", "error"] = "uniform"
    fraction: float = 0.5
    block_px: int = 16
    ema: float = 0.5


@dataclass
class NerfactoConfig:
    """Everything the nerfacto model and its trainer need; JSON-serialisable."""

    field: FieldConfig = _field(default_factory=FieldConfig)
    proposal_nets: tuple[ProposalNetConfig, ...] = _field(default_factory=_default_proposal_nets)
    sampler: SamplerConfig = _field(default_factory=SamplerConfig)
    losses: LossConfig = _field(default_factory=LossConfig)
    optim: OptimConfig = _field(default_factory=OptimConfig)
    camera_opt: CameraOptConfig = _field(default_factory=CameraOptConfig)
    fit: SceneFitConfig = _field(default_factory=SceneFitConfig)
    occupancy: OccupancyConfig = _field(default_factory=OccupancyConfig)
    pixel_sampling: PixelSamplingConfig = _field(default_factory=PixelSamplingConfig)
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
    """nerfacto made cheap enough for a 2-core CPU, chosen by measurement on bench-room.

    What a sweep of switches on bench-room (600 steps each, PSNR at equal steps and CPU time per
    step; a one-off script whose figures are not kept here, since nothing shipped reruns it)
    decided: appearance embedding and pose refinement "auto" (on only when the capture needs
    them; both off on bench-room) won on quality and time against nerfacto's own switches
    (contraction, appearance and pose refinement always on); the bounded (AABB) mode, the
    footprint max resolution or max_res 256, the occupancy grid and a short lr decay (1e-2 ->
    1e-3) are implemented and switchable but lost on bench-room at this budget, so they stay off.
    All variants use the fused Adam step (nerf/optim.py). The preset's own figures come from
    `cloudstudio bench nerf --scene bench-room --preset cpu-fast --minutes 5`
    (bench/results/nerf-bench-room-cpu-fast-5min.json: 3160 steps, 30.81 dB / SSIM 0.917 on the
    20 held-out views, 10.9 K rays/s, peak RSS 1.1 GB, with this machine's calibrated plan).

    bf16 MLP heads (``field.mlp_bf16``) are not part of the preset: a bf16 colour head was +7 %
    rays/s on an AMX machine and about 5x slower on AVX2-only CPUs, so the per-machine
    calibration (nerf/calibrate.py) decides them with the threads, the render chunk and the
    kernels; `cloudstudio bench calibration` compares its choice with the fixed choices.
    """
    cfg = NerfactoConfig()
    cfg.train_num_rays_per_batch = 1024
    cfg.sampler.num_proposal_samples_per_ray = (64, 32)
    cfg.sampler.num_nerf_samples_per_ray = 24
    cfg.field.grid.log2_hashmap_size = 17
    cfg.field.grid.max_res = 1024
    cfg.fit.appearance = "auto"
    cfg.fit.pose_refinement = "auto"
    # a render chunk small enough to stay in cache; the per-machine calibration times it against
    # larger ones and keeps the faster (nerf/calibrate.py CHUNKS; `cloudstudio doctor` shows the
    # timings, `cloudstudio bench calibration` compares the choice with this fixed 1024)
    cfg.eval_num_rays_per_chunk = 1024
    cfg.mixed_precision = False
    # float32 heads: bf16 is a question of how to compute on a given CPU, which the per-machine
    # calibration answers (nerf/compute.py; it turns the colour head to bf16 where that is faster)
    return cfg


_PRESETS = {"nerfacto": NerfactoConfig, "cpu-fast": _cpu_fast, "big": _big}
PRESET_NAMES = tuple(_PRESETS)


def preset(name: str) -> NerfactoConfig:
    """A fresh config for preset ``name`` (one of PRESET_NAMES)."""
    try:
        return _PRESETS[name]()
    except KeyError:
        raise InputError(f"unknown preset {name!r}", f"use one of {', '.join(PRESET_NAMES)}") from None


def apply_overrides(cfg, assignments: list[str] | tuple[str, ...]):
    """Set dotted config values in place from ``"path=value"`` strings, e.g.
    ``["fit.bounds=aabb", "near_plane=0.02", "sampler.num_proposal_samples_per_ray=128,64"]``;
    -> ``cfg``. Values are parsed by the field's type (bool: true/false/on/off/1/0; tuples:
    comma-separated; Literal choices checked). An unknown path or a bad value raises InputError
    naming it (what ``--set`` on the CLI and the benches take, for before/after experiments)."""
    for text in assignments:
        path, sep, raw = str(text).partition("=")
        if not sep or not path.strip():
            raise InputError(f"--set {text!r} is not PATH=VALUE", "write it like fit.bounds=aabb")
        obj, names = cfg, path.strip().split(".")
        for i, name in enumerate(names):
            if not dataclasses.is_dataclass(obj) or name not in {f.name for f in dataclasses.fields(obj)}:
                valid = sorted(f.name for f in dataclasses.fields(obj)) if dataclasses.is_dataclass(obj) else []
                raise InputError(f"--set {text!r}: no setting {'.'.join(names[:i + 1])!r}",
                                 f"valid names here: {', '.join(valid)}" if valid else "check the path")
            if i < len(names) - 1:
                obj = getattr(obj, name)
        tp = typing.get_type_hints(type(obj))[names[-1]]
        setattr(obj, names[-1], _parse_value(tp, raw.strip(), text))
    return cfg


def _parse_value(tp, raw: str, text: str):
    origin = typing.get_origin(tp)
    bad = InputError(f"--set {text!r}: {raw!r} is not a valid {getattr(tp, '__name__', str(tp))}",
                     "check the value's type")
    if origin is Literal:
        choices = typing.get_args(tp)
        if raw not in choices:
            raise InputError(f"--set {text!r}: {raw!r} is not one of {', '.join(map(str, choices))}",
                             "use one of those")
        return raw
    if origin is tuple:
        item = typing.get_args(tp)[0]
        return tuple(_parse_value(item, r.strip(), text) for r in raw.split(",") if r.strip())
    args = [a for a in typing.get_args(tp) if a is not type(None)]
    if origin in (typing.Union, types.UnionType) and args:
        if raw.lower() == "none" and len(args) < len(typing.get_args(tp)):
            return None
        return _parse_value(args[0], raw, text)
    if dataclasses.is_dataclass(tp):
        raise InputError(f"--set {text!r}: that is a group of settings", "set one of its fields")
    try:
        if tp is bool:
            low = raw.lower()
            if low not in ("true", "false", "on", "off", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "on", "1", "yes")
        if tp is int:
            return int(raw)
        if tp is float:
            v = float(raw)
            if v != v:
                raise ValueError
            return v
        return tp(raw)
    except (TypeError, ValueError):
        raise bad from None
