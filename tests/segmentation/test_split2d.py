"""The 2D-boundary split: a surface made of two differently coloured halves is parted at the
colour edge seen in every view; one material with texture spots stays whole."""

from __future__ import annotations

import numpy as np

from cloudstudio.segmentation.split2d import Split2DConfig, split_by_2d_boundaries
from helpers.plane_views import VOXEL, plane_points, plane_views, spots


def test_two_colours_are_split_at_the_edge() -> None:
    red, blue = np.array([170, 40, 40], np.uint8), np.array([40, 60, 170], np.uint8)
    colour = lambda x, y: np.where(spots(x, y), 20, np.where((x < 0)[..., None], red, blue)).astype(np.uint8)
    pts, x = plane_points()
    colours = np.where((x < 0)[:, None], red / 255.0, blue / 255.0)
    parts = split_by_2d_boundaries([np.arange(len(pts))], pts, colours, plane_views(colour), VOXEL)
    assert len(parts) == 2
    # each part lies on one side of x = 0, give or take the two voxels next to the edge
    for p in parts:
        side = np.sign(np.median(x[p]))
        assert np.mean(np.sign(x[p]) == side) > 0.97
    assert sorted(len(p) for p in parts)[0] > 0.4 * len(pts)


def test_one_material_with_texture_stays_whole() -> None:
    base = np.array([150, 120, 60], np.uint8)
    colour = lambda x, y: np.where(spots(x, y), 20, base).astype(np.uint8)
    pts, _ = plane_points()
    parts = split_by_2d_boundaries([np.arange(len(pts))], pts, np.tile(base / 255.0, (len(pts), 1)),
                                   plane_views(colour), VOXEL)
    assert len(parts) == 1 and len(parts[0]) == len(pts)


def test_disabled_or_without_views_returns_the_clusters() -> None:
    pts, _ = plane_points()
    c = [np.arange(len(pts))]
    assert split_by_2d_boundaries(c, pts, np.zeros_like(pts), [], VOXEL)[0] is c[0]
    out = split_by_2d_boundaries(c, pts, np.zeros_like(pts), plane_views(lambda x, y: np.zeros(x.shape + (3,), np.uint8)),
                                 VOXEL, Split2DConfig(enabled=False))
    assert len(out) == 1


def test_growth_follows_colour_not_distance_to_the_seed() -> None:
    """A row of points: 0-59 purple (a sofa; 0-39 seeded), 60-99 red (a side table seeded only at
    its far end, 90-99, as when 2D boundaries erode a textured top). Growing by distance would
    hand 60-64 to the sofa; by colour every red point joins the table, every purple one the sofa."""
    from cloudstudio.segmentation.split2d import _grow

    p = np.stack([np.arange(100) * 0.01, np.zeros(100), np.zeros(100)], 1)
    pairs = np.stack([np.arange(99), np.arange(1, 100)], 1)
    rng = np.random.default_rng(0)
    chroma = np.where(np.arange(100)[:, None] < 60, (40.0, -30.0), (50.0, 30.0)) + rng.normal(0, 5, (100, 2))
    part = np.full(100, -1)
    part[:40], part[90:] = 0, 1
    out = _grow(part, pairs, p, chroma)
    np.testing.assert_array_equal(out, np.where(np.arange(100) < 60, 0, 1))


def test_one_hue_of_different_saturation_is_one_material() -> None:
    """same_material: a lamp's base and pole (one hue, chroma 45 vs 22: 22 apart in a, b) are one
    material; a purple sofa and a green table are not, nor two saturated colours 20 deg apart;
    greys too pale to have a hue fall back to the (a, b) distance."""
    from cloudstudio.segmentation.split2d import same_material

    kw = dict(min_delta_e=14.0, max_hue_deg=8.0, min_chroma=10.0)
    assert same_material(np.array([40.0, -20.0]), np.array([20.0, -10.0]), **kw)
    assert not same_material(np.array([20.8, -9.4]), np.array([-14.4, 2.7]), **kw)
    a, b = np.radians(0.0), np.radians(20.0)
    assert not same_material(50 * np.array([np.cos(a), np.sin(a)]), 50 * np.array([np.cos(b), np.sin(b)]), **kw)
    assert same_material(np.array([5.0, 0.0]), np.array([0.0, 5.0]), **kw)
    assert not same_material(np.array([8.0, 0.0]), np.array([30.0, 0.0]), **kw)
