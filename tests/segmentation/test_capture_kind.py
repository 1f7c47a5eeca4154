"""segment --kind auto: a room or one object, from the cameras and the scene points."""

from __future__ import annotations

import numpy as np
import pytest
from cloudstudio.bench.data import data_dir
from cloudstudio.segmentation.capture_kind import MAX_BEYOND, decide

DATA = data_dir()


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """c2w (4,4), OpenCV axes (+z forward, +y down)."""
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    x /= np.linalg.norm(x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, np.cross(z, x), z, eye
    return m


def ring(n=24, radius=1.0, height=0.5, target=(0.0, 0.0, 0.0)) -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([look_at((radius * np.cos(a), radius * np.sin(a), height), target) for a in t])


def test_a_ring_round_an_object_is_an_object_and_walls_round_it_make_a_room() -> None:
    rng = np.random.default_rng(0)
    cams = ring()
    cup = rng.normal(0, 0.1, (2000, 3))
    d = decide(cams, cup)
    assert d.kind == "object" and d.beyond == 0.0 and d.axis_deg < 1.0
    # the same ring inside a 4 m room: floor and walls all lie beyond the cameras
    floor = np.c_[rng.uniform(-2, 2, (3000, 2)), np.full(3000, -0.8)]
    walls = np.c_[rng.choice([-2.0, 2.0], 3000), rng.uniform(-2, 2, 3000), rng.uniform(-0.8, 1.8, 3000)]
    d = decide(cams, np.concatenate([cup, floor, walls]))
    assert d.kind == "room" and d.beyond > MAX_BEYOND and "beyond" in d.reason
    # a little background behind the object is still an object (cup: 2 % beyond, beer 11 %)
    d = decide(cams, np.concatenate([cup, walls[:150]]))
    assert d.kind == "object" and 0.05 < d.beyond < MAX_BEYOND


def test_cameras_looking_outward_or_parallel_are_a_room() -> None:
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    outward = np.stack([look_at((0.1 * np.cos(a), 0.1 * np.sin(a), 1.5), (3 * np.cos(a), 3 * np.sin(a), 1.2))
                        for a in t])
    pts = np.random.default_rng(1).normal(0, 0.1, (500, 3))
    d = decide(outward, pts)
    assert d.kind == "room" and "do not look at one point" in d.reason
    dolly = np.stack([look_at((x, 0.0, 1.5), (x, 3.0, 1.5)) for x in np.linspace(0, 2, 10)])
    assert decide(dolly, pts).kind == "room"
    assert decide(ring()[:2], pts).kind == "room"  # two cameras: not enough to tell


def test_without_points_it_stays_a_room_and_says_why() -> None:
    d = decide(ring(), None)
    assert d.kind == "room" and "too few" in d.reason
    assert decide(ring(), np.zeros((10, 3))).kind == "room"


@pytest.mark.parametrize("name", ["cup", "beer", "mouse"])
def test_the_real_object_captures_are_objects(name) -> None:
    from cloudstudio.io.dataset import load_colmap_model

    if not (DATA / name / "sparse" / "0").is_dir():
        pytest.skip(f"{DATA / name} is not here")
    scene = load_colmap_model(DATA / name / "sparse" / "0", DATA / name / "images")
    d = decide(scene.c2w, scene.points)
    assert d.kind == "object", d


def test_a_synthetic_room_is_a_room_though_its_cameras_look_at_its_centre(tmp_path) -> None:
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.segmentation.capture_kind import decide_for_project

    root = write_scene(tmp_path / "r", "room-table_top-0", n_views=12, width=48, height=36).root
    d = decide_for_project(root)
    assert d.kind == "room" and d.axis_deg < 20 and d.beyond > 0.3, d
