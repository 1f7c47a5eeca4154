"""Input encodings: multi-resolution hash grid (instant-ngp) and spherical harmonics.

Hash grid
---------
Positions x in [0, 1]^3 (values outside are clamped). Level l has resolution
N_l = floor(base_res * b**l) with b = exp((ln max_res - ln base_res) / (num_levels - 1)), as
nerfstudio's torch HashEncoding. The level's lattice has (N_l + 1)^3 vertices. A level whose
lattice fits the table ((N_l + 1)^3 <= 2^log2_hashmap_size) is indexed DENSELY
(i + j (N+1) + k (N+1)^2: no collisions, and a smaller table slice; ``dense_coarse_levels=False``
hashes every level, nerfstudio's torch layout: level l owns rows [l T, (l+1) T)); finer levels are HASHED with
instant-ngp's primes, (i * 1) xor (j * 2654435761) xor (k * 805459861) mod 2^log2 (int64 products
keep the low 32 bits of tcnn's uint32 arithmetic, so for a power-of-two table the index is
tcnn's). Features are trilinearly interpolated from the 8 corners; the output is
(n, num_levels * features_per_level), level-major. Differentiable to the table and to x.
All levels share one parameter ``table`` (sum of level sizes, F), init U(-1e-4, 1e-4) as tcnn.

``hash_grid_reference`` is the slow obviously-correct version (a Python loop over levels and
the 8 corners) that tests compare with on outputs and gradients. tcnn is not available on
these CPUs; ``backend`` picks the implementation: "torch" (this file, the reference), "cpp"
(nerf/hashgrid_cpp.py, a compiled OpenMP kernel with the same numbers; raises if it cannot be
built) or "auto" (cpp for CPU float32/float64 inputs when it builds and the kernel switch,
nerf/kernels.py, is on "fast"; else torch, with one logged warning if the build fails).

Spherical harmonics
-------------------
``sh_encode(d, degree)`` gives degree**2 real SH components of unit directions d (..., 3) (degree
4 -> 16 values, bands 0..3), with tcnn's SphericalHarmonics constants and signs (tcnn takes
(d+1)/2 and undoes it internally; here d itself is passed). Y_0 = 0.28209479 for every d.
"""

from __future__ import annotations

import logging
import math

import torch
from torch import nn

PRIMES = (1, 2654435761, 805459861)
BACKENDS = ("auto", "torch", "cpp")
_log = logging.getLogger(__name__)
_warned: list[str] = []  # fallback warning logged once per process


def level_resolutions(num_levels: int, base_res: int, max_res: int) -> list[int]:
    """Grid resolution N_l of every level (nerfstudio's floor(base * b**l))."""
    if num_levels < 1 or base_res < 1 or max_res < base_res:
        raise ValueError(f"bad hash grid levels={num_levels} base={base_res} max={max_res}")
    if num_levels == 1:
        return [base_res]
    growth = math.exp((math.log(max_res) - math.log(base_res)) / (num_levels - 1))
    # 1e-9 so that floor(16 * b**15) is 2048, not 2047.9999999 -> 2047 from rounding
    return [int(math.floor(base_res * growth**lvl * (1 + 1e-9))) for lvl in range(num_levels)]


class HashGridEncoding(nn.Module):
    """Multi-resolution hash grid; forward (n, 3) in [0,1] -> (n, num_levels * features)."""

    def __init__(self, num_levels: int = 16, features_per_level: int = 2, log2_hashmap_size: int = 19,
                 base_res: int = 16, max_res: int = 2048, init_scale: float = 1e-4,
                 backend: str = "auto", dense_coarse_levels: bool = True) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"hash grid backend must be one of {BACKENDS}, got {backend!r}")
        self.backend = backend
        self.num_levels = num_levels
        self.features_per_level = features_per_level
        self.table_size = 2**log2_hashmap_size
        resolutions = level_resolutions(num_levels, base_res, max_res)
        dense = [dense_coarse_levels and (n + 1) ** 3 <= self.table_size for n in resolutions]
        sizes = [(n + 1) ** 3 if d else self.table_size for n, d in zip(resolutions, dense)]
        offsets = [0]
        for s in sizes[:-1]:
            offsets.append(offsets[-1] + s)
        self.resolutions = resolutions
        self.dense_levels = dense
        self.level_sizes = sizes
        self.level_offsets = offsets
        self.register_buffer("_res", torch.tensor(resolutions, dtype=torch.int64), persistent=False)
        self.register_buffer("_dense", torch.tensor(dense), persistent=False)
        self.register_buffer("_offsets", torch.tensor(offsets, dtype=torch.int64), persistent=False)
        self.table = nn.Parameter(torch.empty(sum(sizes), features_per_level).uniform_(-init_scale, init_scale))

    @property
    def out_dim(self) -> int:
        return self.num_levels * self.features_per_level

    def corner_indices(self, base: torch.Tensor) -> torch.Tensor:
        """Table rows (n, L, 8) of the 8 corners of lattice cells ``base`` (n, L, 3) int64.

        Corner c = dx + 2 dy + 4 dz. Built from per-axis terms by outer sums/xors, so no
        (n, L, 8, 3) int64 corner tensor is materialised (3x the memory of the indices).
        """
        n = base.shape[0]
        one = torch.tensor([0, 1], dtype=base.dtype, device=base.device)
        cx, cy, cz = (base[..., a, None] + one for a in range(3))  # each (n, L, 2)
        stride = (self._res + 1)[None, :, None, None, None]
        dense = cz[..., :, None, None] * (stride * stride) + cy[..., None, :, None] * stride + cx[..., None, None, :]
        hashed = ((cz * PRIMES[2])[..., :, None, None] ^ (cy * PRIMES[1])[..., None, :, None]
                  ^ (cx * PRIMES[0])[..., None, None, :])
        hashed = hashed & (self.table_size - 1)
        idx = torch.where(self._dense[None, :, None, None, None], dense, hashed)
        return idx.reshape(n, self.num_levels, 8) + self._offsets[None, :, None]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[-1] != 3:
            raise ValueError(f"hash grid expects (n, 3) positions, got {tuple(x.shape)}")
        if self.backend != "torch":
            from cloudstudio.nerf import hashgrid_cpp
            if self.backend == "cpp":
                return hashgrid_cpp.hash_grid_cpp(self, x)
            from cloudstudio.nerf import kernels
            if kernels.fast() and hashgrid_cpp.supports(x, self.table):
                if hashgrid_cpp.load_extension() is not None:
                    return hashgrid_cpp.hash_grid_cpp(self, x)
                if not _warned:
                    _warned.append(str(hashgrid_cpp.load_error()))
                    _log.warning("C++ hash grid unavailable (%s); using the slower torch path", _warned[0])
        return self.forward_torch(x)

    def forward_torch(self, x: torch.Tensor) -> torch.Tensor:
        """The pure-torch encoding (the reference the C++ kernel is tested against)."""
        res_f = self._res.to(x.dtype)
        scaled = torch.clamp(x, 0.0, 1.0)[:, None, :] * res_f[None, :, None]  # (n, L, 3)
        # clamp so x = 1 uses the last cell with frac 1 (corner N exists, N + 1 does not)
        base = torch.minimum(torch.floor(scaled).long(), (self._res - 1)[None, :, None])
        frac = scaled - base.to(x.dtype)  # (n, L, 3), carries the gradient to x
        idx = self.corner_indices(base)  # (n, L, 8)
        # per-axis weights (1 - f, f), combined by outer product in corner order c = x + 2y + 4z
        wa = torch.stack([1 - frac, frac], dim=-1)  # (n, L, 3, 2)
        w = (wa[:, :, 2, :, None, None] * wa[:, :, 1, None, :, None] * wa[:, :, 0, None, None, :])
        w = w.reshape(x.shape[0], self.num_levels, 1, 8)
        # index_select, not embedding: its backward (index_add) was 3-4x faster than
        # embedding_dense_backward in a one-off probe here (not yet a shipped bench: confirm there)
        feats = torch.index_select(self.table, 0, idx.reshape(-1)).view(*idx.shape, self.features_per_level)
        out = torch.matmul(w, feats)  # (n, L, 1, F): the weighted sum without an (n, L, 8, F) product
        return out.reshape(x.shape[0], self.out_dim)


def hash_grid_reference(enc: HashGridEncoding, x: torch.Tensor) -> torch.Tensor:
    """Slow, obviously correct hash grid: loop over levels and the 8 corners (tests only)."""
    x = torch.clamp(x, 0.0, 1.0)
    t = enc.table_size
    outs = []
    for lvl, n in enumerate(enc.resolutions):
        pos = x * n
        cell = torch.clamp(torch.floor(pos), max=n - 1)
        frac = pos - cell
        cell = cell.long()
        acc = torch.zeros(x.shape[0], enc.features_per_level, dtype=x.dtype)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    i, j, k = cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz
                    if enc.dense_levels[lvl]:
                        row = i + j * (n + 1) + k * (n + 1) ** 2
                    else:
                        row = torch.remainder(i ^ (j * 2654435761) ^ (k * 805459861), t)
                    wx = frac[:, 0] if dx else 1 - frac[:, 0]
                    wy = frac[:, 1] if dy else 1 - frac[:, 1]
                    wz = frac[:, 2] if dz else 1 - frac[:, 2]
                    acc = acc + (wx * wy * wz)[:, None] * enc.table[enc.level_offsets[lvl] + row]
        outs.append(acc)
    return torch.cat(outs, dim=-1)


def sh_encode_nerfstudio_torch(directions: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """What nerfstudio 1.1.5's torch SHEncoding returns for unit ``directions`` (..., 3): its basis
    evaluated at (d + 1) / 2 (nerfacto shifts directions for tcnn, which shifts them back; the
    torch path does not), equal to ``sh_encode`` there with every odd component negated (measured
    against nerfstudio on random inputs). For bench nerf-lockstep only (FieldConfig.sh_input)."""
    signs = torch.tensor([1.0, -1.0] * 8, dtype=directions.dtype, device=directions.device)[:degree**2]
    return sh_encode((directions + 1.0) / 2.0, degree) * signs


def sh_encode(directions: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Real spherical harmonics (..., degree**2) of unit directions (..., 3); degree 1..4."""
    if directions.shape[-1] != 3:
        raise ValueError(f"directions must be (..., 3), got {tuple(directions.shape)}")
    if not 1 <= degree <= 4:
        raise ValueError(f"SH degree must be 1..4 (1, 4, 9 or 16 components), got {degree}")
    x, y, z = directions.unbind(-1)
    out = [torch.full_like(x, 0.28209479177387814)]
    if degree > 1:
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:
        xx, yy, zz = x * x, y * y, z * z
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                0.94617469575755997 * zz - 0.31539156525251999, -1.0925484305920792 * x * z,
                0.54627421529603959 * (xx - yy)]
    if degree > 3:
        out += [0.59004358992664352 * y * (-3.0 * xx + yy), 2.8906114426405538 * x * y * z,
                0.45704579946446572 * y * (1.0 - 5.0 * zz), 0.3731763325901154 * z * (5.0 * zz - 3.0),
                0.45704579946446572 * x * (1.0 - 5.0 * zz), 1.4453057213202769 * z * (xx - yy),
                0.59004358992664352 * x * (-xx + 3.0 * yy)]
    return torch.stack(out, dim=-1)
