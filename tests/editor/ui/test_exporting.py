"""Exports without a GUI: PLY round trip, the fly-through path, an MP4 that decodes, and the
mesh export writing the very bytes `cloudstudio export` writes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cloudstudio.editor.jobs import JobFailed, JobFinished, JobRunner, QueueBridge
from cloudstudio.editor.ui import exporting
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.errors import InputError
from cloudstudio.io.ply import read_points_ply


def test_point_cloud_round_trip(tmp_path: Path) -> None:
    pts = np.array([[0, 0, 0], [1, 2, 3]], np.float32)
    cols = np.array([[255, 0, 0], [0, 10, 200]], np.uint8)
    out = exporting.export_point_cloud(tmp_path / "e" / "p.ply", pts, cols)
    xyz, rgb = read_points_ply(out)
    np.testing.assert_array_equal(xyz, pts)
    np.testing.assert_array_equal(rgb, cols)
    with pytest.raises(InputError):
        exporting.export_point_cloud(tmp_path / "q.ply", np.zeros((0, 3)), np.zeros((0, 3)))


def _run(job, timeout: float = 30):
    bridge, events = QueueBridge(), []
    JobRunner(bridge, events.append).start("job", job)
    bridge.run_until(lambda: events and isinstance(events[-1], (JobFinished, JobFailed)), timeout)
    return events[-1]


def test_flythrough_path_is_io_geometrys_linear_path_through_the_cameras(tmp_path: Path, monkeypatch) -> None:
    from cloudstudio.io.geometry import interpolate_poses
    from cloudstudio.nerf import render_api
    from scipy.spatial.transform import Rotation

    seen = []

    class View:
        def __init__(self, intr):
            self.rgb = np.zeros((intr.height, intr.width, 3), np.float32)

    def fake_render(tm, intr, c2w, cancel=None):
        seen.append(np.array(c2w))
        return View(intr)

    monkeypatch.setattr(render_api, "render_view", fake_render)
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    # two cameras 2 apart, the second turned 90 deg about z: halfway is x = 1 at 45 deg
    a, b = np.eye(4), np.eye(4)
    b[:3, 3] = [2.0, 0.0, 0.0]
    b[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    assert isinstance(_run(exporting.flythrough_job(None, [(intr, a), (intr, b)], tmp_path / "f.mp4",
                                                    width=32, frames_per_camera=2)), JobFinished)
    assert len(seen) == 3
    np.testing.assert_allclose(seen[1][:3, 3], [1.0, 0.0, 0.0])
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    np.testing.assert_allclose(seen[1][:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_array_equal(seen[0], a)
    np.testing.assert_array_equal(seen[2], b)
    # random cameras: the path is io.geometry's linear one, and passes every camera bit for bit
    rng = np.random.default_rng(0)
    keys = np.tile(np.eye(4), (4, 1, 1))
    keys[:, :3, :3] = Rotation.random(4, random_state=1).as_matrix()
    keys[:, :3, 3] = rng.normal(size=(4, 3))
    for n in (1, 3):
        seen.clear()
        assert isinstance(_run(exporting.flythrough_job(None, [(intr, k) for k in keys], tmp_path / f"{n}.mp4",
                                                        width=32, frames_per_camera=n)), JobFinished)
        np.testing.assert_array_equal(np.stack(seen), interpolate_poses(keys, n, "linear"))
        np.testing.assert_array_equal(np.stack(seen)[::n], keys)


def test_flythrough_writes_a_decodable_mp4(tmp_path: Path, monkeypatch) -> None:
    import cv2
    from cloudstudio.nerf import render_api

    class View:
        def __init__(self, rgb):
            self.rgb = rgb

    def fake_render(tm, intr, c2w, cancel=None):
        # grey level = 0.2 + camera x / 10: frames get brighter along the path
        return View(np.full((intr.height, intr.width, 3), 0.2 + c2w[0, 3] / 10, np.float32))

    monkeypatch.setattr(render_api, "render_view", fake_render)
    intr = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)
    cams = []
    for x in range(4):
        c = np.eye(4)
        c[0, 3] = float(x)
        cams.append((intr, c))
    out = tmp_path / "fly.mp4"
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append)
    runner.start("fly", exporting.flythrough_job(None, cams, out, width=32, frames_per_camera=2))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished), 30)
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f.mean())
    # 3 segments x 2 frames + the last camera = 7 frames of 32x24; brightness rises with x:
    # 255 * (0.2 + x/10) for x = 0, 0.5, ..., 3 -> 51 ... 127.5 (mp4v is lossy: +-4 levels)
    assert len(frames) == 7
    np.testing.assert_allclose(frames, [255 * (0.2 + x / 20) for x in range(7)], atol=4)
    assert not list(tmp_path.glob(".*part*"))


def _baked_box():
    """A coloured box as nerf.bake would hand it over (colours in [0, 1])."""
    import trimesh
    from cloudstudio.nerf.bake import BakedMesh
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2))
    colours = np.linspace(0.0, 1.0, len(box.vertices) * 3).reshape(-1, 3)
    return BakedMesh(np.asarray(box.vertices), np.asarray(box.faces), colours, watertight=True, voxel=0.01)


def _editor_export(tm, cams, path: Path, project: Path):
    bridge, events = QueueBridge(), []
    runner = JobRunner(bridge, events.append)
    runner.start("mesh", exporting.export_mesh_job(tm, cams, path, project))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished | JobFailed), 30)
    return events[-1]


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
def test_editor_mesh_export_writes_the_bytes_the_cli_writes(tmp_path: Path, monkeypatch, fmt) -> None:
    """The same baked mesh through `cloudstudio export` and through the editor's Export mesh
    button: the same writer (nerf.export.write_baked), so byte for byte the same file; a GLB
    carries the scene's up axis (here a tilted one) in its node transform."""
    from cloudstudio import cli
    from cloudstudio.io.export import mesh_bytes
    from cloudstudio.nerf import bake, export
    project = tmp_path / "project"
    project.mkdir()
    baked = _baked_box()
    up = np.array([0.0, -0.6, 0.8])
    monkeypatch.setattr(export, "scene_up", lambda p: up if Path(p) == project else None)
    monkeypatch.setattr(export, "bake_scene", lambda *a, **k: (baked, []))
    monkeypatch.setattr(bake, "bake_mesh", lambda *a, **k: baked)
    by_cli, by_editor = tmp_path / f"cli.{fmt}", tmp_path / f"editor.{fmt}"
    assert cli.main(["export", str(project), "--what", "mesh", "-o", str(by_cli), "-q"]) == 0
    done = _editor_export(None, [], by_editor, project)
    assert isinstance(done, JobFinished) and done.result == by_editor
    assert by_editor.read_bytes() == by_cli.read_bytes()
    if fmt == "glb":  # upright: not the bytes of the same mesh without the up axis
        assert by_cli.read_bytes() != mesh_bytes(baked.vertices, baked.faces, baked.vertex_colors, "glb")


def test_editor_mesh_export_refuses_an_empty_mesh(tmp_path: Path, monkeypatch) -> None:
    from cloudstudio.nerf import bake, export
    from cloudstudio.nerf.bake import BakedMesh
    monkeypatch.setattr(export, "scene_up", lambda p: None)
    empty = BakedMesh(np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3)), watertight=False, voxel=0.01)
    monkeypatch.setattr(bake, "bake_mesh", lambda *a, **k: empty)
    done = _editor_export(None, [], tmp_path / "m.ply", tmp_path)
    assert isinstance(done, JobFailed) and "came out empty" in done.error.what
    assert not (tmp_path / "m.ply").exists()
