"""Targets of a delete (nerf.edit.targets) on exact geometry: a 2 m room whose floor, walls and
ceiling have their own colours, a box on the floor, ray-cast views from a ring of cameras
(tests/helpers/rooms.py) standing in for the field's depth, and labels sampled from the meshes
with the floor under the box left out (no camera sees it). The truth to compare with is the same
room ray-cast without the box."""

from __future__ import annotations

import numpy as np
import pytest
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.nerf.edit.targets import (COLOUR_INPAINTED, DEPTH_PLANE, DeleteRegion, Plane, delete_targets,
                                           ray_directions)
from helpers.rooms import look_at, raycast_views

BOX_LO, BOX_HI = np.array([-0.2, -0.2, 0.0]), np.array([0.2, 0.2, 0.4])
BOX_ID = 2
FACES = {  # id: (colour, axis, value): the room's six faces
    101: ((190, 170, 60), 2, 0.0), 102: ((240, 240, 240), 2, 2.0), 103: ((60, 90, 200), 1, -1.0),
    104: ((200, 60, 60), 1, 1.0), 105: ((60, 180, 90), 0, -1.0), 106: ((150, 80, 180), 0, 1.0)}
VOXEL = 0.02


def _face(axis: int, value: float):
    import trimesh

    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 2.0])
    lo[axis], hi[axis] = value - 1e-4, value + 1e-4
    return trimesh.creation.box(bounds=np.stack([lo, hi]))


def _meshes(with_box: bool = True):
    import trimesh

    meshes = [_face(a, v) for _c, a, v in FACES.values()]
    colours = [c for c, _a, _v in FACES.values()]
    if with_box:
        meshes.append(trimesh.creation.box(bounds=np.stack([BOX_LO, BOX_HI])))
        colours.append((20, 20, 20))
    return meshes, colours


def _cameras(n: int = 8):
    intr = Intrinsics(64, 48, 45.0, 45.0, 32.0, 24.0)
    centre = (BOX_LO + BOX_HI) / 2
    return [(intr, look_at(np.array([0.75 * np.cos(a), 0.75 * np.sin(a), 0.9]), centre))
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def _region():
    import trimesh
    from cloudstudio.segmentation.label_field import LabelField

    pts, ids = [], []
    for sid, (_c, axis, value) in FACES.items():
        p, _ = trimesh.sample.sample_surface(_face(axis, value), 40000, seed=sid)
        if sid == 101:  # the floor under the box: never seen
            p = p[~((p[:, :2] > BOX_LO[:2]) & (p[:, :2] < BOX_HI[:2])).all(1)]
        pts.append(p)
        ids.append(np.full(len(p), sid))
    p, _ = trimesh.sample.sample_surface(trimesh.creation.box(bounds=np.stack([BOX_LO, BOX_HI])), 4000, seed=1)
    pts.append(p)
    ids.append(np.full(len(p), BOX_ID))
    field = LabelField(np.concatenate(pts), np.concatenate(ids), VOXEL)
    own = field.segment == BOX_ID
    planes = []
    for sid, (_c, axis, value) in FACES.items():
        sign = 1.0 if value <= 0 else -1.0  # the normal points into the room
        planes.append(Plane(np.eye(3)[axis] * sign, -sign * value, None, str(sid)))
    return DeleteRegion(np.stack([BOX_LO, BOX_HI]), BOX_ID, field.lookup, field.points[~own], field.points,
                        planes, VOXEL, field.points[own])


@pytest.fixture(scope="module")
def scene():
    cams = _cameras()
    meshes, colours = _meshes(True)
    views = raycast_views(meshes, cams, colours)
    truth = raycast_views(*_meshes(False)[:1], cams, _meshes(False)[1])
    images = [v.rgb.astype(np.float32) / 255 for v in views]
    depth_of = lambda k, rows, cols: views[k].distance[rows, cols]  # noqa: E731
    region = _region()
    return cams, views, truth, images, region, delete_targets(region, cams, images, depth_of, grow_px=2)


def test_planes_are_oriented_to_the_inside() -> None:
    region = _region()
    centre = np.array([[0.0, 0.0, 1.0]])
    assert all(pl.distance(centre)[0] > 0.9 for pl in region.planes)


def test_every_view_that_sees_the_box_gets_a_mask_covering_it(scene) -> None:
    _cams, views, truth, _images, _region, targets = scene
    assert len(targets) == len(views)
    for t in targets:
        box_px = np.abs(views[t.view].distance - truth[t.view].distance) > 1e-4  # where the box is in front
        assert box_px.sum() > 50
        assert t.mask[box_px].all()
        assert t.mask.sum() < 2.0 * box_px.sum()  # grown by 2 px, not swallowing the room


def test_the_holes_depth_is_the_room_behind_and_the_floor_plane_under_the_box(scene) -> None:
    cams, _views, truth, _images, _region, targets = scene
    under = from_plane = 0
    for t in targets:
        intr, c2w = cams[t.view]
        rows, cols = np.nonzero(t.mask)
        assert (t.depth[rows, cols] > 0).all()
        err = np.abs(t.depth[rows, cols] - truth[t.view].distance[rows, cols])
        assert np.mean(err < 0.02) > 0.97, np.percentile(err, [50, 90, 99])
        # the hidden floor under the box: exactly on the floor plane (the surface samples round
        # it are splatted a pixel or two into it; beyond that only the plane knows it)
        pts = c2w[:3, 3] + ray_directions(intr, c2w)[rows, cols] * t.depth[rows, cols, None]
        hidden = ((pts[:, :2] > BOX_LO[:2] + 0.03) & (pts[:, :2] < BOX_HI[:2] - 0.03)).all(1) & (pts[:, 2] < 0.05)
        np.testing.assert_allclose(pts[hidden, 2], 0.0, atol=1e-5)
        under += hidden.sum()
        from_plane += (t.depth_source[rows[hidden], cols[hidden]] == DEPTH_PLANE).sum()
    assert under > 200 and from_plane > 0.15 * under


def test_the_holes_colour_is_what_the_other_views_saw(scene) -> None:
    _cams, _views, truth, _images, _region, targets = scene
    for t in targets:
        rows, cols = np.nonzero(t.mask)
        want = truth[t.view].rgb[rows, cols].astype(np.float32) / 255
        close = np.abs(t.rgb[rows, cols] - want).max(1) < 0.05
        assert close.mean() > 0.9
        outside = ~t.mask
        np.testing.assert_array_equal(t.rgb[outside], _images[t.view][outside])


def test_with_one_view_nothing_is_seen_twice_so_the_colour_is_inpainted() -> None:
    cams = _cameras(1)
    meshes, colours = _meshes(True)
    views = raycast_views(meshes, cams, colours)
    images = [views[0].rgb.astype(np.float32) / 255]
    (t,) = delete_targets(_region(), cams, images, lambda k, r, c: views[0].distance[r, c], grow_px=2)
    assert (t.colour_source[t.mask] == COLOUR_INPAINTED).all()
    assert (t.depth[t.mask] > 0).all()


def test_bad_inputs_are_refused() -> None:
    cams = _cameras(2)
    region = _region()
    images = [np.zeros((48, 64, 3), np.float32)] * 2
    region.box = np.array([[np.nan, 0, 0], [1, 1, 1]])
    with pytest.raises(ValueError, match="finite"):
        delete_targets(region, cams, images, lambda k, r, c: np.ones(len(r)))
    region.box = np.stack([BOX_LO, BOX_HI])
    with pytest.raises(ValueError, match="2 cameras but 1 images"):
        delete_targets(region, cams, images[:1], lambda k, r, c: np.ones(len(r)))
