"""Fixtures of the GUI tests: a virtual X display (Xvfb) and a tiny synthetic project with labels."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest


def _free_display() -> int:
    for n in range(120, 200):
        if not Path(f"/tmp/.X{n}-lock").exists() and not Path(f"/tmp/.X11-unix/X{n}").exists():
            return n
    raise RuntimeError("no free X display number between :120 and :199")


@pytest.fixture(scope="session")
def xdisplay():
    """DISPLAY of a private Xvfb server for this test session (skipped only without Xvfb)."""
    if shutil.which("Xvfb") is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb): the GUI tests need a virtual display")
    n = _free_display()
    proc = subprocess.Popen(["Xvfb", f":{n}", "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 10
    while not Path(f"/tmp/.X11-unix/X{n}").exists():
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"Xvfb :{n} did not start")
        time.sleep(0.05)
    yield f":{n}"
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="session")
def tiny_project(tmp_path_factory) -> Path:
    """A 10-view 64x48 synthetic room (transforms.json + points) with a two-segment label field:
    segment 1 ("table", a thing) = the points within 0.3 m of camera 0's optical axis, in front
    of it; segment 2 ("wall", stuff) = all the others."""
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.segmentation.label_field import LabelField
    from cloudstudio.segmentation.scene import PanopticScene, Segment
    root = tmp_path_factory.mktemp("gui") / "tiny"
    write_scene(root, "room-living-3", n_views=10, width=64, height=48)
    scene = load_project_scene(root)
    c2w = scene.c2w[0]
    rel = scene.points.astype(np.float64) - c2w[:3, 3]
    along = rel @ c2w[:3, 2]
    off_axis = np.linalg.norm(rel - along[:, None] * c2w[:3, 2], axis=1)
    segment = np.where((along > 0) & (off_axis < 0.3), 1, 2).astype(np.int32)
    assert (segment == 1).sum() > 20, "the test room must have points on camera 0's axis"
    PanopticScene(LabelField(scene.points, segment, 0.05),
                  [Segment(1, 4, "table", (255, 0, 0)), Segment(2, 2, "wall", (0, 0, 255))]).save(root)
    return root


@pytest.fixture
def editor_env(xdisplay, tmp_path: Path) -> dict:
    """Environment of an editor subprocess: the private display, a private config folder."""
    env = dict(os.environ, DISPLAY=xdisplay, XDG_CONFIG_HOME=str(tmp_path / "config"),
               XDG_RUNTIME_DIR=str(tmp_path / "runtime"), OMP_NUM_THREADS="2", OMP_WAIT_POLICY="PASSIVE")
    (tmp_path / "runtime").mkdir(parents=True, exist_ok=True, mode=0o700)
    return env
