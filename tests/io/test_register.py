"""Registration of a new capture into a project's frozen camera frame (io/register.py, issue 20):
a second walk through a synthetic room lands on its ground-truth poses with every old camera
untouched; a capture of something else is refused and writes nothing."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from cloudstudio.io.cameras import rotation_error_deg
from cloudstudio.io.errors import InputError
from cloudstudio.io.register import RegisterConfig, new_intrinsics, register_source
from cloudstudio.io.register_colmap import pairs_to_match
from cloudstudio.io.scenefile import load_scene

from helpers.update_rooms import new_capture, old_project


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    base = tmp_path_factory.mktemp("register")
    files, proj = old_project(base)
    return base, files, proj


def test_pairs_known_answer() -> None:
    # 3 old, 2 new, overlaps 1: old neighbours (0,1)(1,2), new neighbours (3,4), then each new
    # frame with every old one
    cfg = RegisterConfig(old_overlap=1, new_overlap=1)
    assert pairs_to_match(3, 2, cfg) == [(0, 1), (1, 2), (3, 4), (0, 3), (1, 3), (2, 3), (0, 4), (1, 4), (2, 4)]
    # at most 4 new x old pairs: 2 evenly spaced old frames (0 and 2) per new frame
    cfg.max_new_old_pairs = 4
    assert pairs_to_match(3, 2, cfg)[3:] == [(0, 3), (2, 3), (0, 4), (2, 4)]


def test_new_intrinsics_share_or_scale_the_old_camera() -> None:
    from cloudstudio.io.cameras import Intrinsics
    old = [Intrinsics(160, 120, 114.0, 114.0, 80.0, 60.0)]
    assert new_intrinsics(old, 160, 120) is old[0]
    assert new_intrinsics(old, 320, 240).fx == 228.0  # same aspect: scaled x2
    with pytest.raises(InputError, match="fits none of the project's cameras"):
        new_intrinsics(old, 120, 160)  # portrait


def test_second_walk_registers_in_the_old_frame(room) -> None:
    base, files, proj = room
    before_files = _tree_digest(proj)
    old_c2w = load_scene(proj).c2w.copy()
    new = new_capture(base / "walk2", files.gt, n=8, seed=5)
    reg = register_source(proj, new.folder, base / "work-walk2")
    assert reg.registered == 8 == reg.total and reg.unregistered == []
    gt = new.c2w[[int(n[:5]) for n in reg.names]]
    rot = rotation_error_deg(reg.c2w[:, :3, :3], gt[:, :3, :3])
    centre = np.linalg.norm(reg.c2w[:, :3, 3] - gt[:, :3, 3], axis=1)
    extent = float(np.linalg.norm(np.ptp(old_c2w[:, :3, 3], axis=0)))
    print(f"rotation error median {np.median(rot):.3f} max {rot.max():.3f} deg; centre error median "
          f"{np.median(centre) * 1000:.1f} mm ({np.median(centre) / extent:.2%} of the camera extent "
          f"{extent:.2f} m); reprojection median {np.median(reg.reprojection_error_px):.3f} px; "
          f"old cameras moved in COLMAP's model {reg.old_cameras_moved:.2g}; {reg.seconds}")
    # measured at 160x120 px: median 0.04 deg, max 0.16 deg, 3.7 mm (the targets are
    # 0.2 deg and 0.5 % of the extent)
    assert np.median(rot) < 0.2 and rot.max() < 0.4, rot
    assert np.median(centre) < 0.005 * extent, centre
    assert (reg.reprojection_error_px < 1.0).all() and (reg.observations >= 30).all()
    # the old cameras: the project's own poses, bit for bit, and COLMAP held them (to rounding)
    assert np.array_equal(reg.old_c2w, old_c2w)
    assert np.array_equal(load_scene(proj).c2w, old_c2w)
    assert reg.old_cameras_moved <= 1e-12
    assert _tree_digest(proj) == before_files  # the project is only read
    assert len(reg.points) > 100


@pytest.mark.parametrize("what", ["noise", "other-room"])
def test_capture_of_something_else_is_refused(room, what: str) -> None:
    import cv2
    base, _files, proj = room
    before_files = _tree_digest(proj)
    folder = base / f"new-{what}"
    if what == "noise":
        folder.mkdir()
        rng = np.random.default_rng(0)
        for i in range(8):
            noise = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
            cv2.imwrite(str(folder / f"{i:05d}.png"), cv2.GaussianBlur(noise, (3, 3), 0))
    else:  # another room (bedroom layout, seed 7): textured, but nothing of the project's room
        from cloudstudio.io.synthetic import write_scene
        write_scene(base / "other", "room-bedroom-7", n_views=8, width=160, height=120, holdout_every=0)
        folder = base / "other" / "images"
    with pytest.raises(InputError, match="does not fit the project's room: 0 of 8"):
        register_source(proj, folder, base / f"work-{what}")
    assert _tree_digest(proj) == before_files


BEER = __import__("cloudstudio.bench.data", fromlist=["data_dir"]).data_dir() / "beer"


@pytest.mark.skipif(not (BEER / "sparse" / "0").is_dir(), reason="shared data not present")
def test_real_capture_registers_against_the_reference_cameras(tmp_path: Path) -> None:
    # beer (a phone video of a can): the reference COLMAP model's even frames are the old,
    # fixed cameras, its odd frames the new capture, at half size (360x640)
    import cv2
    from cloudstudio.io.dataset import load_colmap_model
    from cloudstudio.io.register import register_capture
    scene = load_colmap_model(BEER / "sparse" / "0", BEER / "images")
    (tmp_path / "img").mkdir()
    paths = []
    for p in scene.image_paths:
        im = cv2.imread(str(p))
        im = cv2.resize(im, (im.shape[1] // 2, im.shape[0] // 2), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(tmp_path / "img" / p.name), im, [cv2.IMWRITE_JPEG_QUALITY, 95])
        paths.append(tmp_path / "img" / p.name)
    intr = [k.scaled(0.5) for k in scene.intrinsics]
    old, new = list(range(0, len(paths), 2)), list(range(1, len(paths), 2))
    old_c2w = scene.c2w[old].copy()
    reg = register_capture([paths[i] for i in old], [intr[i] for i in old], old_c2w,
                           [paths[i] for i in new], tmp_path / "work")
    assert reg.registered == len(new) and np.array_equal(reg.old_c2w, old_c2w)
    assert reg.old_cameras_moved <= 1e-12
    gt = scene.c2w[[new[[paths[i].name for i in new].index(n)] for n in reg.names]]
    rot = rotation_error_deg(reg.c2w[:, :3, :3], gt[:, :3, :3])
    centre = np.linalg.norm(reg.c2w[:, :3, 3] - gt[:, :3, 3], axis=1)
    extent = float(np.linalg.norm(np.ptp(scene.c2w[:, :3, 3], axis=0)))
    print(f"beer: {reg.registered}/{len(new)}, rotation median {np.median(rot):.3f} deg, centre "
          f"median {np.median(centre) / extent:.3%} of the extent; off by > 1 deg: "
          f"{[n for n, a in zip(reg.names, rot) if a > 1]}")
    # measured: median 0.13-0.14 deg, 0.24-0.28 % of the extent; 0053 is off (179 deg), in some runs
    # 0035 too (36 deg; multi-threaded RANSAC is not deterministic):
    # the reference model itself folds there (0034 -> 0035 turns 170 deg, 0052 -> 0053 167 deg,
    # its other neighbours ~10 deg), and a new frame follows the fixed old frames it matches
    assert np.median(rot) < 0.3 and np.median(centre) < 0.005 * extent
    assert (rot < 1.0).mean() >= 0.9


def test_video_of_a_second_walk_registers(room) -> None:
    # the new capture as a video (mp4v, 40 frames): keyframes by io/capture, then registration
    import cv2
    from cloudstudio.io.synthetic import camera_path, default_intrinsics, render_views, room_from_gt
    base, files, proj = room
    scene_room = room_from_gt(files.gt)
    c2w = camera_path(scene_room, 40, "walk", seed=5)
    views = render_views(scene_room, c2w, default_intrinsics(160, 120))
    video = base / "walk2.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (160, 120))
    for im in views.rgb:
        writer.write(np.ascontiguousarray(im[..., ::-1]))
    writer.release()
    reg = register_source(proj, video, base / "work-video")
    assert reg.registered == reg.total >= 20 and len(reg.sources) == reg.registered
    rot = rotation_error_deg(reg.c2w[:, :3, :3], c2w[reg.sources, :3, :3])
    print(f"video: {reg.registered} keyframes of 40 frames placed, rotation error median "
          f"{np.median(rot):.3f} max {rot.max():.3f} deg")
    assert np.median(rot) < 0.2 and rot.max() < 0.5
