"""`cloudstudio train`: out-of-range flags are refused before anything happens, and --fresh
never loses the last good model (it moves aside and comes back unless the new run saves)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from cloudstudio.cli import main
from cloudstudio.nerf import checkpoint as ckpt


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    return write_scene(tmp_path_factory.mktemp("t") / "room", "bench-room", n_views=6, width=48, height=36).transforms.parent


def _old_model(folder: Path) -> bytes:
    model = folder / "model"
    model.mkdir(exist_ok=True)
    (model / ckpt.CHECKPOINT_NAME).write_bytes(b"the last good model")
    return (model / ckpt.CHECKPOINT_NAME).read_bytes()


@pytest.mark.parametrize("flags", [["--image-scale", "0"], ["--image-scale", "30"], ["--max-steps", "-5"],
                                   ["--minutes", "-1"], ["--minutes", "0"]])
def test_bad_flags_are_refused_and_the_model_stays(dataset, flags, capsys) -> None:
    before = _old_model(dataset)
    assert main(["train", str(dataset), "--fresh", "-q", *flags]) == 2
    assert "out of range" in capsys.readouterr().err
    assert (dataset / "model" / ckpt.CHECKPOINT_NAME).read_bytes() == before
    assert not (dataset / "model.previous").exists()


def test_a_fresh_run_replaces_the_model_only_once_it_saved(dataset, monkeypatch) -> None:
    _old_model(dataset)
    from cloudstudio.nerf import cli_commands

    def boom(*a, **k):
        raise RuntimeError("killed before the first save")
    monkeypatch.setattr(cli_commands, "_run_with_sigint", boom)
    with pytest.raises(RuntimeError):
        main(["train", str(dataset), "--fresh", "-q", "--max-steps", "2"])
    assert (dataset / "model" / ckpt.CHECKPOINT_NAME).read_bytes() == b"the last good model"
    assert not (dataset / "model.previous").exists()
    monkeypatch.undo()
    assert main(["train", str(dataset), "--fresh", "-q", "--max-steps", "2", "--no-early-stop"]) == 0
    assert ckpt.has_checkpoint(dataset / "model") and not (dataset / "model.previous").exists()
    assert (dataset / "model" / ckpt.CHECKPOINT_NAME).read_bytes() != b"the last good model"


def test_a_killed_fresh_start_is_put_back_by_the_next_run(dataset) -> None:
    import shutil
    shutil.rmtree(dataset / "model", ignore_errors=True)
    (dataset / "model.previous").mkdir()
    (dataset / "model.previous" / ckpt.CHECKPOINT_NAME).write_bytes(b"the last good model")
    (dataset / "model").mkdir()  # the killed run had not saved yet
    # the stand-in checkpoint cannot be resumed (a clear error): the point is where it is now
    assert main(["train", str(dataset), "-q", "--max-steps", "1"]) == 2
    assert (dataset / "model" / ckpt.CHECKPOINT_NAME).read_bytes() == b"the last good model"
    assert not (dataset / "model.previous").exists()


def test_a_second_training_of_the_same_project_is_refused(dataset, capsys) -> None:
    import subprocess
    import sys

    hold = ("import sys, time\nfrom cloudstudio.io.project import project_lock\n"
            "with project_lock(sys.argv[1], 'train'):\n    print('held', flush=True)\n    time.sleep(60)\n")
    holder = subprocess.Popen([sys.executable, "-c", hold, str(dataset)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        before = sorted(p.name for p in dataset.iterdir())
        assert main(["train", str(dataset), "--fresh", "-q", "--max-steps", "2"]) == 2
        assert f"busy: train by process {holder.pid}" in capsys.readouterr().err
        assert sorted(p.name for p in dataset.iterdir()) == before  # the model was not set aside
    finally:
        holder.kill()
        holder.wait()
        holder.stdout.close()
