"""The error-guided pixel sampler: its draws, its running error map against a plain loop, its state."""

from __future__ import annotations

import math

import pytest
import torch
from cloudstudio.nerf import pixel_sampler
from cloudstudio.nerf.pixel_sampler import ErrorMap, reference_block_means


def test_before_any_update_every_draw_is_uniform() -> None:
    m = ErrorMap(1000, block_px=10, fraction=0.5)
    g = torch.Generator().manual_seed(0)
    px = m.draw(20000, g)
    assert px.shape == (20000,) and px.dtype == torch.int64
    assert int(px.min()) >= 0 and int(px.max()) < 1000
    counts = torch.bincount(px // 100, minlength=10).float()  # ten equal bins
    assert float(counts.min()) > 0.9 * 2000 and float(counts.max()) < 1.1 * 2000


def test_update_matches_the_reference_loop() -> None:
    g = torch.Generator().manual_seed(1)
    m = ErrorMap(997, block_px=16, fraction=0.5, ema=0.25)
    pixels = torch.randint(0, 997, (300,), generator=g)
    err = torch.rand(300, generator=g)
    m.update(pixels, err)
    ref = reference_block_means(pixels.tolist(), err.tolist(), 16)
    first = sum(ref.values()) / len(ref)  # unseen blocks start at the first batch's mean
    for b in range(m.num_blocks):
        want = 0.75 * first + 0.25 * ref[b] if b in ref else first
        assert math.isclose(float(m.error[b]), want, rel_tol=1e-5), b
    # a second batch folds into the running values
    before = m.error.clone()
    p2, e2 = torch.randint(0, 997, (200,), generator=g), torch.rand(200, generator=g)
    m.update(p2, e2)
    ref2 = reference_block_means(p2.tolist(), e2.tolist(), 16)
    for b in range(m.num_blocks):
        want = 0.75 * float(before[b]) + 0.25 * ref2[b] if b in ref2 else float(before[b])
        assert math.isclose(float(m.error[b]), want, rel_tol=1e-5), b


def test_guided_draws_follow_the_error() -> None:
    m = ErrorMap(1600, block_px=16, fraction=0.5, ema=1.0)
    m.update(torch.arange(1600), torch.full((1600,), 1e-4))
    hot = torch.arange(7 * 16, 8 * 16)  # block 7 errs 1000x more than any other
    m.update(hot, torch.full((16,), 0.1))
    px = m.draw(40000, torch.Generator().manual_seed(2))
    share = float(((px // 16) == 7).float().mean())
    # half the draws are guided: 0.1 / (0.1 + 99 * 1e-4) of them land in block 7; plus 1/100 of the rest
    want = 0.5 * 0.1 / (0.1 + 99e-4) + 0.5 / 100
    assert abs(share - want) < 0.02, (share, want)
    inside = px[(px // 16) == 7]
    assert len(torch.unique(inside)) == 16  # every pixel of the block is drawn, not only its first


def test_non_finite_errors_are_ignored_and_the_last_block_stays_in_range() -> None:
    m = ErrorMap(100, block_px=16)  # 7 blocks; the last holds pixels 96..99 only
    m.update(torch.tensor([0, 1, 99]), torch.tensor([float("nan"), 0.2, float("inf")]))
    assert m.started and torch.isfinite(m.error).all()
    assert math.isclose(float(m.error[0]), 0.2, rel_tol=1e-6)
    m.error.zero_()
    m.error[6] = 1.0
    m.fraction = 1.0
    px = m.draw(500, torch.Generator().manual_seed(3))
    assert int(px.min()) >= 96 and int(px.max()) <= 99


def test_state_round_trip_and_mismatch() -> None:
    a = ErrorMap(500, block_px=8)
    a.update(torch.arange(0, 500, 3), torch.rand(167, generator=torch.Generator().manual_seed(4)))
    b = ErrorMap(500, block_px=8)
    b.load_state_dict(a.state_dict())
    assert b.started and torch.equal(a.error, b.error)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    assert torch.equal(a.draw(64, g1), b.draw(64, g2))
    with pytest.raises(ValueError, match="does not fit"):
        ErrorMap(500, block_px=16).load_state_dict(a.state_dict())


def test_blocks_grow_to_stay_under_multinomials_limit(monkeypatch) -> None:
    monkeypatch.setattr(pixel_sampler, "MAX_BLOCKS", 100)
    m = ErrorMap(10_000, block_px=16)
    assert m.block_px == 100 and m.num_blocks == 100


@pytest.mark.parametrize("kw", [{"num_pixels": 0}, {"block_px": 0}, {"fraction": 1.5}, {"ema": 0.0}])
def test_bad_settings_are_refused(kw) -> None:
    args = {"num_pixels": 10, **kw}
    with pytest.raises(ValueError):
        ErrorMap(**args)
