"""The whole editor under Xvfb, in a subprocess with a timeout, driven by a script.

One session: open a tiny project, wait for the proxy, screenshot, pick the object on camera 0's
axis, rename it, train a few steps (pause and resume on the way), wait for the field image,
screenshot again, export a PLY and an MP4, switch to Spanish, screenshot, quit. Assertions are on
the files written: PNGs that are not blank and that change when the field replaces the proxy and
when the language changes, the pick, the saved rename, a PLY and an MP4 that parse.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytestmark = pytest.mark.slow


def run_editor(args: list[str], env: dict, timeout: float = 540) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "cloudstudio.editor.ui.cli_commands", "edit", *args]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, check=False)


def script_lines(stdout: str, prefix: str = "EDITOR-SCRIPT ") -> list[dict]:
    return [json.loads(line[len(prefix):]) for line in stdout.splitlines() if line.startswith(prefix)]


def test_screenshot_without_project_shows_open_buttons(editor_env, tmp_path: Path) -> None:
    out = tmp_path / "empty.png"
    env = editor_env
    proc = subprocess.run([sys.executable, "-m", "cloudstudio.editor.ui.cli_commands", "edit",
                           "--screenshot", str(out)], env=env, capture_output=True, text=True,
                          timeout=180, cwd=tmp_path, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    img = np.asarray(Image.open(out).convert("L"), np.float64)
    assert img.shape[0] >= 700 and img.std() > 5   # menus and panels drawn, not a blank frame


def test_scripted_session(editor_env, tiny_project: Path, tmp_path: Path) -> None:
    shots = {k: tmp_path / f"{k}.png" for k in ("proxy", "field", "es")}
    ply, mp4 = tmp_path / "points.ply", tmp_path / "fly.mp4"
    script = [
        {"do": "wait_jobs"}, {"do": "wait_proxy", "seconds": 1.0},
        {"do": "screenshot", "path": str(shots["proxy"])},
        {"do": "select", "u": 0.5, "v": 0.5}, {"do": "rename", "name": "centre table"},
        {"do": "train", "steps": 8, "preset": "cpu-fast", "snapshot_every_s": 0.5},
        {"do": "wait_step", "step": 2, "timeout": 300}, {"do": "pause"}, {"do": "wait", "seconds": 0.5},
        {"do": "resume"}, {"do": "wait_step", "step": 8, "timeout": 300}, {"do": "wait_jobs", "timeout": 300},
        {"do": "orbit", "degrees": 0.5}, {"do": "wait_field", "level": "first", "timeout": 300},
        {"do": "screenshot", "path": str(shots["field"])},
        {"do": "export", "what": "ply", "path": str(ply)},
        {"do": "export", "what": "mp4", "path": str(mp4), "width": 32, "timeout": 300},
        {"do": "language", "lang": "es"}, {"do": "wait", "seconds": 0.5},
        {"do": "screenshot", "path": str(shots["es"])}, {"do": "quit"}]
    proc = run_editor([str(tiny_project), "--field-size", "64", "--script", json.dumps(script)],
                      editor_env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    steps = script_lines(proc.stdout)
    assert [s["do"] for s in steps] == [a["do"] for a in script] and all(s["ok"] for s in steps), steps
    assert "EDITOR-ERROR" not in proc.stdout

    # the pick: the segment on camera 0's optical axis is 1 (conftest), and the rename was saved
    assert next(s for s in steps if s["do"] == "select")["picked"] == 1
    segs = json.loads((tiny_project / "labels" / "segments.json").read_text())["segments"]
    assert {s["id"]: s["name"] for s in segs}[1] == "centre table"
    assert next(s for s in steps if s["do"] == "pause")["phase"] == "paused"

    proxy, field, es = (np.asarray(Image.open(shots[k]).convert("RGB"), np.float64) for k in ("proxy", "field", "es"))
    assert proxy.std() > 10 and field.std() > 10
    h, w = proxy.shape[:2]
    view = (slice(40, h - 40), slice(0, int(w * 0.6)))        # the viewport, left of the panels
    assert np.abs(proxy[view] - field[view]).mean() > 3       # the field image replaced the proxy
    panels = (slice(0, h), slice(int(w * 0.8), w))
    assert np.abs(field[panels] - es[panels]).mean() > 0.5    # the labels changed language

    from cloudstudio.io.ply import read_points_ply
    from cloudstudio.nerf.data import load_project_scene
    xyz, _ = read_points_ply(ply)
    assert len(xyz) == len(load_project_scene(tiny_project).points)   # the SfM proxy, every point
    import cv2
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == 19                                            # 10 cameras: 9 x 2 + 1 frames
    from cloudstudio.nerf import checkpoint as ckpt
    assert ckpt.has_checkpoint(tiny_project / "model")
    # the project is remembered for the next start without arguments
    recent = json.loads((tmp_path / "config" / "cloudstudio" / "recent.json").read_text())
    assert recent["projects"][0] == str(tiny_project.resolve())


def test_a_bad_project_opens_an_error_dialog(editor_env, tmp_path: Path) -> None:
    (tmp_path / "not-a-project").mkdir()
    out = tmp_path / "dialog.png"
    proc = run_editor([str(tmp_path / "not-a-project"), "--screenshot", str(out)], editor_env, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    # the dialog says what is wrong (naming the folder) and what to do (nerf.data's InputError)
    line = next(l for l in proc.stdout.splitlines() if l.startswith("EDITOR-ERROR"))
    assert "not-a-project" in line and "has no cameras" in line and "cloudstudio ingest" in line
    assert out.is_file()
