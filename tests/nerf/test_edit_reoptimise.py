"""The masked re-optimisation (nerf.edit.reoptimise) on a tiny untrained model and a stand-in ray
set (two 16x16 views looking down +z): changed pixels move to their targets, the region to
empty loses its density, the budgets, cancel and bad input."""

from __future__ import annotations

import threading

import pytest
import torch
from cloudstudio.nerf.data import RayBatch
from cloudstudio.nerf.edit.reoptimise import ChangedPixels, ReoptConfig, reoptimise
from cloudstudio.nerf.model import NerfactoModel, render_in_chunks
from helpers.training import tiny_config

SIDE = 16


class _Views:
    """Two 16x16 pinhole views at z = -1 looking along +z, grey images (what RayDataset offers
    the re-optimisation: num_pixels and rays_of_pixels)."""

    num_pixels = 2 * SIDE * SIDE

    def rays_of_pixels(self, flat: torch.Tensor) -> RayBatch:
        cam = flat // (SIDE * SIDE)
        local = flat % (SIDE * SIDE)
        u = ((local % SIDE).float() + 0.5) / SIDE - 0.5
        v = ((local // SIDE).float() + 0.5) / SIDE - 0.5
        d = torch.stack([u * 0.6, v * 0.6, torch.ones_like(u)], -1)
        d = d / d.norm(dim=-1, keepdim=True)
        o = torch.stack([cam.float() * 0.2 - 0.1, torch.zeros_like(u), torch.full_like(u, -1.0)], -1)
        return RayBatch(o, d, cam, torch.full((len(flat), 3), 0.5), None)


def _model() -> NerfactoModel:
    torch.manual_seed(0)
    cfg = tiny_config().model
    cfg.train_num_rays_per_batch = 64
    return NerfactoModel(cfg, num_images=2)


def _changed() -> ChangedPixels:
    flat = torch.arange(0, 64)
    return ChangedPixels(flat, torch.tensor([[0.9, 0.1, 0.1]]).expand(64, 3).clone(), torch.full((64,), 1.5))


def _empty() -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    return torch.rand(2000, 3, generator=g) * 0.3 - 0.15  # a 30 cm cube round the origin


def _rgb(model, data, flat) -> torch.Tensor:
    b = data.rays_of_pixels(flat)
    return render_in_chunks(model, model.make_rays(b.origins, b.directions, None)).rgb


def test_changed_pixels_move_to_their_targets_and_the_region_empties() -> None:
    data, changed, empty = _Views(), _changed(), _empty()
    # an untrained field: all its density is faint, and its geometry no anchor
    cfg = ReoptConfig(max_steps=25, empty_batch=512, lr=1e-2, empty_threshold=0.0, changed_fraction=0.5,
                      anchor_depth_mult=0.0)
    kept, emptied = _model(), _model()  # the same start (seeded)
    err0 = (_rgb(emptied, data, changed.flat) - changed.rgb).abs().mean()
    reoptimise(kept, data, changed, None, cfg)
    result = reoptimise(emptied, data, changed, empty, cfg)
    assert result.steps == 25 and result.reason == "max_steps" and result.changed_pixels == 64
    assert not emptied.training
    # the changed rays cross the cube on their way to a depth of 1.5 m: fitting them alone puts
    # density there; the emptying term keeps it out
    with torch.no_grad():
        dens_kept, dens_emptied = kept.field.density(empty)[0].mean(), emptied.field.density(empty)[0].mean()
    assert dens_emptied < 0.5 * dens_kept, (dens_kept, dens_emptied)
    err1 = (_rgb(emptied, data, changed.flat) - changed.rgb).abs().mean()
    assert err1 < 0.7 * err0, (err0, err1)


def test_budgets_cancel_and_progress() -> None:
    data, changed = _Views(), _changed()
    seen = []
    r = reoptimise(_model(), data, changed, None, ReoptConfig(max_steps=3), progress=seen.append)
    assert (r.steps, r.reason) == (3, "max_steps") and [p.step for p in seen] == [1, 2, 3]
    assert all(p.eta_seconds >= 0 and p.max_steps == 3 for p in seen)
    r = reoptimise(_model(), data, changed, None, ReoptConfig(max_steps=50, max_seconds=0.0))
    assert (r.steps, r.reason) == (0, "time_budget")
    stop = threading.Event()
    stop.set()
    r = reoptimise(_model(), data, changed, None, ReoptConfig(max_steps=50), cancel=stop)
    assert (r.steps, r.reason) == (0, "cancelled")
    empty = ChangedPixels(torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3), torch.zeros(0))
    assert reoptimise(_model(), data, empty).reason == "nothing_changed"


def test_bad_input_is_refused_before_any_step() -> None:
    model, data = _model(), _Views()
    before = {k: v.clone() for k, v in model.state_dict().items() if torch.is_tensor(v)}
    with pytest.raises(ValueError, match="changed_fraction"):
        reoptimise(model, data, _changed(), None, ReoptConfig(changed_fraction=1.0))
    with pytest.raises(ValueError, match="finite"):
        reoptimise(model, data, _changed(), torch.full((4, 3), float("nan")))
    with pytest.raises(ValueError, match="finite"):
        ChangedPixels(torch.arange(2), torch.zeros(2, 3), torch.tensor([1.0, float("inf")]))
    with pytest.raises(ValueError, match="flat"):
        ChangedPixels(torch.arange(2), torch.zeros(3, 3), torch.zeros(2))
    after = model.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)
