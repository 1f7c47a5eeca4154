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
                                            "eval_psnr": None, "preset": "cpu-fast", "compute_plan": {"threads": 2}}
    # the warm-up steps are left out: medians 0.2 s and 0.4 CPU-s, mean 0.2 s
    assert speed_record(trainer) == {"seconds_per_step": 0.2, "cpu_seconds_per_step": 0.4,
                                     "mean_seconds_per_step": 0.2}
    trainer.step_seconds = trainer.step_seconds[:WARMUP_STEPS]
    assert speed_record(trainer) == {}
