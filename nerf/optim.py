"""Optimisers and learning-rate schedules from ``OptimConfig`` (nerfstudio's per-group setup).

Each named parameter group ("fields", "proposal_networks", "camera_opt") gets its own
optimiser (Adam or RAdam, with the group's lr/eps/weight decay) and nerfstudio's
ExponentialDecayScheduler without warm-up: lr(step) = exp((1 - t) ln lr + t ln lr_final),
t = clip(step / max_steps, 0, 1); ``lr_final=None`` keeps lr constant.
"""

from __future__ import annotations

import math

import torch

from cloudstudio.nerf.config import OptimConfig, OptimizerGroupConfig


def lr_at(step: int, group: OptimizerGroupConfig) -> float:
    """Learning rate of ``group`` at ``step`` (0-based)."""
    if group.lr_final is None:
        return group.lr
    t = min(max(step / max(group.max_steps, 1), 0.0), 1.0)
    return math.exp((1 - t) * math.log(group.lr) + t * math.log(group.lr_final))


def build_optimizers(param_groups: dict[str, list[torch.nn.Parameter]], cfg: OptimConfig
                     ) -> dict[str, tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]]:
    """One (optimiser, scheduler) per non-empty group; call scheduler.step() after optimiser.step()."""
    out = {}
    for name, params in param_groups.items():
        params = [p for p in params if p.requires_grad]
        if not params:
            continue
        g: OptimizerGroupConfig = getattr(cfg, name)
        cls = torch.optim.Adam if g.optimizer == "adam" else torch.optim.RAdam
        # fused: one kernel per group instead of ~10 elementwise passes over every table (the
        # unfused Adam step was ~15 % of a cpu-fast step here; same update rule)
        fused = cls is torch.optim.Adam and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in params)
        opt = cls(params, lr=g.lr, eps=g.eps, weight_decay=g.weight_decay, **({"fused": True} if fused else {}))
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step, g=g: lr_at(step, g) / g.lr)
        out[name] = (opt, sched)
    return out
