"""Things rules on constructed point sets: a cup standing on a table top survives the floater
threshold (``min_piece_voxels``) that drops a free-floating speck of the same size."""

from __future__ import annotations

import numpy as np

from cloudstudio.segmentation.things import OBJECT, TABLE, ThingsConfig, segment_things

VOX = 0.02


def _grid(x0, x1, y0, y1, z):
    g = lambda a, b: np.arange(a, b + 1e-9, VOX / 2)
    xx, yy = np.meshgrid(g(x0, x1), g(y0, y1))
    return np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, z)], 1)


def _cylinder(cx, cy, r, z0, h):
    a, z = np.meshgrid(np.linspace(0, 2 * np.pi, 64, endpoint=False), np.arange(z0, z0 + h, VOX / 2))
    side = np.stack([cx + r * np.cos(a.ravel()), cy + r * np.sin(a.ravel()), z.ravel()], 1)
    top = _grid(cx - r * 0.7, cx + r * 0.7, cy - r * 0.7, cy + r * 0.7, z0 + h)
    return side, top


def _room():
    """A 1.0 x 0.8 m table top at 0.75 m on four legs, a cup (r 3.5 cm, 8 cm: ~70 voxels) on its centre, and a
    speck as big as the cup floating at 1.5 m far from everything. -> (points, normals, cup rows)."""
    top = _grid(-0.5, 0.5, -0.4, 0.4, 0.75)
    leg_pts = np.concatenate([np.stack([np.full(800, x), np.full(800, y), np.linspace(0.0, 0.74, 800)], 1)
                              for x in (-0.45, 0.45) for y in (-0.35, 0.35)])
    side, ctop = _cylinder(0.0, 0.0, 0.035, 0.75, 0.08)
    speck_side, speck_top = _cylinder(2.0, 2.0, 0.035, 1.5, 0.08)
    pts = np.concatenate([top, leg_pts, side, ctop, speck_side, speck_top])
    up = np.tile([0.0, 0, 1], (len(pts), 1))
    normals = up.copy()
    k = len(top) + len(leg_pts)
    normals[k:k + len(side)] = [1.0, 0, 0]  # sides face sideways (only "up" matters to the rules)
    k2 = k + len(side) + len(ctop)
    normals[k2:k2 + len(speck_side)] = [1.0, 0, 0]
    return pts, normals, np.arange(k, k + len(side) + len(ctop))


def test_cup_on_a_table_survives_the_floater_threshold_a_speck_does_not() -> None:
    pts, normals, cup = _room()
    up = np.array([0.0, 0, 1])
    strict = segment_things(pts, normals, up, 0.0, VOX, ThingsConfig(min_voxels=120))
    assert [t.cls for t in strict] == [TABLE]  # cup and speck both dropped (< 120 voxels)
    kept = segment_things(pts, normals, up, 0.0, VOX, ThingsConfig(min_voxels=120, min_piece_voxels=30))
    assert sorted(t.cls for t in kept) == sorted([TABLE, OBJECT])  # the cup is back, the speck is not
    obj = next(t for t in kept if t.cls == OBJECT)
    assert np.isin(obj.indices, cup).mean() > 0.8 and np.isin(cup, obj.indices).mean() > 0.8


def test_lifted_furniture_without_legs_is_no_object_a_box_on_a_table_is() -> None:
    from cloudstudio.segmentation.things import classify

    def box(x, y, z0, z1):  # faces of an axis-aligned box: top (facing up) and four sides
        top = _grid(-x / 2, x / 2, -y / 2, y / 2, z1)
        zs = np.arange(z0, z1, VOX / 2)
        sides = [np.stack([np.full(len(zs), sx * x / 2), np.full(len(zs), sy * y / 2), zs], 1)
                 for sx in np.linspace(-1, 1, 20) for sy in (-1, 1)]
        pts = np.concatenate([top] + sides)
        return pts, np.arange(len(pts)) < len(top)

    # a side table's top and apron (0.6 x 0.5 m at 0.31-0.55 m) whose legs went to a neighbour
    pts, up = box(0.6, 0.5, 0.31, 0.55)
    assert classify(pts, up, VOX) == TABLE
    pts, up = box(0.2, 0.15, 0.75, 0.87)  # a box standing on a table
    assert classify(pts, up, VOX) == OBJECT


def test_legs_left_on_the_neighbour_rejoin_a_lifted_table_top() -> None:
    from cloudstudio.segmentation.things import reattach_legs

    top = _grid(0.0, 0.5, 0.0, 0.5, 0.55)                       # side table top, 0.5 x 0.5 m
    legs = np.concatenate([np.stack([np.full(200, x), np.full(200, y), np.linspace(0.0, 0.53, 200)], 1)
                           for x in (0.03, 0.47) for y in (0.03, 0.47)])
    sofa = _grid(-1.0, -0.01, 0.0, 0.5, 0.8)                     # the neighbour beside it
    pts = np.concatenate([top, legs, sofa])
    t = np.arange(len(top))
    l = np.arange(len(top), len(top) + len(legs))
    s = np.arange(len(top) + len(legs), len(pts))
    parts = reattach_legs([t, np.concatenate([l, s])], [0, 0], pts, VOX)
    assert len(parts) == 2
    assert set(parts[0]) == set(t) | set(l) and set(parts[1]) == set(s)
    # another cluster's points under the top stay where they are; so does everything under a
    # part that stands on the floor (a table with its legs)
    assert [len(p) for p in reattach_legs([t, np.concatenate([l, s])], [0, 1], pts, VOX)] == [len(t), len(l) + len(s)]
    grounded = np.concatenate([t, l[:200]])
    out = reattach_legs([grounded, np.concatenate([l[200:], s])], [0, 0], pts, VOX)
    assert len(out[0]) == len(grounded)


def test_a_side_table_with_stray_points_above_its_top_is_still_a_table() -> None:
    """classify: a 0.5 x 0.5 m top at 0.55 m on legs, plus 1.5 % of its points scattered 2-12 cm
    above the top (what a rendered field leaves there): the top face still covers the footprint
    -> table; a chair (seat at 0.45 m, a back up to 0.9 m on one edge) stays a chair."""
    from cloudstudio.segmentation.things import CHAIR, classify

    rng = np.random.default_rng(0)
    top = _grid(-0.25, 0.25, -0.25, 0.25, 0.55)
    legs = np.concatenate([np.stack([np.full(300, x), np.full(300, y), np.linspace(0.0, 0.54, 300)], 1)
                           for x in (-0.22, 0.22) for y in (-0.22, 0.22)])
    table = np.concatenate([top, legs])
    stray = np.column_stack([rng.uniform(-0.2, 0.2, (int(0.015 * len(table)), 2)),
                             rng.uniform(0.57, 0.67, int(0.015 * len(table)))])
    pts = np.concatenate([table, stray])
    facing_up = np.zeros(len(pts), bool)
    facing_up[:len(top)] = True
    facing_up[len(table):] = True
    assert classify(pts, facing_up, VOX) == TABLE
    seat = _grid(-0.22, 0.22, -0.22, 0.22, 0.45)
    back = np.stack(np.meshgrid(np.arange(-0.22, 0.22, VOX / 2), [-0.22], np.arange(0.45, 0.9, VOX / 2)), -1).reshape(-1, 3)
    chair = np.concatenate([seat, back, legs * [1, 1, 0.45 / 0.55]])
    up = np.zeros(len(chair), bool)
    up[:len(seat)] = True
    assert classify(chair, up, VOX) == CHAIR


def test_a_pole_seen_without_its_top_is_a_lamp_a_chair_is_not() -> None:
    """classify: a lamp's 3 cm pole seen from the floor to 1.25 m only (its shade above every
    view's frame) with a little of its base -> lamp (under the 1.3 m of a whole lamp); a chair
    whose back is a metre high stays a chair (it is 0.45 m across)."""
    from cloudstudio.segmentation.things import CHAIR, LAMP, classify

    pts = np.concatenate(_cylinder(0.0, 0.0, 0.015, 0.03, 1.22) + _cylinder(0.0, 0.0, 0.06, 0.0, 0.03))
    assert classify(pts, np.zeros(len(pts), bool), VOX) == LAMP
    seat = _grid(-0.22, 0.22, -0.22, 0.22, 0.45)
    back = np.stack(np.meshgrid(np.arange(-0.22, 0.22, VOX / 2), [-0.22], np.arange(0.45, 1.05, VOX / 2)), -1).reshape(-1, 3)
    chair = np.concatenate([seat, back])
    up = np.zeros(len(chair), bool)
    up[:len(seat)] = True
    assert classify(chair, up, VOX) == CHAIR


def test_a_cup_takes_no_skirt_of_the_table_top_round_it() -> None:
    """The table top's points in a ring 0.5-2.5 cm beyond the cup's rim have normals tilted 45 deg
    (what a TSDF gives at the concave corner): they are no longer "up" but are the table, not the
    cup's bottom; only those that share a footprint cell with the cup's own wall may go with it.
    The ring still counts towards the cup's size: its own 64 cells are under the 75 asked for."""
    pts, normals, cup = _room()
    r = np.linalg.norm(pts[:, :2], axis=1)
    ring = np.flatnonzero((np.abs(pts[:, 2] - 0.75) < 1e-9) & (r > 0.04) & (r < 0.06))
    normals[ring] = [0.7071, 0, 0.7071]
    kept = segment_things(pts, normals, np.array([0.0, 0, 1]), 0.0, VOX, ThingsConfig(min_voxels=120, min_piece_voxels=75))
    obj = next(t for t in kept if t.cls == OBJECT)
    assert np.isin(cup, obj.indices).mean() > 0.95
    assert np.isin(ring, obj.indices).mean() < 0.5


def test_a_top_spread_over_two_height_bins_still_supports_a_cup() -> None:
    """A 0.5 x 0.5 m side table (0.25 m2 >= min_support_m2 0.2) whose top lies on a bin boundary
    (0.54 m at 2 cm voxels): rendered depth puts part of it just under, part just over, so each
    height bin alone holds less than 0.2 m2; the cup on it is still its own object."""
    left = _grid(-0.25, 0.025, -0.25, 0.25, 0.5399)
    right = _grid(0.035, 0.25, -0.25, 0.25, 0.5401)
    legs = np.concatenate([np.stack([np.full(600, x), np.full(600, y), np.linspace(0.0, 0.53, 600)], 1)
                           for x in (-0.22, 0.22) for y in (-0.22, 0.22)])
    side, ctop = _cylinder(0.0, 0.0, 0.035, 0.54, 0.08)
    pts = np.concatenate([left, right, legs, side, ctop])
    normals = np.tile([0.0, 0, 1], (len(pts), 1))
    k = len(left) + len(right) + len(legs)
    normals[k:k + len(side)] = [1.0, 0, 0]
    cup = np.arange(k, len(pts))
    things = segment_things(pts, normals, np.array([0.0, 0, 1]), 0.0, VOX, ThingsConfig(min_voxels=120, min_piece_voxels=30))
    assert sorted(t.cls for t in things) == sorted([TABLE, OBJECT])
    obj = next(t for t in things if t.cls == OBJECT)
    assert np.isin(cup, obj.indices).mean() > 0.8
