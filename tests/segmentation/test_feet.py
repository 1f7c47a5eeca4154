"""Feet: a standing thing's low base is taken back from the floor; raised floor touching no thing stays."""

from __future__ import annotations

import numpy as np
from cloudstudio.segmentation.feet import FeetConfig, grow_feet


def _disc(cx, cy, r, z, step, rng, noise=0.0):
    g = np.arange(-r, r + 1e-9, step)
    x, y = np.meshgrid(g, g)
    keep = x ** 2 + y ** 2 <= r ** 2
    p = np.stack([x[keep] + cx, y[keep] + cy, np.full(keep.sum(), z)], 1)
    p[:, 2] += rng.normal(0, noise, len(p)) if noise else 0
    return p


def _scene():
    """Floor (2 x 2 m, heights N(0, 0.5 cm)) with a lamp's 3 cm base disc under a pole, a raised
    rug far from anything, and a box standing on the floor with no base."""
    rng = np.random.default_rng(0)
    s = 0.02
    g = np.arange(-1, 1, s)
    x, y = np.meshgrid(g, g)
    floor = np.stack([x.ravel(), y.ravel(), rng.normal(0, 0.005, x.size)], 1)
    away = lambda p, c, r: np.hypot(p[:, 0] - c[0], p[:, 1] - c[1]) > r  # noqa: E731
    floor = floor[away(floor, (-0.5, -0.5), 0.17) & away(floor, (0.5, 0.5), 0.3)]
    disc = _disc(-0.5, -0.5, 0.16, 0.03, s, rng, 0.003)
    rug = _disc(0.5, 0.5, 0.3, 0.03, s, rng, 0.003)
    zz = np.arange(0.04, 1.3, s)
    pole = np.stack([np.full_like(zz, -0.5), np.full_like(zz, -0.5), zz], 1)
    bx = np.arange(0.3, 0.7, s)
    X, Z = np.meshgrid(bx, np.arange(0.0, 0.4, s))
    box = np.stack([X.ravel(), np.full(X.size, -0.6), Z.ravel()], 1)  # one face of a box at y = -0.6
    pts = np.concatenate([floor, disc, rug, pole, box])
    n = np.cumsum([0, len(floor), len(disc), len(rug), len(pole), len(box)])
    idx = [np.arange(n[k], n[k + 1]) for k in range(5)]
    return pts, idx, s


def _up_normals(pts):
    return np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def test_a_lamps_base_joins_the_lamp_and_a_rug_stays_floor() -> None:
    pts, (floor, disc, rug, pole, box), s = _scene()
    floor_idx = np.concatenate([floor, disc, rug])  # stuff took the disc and the rug (2-voxel band)
    feet = grow_feet(pts, _up_normals(pts), floor_idx, [pole, box], np.array([0, 0, 1.0]), 0.0, s)
    lamp_feet, box_feet = set(feet[0].tolist()), set(feet[1].tolist())
    assert len(lamp_feet & set(disc.tolist())) > 0.9 * len(disc)
    assert not lamp_feet & set(rug.tolist()) and not box_feet & set(rug.tolist())
    assert len((lamp_feet | box_feet) & set(floor.tolist())) < 0.01 * len(floor)  # 3 sigma: few strays


def test_disabled_or_without_things_nothing_moves() -> None:
    pts, (floor, disc, rug, pole, box), s = _scene()
    floor_idx = np.concatenate([floor, disc, rug])
    up = np.array([0, 0, 1.0])
    off = grow_feet(pts, _up_normals(pts), floor_idx, [pole, box], up, 0.0, s, FeetConfig(enabled=False))
    assert all(len(f) == 0 for f in off)
    assert grow_feet(pts, _up_normals(pts), floor_idx, [], up, 0.0, s) == []
    far = grow_feet(pts, _up_normals(pts), floor_idx, [pole[pts[pole, 2] > 0.5]], up, 0.0, s)  # nothing low: no contact
    assert len(far[0]) == 0


def _sloped_base_scene():
    """A base whose fused rim slopes from 3 cm (r = 0.10 m) down to 1.2 cm (r = 0.16 m) and with a
    fifth of its top sunk to 1.2 cm: under the 3-sigma raise (sigma 0.5 cm), above 1 sigma."""
    pts, (floor, disc, rug, pole, box), s = _scene()
    rng = np.random.default_rng(1)
    r = np.hypot(pts[disc, 0] + 0.5, pts[disc, 1] + 0.5)
    z = np.where(r < 0.10, 0.03, 0.03 - (r - 0.10) / 0.06 * 0.018)
    z[(r < 0.10) & (rng.random(len(disc)) < 0.2)] = 0.012
    pts[disc, 2] = z
    return pts, (floor, disc, rug, pole, box), s


def test_a_bases_low_rim_and_sunk_top_join_through_its_footprint() -> None:
    pts, (floor, disc, rug, pole, box), s = _sloped_base_scene()
    floor_idx = np.concatenate([floor, disc, rug])
    up = np.array([0, 0, 1.0])
    low = pts[disc, 2] < 0.015  # under 3 sigma: the raise alone leaves these to the floor
    assert low.sum() > 0.15 * len(disc)
    bare = set(grow_feet(pts, _up_normals(pts), floor_idx, [pole, box], up, 0.0, s, FeetConfig(fill=False))[0].tolist())
    assert len(bare & set(disc[low].tolist())) < 0.05 * low.sum()
    feet = grow_feet(pts, _up_normals(pts), floor_idx, [pole, box], up, 0.0, s)
    lamp = set(feet[0].tolist())
    assert len(lamp & set(disc.tolist())) > 0.95 * len(disc)
    assert len(lamp & set(disc[low].tolist())) > 0.9 * low.sum()
    assert not lamp & set(rug.tolist())
    assert len(lamp & set(floor.tolist())) < 0.005 * len(floor)  # the footprint's margin takes few


def test_a_footprint_takes_no_flat_floor() -> None:
    """Exact depth: the floor is flat, so nothing round a base but the base itself moves."""
    pts, (floor, disc, rug, pole, box), s = _sloped_base_scene()
    pts[floor, 2] = 0.0
    floor_idx = np.concatenate([floor, disc, rug])
    feet = grow_feet(pts, _up_normals(pts), floor_idx, [pole, box], np.array([0, 0, 1.0]), 0.0, s)
    assert not set(feet[0].tolist()) & set(floor.tolist())
    assert len(set(feet[0].tolist()) & set(disc.tolist())) > 0.95 * len(disc)
