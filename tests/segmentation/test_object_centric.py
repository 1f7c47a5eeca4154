"""Object-centred captures: the focus point of converging cameras, and the main object apart from
the surface it stands on (ground-truth depth of a synthetic orbit, so no field is trained)."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.io.synthetic import look_at, write_scene
from cloudstudio.segmentation.fusion import SyntheticDepthSource
from cloudstudio.segmentation.object_centric import focus_point, segment_object_centric
from cloudstudio.segmentation.stuff import FLOOR


def test_focus_point_of_cameras_looking_at_one_point() -> None:
    target = np.array([0.3, -0.2, 0.6])
    eyes = [np.array([2 * np.cos(a), 2 * np.sin(a), 1.5]) for a in np.linspace(0, 5, 7)]
    c2w = np.stack([look_at(e, target) for e in eyes])
    np.testing.assert_allclose(focus_point(c2w), target, atol=1e-9)


class _KeepClasses(SyntheticDepthSource):
    """Ground-truth depth with only the pixels of some classes (the rest: no hit)."""

    def __init__(self, root, keep, **kw) -> None:
        super().__init__(root, **kw)
        self.keep = keep

    def views(self):
        for i, (rgb, depth, intr, c2w) in zip(self.indices, super().views()):
            sem, _ = self.ground_truth(i)
            yield rgb, np.where(np.isin(sem, self.keep), depth, 0).astype(np.float32), intr, c2w


@pytest.fixture(scope="module")
def orbit(tmp_path_factory):
    # table_top is filmed on an orbit looking at (0, 0, 0.6): the table is the centred object
    return write_scene(tmp_path_factory.mktemp("o") / "t", "room-table_top-0", n_views=16, width=160, height=120).root


def test_main_object_is_apart_from_its_support(orbit) -> None:
    import json

    src = _KeepClasses(orbit, keep=[1, 4, 9])  # floor, table, objects (no walls: an object capture)
    scene, st = segment_object_centric(src, src.c2w[src.indices])
    names = {s.name: s for s in scene.segments.values()}
    assert names["support"].cls == FLOOR and "main_object" in names
    # the support is the floor: its points lie at height 0 (within the voxel)
    assert abs(np.median(scene.points(names["support"].id)[:, 2])) < st["voxel"]
    # the main object is the table (with what stands on it): its box matches the ground truth's
    gt = json.loads((orbit / "gt.json").read_text())
    table = next(o for o in gt["objects"] if o["class"] == 4)
    box = scene.bbox(names["main_object"].id)
    np.testing.assert_allclose(box[1, :2] - box[0, :2], np.subtract(*table["aabb"][::-1])[:2], atol=0.1)
    assert box[0, 2] > 0.02  # it does not reach into the floor


def test_empty_depth_gives_an_empty_scene(orbit) -> None:
    src = _KeepClasses(orbit, keep=[], indices=[0, 5])
    scene, _ = segment_object_centric(src, src.c2w[src.indices])
    assert len(scene) == 0 and scene.things() == []


@pytest.mark.parametrize("n_views", [1, 2])
def test_few_views_give_a_scene(orbit, n_views: int) -> None:
    # one view cannot be confirmed by another (fused as it is); two confirm each other once
    src = _KeepClasses(orbit, keep=[1, 4, 9], indices=[0, 4][:n_views])
    scene, st = segment_object_centric(src, src.c2w[src.indices])
    assert st["points"] > 0 and len(scene.things()) >= 1
