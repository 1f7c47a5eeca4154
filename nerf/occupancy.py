"""Occupancy grid: skip samples in empty space, in training and in rendering (instant-ngp / nerfacc).

A (R, R, R) grid of densities over the field's unit cube [0, 1]^3 (the hash grid's coordinates,
after contraction or the AABB map), cell (i, j, k) = [i/R, (i+1)/R) x ... (x indexes axis 0).
A sample whose cell's stored density is <= min(``threshold`` (per model unit), the grid's mean
density) is not evaluated: its density and colour are exactly 0. Numerics: skipping densities below sigma_t changes the
transmittance of a ray that crosses L model units of skipped space by at most 1 - exp(-sigma_t L)
(0.01 per unit over a 2.2-unit room: <= 2.2 %, and only where the field itself is that thin).

Update (``update(density_fn, step)``, called by the model's after-step callback every
``update_every`` steps from ``warmup_steps`` on): all cells decay by ``decay``, then
``cells_per_update`` random cells (every cell at the first update) take max(decayed, density at one
jittered point in the cell). Cells start occupied (no skipping before the first update). The
random cells come from a generator seeded by the step, so a resumed run updates exactly like an
uninterrupted one; the grid is a buffer and travels in the state dict.
Hand-written rather than nerfacc's OccGridEstimator: nerfacc needs CUDA; this is ~100 lines of torch.
Shapes: positions (n, 3) in [0, 1]; masks (n,) bool. Thread affinity: the training thread.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from cloudstudio.nerf.config import OccupancyConfig

EVAL_CHUNK = 1 << 16


class OccupancyGrid(nn.Module):
    def __init__(self, cfg: OccupancyConfig) -> None:
        super().__init__()
        if cfg.resolution < 1 or not 0 < cfg.decay <= 1:
            raise ValueError(f"bad occupancy grid resolution {cfg.resolution} / decay {cfg.decay}")
        self.cfg = cfg
        r = cfg.resolution
        self.register_buffer("density", torch.full((r, r, r), float("inf")))
        self.register_buffer("updates", torch.zeros((), dtype=torch.int64))
        self.register_buffer("occupied_grid", torch.ones((r, r, r), dtype=torch.bool))  # (R, R, R)

    def _refresh(self) -> None:
        # nerfacc's rule: never a threshold above the mean density, so a young field whose
        # density is still uniformly low is not declared empty everywhere (and frozen so)
        thr = min(self.cfg.threshold, float(self.density.mean()))
        self.occupied_grid.copy_(self.density > thr)

    def occupied_fraction(self) -> float:
        return float(self.occupied_grid.float().mean())

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        """(n,) bool: is the cell of each unit-cube position x (n, 3) occupied (outside: False)."""
        r = self.cfg.resolution
        inside = ((x >= 0) & (x <= 1)).all(dim=-1)
        ijk = torch.clamp((x * r).long(), 0, r - 1)
        flat = (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]
        return self.occupied_grid.reshape(-1)[flat] & inside

    def due(self, step: int) -> bool:
        c = self.cfg
        return c.enabled and step >= c.warmup_steps and (step - c.warmup_steps) % max(c.update_every, 1) == 0

    @torch.no_grad()
    def update(self, density_fn: Callable[[torch.Tensor], torch.Tensor], step: int) -> None:
        """Refresh the grid from ``density_fn`` (unit-cube positions (n, 3) -> densities (n,))."""
        c, r = self.cfg, self.cfg.resolution
        gen = torch.Generator().manual_seed(1_000_003 + step)
        n_cells = r**3
        if int(self.updates) == 0 or c.cells_per_update >= n_cells:
            cells = torch.arange(n_cells)
        else:
            cells = torch.randint(0, n_cells, (c.cells_per_update,), generator=gen)
        ijk = torch.stack([cells // (r * r), (cells // r) % r, cells % r], dim=-1).float()
        x = (ijk + torch.rand(ijk.shape, generator=gen)) / r
        dev = self.density.device
        fresh = torch.cat([density_fn(x[i:i + EVAL_CHUNK].to(dev)).float()
                           for i in range(0, len(x), EVAL_CHUNK)])
        flat = self.density.reshape(-1)
        if int(self.updates) == 0:
            flat.zero_()
        else:
            flat.mul_(c.decay)
        flat.scatter_reduce_(0, cells.to(dev), torch.nan_to_num(fresh, nan=float("inf")), reduce="amax")
        self.updates += 1
        self._refresh()


def masked_eval(keep: torch.Tensor, fn: Callable[..., torch.Tensor | tuple], *inputs: torch.Tensor):
    """fn(*inputs[keep]) scattered back into zeros of the full length (n, ...); differentiable.
    ``fn`` returns one tensor or a tuple of tensors, each with the kept rows first."""
    idx = torch.nonzero(keep, as_tuple=True)[0]
    out = fn(*(t[idx] for t in inputs))
    single = isinstance(out, torch.Tensor)
    outs = (out,) if single else out
    full = tuple(torch.zeros((keep.shape[0], *o.shape[1:]), dtype=o.dtype, device=o.device).index_put((idx,), o)
                 for o in outs)
    return full[0] if single else full
