"""Occupancy grid: a known occupied box is marked and empty space is skipped; skipping changes
nothing where everything is occupied (reference: the model without a grid)."""

from __future__ import annotations

import torch
from cloudstudio.nerf.config import HashGridConfig, OccupancyConfig, ProposalNetConfig, preset
from cloudstudio.nerf.model import NerfactoModel
from cloudstudio.nerf.occupancy import OccupancyGrid, masked_eval


def _box_density(x: torch.Tensor) -> torch.Tensor:
    """5 per unit inside [0.25, 0.5)^3, 0 elsewhere."""
    inside = ((x >= 0.25) & (x < 0.5)).all(dim=-1)
    return inside.float() * 5.0


def test_a_known_box_is_marked_and_the_rest_is_empty() -> None:
    grid = OccupancyGrid(OccupancyConfig(enabled=True, resolution=16, warmup_steps=0, update_every=1))
    assert grid.occupied(torch.rand(100, 3)).all()  # before the first update nothing is skipped
    grid.update(_box_density, step=0)
    # cells 4..7 of 16 on each axis span exactly [0.25, 0.5): 4^3 = 64 of 4096 cells
    assert grid.occupied_fraction() == 64 / 4096
    occ = grid.occupied_grid
    assert occ[4:8, 4:8, 4:8].all() and int(occ.sum()) == 64
    pts = torch.tensor([[0.3, 0.3, 0.3], [0.49, 0.26, 0.4], [0.7, 0.3, 0.3], [0.1, 0.1, 0.1], [1.2, 0.3, 0.3]])
    assert grid.occupied(pts).tolist() == [True, True, False, False, False]
    # later partial updates decay the box (5 -> 4.75) but keep it: max(decayed, fresh)
    grid.cfg.cells_per_update = 100
    grid.update(_box_density, step=1)
    assert float(grid.density[5, 5, 5]) >= 5.0 * 0.95 - 1e-6 and int(grid.occupied_grid.sum()) == 64


def test_update_schedule_and_young_fields_are_not_emptied() -> None:
    grid = OccupancyGrid(OccupancyConfig(enabled=True, resolution=8, warmup_steps=10, update_every=4))
    assert [s for s in range(25) if grid.due(s)] == [10, 14, 18, 22]
    # a field of uniform density 0.001 (below the 0.01 threshold) is not declared empty:
    # the threshold never exceeds the mean density (nerfacc's rule)
    grid.update(lambda x: torch.full((x.shape[0],), 0.001) + 1e-4 * x[:, 0], step=10)
    assert 0.3 < grid.occupied_fraction() < 0.7  # cells above the mean stay
    grid.update(lambda x: torch.full((x.shape[0],), float("nan")), step=14)
    assert grid.occupied_fraction() == 1.0  # NaN densities count as occupied (never skip on garbage)


def test_masked_eval_matches_full_evaluation_with_gradients() -> None:
    torch.manual_seed(0)
    lin = torch.nn.Linear(3, 2).double()
    x = torch.randn(50, 3, dtype=torch.float64, requires_grad=True)
    keep = torch.rand(50) > 0.4
    got = masked_eval(keep, lin, x)
    ref = lin(x) * keep[:, None]
    torch.testing.assert_close(got, ref)
    g1 = torch.autograd.grad(got.sum(), lin.weight)[0]
    g2 = torch.autograd.grad(ref.sum(), lin.weight)[0]
    torch.testing.assert_close(g1, g2)
    empty = masked_eval(torch.zeros(5, dtype=torch.bool), lin, x[:5])
    assert empty.shape == (5, 2) and float(empty.detach().abs().sum()) == 0.0


def _tiny_model(occupancy: bool) -> NerfactoModel:
    cfg = preset("cpu-fast")
    cfg.field.grid = HashGridConfig(num_levels=4, log2_hashmap_size=10, base_res=8, max_res=32)
    cfg.field.hidden_dim = cfg.field.hidden_dim_color = 16
    cfg.proposal_nets = (ProposalNetConfig(num_levels=2, log2_hashmap_size=8, max_res=16, hidden_dim=8),) * 2
    cfg.sampler.num_proposal_samples_per_ray = (16, 8)
    cfg.sampler.num_nerf_samples_per_ray = 8
    cfg.scene_contraction = "none"
    cfg.occupancy = OccupancyConfig(enabled=occupancy, resolution=8, warmup_steps=0)
    torch.manual_seed(3)
    return NerfactoModel(cfg, num_images=2, aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])).eval()


def test_skipping_renders_like_the_reference_where_occupied_and_skips_empty_cells() -> None:
    ref, occ = _tiny_model(False), _tiny_model(True)
    occ.load_state_dict(ref.state_dict(), strict=False)
    o = torch.zeros(64, 3)
    d = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    rays = ref.make_rays(o, d)
    occ.occupancy.update(lambda x: torch.full((x.shape[0],), 1e3), step=0)  # everything occupied
    a, b = ref(rays), occ(rays)
    torch.testing.assert_close(b.rgb, a.rgb)
    torch.testing.assert_close(b.depth, a.depth)
    # mark only the half x < 0 (grid x < 0.5) occupied: the field sees no sample of the other half
    occ.occupancy.density.zero_()
    occ.occupancy.density[:4] = 1e3
    occ.occupancy._refresh()
    seen = []
    real = occ.field.forward

    def spy(pos, dirs, cams=None):
        seen.append(pos.detach().clone())
        return real(pos, dirs, cams)
    occ.field.forward = spy
    occ(rays)
    assert seen and all(bool((p[:, 0] < 1e-6).all()) for p in seen)
    assert sum(len(p) for p in seen) < 64 * 8  # fewer field evaluations than samples
