"""PanopticScene and LabelField on a hand-built field: pick, masks, rename, merge, split, hide,
bbox, save/load (JSON + npz, no pickle)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.errors import InputError, ProjectError
from cloudstudio.segmentation.label_field import LabelField
from cloudstudio.segmentation.scene import PanopticScene, Segment

V = 0.05  # voxel (m)


def _scene() -> tuple[PanopticScene, Intrinsics, np.ndarray]:
    """A wall plane z = 2 (segment 1, stuff) with two object patches at z = 1.5 (segments 2, 3)
    in front of it: x < -0.1 is object 2, x > 0.1 is object 3 (a camera at the origin looks +z)."""
    g = np.arange(-1.0, 1.0 + 1e-9, V)
    X, Y = np.meshgrid(g, g)
    wall = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 2.0)], 1)
    left = wall[(wall[:, 0] < -0.1) & (wall[:, 0] > -0.62) & (np.abs(wall[:, 1]) < 0.3)].copy()
    right = wall[(wall[:, 0] > 0.1) & (wall[:, 0] < 0.62) & (np.abs(wall[:, 1]) < 0.3)].copy()
    left[:, 2] = right[:, 2] = 1.5
    pts = np.concatenate([wall, left, right])
    seg = np.concatenate([np.full(len(wall), 1), np.full(len(left), 2), np.full(len(right), 3)])
    segs = [Segment(1, 2, "wall_1", (200, 200, 200)), Segment(2, 9, "object_1", (255, 0, 0)),
            Segment(3, 9, "object_2", (0, 255, 0))]
    return PanopticScene(LabelField(pts, seg, V), segs), Intrinsics(40, 30, 30.0, 30.0, 20.0, 15.0), np.eye(4)


def _depth(intr: Intrinsics) -> np.ndarray:
    """z-depth of the scene above seen by the identity camera: 1.5 on the objects, else 2."""
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    x = (u + 0.5 - intr.cx) / intr.fx  # x / z per pixel
    y = (v + 0.5 - intr.cy) / intr.fy
    on_obj = (np.abs(x * 1.5) > 0.12) & (np.abs(x * 1.5) < 0.6) & (np.abs(y * 1.5) < 0.28)
    return np.where(on_obj, 1.5, 2.0).astype(np.float32)


def test_pick_and_panoptic_mask() -> None:
    sc, intr, c2w = _scene()
    d = _depth(intr)
    # pixel (5, 15): x/z = (5.5 - 20)/30 = -0.483 -> x = -0.725 at z 1.5: off the objects -> wall
    assert sc.pick(d, intr, c2w, 5, 15) == 1
    # pixel (10, 15): x/z = -0.317, x = -0.475 at z = 1.5 -> object 2; (30, 15): +0.35 -> object 3
    assert sc.pick(d, intr, c2w, 10, 15) == 2 and sc.pick(d, intr, c2w, 30, 15) == 3
    assert sc.pick(d, intr, c2w, -1, 0) == 0  # outside the image
    sem, inst = sc.panoptic_mask(d, intr, c2w)
    assert sem[15, 5] == 2 and inst[15, 5] == 0  # stuff: class wall, instance 0
    assert sem[15, 10] == 9 and inst[15, 10] == 2 and inst[15, 30] == 3
    assert np.array_equal(sc.mask(2, d, intr, c2w), inst == 2)


def test_pick_is_the_label_of_the_back_projected_pixel_centre() -> None:
    from cloudstudio.io.geometry import backproject, z_to_distance
    sc, intr, _ = _scene()
    c2w = np.eye(4)
    c2w[:3, 3] = [0.02, -0.01, 0.03]
    d = _depth(intr)
    d[::4, ::3] = 0.0  # no hit: 0
    labels = np.zeros(d.shape, np.int64)
    labels[d > 0] = sc.field.lookup(backproject(d, intr, c2w))  # every hit pixel, row-major
    ray = z_to_distance(d, intr)
    for row in range(intr.height):
        for col in range(intr.width):
            u, v = col + 0.25, row + 0.75  # anywhere inside the pixel picks its centre
            assert sc.pick(d, intr, c2w, u, v) == labels[row, col]
            assert sc.pick(ray, intr, c2w, u, v, ray_distance=True) == labels[row, col]
    assert len(np.unique(labels)) == 4  # void, the wall and both objects were picked
    assert sc.pick(d, intr, c2w, intr.width, 0) == 0 and sc.pick(d, intr, c2w, 0, -0.5) == 0
    with pytest.raises(ValueError, match="intrinsics say"):
        sc.pick(d[:, :-1], intr, c2w, 5, 5)


def test_rename_merge_split_hide_bbox() -> None:
    sc, intr, c2w = _scene()
    sc.rename(2, "sofa", cls=6)
    assert sc.segment(2).name == "sofa" and sc.panoptic_mask(_depth(intr), intr, c2w)[0][15, 10] == 6
    with pytest.raises(ValueError):
        sc.rename(2, "x", cls=99)
    n2, n3 = len(sc.points(2)), len(sc.points(3))
    assert sc.merge([2, 3]) == 2 and 3 not in sc.segments and len(sc.points(2)) == n2 + n3
    # the merged segment spans both patches: x from -0.6 to 0.6 (grid step 0.05, 0.1 < |x| < 0.62)
    np.testing.assert_allclose(sc.bbox(2)[:, 0], [-0.6, 0.6], atol=1e-9)
    ids = sc.split(2)  # re-clustering: two 26-connected components 0.3 m apart
    assert len(ids) == 2 and sorted(len(sc.points(i)) for i in ids) == sorted([n2, n3])
    a, b = ids
    sc.merge([a, b])
    ids = sc.split(a, plane=(np.array([1.0, 0, 0]), 0.0))  # x > 0 side gets the new id
    assert np.all(sc.points(ids[1])[:, 0] > 0) and np.all(sc.points(ids[0])[:, 0] < 0)
    sc.hide(ids[0])
    assert not sc.segment(ids[0]).visible
    with pytest.raises(InputError):
        sc.segment(42)


def test_save_load_round_trip(tmp_path) -> None:
    sc, intr, c2w = _scene()
    sc.rename(3, "lamp", cls=8)
    sc.hide(1)
    sc.save(tmp_path)
    meta = json.loads((tmp_path / "labels" / "segments.json").read_text())
    assert [s["name"] for s in meta["segments"]] == ["wall_1", "object_1", "lamp"]
    back = PanopticScene.load(tmp_path)
    np.testing.assert_array_equal(back.up, [0, 0, 1])
    assert {k: (s.cls, s.name, s.visible) for k, s in back.segments.items()} == \
        {1: (2, "wall_1", False), 2: (9, "object_1", True), 3: (8, "lamp", True)}
    d = _depth(intr)
    for a, b in zip(back.panoptic_mask(d, intr, c2w), sc.panoptic_mask(d, intr, c2w)):
        assert np.array_equal(a, b)
    (tmp_path / "labels" / "field.npz").write_bytes(b"broken")
    with pytest.raises(ProjectError, match="field.npz"):  # a damaged project file
        PanopticScene.load(tmp_path)


def test_editor_hooks_object_list_colour_map_and_ray_depth() -> None:
    sc, intr, c2w = _scene()
    objs = sc.objects()
    assert [o["id"] for o in objs] == [1, 2, 3] and objs[1]["name"] == "object_1"
    assert objs[0]["thing"] is False and objs[1]["class_name"] == "object" and objs[2]["colour"] == (0, 255, 0)
    assert sum(o["points"] for o in objs) == len(sc.field.points)
    d = _depth(intr)
    sc.hide(3)
    cmap = sc.colour_map(d, intr, c2w)
    assert tuple(cmap[15, 10]) == (255, 0, 0) and tuple(cmap[15, 30]) == (0, 0, 0)  # 3 is hidden
    assert tuple(cmap[15, 5]) == (200, 200, 200)
    # the same view as a radiance field reports it: distance along the ray = z / cos
    v, u = np.mgrid[0:intr.height, 0:intr.width]
    ray = d * np.sqrt(1 + ((u + 0.5 - intr.cx) / intr.fx) ** 2 + ((v + 0.5 - intr.cy) / intr.fy) ** 2)
    assert sc.pick(ray, intr, c2w, 10, 15, ray_distance=True) == 2
    for a, b in zip(sc.panoptic_mask(ray, intr, c2w, ray_distance=True), sc.panoptic_mask(d, intr, c2w)):
        assert np.array_equal(a, b)


def test_merge_split_rename_survive_save_and_reopen(tmp_path) -> None:
    sc, intr, c2w = _scene()
    sc.merge([2, 3])
    ids = sc.split(2, plane=(np.array([1.0, 0, 0]), 0.0))
    sc.rename(ids[1], "side table", cls=4)
    sc.save(tmp_path)
    back = PanopticScene.load(tmp_path)
    assert sorted(back.segments) == sorted(sc.segments) == [1, 2, ids[1]]
    assert back.segment(ids[1]).name == "side table" and back.segment(ids[1]).cls == 4
    d = _depth(intr)
    assert back.pick(d, intr, c2w, 30, 15) == ids[1] and back.pick(d, intr, c2w, 10, 15) == 2
