"""Saved viewpoints: the fly-through interpolation (known answers) and the file round trip."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from cloudstudio.editor.ui import viewpoints as vp
from cloudstudio.io.errors import InputError
from scipy.spatial.transform import Rotation


def pose(rotvec_deg, centre) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    m[:3, 3] = centre
    return m


def test_midpoint_of_two_poses_is_half_angle_and_mean_centre() -> None:
    a = pose([0, 0, 0], [0.0, 0.0, 0.0])
    b = pose([0, 0, 90], [2.0, 4.0, -2.0])
    for mode in vp.CENTRE_MODES:
        out = vp.interpolate_poses(np.stack([a, b]), 2, centres=mode)
        assert len(out) == 3  # (2 keys - 1) * 2 frames + 1
        # half of a 90 deg turn about z is 45 deg about z; the centre is the mean (1, 2, -1)
        np.testing.assert_allclose(out[1][:3, :3], pose([0, 0, 45], [0, 0, 0])[:3, :3], atol=1e-12)
        np.testing.assert_allclose(out[1][:3, 3], [1.0, 2.0, -1.0], atol=1e-12)


def test_endpoints_and_keys_are_exact() -> None:
    keys = np.stack([pose([0, 0, 0], [0, 0, 0]), pose([10, 20, 30], [1, 0, 0]),
                     pose([-40, 5, 170], [1, 1, 0.5]), pose([0, 90, 0], [0, 2, 1])])
    for mode in vp.CENTRE_MODES:
        out = vp.interpolate_poses(keys, 5, centres=mode)
        assert len(out) == 3 * 5 + 1
        np.testing.assert_array_equal(out[::5], keys)  # bit for bit, not just close


def test_rotations_stay_orthonormal_and_turn_monotonically() -> None:
    a, b = pose([0, 0, 0], [0, 0, 0]), pose([30, -60, 120], [1, 2, 3])
    out = vp.interpolate_poses(np.stack([a, b]), 50)
    for m in out:
        r = m[:3, :3]
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
        assert math.isclose(np.linalg.det(r), 1.0, abs_tol=1e-12)
        np.testing.assert_array_equal(m[3], [0, 0, 0, 1])
    # slerp: the angle from `a` grows linearly, one fiftieth of the whole turn per frame
    total = Rotation.from_matrix(b[:3, :3]).magnitude()
    angles = [Rotation.from_matrix(m[:3, :3]).magnitude() for m in out]
    np.testing.assert_allclose(angles, np.linspace(0, total, 51), atol=1e-9)


def test_catmull_rom_is_smooth_where_linear_has_a_corner() -> None:
    # centres on an L: (0,0,0) -> (1,0,0) -> (1,1,0); at the corner key the linear path's
    # velocity jumps from +x to +y (1 per axis), Catmull-Rom's is continuous up to the
    # one-sided difference error (~0.025 at n = 100); its tangent there is (p2 - p0) / 2 =
    # (0.5, 0.5, 0) (the central difference adds ~h^2 error: 0.0025)
    keys = np.stack([pose([0, 0, 0], c) for c in ([0, 0, 0], [1, 0, 0], [1, 1, 0])])
    n = 100
    for mode, continuous in (("catmull-rom", True), ("linear", False)):
        c = vp.interpolate_poses(keys, n, centres=mode)[:, :3, 3]
        before, after = (c[n] - c[n - 1]) * n, (c[n + 1] - c[n]) * n
        assert (np.abs(before - after).max() < 0.1) == continuous, (mode, before, after)
    c = vp.interpolate_poses(keys, n, centres="catmull-rom")[:, :3, 3]
    np.testing.assert_allclose((c[n + 1] - c[n - 1]) * n / 2, [0.5, 0.5, 0.0], atol=5e-3)


def test_one_key_and_bad_input() -> None:
    k = pose([1, 2, 3], [4, 5, 6])
    np.testing.assert_array_equal(vp.interpolate_poses(k[None], 10), k[None])
    with pytest.raises(ValueError, match="orthonormal"):
        bad = k.copy()
        bad[:3, :3] *= 2.0
        vp.interpolate_poses(np.stack([k, bad]), 2)
    with pytest.raises(ValueError, match="at least one"):
        vp.interpolate_poses(np.zeros((0, 4, 4)), 2)


def test_file_round_trip(tmp_path: Path) -> None:
    assert vp.load_viewpoints(tmp_path) == []          # no file: no saved views
    a, b = pose([10, 0, 0], [1, 2, 3]), pose([0, 0, 45], [-1, 0.5, 2])
    vp.add_viewpoint(tmp_path, a, 50.0)
    views = vp.add_viewpoint(tmp_path, b, 70.0, name="Sofa")
    assert [v.name for v in views] == ["View 1", "Sofa"]
    back = vp.load_viewpoints(tmp_path)
    assert back == views                                # floats survive JSON exactly
    np.testing.assert_array_equal(back[0].matrix(), a)
    assert back[1].fov_y_deg == 70.0
    doc = json.loads((tmp_path / "viewpoints.json").read_text())
    assert doc["format"] == "cloudstudio-viewpoints" and doc["version"] == 1
    assert not list(tmp_path.glob("*.tmp*")) and not list(tmp_path.glob(".*"))  # atomic: no leftovers


@pytest.mark.parametrize("content, says", [
    ("{not json", "not readable JSON"),
    ('{"format": "other", "version": 1, "viewpoints": []}', "not a cloudstudio-viewpoints file"),
    (('{"format": "cloudstudio-viewpoints", "version": 1, "viewpoints": [{"name": "a", '
      '"c2w": [[2,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}]}'), "not orthonormal"),
    ('{"format": "cloudstudio-viewpoints", "version": 1, "viewpoints": [{"c2w": []}]}', "name"),
])
def test_bad_file_names_the_file_and_the_fix(tmp_path: Path, content: str, says: str) -> None:
    (tmp_path / "viewpoints.json").write_text(content)
    with pytest.raises(InputError) as err:
        vp.load_viewpoints(tmp_path)
    assert says in err.value.what and "viewpoints.json" in err.value.what
    assert "Save this view" in err.value.fix


def test_newer_version_says_update(tmp_path: Path) -> None:
    (tmp_path / "viewpoints.json").write_text('{"format": "cloudstudio-viewpoints", "version": 9}')
    with pytest.raises(InputError, match="version 9"):
        vp.load_viewpoints(tmp_path)


def test_flythrough_through_saved_views_writes_the_interpolated_frames(tmp_path: Path, monkeypatch) -> None:
    import cv2
    from cloudstudio.editor.jobs import JobFinished, JobRunner, QueueBridge
    from cloudstudio.editor.ui import exporting
    from cloudstudio.io.cameras import Intrinsics
    from cloudstudio.nerf import render_api
    seen = []

    class View:
        def __init__(self, rgb):
            self.rgb = rgb

    def fake_render(tm, intr, c2w, cancel=None):
        seen.append((intr, c2w.copy()))
        # grey level = 0.2 + camera x / 10: frames get brighter along the path
        return View(np.full((intr.height, intr.width, 3), 0.2 + c2w[0, 3] / 10, np.float32))

    monkeypatch.setattr(render_api, "render_view", fake_render)
    for x in (0.0, 2.0, 4.0):
        vp.add_viewpoint(tmp_path, pose([0, 0, 0], [x, 0, 0]), 60.0)
    views = vp.load_viewpoints(tmp_path)
    out = tmp_path / "fly.mp4"
    bridge, events = QueueBridge(), []
    JobRunner(bridge, events.append).start("fly", exporting.viewpoints_flythrough_job(
        None, views, Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0), out, width=32, frames_per_view=4))
    bridge.run_until(lambda: events and isinstance(events[-1], JobFinished), 30)
    # 2 segments x 4 frames + the last view = 9 frames, 32x24 (the capture's 4:3), 60 deg fov:
    # fy = 12 / tan(30 deg) = 20.78; centres collinear and evenly spaced, so Catmull-Rom gives
    # x = 0, 0.5, ..., 4 exactly like a straight line
    assert len(seen) == 9 and (seen[0][0].width, seen[0][0].height) == (32, 24)
    assert seen[0][0].fy == pytest.approx(12 / math.tan(math.radians(30)))
    np.testing.assert_allclose([c[0, 3] for _, c in seen], np.arange(9) * 0.5, atol=1e-12)
    cap = cv2.VideoCapture(str(out))
    frames = []
    while (f := cap.read())[0]:
        frames.append(f[1].mean())
    cap.release()
    # 255 * (0.2 + x/10) for x = 0 ... 4 -> 51 ... 153 (mp4v is lossy: +-4 levels)
    np.testing.assert_allclose(frames, [255 * (0.2 + 0.05 * i) for i in range(9)], atol=4)


def test_flythrough_needs_two_views(tmp_path: Path) -> None:
    from cloudstudio.editor.ui import exporting
    from cloudstudio.io.cameras import Intrinsics
    vp.add_viewpoint(tmp_path, np.eye(4))
    with pytest.raises(InputError, match="fewer than two"):
        exporting.viewpoints_flythrough_job(None, vp.load_viewpoints(tmp_path),
                                            Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0), tmp_path / "f.mp4")
