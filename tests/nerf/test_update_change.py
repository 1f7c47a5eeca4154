"""The change mask of a new view against the old room (nerf/update/change.py, issue 20): known
answers for the robust parts, then a synthetic room changed by io.synthetic edits, compared
with the exact render of the old room at the new cameras (the ideal old field) and against a tiny
trained field: the mask matches the generator's changed pixels, and no change under a 10 %
exposure / white-balance change finds almost nothing."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.io.geometry import z_to_distance
from cloudstudio.io.synthetic import Move, Remove, render_views, room_from_gt
from cloudstudio.nerf.update.change import (ChangeConfig, change_mask, changed_fraction, cleanup,
                                            fit_colour_map, hysteresis, robust_threshold)

from helpers.update_rooms import new_capture, old_project

GAIN = (1.1, 1.0, 0.92)  # exposure +10 % in red, white balance towards red


def test_robust_threshold_known_answer() -> None:
    # median 2, |v - 2| = 2 1 0 1 98 -> MAD 1 -> 2 + 2 * 1.4826 * 1 = 4.9652
    assert robust_threshold(np.array([0.0, 1, 2, 3, 100]), 2.0, 0.0) == pytest.approx(4.9652)
    assert robust_threshold(np.zeros(10), 6.0, 0.08) == 0.08  # the floor when MAD is 0
    assert robust_threshold(np.array([]), 6.0, 0.5) == 0.5


def test_colour_map_is_recovered_despite_a_changed_fifth() -> None:
    rng = np.random.default_rng(0)
    old = rng.uniform(0.1, 0.8, (60, 80, 3)).astype(np.float32)
    A = np.array([[1.1, 0.02, 0.0, 0.01], [0.0, 0.95, 0.03, -0.02], [0.01, 0.0, 0.9, 0.03]])
    new = (old.reshape(-1, 3) @ A[:, :3].T + A[:, 3]).reshape(old.shape)
    new[:12] = rng.uniform(0, 1, (12, 80, 3))  # 20 % of the rows changed
    got = fit_colour_map(old, new, np.ones((60, 80), bool), rounds=3)
    np.testing.assert_allclose(got, A, atol=1e-4)  # plain least squares is off by ~0.1 here


def test_hysteresis_and_cleanup() -> None:
    strong = np.zeros((40, 40), bool)
    weak = np.zeros((40, 40), bool)
    weak[5:15, 5:15] = True  # a weak region with one strong pixel: kept whole
    strong[10, 10] = True
    weak[25:35, 25:35] = True  # a weak region with none: dropped
    grown = hysteresis(strong, weak)
    assert grown[5:15, 5:15].all() and grown.sum() == 100
    noisy = grown.copy()
    noisy[30, 2] = True  # a speck: removed by the opening
    cfg = ChangeConfig(open_px=1, close_px=1, min_region_fraction=0.01)
    assert cleanup(noisy, cfg).sum() == cleanup(grown, cfg).sum()
    assert not cleanup(noisy, cfg)[30, 2]


def test_sparse_depth_flags_a_change_colour_cannot_see() -> None:
    # same colours, but a patch of depth observations 40 % nearer: only depth can tell
    rng = np.random.default_rng(1)
    img = rng.uniform(0.2, 0.8, (48, 64, 3)).astype(np.float32)
    old_depth = np.full((48, 64), 3.0, np.float32)
    new_depth = np.full((48, 64), np.nan, np.float32)
    new_depth[::4, ::4] = 3.0 + rng.normal(0, 0.01, (12, 16))  # agreeing observations
    new_depth[20:30:2, 30:40:2] = 1.8  # 25 disagreeing ones in a 10 x 10 patch
    cfg = ChangeConfig(min_region_fraction=0.0)
    ch = change_mask(img, img, old_depth, np.ones((48, 64)), new_depth, cfg)
    assert ch.depth_changed == 25
    # the patch and the depth_radius_px = 3 discs round its observations, nothing elsewhere
    assert ch.mask[20:30, 30:40].mean() > 0.9 and ch.mask.sum() <= (10 + 2 * 3) ** 2
    assert not ch.mask[:15].any() and not ch.mask[:, :25].any()
    assert not change_mask(img, img, old_depth, np.ones((48, 64)), None, cfg).mask.any()


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    base = tmp_path_factory.mktemp("change")
    files, proj = old_project(base)
    return base, files, proj


def _iou(pred: np.ndarray, gt: np.ndarray) -> float:
    return float((pred & gt).sum() / max(1, (pred | gt).sum()))


def _exact_changes(base, gt_json, name, edit, gain):
    new = new_capture(base / name, gt_json, n=6, seed=5, edit=edit, gain=gain)
    old = render_views(room_from_gt(gt_json), new.c2w, new.intr)  # the ideal old field
    changes = [change_mask(new.rgb[i], old.rgb[i], z_to_distance(old.depth[i], new.intr),
                           (old.depth[i] > 0).astype(np.float32)) for i in range(len(new.c2w))]
    return new, changes


MOVE = np.eye(4)
MOVE[:3, 3] = [0.0, -0.5, 0.0]  # slide the chair 0.5 m along the floor
EDITS = {"remove-chair": Remove(2), "move-chair": Move(2, MOVE), "remove-shelf": Remove(7)}


@pytest.mark.parametrize("name", sorted(EDITS))
def test_mask_matches_the_changed_pixels(room, name: str) -> None:
    base, files, _proj = room
    new, changes = _exact_changes(base, files.gt, name, EDITS[name], GAIN)
    pred = np.array([c.mask for c in changes])
    iou = _iou(pred, new.changed)
    print(f"{name}: IoU {iou:.3f}, changed {pred.mean():.4f} (truth {new.changed.mean():.4f})")
    # measured (exact old renders, 160x120, 6 views, exposure change): IoU 0.71 remove chair,
    # 0.78 move chair, 0.81 remove shelf; the misses are a 1-2 px rim round the objects (the
    # residual's blur), so the share predicted runs 20-30 % high at this small size
    assert iou >= 0.68, iou
    assert abs(changed_fraction(changes) - new.changed.mean()) < 0.5 * new.changed.mean()


def test_no_change_under_an_exposure_change_finds_almost_nothing(room) -> None:
    base, files, _proj = room
    new, changes = _exact_changes(base, files.gt, "none", None, GAIN)
    frac = changed_fraction(changes)
    print(f"no change, gain {GAIN}: changed {frac:.4%}")
    assert frac <= 0.01, frac
    for c in changes:  # the colour map took the gain: diagonal ~ GAIN
        np.testing.assert_allclose(np.diag(c.colour_map[:, :3]), GAIN, atol=0.03)


def test_change_masks_render_the_field_at_the_registered_poses(room) -> None:
    # plumbing of the field path: register a second walk, render a (2-step) field at each new
    # pose, one mask per registered frame with the frames' sparse depth; progress and cancel
    import threading

    from cloudstudio.io.register import register_source
    from cloudstudio.nerf.render_api import TrainedModel
    from cloudstudio.nerf.training import build_trainer
    from cloudstudio.nerf.update.change import change_masks

    from helpers.training import tiny_config
    base, files, proj = room
    new = new_capture(base / "walk-shelf", files.gt, n=6, seed=5, edit=Remove(7), gain=GAIN)
    reg = register_source(proj, new.folder, base / "work-shelf")
    assert reg.registered == 6
    trainer = build_trainer(proj, tiny_config(max_steps=2), plan=None)
    tm = TrainedModel.from_trainer(trainer)
    done: list[int] = []
    changes = change_masks(tm, reg, progress=lambda d, t: done.append(d))
    assert done == [1, 2, 3, 4, 5, 6] and len(changes) == 6
    for c in changes:
        assert c.mask.shape == (120, 160) and c.mask.dtype == bool
        assert c.depth_changed is not None and np.isfinite(c.threshold)
    stop = threading.Event()
    stop.set()
    assert change_masks(tm, reg, cancel=stop) is None
