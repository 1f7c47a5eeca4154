"""Learning-rate schedule known answers and optimiser construction."""

from __future__ import annotations

import math

import torch

from cloudstudio.nerf.config import OptimConfig, OptimizerGroupConfig, preset
from cloudstudio.nerf.optim import build_optimizers, lr_at


def test_exponential_decay_known_answers() -> None:
    g = OptimizerGroupConfig()  # 1e-2 -> 1e-4 over 200k steps
    assert math.isclose(lr_at(0, g), 1e-2)
    # half way: geometric mean sqrt(1e-2 * 1e-4) = 1e-3
    assert math.isclose(lr_at(100000, g), 1e-3, rel_tol=1e-12)
    assert math.isclose(lr_at(10**6, g), 1e-4)
    assert lr_at(5, OptimizerGroupConfig(lr_final=None)) == 1e-2


def test_build_optimizers_uses_groups_and_schedules() -> None:
    a, b = torch.nn.Parameter(torch.zeros(2)), torch.nn.Parameter(torch.zeros(3))
    cfg = preset("big").optim
    opts = build_optimizers({"fields": [a], "proposal_networks": [b], "camera_opt": []}, cfg)
    assert set(opts) == {"fields", "proposal_networks"}  # empty group skipped
    assert isinstance(opts["fields"][0], torch.optim.RAdam)
    opt, sched = opts["fields"]
    for _ in range(25000):  # half of nerfacto-big's 50k decay steps
        opt.step()
        sched.step()
    assert math.isclose(opt.param_groups[0]["lr"], 1e-3, rel_tol=1e-9)
    assert opts["proposal_networks"][0].param_groups[0]["eps"] == 1e-15
    assert isinstance(build_optimizers({"fields": [a]}, OptimConfig())["fields"][0], torch.optim.Adam)
