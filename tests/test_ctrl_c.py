"""Ctrl-C (issue 21): `train` (also --final-eval), `segment`, `export` and `demo` exit 130 within 3 s
of a SIGINT, say what they kept, and leave the project loadable with no temporary leftovers.

Each command runs in a subprocess on a tiny imported project. A run is made long enough to be
interrupted by a small wrapper that repeats one stage's real work (the wrapped function is
named in each test), so the signal lands in torch rendering or training, not in a sleep; one
test makes the command hang in a native call that Python cannot interrupt, to check the
deadline (io.interrupt) ends it.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # a scene, an import, a short training and five subprocesses

LIMIT_S = 3.0

# argv[1]: "module:function" (or "module:Class.method") to slow down ("-" for none), argv[2]:
# "repeat" (call it 50 times: real work), "hang" (a native call of ~a minute before it), "mark"
# (only print the marker); argv[3:]: the cloudstudio argv
WRAPPER = r"""
import importlib, sys
target, how, argv = sys.argv[1], sys.argv[2], sys.argv[3:]
if target != "-":
    mod_name, path = target.split(":")
    mod = importlib.import_module(mod_name)
    *owners, fn_name = path.split(".")
    for name in owners:
        mod = getattr(mod, name)
    real = getattr(mod, fn_name)
    if how == "hang":
        import numpy as np
        big = np.random.default_rng(0).random((3000, 3000))
    def slowed(*a, **k):
        print("WORKING", file=sys.stderr, flush=True)
        if how == "hang":
            np.linalg.eigvals(big)  # one C call of about a minute here, deaf to signals
        for _ in range(49 if how == "repeat" else 0):
            real(*a, **k)
        return real(*a, **k)
    setattr(mod, fn_name, slowed)
from cloudstudio.cli import main
sys.exit(main(argv))
"""


@pytest.fixture(scope="module")
def project(tmp_path_factory) -> Path:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.cli import main
    from cloudstudio.io.synthetic import write_scene
    root = tmp_path_factory.mktemp("ctrlc")
    ds = write_scene(root / "room", "bench-room", n_views=8, width=64, height=48).transforms.parent
    proj = root / "project"
    assert main(["import", str(ds), "-o", str(proj), "-q", "--no-triangulate"]) == 0
    assert main(["train", str(proj), "-q", "--max-steps", "4", "--no-early-stop"]) == 0
    return proj


def interrupt(argv: list[str], target: str = "-", how: str = "repeat", wait_for: str = "WORKING",
              after_s: float = 0.5) -> tuple[int, float, str]:
    """Run the CLI in a subprocess, SIGINT it `after_s` after `wait_for` shows on stderr;
    -> (exit status, seconds from the signal to the exit, all output)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-c", WRAPPER, target, how, *argv], stderr=subprocess.PIPE,
                         stdout=subprocess.PIPE, env=env, text=True)
    seen = ""
    t_start = time.monotonic()
    while wait_for not in seen:
        line = p.stderr.readline()
        if not line:
            p.wait()
            raise AssertionError(f"the command ended before {wait_for!r}: {seen[-2000:]}")
        seen += line
        assert time.monotonic() - t_start < 300, "the command never got going"
    time.sleep(after_s)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    try:
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    dt = time.monotonic() - t0
    print(f"{argv[0]} ({target}, {how}): exit {p.returncode} {dt:.2f} s after SIGINT")
    return p.returncode, dt, seen + err + out


def leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob(".*") if ".tmp" in p.name or ".partial-" in p.name
            or ".old-" in p.name]


def assert_loads(project: Path) -> int:
    """The project opens and its model loads; -> the model's step."""
    from cloudstudio.io.project import Project
    from cloudstudio.nerf.render_api import TrainedModel
    Project.open(project)
    assert not leftovers(project), leftovers(project)
    return TrainedModel.load(project / "model", "cpu").step


def test_train_stops_saving_within_3_s(project: Path) -> None:
    before = assert_loads(project)
    rc, dt, out = interrupt(["train", str(project), "--max-steps", "100000", "--no-early-stop",
                             "--final-eval", "-q"], wait_for="Resuming at step", after_s=2.0)
    assert rc == 130, out
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{out}"
    assert "Stopping after this step and saving" in out and "the model is saved" in out
    assert assert_loads(project) > before  # the steps trained before Ctrl-C were kept
    doc = json.loads((project / "project.json").read_text())
    assert doc["stages"]["train"]["reason"] == "cancelled"


def test_train_final_eval_stops_within_3_s(project: Path) -> None:
    before = assert_loads(project)
    rc, dt, out = interrupt(["train", str(project), "--max-steps", str(before + 2),
                             "--no-early-stop", "--final-eval", "-q"],
                            "cloudstudio.nerf.evaluate:evaluate_views")
    assert rc == 130, out
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{out}"
    assert "the model of step" in out
    assert assert_loads(project) == before + 2


def test_segment_stops_within_3_s(project: Path) -> None:
    rc, dt, out = interrupt(["segment", str(project), "--max-views", "4"],
                            "cloudstudio.nerf.render_api:render_view")
    assert rc == 130, out
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{out}"
    assert "Cancelled" in out
    assert not any((project / "labels").iterdir())  # nothing half-written (import made it empty)
    assert_loads(project)


def test_export_stops_within_3_s(project: Path) -> None:
    rc, dt, out = interrupt(["export", str(project), "--what", "pointcloud", "--views", "4", "-q"],
                            "cloudstudio.nerf.render_api:render_view")
    assert rc == 130, out
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{out}"
    exports = project / "exports"
    assert not exports.exists() or not any(exports.iterdir())  # nothing half-written
    assert_loads(project)


def test_demo_training_stops_saving_within_3_s(project: Path, tmp_path: Path) -> None:
    out = tmp_path / "demo"
    shutil.copytree(project, out / "demo-project")  # the demo reuses a project that is there
    config = out / "demo-project" / "model" / "config.json"  # the demo trains by --minutes alone
    config.write_text(json.dumps({**json.loads(config.read_text()), "max_steps": None}))
    before = assert_loads(out / "demo-project")
    rc, dt, text = interrupt(["demo", "--out", str(out), "--no-gui", "-q", "--minutes", "10"],
                             "cloudstudio.nerf.trainer:Trainer.step", how="mark", after_s=0.5)
    assert rc == 130, text
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{text}"
    assert "the exports were skipped" in text and "the model is saved" in text
    assert not any((out / "demo-project" / "exports").iterdir())
    assert assert_loads(out / "demo-project") > before


def test_a_command_stuck_in_native_code_is_ended_at_the_deadline(project: Path) -> None:
    rc, dt, out = interrupt(["export", str(project), "--what", "mesh", "--views", "4", "-q"],
                            "cloudstudio.nerf.export:bake_scene", how="hang", after_s=1.0)
    assert rc == 130, out
    assert dt <= LIMIT_S, f"{dt:.2f} s\n{out}"
    assert "did not stop within" in out
    assert_loads(project)
