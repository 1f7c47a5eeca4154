"""nerf.training: one "saved config or a preset" for every caller, and the stage's record."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.trainer import StopReason, TrainConfig
from cloudstudio.nerf.training import (
    CPU_PRESET,
    WARMUP_STEPS,
    discard_model,
    resume_or_preset,
    run_record,
    saved_config,
    speed_record,
)


def _saved(model_dir: Path, cfg: TrainConfig, checkpoint: bool = True) -> None:
    model_dir.mkdir(parents=True)
    (model_dir / ckpt.CONFIG_NAME).write_text(cfg.to_json())
    if checkpoint:
        (model_dir / ckpt.CHECKPOINT_NAME).write_bytes(b"stand-in")  # has_checkpoint looks for the file


def test_a_saved_model_keeps_its_own_config(tmp_path: Path) -> None:
    old = TrainConfig.for_preset("big", "depth-nerfacto")
    old.seed, old.image_scale = 7, 0.5
    _saved(tmp_path / "model", old)
    cfg, saved = resume_or_preset(tmp_path / "model", "nerfacto", "nerfacto", "cpu")
    assert saved and (cfg.preset, cfg.method, cfg.seed, cfg.image_scale) == ("big", "depth-nerfacto", 7, 0.5)
    assert cfg.to_json() == old.to_json()


def test_without_a_checkpoint_a_preset_starts_a_new_run(tmp_path: Path) -> None:
    # a config without its checkpoint (a run killed before its first save) is not a model
    _saved(tmp_path / "model", TrainConfig.for_preset("big"), checkpoint=False)
    assert saved_config(tmp_path / "model") is None
    cfg, saved = resume_or_preset(tmp_path / "model", "nerfacto", None, "cpu")
    assert not saved and (cfg.preset, cfg.method) == ("nerfacto", "nerfacto")
    assert cfg.to_json() == TrainConfig.for_preset("nerfacto").to_json()
    cfg, _ = resume_or_preset(tmp_path / "nowhere", None, "depth-nerfacto", "cpu")  # the device's default
    assert (cfg.preset, cfg.method) == (CPU_PRESET, "depth-nerfacto")


def test_discard_model(tmp_path: Path) -> None:
    _saved(tmp_path / "model", TrainConfig.for_preset("cpu-fast"))
    discard_model(tmp_path)
    assert not (tmp_path / "model").exists()
    discard_model(tmp_path)  # nothing to discard: no error


def test_run_record_and_speeds() -> None:
    plan = SimpleNamespace(to_dict=lambda: {"threads": 2})
    trainer = SimpleNamespace(cfg=TrainConfig.for_preset("cpu-fast"), plan=plan,
                              step_seconds=[9.0] * WARMUP_STEPS + [0.1, 0.3, 0.2],
                              step_cpu_seconds=[9.0] * WARMUP_STEPS + [0.2, 0.6, 0.4])
    summary = SimpleNamespace(reason=StopReason.MAX_STEPS, steps=7, seconds=12.345, eval_psnr=None)
    assert run_record(trainer, summary) == {"reason": "max_steps", "steps": 7, "train_seconds": 12.3,
                                            "eval_psnr": None, "preset": "cpu-fast", "method": "nerfacto",
                                            "compute_plan": {"threads": 2}}
    # the warm-up steps are left out: medians 0.2 s and 0.4 CPU-s, mean 0.2 s
    assert speed_record(trainer) == {"seconds_per_step": 0.2, "cpu_seconds_per_step": 0.4,
                                     "mean_seconds_per_step": 0.2}
    trainer.step_seconds = trainer.step_seconds[:WARMUP_STEPS]
    assert speed_record(trainer) == {}


def test_the_method_defaults_to_depth_supervision_where_there_are_points(tmp_path: Path) -> None:
    import json

    import numpy as np
    from PIL import Image
    from cloudstudio.nerf.training import MIN_DEPTH_POINTS, default_method

    def dataset(folder: Path, n_points: int) -> Path:
        (folder / "images").mkdir(parents=True)
        frames = []
        for i in range(3):
            Image.fromarray(np.full((24, 32, 3), 40 * i, np.uint8)).save(folder / "images" / f"{i}.png")
            c2w = np.eye(4)
            c2w[0, 3] = 0.1 * i
            frames.append({"file_path": f"images/{i}.png", "transform_matrix": c2w.tolist()})
        doc = {"w": 32, "h": 24, "fl_x": 30.0, "fl_y": 30.0, "cx": 16.0, "cy": 12.0, "frames": frames}
        if n_points:
            pts = np.random.default_rng(0).uniform(-1, 1, (n_points, 3))
            lines = ["ply", "format ascii 1.0", f"element vertex {n_points}", "property float x",
                     "property float y", "property float z", "end_header"] + [" ".join(map(str, p)) for p in pts]
            (folder / "points.ply").write_text("\n".join(lines) + "\n")
            doc["ply_file_path"] = "points.ply"
        (folder / "transforms.json").write_text(json.dumps(doc))
        return folder

    with_points = dataset(tmp_path / "a", MIN_DEPTH_POINTS)
    few_points = dataset(tmp_path / "b", MIN_DEPTH_POINTS - 1)
    no_points = dataset(tmp_path / "c", 0)
    assert default_method(with_points) == "depth-nerfacto"
    assert default_method(few_points) == default_method(no_points) == "nerfacto"
    assert default_method(tmp_path / "nowhere") == "nerfacto"  # the trainer reports the bad project
    cfg, saved = resume_or_preset(with_points / "model", "cpu-fast", None, "cpu")
    assert not saved and cfg.method == "depth-nerfacto" and cfg.model.losses.depth_loss_mult > 0
    assert resume_or_preset(with_points / "model", "cpu-fast", "nerfacto", "cpu")[0].method == "nerfacto"
