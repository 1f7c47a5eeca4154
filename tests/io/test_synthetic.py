"""Ground-truth rooms: geometry known answers, exact labels, edits, determinism, scene folders.

Renders at tiny sizes (80x60 .. 320x240). The living room of seed 0 is the demo room; tests build
it once per module with coarse textures (100 texels/m instead of 320: 10x less to synthesise and
upload, same geometry); only the texture-richness test uses the real density.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from cloudstudio.io.cameras import project
from cloudstudio.io.geometry import backproject
from cloudstudio.io.synthetic import (Add, Move, Remove, apply_edit, camera_path,
                                      default_intrinsics, named_scene, render_edited, render_views,
                                      room_from_gt, write_scene)
from cloudstudio.io.synthetic_layouts import make_room, make_room_spec
from cloudstudio.io.synthetic_room import CLASSES, LAYOUTS, furniture_parts


FAST_TEXELS = 100.0


@pytest.fixture(scope="module")
def room():
    return make_room(0, "living", texels_per_m=FAST_TEXELS)


def _pose(eye, R) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, eye
    return T


DOWN = np.diag([1.0, -1.0, -1.0])  # camera +z = world -z, +x = world +x, +y = world -y (det 1)
UP = np.eye(3)  # camera +z = world +z, +x = world +x, so +y = z cross x = world +y


def _corners(lo, hi) -> np.ndarray:
    """(8, 3) corners of the box [lo, hi]."""
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


def _world_part_boxes(spec, name):
    item = next(it for it in spec.items if it.name == name)
    T = item.pose()
    boxes = []
    for part in furniture_parts(item):
        lo, hi = part.aabb()
        w = _corners(lo, hi) @ T[:3, :3].T + T[:3, 3]
        boxes.append(np.stack([w.min(0), w.max(0)]))
    return boxes


def _union(boxes):
    return np.stack([np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)])


# ---------------------------------------------------------------- geometry known answers

def test_depth_and_labels_looking_down_and_up(room):
    intr = default_intrinsics(81, 61)
    eye = np.array([0.0, -1.8, 0.6])  # clear floor: table/chairs end at |y| < 0.9, wall at y=-D/2<-2.3
    high = np.array([0.0, -1.0, 1.9])  # above the table/chairs zone; 0.6-0.9 m under the ceiling
    v = render_views(room, np.stack([_pose(eye, DOWN), _pose(high, UP)]), intr)
    # looking straight down from 0.6 m: the floor plane is fronto-parallel, z-depth 0.6 everywhere
    assert v.depth[0, 30, 40] == pytest.approx(0.6, abs=1e-4)
    np.testing.assert_allclose(v.depth[0], 0.6, atol=1e-4)
    assert (v.semantic[0] == 1).all() and (v.instance[0] == 0).all()
    # looking straight up: the ceiling at height H, z-depth H - 1.9 everywhere, class ceiling (3)
    np.testing.assert_allclose(v.depth[1], room.spec.height - 1.9, atol=1e-4)
    assert (v.semantic[1] == 3).all()


def test_wall_depth_and_backprojection(room):
    intr = default_intrinsics(80, 60)
    s = room.spec
    # at 2.3 m (above every object but below the ceiling) looking horizontally at the south wall
    eye = np.array([0.3, 0.2, 2.3])
    R = np.stack([[-1.0, 0, 0], [0, 0, -1.0], [0, -1.0, 0]], 1)  # x=-X, y(down)=-Z, z(fwd)=-Y
    v = render_views(room, _pose(eye, R), intr)
    # a wall perpendicular to the optical axis: z-depth = distance to it = 0.2 + D/2
    assert v.semantic[0, 30, 40] == 2
    wall = v.semantic[0] == 2
    np.testing.assert_allclose(v.depth[0][wall], 0.2 + s.depth / 2, atol=1e-4)
    assert (v.semantic[0][:5] == 3).any()  # the top rows (up to 28 deg up) see the ceiling


def test_backprojected_pixels_land_on_their_surfaces(room):
    intr = default_intrinsics(80, 60)
    c2w = camera_path(room, 12, "walk", seed=0)[::4]
    v = render_views(room, c2w, intr)
    s = room.spec
    for k in range(len(c2w)):
        pts = backproject(v.depth[k], intr, c2w[k]).reshape(60, 80, 3)
        sem = v.semantic[k]
        assert (sem == 1).sum() > 100
        # floor z = 0; 2e-4 m allows 24-bit depth quantisation (~z^2 * 1.2e-6 m) at 5.5 m and
        # would fail if depth were sampled off the pixel centre (an MSAA sample: ~mm here)
        np.testing.assert_allclose(pts[sem == 1][:, 2], 0.0, atol=2e-4)
        walls = pts[sem == 2]
        to_wall = np.minimum(abs(abs(walls[:, 0]) - s.width / 2), abs(abs(walls[:, 1]) - s.depth / 2))
        assert to_wall.max() < 2e-4
        for oid in np.unique(v.instance[k])[1:]:  # every object pixel lies in that object's box
            lo, hi = room.object(int(oid)).aabb()
            p = pts[v.instance[k] == oid]
            assert (p > lo - 2e-4).all() and (p < hi + 2e-4).all()


def test_instance_ids_and_masks_match_projected_boxes(room):
    intr = default_intrinsics(160, 120)
    c2w = camera_path(room, 90, "walk", seed=0)[:90:15]
    v = render_views(room, c2w, intr)
    ids = set(room.object_ids())
    assert ids == set(range(1, 9))
    seen = set()
    for k in range(len(c2w)):
        present = set(np.unique(v.instance[k]).tolist()) - {0}
        assert present <= ids
        seen |= present
        for oid in present:
            obj = room.object(oid)
            mask = v.instance[k] == oid
            assert (v.semantic[k][mask] == obj.cls).all()
            lo, hi = obj.aabb()
            uv, _ = project(_corners(lo, hi), c2w[k], intr)
            rows, cols = np.nonzero(mask)
            # every pixel centre of the mask lies inside the projected box's rectangle
            assert cols.min() + 0.5 >= uv[:, 0].min() - 1e-6 and cols.max() + 0.5 <= uv[:, 0].max() + 1e-6
            assert rows.min() + 0.5 >= uv[:, 1].min() - 1e-6 and rows.max() + 0.5 <= uv[:, 1].max() + 1e-6
        stuff = v.instance[k] == 0
        assert set(np.unique(v.semantic[k][stuff]).tolist()) <= {1, 2, 3}
    assert {1, 6} <= seen  # the table and the sofa are filmed


# ---------------------------------------------------------------- layouts and paths

def test_layouts_realise_their_case():
    sp = make_room_spec(4, "touching")
    sofa, side = _union(_world_part_boxes(sp, "sofa")), _union(_world_part_boxes(sp, "side_table"))
    assert side[0, 0] == pytest.approx(sofa[1, 0], abs=1e-9)  # the side table's face on the sofa arm
    assert side[0, 1] < sofa[1, 1] and side[1, 1] > sofa[0, 1]  # ... and they overlap along y

    sp = make_room_spec(2, "table_top")
    table = next(it for it in sp.items if it.kind == "table")
    on = [it for it in sp.items if it.kind in ("box", "cup")]
    assert len(on) == 4
    top = _union(_world_part_boxes(sp, "table"))
    for it in on:
        b = _union(_world_part_boxes(sp, it.name))
        assert b[0, 2] == pytest.approx(table.params["h"]) == pytest.approx(top[1, 2])
        assert (b[0, :2] >= top[0, :2]).all() and (b[1, :2] <= top[1, :2]).all()

    sp = make_room_spec(1, "chair_under_table")
    tb, ch = _world_part_boxes(sp, "table"), _world_part_boxes(sp, "chair_under")
    t, c = _union(tb), _union(ch)
    assert c[1, 1] - t[0, 1] == pytest.approx(0.2)  # pushed 0.2 m under the table top
    for a in tb:  # parts touch nothing: pushed under, not through
        for b in ch:
            assert not ((a[0] < b[1] - 1e-9) & (b[0] < a[1] - 1e-9)).all()

    sp = make_room_spec(3, "shelf_wall")
    shelf = _union(_world_part_boxes(sp, "shelf"))
    assert shelf[1, 1] == pytest.approx(sp.depth / 2, abs=1e-9) and shelf[1, 2] > 1.8

    assert make_room_spec(0, "empty").items == []
    assert {it.kind for it in make_room_spec(0, "living").items} == {"table", "chair", "box", "cup",
                                                                    "sofa", "shelf", "lamp"}
    with pytest.raises(ValueError, match="unknown layout"):
        make_room_spec(0, "kitchen")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_camera_paths_are_clear_smooth_and_closed(layout):
    from cloudstudio.io.cameras import rotation_error_deg
    from cloudstudio.io.synthetic import _clear
    from cloudstudio.io.synthetic_room import build_room

    lite = build_room(make_room_spec(5, layout), textured=False)  # paths need only the geometry
    for kind in ("walk", "orbit"):
        c2w = camera_path(lite, 60, kind, seed=3)
        assert _clear(lite, c2w[:, :3, 3], clearance=0.3)
        step = np.linalg.norm(np.diff(c2w[:, :3, 3], axis=0, append=c2w[:1, :3, 3]), axis=1)
        assert 0.02 < step.min() and step.max() < 0.35  # parallax without losing overlap (loop closes)
        rot = rotation_error_deg(c2w[:, :3, :3], np.roll(c2w[:, :3, :3], -1, 0))
        assert rot.max() < 12.0
        np.testing.assert_allclose(np.einsum("nij,nik->njk", c2w[:, :3, :3], c2w[:, :3, :3]),
                                   np.broadcast_to(np.eye(3), (60, 3, 3)), atol=1e-9)


# ---------------------------------------------------------------- edits

def _view_of(room, oid, intr):
    """A walk pose of the demo path that sees object ``oid`` well, and its render."""
    c2w = camera_path(room, 90, "walk", seed=0)[::9]
    v = render_views(room, c2w, intr)
    k = int(np.argmax([(v.instance[i] == oid).sum() for i in range(len(c2w))]))
    return c2w[k], type(v)(v.rgb[k:k + 1], v.depth[k:k + 1], v.instance[k:k + 1], v.semantic[k:k + 1])


def test_remove_reveals_what_was_behind(room):
    import cv2

    intr = default_intrinsics(160, 120)
    c2w, before = _view_of(room, 4, intr)  # object 4: the box standing on the table
    mask = before.instance[0] == 4
    assert mask.sum() > 20
    after = render_edited(room, c2w, intr, Remove(4))
    assert 4 not in after.instance and 4 in room.object_ids()  # the original room is unchanged
    # what was behind is farther, except on the contact line with the table, where it is equal
    assert (after.depth[0][mask] >= before.depth[0][mask] - 1e-4).all()
    assert (after.depth[0][mask] > before.depth[0][mask] + 1e-3).mean() > 0.8
    assert (after.instance[0][mask] == 1).mean() > 0.5  # mostly the table (id 1) under it
    for name in ("depth", "instance", "semantic"):
        np.testing.assert_array_equal(getattr(after, name)[0][~mask], getattr(before, name)[0][~mask])
    # colour is anti-aliased on edges: bit-exact outside a 1-pixel ring around the old mask
    ring = cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    np.testing.assert_array_equal(after.rgb[0][~ring], before.rgb[0][~ring])
    with pytest.raises(KeyError, match="no object with id 99"):
        apply_edit(room, Remove(99))


def test_move_shifts_the_mask_by_the_projected_motion(room):
    intr = default_intrinsics(160, 120)
    c2w, before = _view_of(room, 4, intr)
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.08, 0.0] if abs(c2w[0, 2]) > abs(c2w[1, 2]) else [0.08, 0.0, 0.0]  # across the view
    after = render_edited(room, c2w, intr, Move(4, T))
    lo, hi = room.object(4).aabb()
    centre = (lo + hi) / 2
    uv, _ = project(np.stack([centre, centre + T[:3, 3]]), c2w, intr)
    m0, m1 = before.instance[0] == 4, after.instance[0] == 4

    def centroid(m):
        r, c = np.nonzero(m)
        return np.array([c.mean(), r.mean()])
    shift = centroid(m1) - centroid(m0)
    assert np.linalg.norm(uv[1] - uv[0]) > 3.0
    np.testing.assert_allclose(shift, uv[1] - uv[0], atol=1.5)
    pts = backproject(after.depth[0], intr, c2w).reshape(120, 160, 3)[m1]
    assert (pts > lo + T[:3, 3] - 5e-3).all() and (pts < hi + T[:3, 3] + 5e-3).all()


def test_add_inserts_a_mesh(room):
    import trimesh

    intr = default_intrinsics(80, 60)
    eye = np.array([0.0, -1.8, 1.2])
    T = np.eye(4)
    T[:3, 3] = [0.0, -1.8, 0.15]  # a 0.3 m cube standing on the floor below the camera
    edited = apply_edit(room, Add(trimesh.creation.box((0.3, 0.3, 0.3)), T, 9, "crate"))
    new = edited.objects[-1]
    assert new.id == 9 and new.cls == 9 and len(room.objects) == 8
    v = render_views(edited, _pose(eye, DOWN), intr)
    m = v.instance[0] == 9
    # the top face at z = 0.3 seen from 1.2 m: z-depth 0.9 (fronto-parallel); f=57.1 px/m at
    # 0.9 m -> the 0.3 m face spans 0.3 * 57.1 / 0.9 = 19 px
    np.testing.assert_allclose(v.depth[0][m], 0.9, atol=1e-4)
    assert abs(m.sum() - 19.0**2) < 2 * 19 * 2
    assert (v.semantic[0][m] == 9).all() and (v.semantic[0][~m] == 1).all()
    assert v.rgb[0][m].std() > 10  # the inserted mesh is textured, not flat


# ---------------------------------------------------------------- texture richness

def test_demo_frame_has_rich_sift_features():
    import cv2

    room = make_room(0, named_scene("demo").layout)  # the demo's own texture density
    intr = default_intrinsics(320, 240)
    c2w = camera_path(room, 90, named_scene("demo").path, seed=0)[[0, 45]]
    v = render_views(room, c2w, intr)
    for rgb in v.rgb:
        kp = cv2.SIFT_create().detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
        assert len(kp) >= 500, len(kp)


# ---------------------------------------------------------------- scene folders

def _fast(layout: str, seed: int):
    from dataclasses import replace

    return replace(make_room_spec(seed, layout), texels_per_m=FAST_TEXELS)


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "scene"
    calls = []
    files = write_scene(out, _fast("table_top", 3), n_views=6, width=64, height=48, holdout_every=3,
                        progress=lambda d, t: calls.append((d, t)))
    assert calls == [(i, 6) for i in range(1, 7)]
    return files


def test_scene_folder_contents(scene_dir):
    import cv2
    import trimesh

    root = scene_dir.root
    gt = json.loads(scene_dir.gt.read_text())
    assert gt["classes"] == {str(k): v for k, v in CLASSES.items()} and gt["classes"]["7"] == "shelf"
    assert gt["test_indices"] == [0, 3] == scene_dir.test_indices and gt["train_indices"] == [1, 2, 4, 5]
    c2w = np.asarray(gt["c2w"])
    assert c2w.shape == (6, 4, 4)
    np.testing.assert_array_equal(c2w, camera_path(room_from_gt(scene_dir.gt), 6, "orbit", 3))
    inst = cv2.imread(str(root / gt["frames"][1]["instance"]), cv2.IMREAD_UNCHANGED)
    depth = np.load(root / gt["frames"][1]["depth"])
    assert inst.dtype == np.uint16 and depth.dtype == np.float32 and depth.shape == (48, 64)
    ids = {o["id"] for o in gt["objects"]}
    assert set(np.unique(inst).tolist()) - {0} <= ids
    for o in gt["objects"]:
        mesh = trimesh.load(root / o["mesh"])
        lo, hi = np.asarray(o["aabb"])
        np.testing.assert_allclose(mesh.bounds, [lo, hi], atol=1e-5)  # PLY is in world coordinates
        assert mesh.is_watertight
    cap = cv2.VideoCapture(str(scene_dir.video))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 6


def test_transforms_json_matches_gt(scene_dir):
    dataset = pytest.importorskip("cloudstudio.io.dataset", reason="io.dataset not written yet")
    scene = dataset.load_transforms_json(scene_dir.transforms)
    gt = json.loads(scene_dir.gt.read_text())
    np.testing.assert_allclose(scene.c2w, np.asarray(gt["c2w"]), atol=1e-12)
    assert scene.test_indices == [0, 3]
    assert [p.name for p in scene.image_paths][:2] == ["00000.png", "00001.png"]
    assert scene.intrinsics[0].to_dict() == gt["intrinsics"]
    assert scene.points is not None and len(scene.points) > 1000
    np.testing.assert_allclose(scene.up, [0, 0, 1])


def test_write_scene_is_deterministic_and_seed_dependent(scene_dir, tmp_path):
    # the path depends on n_views (one loop), so "again" repeats the fixture's exact arguments
    size = {"n_views": 6, "width": 64, "height": 48, "holdout_every": 3}
    again = write_scene(tmp_path / "again", _fast("table_top", 3), **size)
    other = write_scene(tmp_path / "other", _fast("table_top", 4), **size)
    for i in range(2):
        assert again.images[i].read_bytes() == scene_dir.images[i].read_bytes()
        assert other.images[i].read_bytes() != scene_dir.images[i].read_bytes()
    from cloudstudio.io.errors import InputError

    with pytest.raises(InputError, match="not an empty folder"):
        write_scene(tmp_path / "again", _fast("table_top", 3), n_views=2, width=64, height=48)


def test_named_scenes():
    from cloudstudio.io.errors import InputError

    demo = named_scene("demo")
    assert (demo.n_views, demo.width, demo.height, demo.path) == (90, 640, 480, "walk")
    bench = named_scene("bench-room")
    assert (bench.n_views, bench.width, bench.height, bench.holdout_every) == (100, 320, 240, 5)
    r = named_scene("room-chair_under_table-7")
    assert (r.layout, r.seed) == ("chair_under_table", 7)
    with pytest.raises(InputError, match="Unknown synthetic scene"):
        named_scene("room-kitchen-1")
