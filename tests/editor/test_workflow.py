"""editor.workflow: the demo project is reused, training resumes a model with its own config."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from cloudstudio.editor import workflow
from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.trainer import TrainConfig
from helpers.training import tiny_config


def _tiny(max_steps: int) -> TrainConfig:
    """The tests' tiny cpu-fast config (helpers/training.py)."""
    return tiny_config(max_steps=max_steps)


def test_an_ingested_demo_project_is_reused(tmp_path: Path, monkeypatch) -> None:
    project = tmp_path / "demo-project"
    (project / "sfm").mkdir(parents=True)
    (project / "project.json").write_text("{}")
    (project / "sfm" / "scene.json").write_text("{}")

    def fail(*args, **kwargs):
        raise AssertionError("the demo was rebuilt although a complete project exists")
    monkeypatch.setattr("cloudstudio.io.demo.run_demo", fail)
    got, lines = workflow.ensure_demo_project(tmp_path)
    assert got == project and "Reusing" in lines[0]
    with pytest.raises(AssertionError):  # --rebuild does rebuild
        workflow.ensure_demo_project(tmp_path, rebuild=True)


def test_train_project_resumes_with_the_models_own_config(tmp_path: Path) -> None:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.training import build_trainer
    root = write_scene(tmp_path / "room", "bench-room", n_views=8, width=32, height=24).transforms.parent
    first = build_trainer(root, _tiny(max_steps=3))
    first.run()
    assert ckpt.load_checkpoint(root / "model")["step"] == 3
    # asked for the "nerfacto" preset, but the saved tiny cpu-fast config wins and runs to its own 3 steps
    rec = workflow.train_project(root, preset="nerfacto", minutes=1.0)
    assert rec["preset"] == "cpu-fast" and rec["steps"] == 3 and rec["reason"] == "max_steps"
    # and it left the editor a proxy of that very model (shown on opening, no bake)
    from cloudstudio.nerf.train_process import load_proxy
    points, colors, step = load_proxy(root / "model" / "proxy.npz")
    assert step == 3 and points.shape == colors.shape and points.shape[1:] == (3,)
