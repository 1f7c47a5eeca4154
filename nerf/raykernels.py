"""Fused CPU kernels (nerf/csrc/raykernels.cpp) for the sampler and the field's input mapping.

Each replaces a chain of small torch ops with one pass over the rays (points), forward only; the
torch code is the reference and stays the path for CUDA, gradients and machines without a
compiler. ``usable(*tensors)`` says whether the kernels take these inputs: the extension loaded
(nerf/hashgrid_cpp.py builds both into one module), every tensor a CPU float32/float64 tensor of
one dtype that needs no gradient (autograd is off or none of them requires grad), and the
kernel switch (nerf/kernels.py) on "fast".

Why: a cpu-fast 80x60 render ran ~130 small torch ops per 1024-ray chunk in the sampler alone;
each is a separate OpenMP fork/join and memory pass, and on a shared 2-core machine every join
waits for a preempted thread (bench/nerf.py render_times measures the effect).

Functions (shapes as the torch references in samplers.py / render.py / fields.py):
  ``invert_cdf(bins (R, S+1), weights (R, S), u (R, B), padding, eps) -> (R, B)`` sorted bins;
  ``render_weights(density, deltas (..., S), tau_max) -> (..., S)``;
  ``spatial(positions (n, 3), mode "linf"|"l2"|"none", aabb (2, 3)) -> (x (n, 3), inside (n,))``.
"""

from __future__ import annotations

import torch

from cloudstudio.nerf import hashgrid_cpp, kernels

_MODES = {"linf": 0, "l2": 1, "none": 2}


def usable(*tensors: torch.Tensor) -> bool:
    """True when the fused kernels can take ``tensors`` (see the module docstring)."""
    first = tensors[0]
    if not kernels.fast():
        return False
    if first.device.type != "cpu" or first.dtype not in (torch.float32, torch.float64):
        return False
    grad = torch.is_grad_enabled()
    for t in tensors:
        if t.device.type != "cpu" or t.dtype != first.dtype or (grad and t.requires_grad):
            return False
    return hashgrid_cpp.load_extension() is not None


def invert_cdf(bins: torch.Tensor, weights: torch.Tensor, u: torch.Tensor, padding: float, eps: float
               ) -> torch.Tensor:
    """pdf_bins' resampling at the given u (R, B); see nerf/samplers.py pdf_bins."""
    ext = hashgrid_cpp.load_extension()
    return ext.pdf_bins(bins.contiguous(), weights.contiguous(), u.contiguous(), float(padding), float(eps))


def render_weights(density: torch.Tensor, deltas: torch.Tensor, tau_max: float) -> torch.Tensor:
    """Weights (..., S) as nerf/render.py weights_and_transmittance."""
    return hashgrid_cpp.load_extension().render_weights(density.contiguous(), deltas.contiguous(), float(tau_max))


def spatial(positions: torch.Tensor, mode: str, aabb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(x * inside (n, 3), inside (n,) bool) as nerf/fields.py _Spatial.forward."""
    x, inside = hashgrid_cpp.load_extension().spatial(positions.contiguous(), _MODES[mode], aabb.cpu())
    return x, inside
