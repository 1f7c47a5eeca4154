"""Rendered-depth clean-up: floaters in front of the floor / in a corner join the stuff planes;
real things (a box of its own colour on the floor, a chair) stay things; a floater standing
farther out from a wall is a ghost only when few views vouch for it."""

from __future__ import annotations

import numpy as np

from cloudstudio.segmentation.cleanup import CleanupConfig, absorb_ghosts, confirmed_fraction, ghost_planes
from cloudstudio.segmentation.stuff import FLOOR, WALL, Plane

FLOOR_PLANE = Plane(np.array([0.0, 0, 1]), 0.0, FLOOR, "floor", 10.0)   # z = 0, free side z > 0
WALL_PLANE = Plane(np.array([1.0, 0, 0]), 2.0, WALL, "wall_1", 10.0)    # x = -2, free side x > -2
BROWN, RED = (0.55, 0.4, 0.2), (0.8, 0.1, 0.1)


def _scene(rng):
    """Floor samples on a 2 cm grid over [-2, 2]^2 and wall samples x = -2, both brown."""
    g = np.arange(-2, 2, 0.02)
    xx, yy = np.meshgrid(g, g)
    floor = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1)
    zz, yy2 = np.meshgrid(np.arange(0, 2.5, 0.02), g)
    wall = np.stack([np.full(zz.size, -2.0), yy2.ravel(), zz.ravel()], 1)
    return floor, wall


def _blob(rng, centre, size, n=400):
    return np.asarray(centre) + rng.uniform(-0.5, 0.5, (n, 3)) * np.asarray(size)


def test_floater_and_corner_blob_are_ghosts_a_box_of_its_own_colour_and_a_chair_are_not() -> None:
    rng = np.random.default_rng(0)
    floor, wall = _scene(rng)
    floater = _blob(rng, (0.5, 0.5, 0.06), (0.4, 0.4, 0.1))        # 1-11 cm over the floor
    corner = _blob(rng, (-1.85, 0.0, 0.15), (0.3, 0.6, 0.3))        # floor-wall corner, 0-30 cm up
    box = _blob(rng, (1.0, -1.0, 0.08), (0.3, 0.3, 0.16))           # a red box on the floor
    chair = _blob(rng, (0.0, -1.0, 0.45), (0.45, 0.45, 0.9))        # 0-0.9 m high
    pts = np.concatenate([floor, wall, floater, corner, box, chair])
    cols = np.concatenate([np.tile(BROWN, (len(floor) + len(wall) + len(floater) + len(corner), 1)),
                           np.tile(RED, (len(box), 1)), np.tile(BROWN, (len(chair), 1))])
    plane_index = np.concatenate([np.zeros(len(floor), int), np.ones(len(wall), int),
                                  np.full(len(pts) - len(floor) - len(wall), -1)])
    start = len(floor) + len(wall)
    groups = np.split(np.arange(start, len(pts)), np.cumsum([len(floater), len(corner), len(box)]))
    out = absorb_ghosts(groups, pts, cols, [FLOOR_PLANE, WALL_PLANE], plane_index, CleanupConfig(enabled=True))
    assert out[0] is not None and np.all(out[0] == 0)                   # the floater joins the floor
    assert out[1] is not None and set(np.unique(out[1])) == {0, 1}      # the corner blob: floor and wall
    c = corner - (-2.0, 0, 0)  # each point to its nearest plane
    np.testing.assert_array_equal(out[1], np.where(c[:, 0] < c[:, 2], 1, 0))
    assert out[2] is None                                               # red box: its own colour
    assert out[3] is None                                               # the chair rises too high
    # without the colour test the low box would be taken for a floater too
    nd = [(FLOOR_PLANE.normal, FLOOR_PLANE.d), (WALL_PLANE.normal, WALL_PLANE.d)]
    assert ghost_planes(box, cols[groups[2]], nd, [floor, wall], [cols[:len(floor)], cols[:len(wall)]],
                        CleanupConfig(enabled=True, max_delta_e=None)) is not None


def test_disabled_or_no_planes_keeps_every_thing() -> None:
    pts = np.zeros((10, 3))
    groups = [np.arange(10)]
    assert absorb_ghosts(groups, pts, pts, [FLOOR_PLANE], np.full(10, -1), CleanupConfig()) == [None]
    assert absorb_ghosts(groups, pts, pts, [], np.full(10, -1), CleanupConfig(enabled=True)) == [None]


def test_a_floater_few_views_vouch_for_may_stand_farther_out() -> None:
    """A blob against the wall reaching 0.5 m out and 0.4 m up (70 % of it within the 20 cm band):
    kept while views confirm it, a ghost when under ``min_confirmed`` of it is seen twice; a chair
    (11 % in the band) stays a thing however few views see it."""
    rng = np.random.default_rng(1)
    floor, wall = _scene(rng)
    blob = _blob(rng, (-1.75, 0.0, 0.2), (0.5, 0.6, 0.4))
    chair = _blob(rng, (0.0, -1.0, 0.45), (0.45, 0.45, 0.9))
    nd = [(FLOOR_PLANE.normal, FLOOR_PLANE.d), (WALL_PLANE.normal, WALL_PLANE.d)]
    ref = [floor, wall], [np.tile(BROWN, (len(floor), 1)), np.tile(BROWN, (len(wall), 1))]
    cfg = CleanupConfig(enabled=True)
    brown = np.tile(BROWN, (len(blob), 1))
    assert ghost_planes(blob, brown, nd, *ref, cfg, confirmed=1.0) is None
    assert ghost_planes(blob, brown, nd, *ref, cfg, confirmed=0.3) is not None
    assert ghost_planes(chair, np.tile(BROWN, (len(chair), 1)), nd, *ref, cfg, confirmed=0.0) is None


def test_confirmed_fraction_counts_views_whose_depth_agrees() -> None:
    """Two views along +z with a depth of 2 m everywhere: points at z = 2 are seen by both
    (confirmed), points at z = 3 lie behind the surface (seen by none), points out of the frame
    by none; a third view whose depth is 0 (no hit) sees nothing."""
    from cloudstudio.io.cameras import Intrinsics

    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    seen_depth, no_hit = np.full((48, 64), 2.0, np.float32), np.zeros((48, 64), np.float32)
    rgb = np.zeros((48, 64, 3), np.uint8)
    views = [(rgb, seen_depth, intr, np.eye(4)), (rgb, seen_depth, intr, np.eye(4)), (rgb, no_hit, intr, np.eye(4))]
    pts = np.array([[0.0, 0, 2.0], [0.1, 0.1, 2.01], [0.0, 0, 3.0], [10.0, 0, 2.0]])
    assert confirmed_fraction(pts, views, 0.05, 2) == 0.5
    assert confirmed_fraction(pts, views, 0.05, 3) == 0.0
    assert confirmed_fraction(pts, [], 0.05, 2) == 1.0
