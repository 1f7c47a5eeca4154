"""Exports without a GUI: PLY round trip, the fly-through path, an MP4 that decodes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from cloudstudio.editor.jobs import JobFinished, JobRunner, QueueBridge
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


def test_interpolated_path_passes_through_cameras() -> None:
    a, b = np.eye(4), np.eye(4)
    b[:3, 3] = [2.0, 0.0, 0.0]
    b[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]   # 90 deg about z
    poses = exporting.interpolate_path(np.stack([a, b]), 2)
    assert len(poses) == 3
    np.testing.assert_allclose(poses[1][:3, 3], [1.0, 0.0, 0.0])
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)      # halfway: 45 deg
    np.testing.assert_allclose(poses[1][:3, :3], [[c, -s, 0], [s, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(poses[2], b)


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
