"""bench/real_rooms.py: the registry of real room captures (well-formed provenance), the message
when a room is missing, the sorted-name every-8th split on tiny fake rooms (COLMAP text model
and transforms.json written with io's own conversions and writer), room_video's reuse of an
ingest in WORK, and bench nerf's scale / source defaults for the rooms. No real data needed."""

from __future__ import annotations

import argparse
import re

import numpy as np
import pytest
from cloudstudio.bench import nerf as bench_nerf
from cloudstudio.bench import real_rooms as rr
from cloudstudio.io.cameras import Intrinsics, c2w_to_colmap, intrinsics_to_colmap
from cloudstudio.io.dataset import SceneData, save_transforms_json
from cloudstudio.io.errors import InputError
from helpers.rooms import ring_c2w
from PIL import Image

INTR = Intrinsics(64, 48, 60.0, 60.0, 32.0, 24.0)


def _images(folder, names) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name in names:
        Image.fromarray(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(folder / name)


def _colmap_room(root, n=10):
    """A COLMAP text model of n ring cameras (one PINHOLE camera) and 5 points; images named
    in reverse of their COLMAP ids, so the split must follow the names."""
    names = [f"frame_{k:03d}.jpg" for k in range(n)]
    _images(root / "images", names)
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    model, params = intrinsics_to_colmap(INTR)
    (sparse / "cameras.txt").write_text(f"1 {model} 64 48 {' '.join(map(str, params))}\n")
    q, t = c2w_to_colmap(ring_c2w(n))
    lines = []
    for k in range(n):
        image_id = n - k
        lines += [f"{image_id} {' '.join(map(str, q[k]))} {' '.join(map(str, t[k]))} 1 {names[k]}", ""]
    (sparse / "images.txt").write_text("\n".join(lines) + "\n")
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (5, 3))
    (sparse / "points3D.txt").write_text("".join(f"{i + 1} {x} {y} {z} 128 128 128 0.5\n"
                                                 for i, (x, y, z) in enumerate(pts)))
    return names


def test_registry_is_well_formed() -> None:
    assert {"room_video", "real_estate_room", "llff_room", "indoor_hall"} <= set(rr.ROOMS)
    for name, room in rr.ROOMS.items():
        assert room.name == name
        assert re.fullmatch(r"[0-9a-f]{40}", room.commit), name
        assert re.fullmatch(r"[\w.-]+/[\w.-]+", room.repository), name
        assert room.format in rr.FORMATS, name
        assert room.licence and room.what and room.staged and room.path
        assert 0 < room.image_scale <= 1
        record = room.source_record()
        assert record["repository"] == room.repository and record["commit"] == room.commit
        assert record["split"] == rr.SPLIT
    assert rr.ROOMS["room_video"].format == "video"
    assert rr.ROOMS["room_video"].commit.startswith("4d65b91")  # the shared data README's commit


def test_missing_room_says_where_to_get_it(tmp_path, monkeypatch) -> None:
    with pytest.raises(InputError) as err:
        rr.room_folder("real_estate_room", tmp_path)
    room = rr.ROOMS["real_estate_room"]
    assert "real_estate_room" in err.value.what and str(tmp_path) in err.value.what
    assert room.repository in err.value.fix and room.commit in err.value.fix
    assert "sparse/0" in err.value.fix and rr.ROOMS_ENV in err.value.fix
    monkeypatch.setenv(rr.ROOMS_ENV, str(tmp_path / "elsewhere"))
    with pytest.raises(InputError, match="elsewhere"):
        rr.room_folder("indoor_hall")
    with pytest.raises(InputError, match="not a registered real room"):
        rr.room_folder("no-such-room", tmp_path)
    with pytest.raises(InputError) as err:
        rr.room_folder("room_video", tmp_path)
    assert "room_video/room.mp4" in err.value.fix


def test_colmap_room_loads_with_every_8th_by_name_held_out(tmp_path) -> None:
    names = _colmap_room(tmp_path / "rooms" / "real_estate_room")
    scene, train, test, split = bench_nerf.load_scene("real_estate_room", tmp_path / "work",
                                                      tmp_path / "rooms", {})
    assert len(scene) == 10 and len(scene.points) == 5 and split == rr.SPLIT
    held = sorted(scene.image_paths[i].name for i in test)
    assert held == [names[0], names[8]]
    assert sorted(train + test) == list(range(10))
    assert scene.intrinsics[0].width == 64 and scene.intrinsics[0].height == 48
    # --data may also name the room's own folder
    again = rr.room_folder("real_estate_room", tmp_path / "rooms" / "real_estate_room")
    assert again == tmp_path / "rooms" / "real_estate_room"


def test_transforms_room_split_follows_sorted_names(tmp_path, monkeypatch) -> None:
    root = tmp_path / "rooms" / "indoor_hall"
    names = [f"{k:06d}.jpg" for k in range(12)]
    order = names[::-1]  # listed in reverse: the split must not follow the file order
    _images(root / "images", names)
    scene = SceneData([root / "images" / n for n in order], [INTR] * 12, ring_c2w(12))
    scene.train_indices, scene.test_indices = list(range(12)), []
    save_transforms_json(scene, root / "transforms.json")
    monkeypatch.setenv(rr.ROOMS_ENV, str(tmp_path / "rooms"))
    loaded, train, test, _ = rr.load_room("indoor_hall", None, tmp_path / "work")
    assert sorted(loaded.image_paths[i].name for i in test) == [names[0], names[8]]
    assert len(train) == 10


def test_too_few_images_to_hold_out(tmp_path) -> None:
    _colmap_room(tmp_path / "real_estate_room", n=1)
    with pytest.raises(InputError, match="too few"):
        rr.load_room("real_estate_room", tmp_path, tmp_path / "work")


def test_room_video_reuses_an_ingest_in_work(tmp_path, monkeypatch) -> None:
    project = tmp_path / "work" / "room_video"
    (project / "sfm").mkdir(parents=True)
    (project / "sfm" / "scene.json").write_text("{}")

    def no_ingest(*a, **k):
        raise AssertionError("must reuse the existing project")
    monkeypatch.setattr("cloudstudio.io.ingest.ingest", no_ingest)
    assert rr.ingest_room_video(tmp_path / "room.mp4", tmp_path / "work") == project


def test_bench_defaults_for_rooms() -> None:
    assert bench_nerf.default_scale("real_estate_room") == 0.5
    assert bench_nerf.default_scale("room_video") == 1.0
    assert bench_nerf.default_scale("cup") == bench_nerf.REAL_SCALE
    assert bench_nerf.default_scale("bench-room") == 1.0
    assert bench_nerf.is_real("indoor_hall") and bench_nerf.is_real("cup")
    assert not bench_nerf.is_real("bench-room")
    assert bench_nerf.source_record("indoor_hall")["commit"] == rr.ROOMS["indoor_hall"].commit
    assert bench_nerf.source_record("bench-room") is None
    parser = argparse.ArgumentParser()
    bench_nerf.add_parser(parser.add_subparsers())
    args = parser.parse_args(["nerf", "--scene", "real_estate_room", "--data", "/x", "--json", "r.json"])
    assert args.scene == "real_estate_room" and args.data == "/x"
