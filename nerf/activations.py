"""Truncated exponential activation for densities (instant-ngp / nerfstudio ``trunc_exp``).

Forward is ``exp(x)``; backward uses ``exp(clamp(x, max=15))`` so a huge pre-activation (a hash
grid can emit one early in training) gives a large but finite gradient instead of inf/NaN.
Hand-written because torch has no such op; it is a custom autograd Function.
"""

from __future__ import annotations

import torch

_GRAD_CLAMP = 15.0


class _TruncExp(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor) -> torch.Tensor:  # type: ignore[override]
        (x,) = ctx.saved_tensors
        return grad_out * torch.exp(torch.clamp(x, max=_GRAD_CLAMP))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """exp(x) with the gradient exp(min(x, 15)); any shape."""
    return _TruncExp.apply(x)
