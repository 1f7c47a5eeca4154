"""Radiance fields: nerfacto's field and the proposal density fields, in pure torch.

NerfactoField (nerfstudio's NerfactoField with tcnn replaced by torch.nn):
  position (..., 3) -> contraction -> [0,1]^3 -> hash grid -> density MLP -> (raw density, geo
  features (geo_feat_dim)); density = average_init_density * trunc_exp(raw) (so a fresh field
  starts near the chosen mean density); positions outside the unit cube get density 0
  (nerfstudio's selector).
  (SH(direction), geo features, appearance embedding of the image) -> colour MLP -> sigmoid RGB.
  In eval the appearance embedding is the mean over training images (or zeros), as nerfstudio.
MLP layer counts are tcnn's: ``num_layers`` Linear layers in all (num_layers - 1 hidden ReLU
layers of width hidden_dim), no output activation (the density head's is trunc_exp).
Units: positions in model units; densities per model unit; rgb in [0, 1].
Shapes: positions (n_rays, n_samples, 3) or (n, 3); outputs match the leading shape.
"""

from __future__ import annotations

import torch
from torch import nn

from cloudstudio.nerf import kernels, raykernels
from cloudstudio.nerf.activations import trunc_exp
from cloudstudio.nerf.config import MLP_BF16_HEADS, FieldConfig, ProposalNetConfig
from cloudstudio.nerf.contraction import contract, to_unit_cube
from cloudstudio.nerf.encodings import HashGridEncoding, sh_encode, sh_encode_nerfstudio_torch


def mlp(in_dim: int, out_dim: int, hidden_dim: int, num_layers: int) -> nn.Sequential:
    """``num_layers`` Linear layers with ReLU between them (tcnn n_hidden_layers = num_layers - 1)."""
    if num_layers < 1:
        raise ValueError("an MLP needs at least one layer")
    dims = [in_dim] + [hidden_dim] * (num_layers - 1) + [out_dim]
    layers: list[nn.Module] = []
    for i in range(num_layers):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < num_layers - 1:
            layers.append(nn.ReLU(inplace=True))  # on the Linear's fresh output: autograd-safe, one buffer less
    return nn.Sequential(*layers)


def _fused_linear_available() -> bool:
    return torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_linear_pointwise")


_FUSED_LINEAR = _fused_linear_available()


def bf16_usable(x: torch.Tensor) -> bool:
    """True when ``run_mlp(..., bf16=True)`` really runs in bf16: a CPU tensor and a torch whose
    CPU autocast supports bfloat16. Other devices (CUDA, meta, ...) run float32 unchanged."""
    return x.device.type == "cpu" and _BF16_AUTOCAST


def _bf16_autocast_available() -> bool:
    try:
        return torch.amp.is_autocast_available("cpu")
    except AttributeError:  # older torch: CPU bf16 autocast has existed since 1.10
        return True


_BF16_AUTOCAST = _bf16_autocast_available()


def run_mlp(net: nn.Module, x: torch.Tensor, bf16: bool = False) -> torch.Tensor:
    """``net(x)`` for an ``mlp`` (or one nn.Linear), x (n, in) -> (n, out), float32 out.

    ``bf16``: on CPU the GEMMs run under bf16 autocast (FieldConfig.mlp_bf16; the output is cast
    back to x's dtype, relative error ~3e-3); ignored on other devices.
    Without gradients on CPU float32 each Linear + ReLU is one oneDNN call (bias and ReLU fused
    into the GEMM, fewer passes over the rows; the output is bit-identical, which
    tests/nerf/test_fields.py checks). It is one of the fast kernels (nerf/kernels.py): whether
    they pay on a machine is measured by its calibration, `cloudstudio bench calibration`."""
    if bf16 and bf16_usable(x):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return net(x).to(x.dtype)
    needs_grad = torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in net.parameters()))
    if not _FUSED_LINEAR or not kernels.fast() or needs_grad or x.device.type != "cpu" or x.dtype != torch.float32 or x.shape[0] == 0:
        return net(x)
    layers = list(net) if isinstance(net, nn.Sequential) else [net]
    h = x.contiguous()
    for i, layer in enumerate(layers):
        if isinstance(layer, nn.ReLU):
            continue
        relu = i + 1 < len(layers) and isinstance(layers[i + 1], nn.ReLU)
        h = torch.ops.mkldnn._linear_pointwise(h, layer.weight, layer.bias, "relu" if relu else "none", [], "")
    return h


class _Spatial(nn.Module):
    """Maps model positions to the grid's [0,1]^3: contraction, or an AABB when it is off."""

    def __init__(self, contraction: str, aabb: torch.Tensor | None) -> None:
        super().__init__()
        if contraction not in ("linf", "l2", "none"):
            raise ValueError(f"contraction must be linf, l2 or none, got {contraction!r}")
        if contraction == "none" and aabb is None:
            raise ValueError("contraction 'none' needs an aabb (2, 3)")
        self.contraction = contraction
        box = torch.tensor([[-1.0] * 3, [1.0] * 3]) if aabb is None else torch.as_tensor(aabb, dtype=torch.float32)
        self.register_buffer("aabb", box)

    def forward(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(unit-cube positions (n, 3), inside mask (n,)); one fused pass when no gradient is
        needed (nerf/raykernels.py), else torch."""
        if positions.ndim == 2 and raykernels.usable(positions, self.aabb):
            return raykernels.spatial(positions, self.contraction, self.aabb)
        if self.contraction == "none":
            x = (positions - self.aabb[0]) / (self.aabb[1] - self.aabb[0])
        else:
            order = float("inf") if self.contraction == "linf" else 2.0
            x = to_unit_cube(contract(positions, order))
        inside = ((x > 0.0) & (x < 1.0)).all(dim=-1)
        return x * inside[..., None], inside


class NerfactoField(nn.Module):
    """nerfacto's field; ``density(positions)`` and ``forward(positions, directions, cams)``."""

    def __init__(self, cfg: FieldConfig, num_images: int, contraction: str = "linf",
                 aabb: torch.Tensor | None = None) -> None:
        super().__init__()
        self.cfg = cfg
        g = cfg.grid
        self.spatial = _Spatial(contraction, aabb)
        self.encoding = HashGridEncoding(g.num_levels, g.features_per_level, g.log2_hashmap_size, g.base_res, g.max_res,
                                         dense_coarse_levels=g.dense_coarse_levels)
        if cfg.sh_input not in ("unit", "nerfstudio-torch"):
            raise ValueError(f"sh_input must be 'unit' or 'nerfstudio-torch', got {cfg.sh_input!r}")
        self._sh = sh_encode if cfg.sh_input == "unit" else sh_encode_nerfstudio_torch
        self.mlp_base = mlp(self.encoding.out_dim, 1 + cfg.geo_feat_dim, cfg.hidden_dim, cfg.num_layers)
        self.appearance_dim = cfg.appearance_embed_dim if cfg.use_appearance_embedding else 0
        self.embedding_appearance = nn.Embedding(max(num_images, 1), self.appearance_dim) if self.appearance_dim else None
        # eval only: render with training image k's appearance instead of the average (None: the
        # average, nerfstudio's eval); set through nerf.model.appearance_of, never saved
        self.eval_appearance_index: int | None = None
        in_color = cfg.sh_degree**2 + cfg.geo_feat_dim + self.appearance_dim
        self.mlp_head = mlp(in_color, 3, cfg.hidden_dim_color, cfg.num_layers_color)
        self.set_bf16_heads(cfg.mlp_bf16)

    def set_bf16_heads(self, heads) -> None:
        """Run the MLP heads named in ``heads`` (some of MLP_BF16_HEADS) under CPU bf16 autocast
        from now on (how to compute, not what: the weights stay float32; nerf/compute.py)."""
        unknown = sorted(set(heads) - set(MLP_BF16_HEADS))
        if unknown:
            raise ValueError(f"mlp_bf16 names unknown MLP heads {unknown}; use some of {MLP_BF16_HEADS}")
        self.bf16_density, self.bf16_color = "density" in heads, "color" in heads

    def density(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(density (...), geo features (..., geo_feat_dim)) at positions (..., 3)."""
        lead = positions.shape[:-1]
        x, inside = self.spatial(positions.reshape(-1, 3))
        sigma, geo = self._density_and_geo(x)
        return (sigma * inside).reshape(lead), geo.reshape(*lead, geo.shape[-1])

    def _density_and_geo(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = run_mlp(self.mlp_base, self.encoding(x), self.bf16_density)
        return self.cfg.average_init_density * trunc_exp(h[:, 0]), h[:, 1:]

    def density_unit(self, x: torch.Tensor) -> torch.Tensor:
        """Density (n,) at unit-cube grid positions x (n, 3) (what the occupancy grid samples)."""
        return self._density_and_geo(x)[0]

    def _appearance(self, camera_indices: torch.Tensor | None, n: int, like: torch.Tensor) -> torch.Tensor | None:
        if self.embedding_appearance is None:
            return None
        if self.training:
            if camera_indices is None:
                raise ValueError("camera indices are needed for the appearance embedding in training")
            return self.embedding_appearance(camera_indices.reshape(-1))
        if self.eval_appearance_index is not None:
            return self.embedding_appearance.weight[self.eval_appearance_index].expand(n, -1)
        if self.cfg.use_average_appearance_embedding:
            return self.embedding_appearance.weight.mean(dim=0).expand(n, -1)
        return torch.zeros(n, self.appearance_dim, dtype=like.dtype, device=like.device)

    def color(self, directions: torch.Tensor, geo: torch.Tensor, camera_indices: torch.Tensor | None) -> torch.Tensor:
        """RGB (..., 3) in [0,1]; directions unit (..., 3); camera_indices broadcast to (...)."""
        lead = directions.shape[:-1]
        d = self._sh(directions.reshape(-1, 3), self.cfg.sh_degree)
        parts = [d, geo.reshape(-1, self.cfg.geo_feat_dim)]
        cams = None if camera_indices is None else camera_indices.expand(lead)
        app = self._appearance(cams, d.shape[0], d)
        if app is not None:
            parts.append(app)
        return torch.sigmoid(run_mlp(self.mlp_head, torch.cat(parts, dim=-1), self.bf16_color)).reshape(*lead, 3)

    def forward(self, positions: torch.Tensor, directions: torch.Tensor,
                camera_indices: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(density (...), rgb (..., 3))."""
        sigma, geo = self.density(positions)
        return sigma, self.color(directions, geo, camera_indices)


class ProposalDensityField(nn.Module):
    """nerfstudio's HashMLPDensityField: a small hash grid + MLP -> density only."""

    def __init__(self, cfg: ProposalNetConfig, average_init_density: float = 0.01, contraction: str = "linf",
                 aabb: torch.Tensor | None = None) -> None:
        super().__init__()
        self.average_init_density = average_init_density
        self.spatial = _Spatial(contraction, aabb)
        self.encoding = HashGridEncoding(cfg.num_levels, cfg.features_per_level, cfg.log2_hashmap_size,
                                         cfg.base_res, cfg.max_res, dense_coarse_levels=cfg.dense_coarse_levels)
        if cfg.use_linear:
            self.net = nn.Linear(self.encoding.out_dim, 1)
        else:
            self.net = mlp(self.encoding.out_dim, 1, cfg.hidden_dim, cfg.num_layers)

    def forward(self, positions: torch.Tensor) -> torch.Tensor:
        """Density (...) at positions (..., 3)."""
        lead = positions.shape[:-1]
        x, inside = self.spatial(positions.reshape(-1, 3))
        raw = run_mlp(self.net, self.encoding(x))[:, 0]
        return (self.average_init_density * trunc_exp(raw) * inside).reshape(lead)
