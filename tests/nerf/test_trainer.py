"""The trainer on a tiny synthetic scene: learning, exact resume, non-finite steps, cancel, stops."""

from __future__ import annotations

import math
import os
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
from cloudstudio.io.dataset import load_transforms_json
from cloudstudio.io.errors import InputError
from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.data import RayDataset, model_similarity
from cloudstudio.nerf.model import LossTerms
from cloudstudio.nerf.trainer import (
    CallbackPoint,
    StopReason,
    TrainConfig,
    Trainer,
    TrainingDiverged,
)
from helpers.training import tiny_config


@pytest.fixture(scope="module")
def transforms(tmp_path_factory) -> Path:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    return write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=12, width=64, height=48).transforms


@pytest.fixture(scope="module")
def data(transforms) -> tuple[RayDataset, RayDataset]:
    scene = load_transforms_json(transforms)
    T = model_similarity(scene)
    return RayDataset(scene, scene.train_indices, T), RayDataset(scene, scene.test_indices, T)


_tiny_config = tiny_config


def _params(t: Trainer) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in t.model.state_dict().items() if isinstance(v, torch.Tensor)}


def test_psnr_on_train_rays_rises(data) -> None:
    train, _ = data
    t = Trainer(tiny_config(max_steps=40), train)  # no held-out set: fixed train rays are measured
    before = t.evaluate()
    summary = t.run()
    after = t.evaluate()
    assert summary.reason is StopReason.MAX_STEPS and summary.steps == 40
    assert after > before + 4.0, (before, after)  # measured: 14.4 dB -> 22.2 dB


@pytest.mark.parametrize("pixels", ["uniform", "error"])
def test_resume_continues_exactly_like_an_uninterrupted_run(data, tmp_path, pixels) -> None:
    train, held = data

    def tiny_config(**kw) -> TrainConfig:  # noqa: F811 - this test's pixel sampling
        cfg = _tiny_config(**kw)
        cfg.model.pixel_sampling.mode = pixels
        return cfg

    a = Trainer(tiny_config(max_steps=6), train, held)
    a.run()
    pa = _params(a)
    extra_a = a.model.get_extra_state()
    lrs_a = [o.param_groups[0]["lr"] for o, _s in a.optimizers.values()]
    loss_a = a.step().loss  # the 7th step

    b = Trainer(tiny_config(max_steps=3), train, held, tmp_path / "model")
    b.run()  # saves at the end (a kill after this point loses nothing)
    assert ckpt.has_checkpoint(tmp_path / "model")
    saved = TrainConfig.from_json((tmp_path / "model" / ckpt.CONFIG_NAME).read_text())
    assert saved == tiny_config(max_steps=3)
    c = Trainer(tiny_config(max_steps=6), train, held, tmp_path / "model")
    assert c.resume() and c.step_count == 3
    c.run()
    pc = _params(c)
    for k in pa:
        if k != "_extra_state":
            assert torch.equal(pa[k], pc[k]), k
    assert extra_a == c.model.get_extra_state()
    assert lrs_a == [o.param_groups[0]["lr"] for o, _s in c.optimizers.values()]
    assert c.step().loss == loss_a  # bit for bit: same batch, same jitter, same optimiser state
    if pixels == "error":  # the map came back with the checkpoint and keeps guiding the draws
        assert c.error_map.started and torch.equal(c.error_map.error, a.error_map.error)


def _inject_nan(t: Trainer, calls: set[int]) -> list[int]:
    """Make the model's loss NaN on the given call numbers; returns the call counter."""
    real = t.model.losses
    counter = [0]

    def losses(out, target, target_depth=None):
        counter[0] += 1
        terms = real(out, target, target_depth)
        if counter[0] in calls:
            return LossTerms(terms.rgb * float("nan"), terms.interlevel, terms.distortion, terms.camera)
        return terms
    t.model.losses = losses
    return counter


@pytest.mark.parametrize("on_disk", [True, False])
def test_a_nan_loss_is_skipped_and_repeated_ones_roll_back(data, tmp_path, on_disk: bool) -> None:
    train, _ = data
    t = Trainer(tiny_config(max_steps=100, max_nonfinite_in_a_row=3), train, None,
                tmp_path / "model" if on_disk else None)
    good_step, good = 0, _params(t)  # without a model folder: the in-memory snapshot of step 0
    for _ in range(2):
        t.step()
    if on_disk:
        t.save()  # last good checkpoint: step 2
        good_step, good = 2, _params(t)
    t.step()
    t.step()  # step 4, parameters moved on
    _inject_nan(t, {1, 3, 4, 5})
    before = _params(t)
    r = t.step()  # call 1: NaN -> skipped, nothing changes
    assert r.skipped and t.step_count == 4
    assert all(torch.equal(before[k], v) for k, v in _params(t).items())
    assert not t.step().skipped and t.step_count == 5  # call 2: fine
    assert t.step().skipped and t.step().skipped  # calls 3, 4: two in a row, no rollback yet
    assert t.step_count == 5
    assert t.step().skipped  # call 5: third in a row -> back to the last good state
    assert t.step_count == good_step and t.rollbacks == 1
    assert all(torch.equal(good[k], v) for k, v in _params(t).items() if k != "_extra_state")
    assert not t.step().skipped and t.step_count == good_step + 1


def test_endless_nan_raises_after_the_allowed_rollbacks(data) -> None:
    train, _ = data
    t = Trainer(tiny_config(max_steps=100, max_nonfinite_in_a_row=2, max_rollbacks=2), train)
    _inject_nan(t, set(range(1, 100)))
    with pytest.raises(TrainingDiverged):
        for _ in range(10):  # 2 per rollback: the 3rd rollback (6th call) raises
            t.step()
    assert t.rollbacks == 3


def test_cancel_from_a_callback_stops_after_that_step_and_saves(data, tmp_path) -> None:
    train, _ = data
    t = Trainer(tiny_config(max_steps=50), train, None, tmp_path / "model")
    t.add_callback(CallbackPoint.AFTER_STEP, lambda tr, step: tr.control.cancel() if step == 2 else None)
    summary = t.run()
    assert summary.reason is StopReason.CANCELLED and t.step_count == 3
    assert ckpt.load_checkpoint(tmp_path / "model")["step"] == 3


def test_cancel_wakes_a_paused_trainer_on_another_thread(data) -> None:
    train, _ = data
    t = Trainer(tiny_config(max_steps=50), train)
    t.control.pause()
    out = {}
    worker = threading.Thread(target=lambda: out.setdefault("s", t.run()))
    worker.start()
    worker.join(0.3)
    assert worker.is_alive() and t.step_count == 0  # paused: waits on the Event, no steps
    t.control.cancel()
    worker.join(10)
    assert not worker.is_alive() and out["s"].reason is StopReason.CANCELLED and out["s"].steps == 0


def test_time_budget_and_plateau_stop_the_run(data) -> None:
    train, held = data
    t = Trainer(tiny_config(max_steps=50, minutes=1e-6), train)
    assert t.run().reason is StopReason.TIME_BUDGET and t.step_count == 1
    cfg = tiny_config(max_steps=50, plateau_patience=2, plateau_min_delta_db=100.0)
    cfg.model.steps_per_eval_batch = 1
    t = Trainer(cfg, train, held)
    s = t.run()
    # eval 1 sets the best (anything beats -inf); evals 2 and 3 do not gain 100 dB -> stop at step 3
    assert s.reason is StopReason.PLATEAU and s.steps == 3 and len(s.history) == 3
    assert all(math.isfinite(h[2]) for h in s.history) and s.history[-1][0] == 3


def test_progress_reports_eta_and_rays_per_second(data) -> None:
    train, _ = data
    seen = []
    Trainer(tiny_config(max_steps=4), train).run(seen.append)
    assert [p.step for p in seen] == [1, 2, 3, 4] and seen[-1].eta_seconds == 0.0
    p = seen[1]  # after step 2 of 4: eta = median step time x 2 remaining
    assert p.eta_seconds > 0 and np.isclose(p.rays_per_second * p.eta_seconds / 2, 256, rtol=0.5)


def test_config_json_round_trip_and_unknown_keys() -> None:
    cfg = TrainConfig.for_preset("big", minutes=3.5, seed=7)
    assert TrainConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(InputError, match="unknown key"):
        TrainConfig.from_json('{"preset": "nerfacto", "epochs": 3}')


_KILLED_WORKER = """
import sys
sys.path.insert(0, sys.argv[1])  # tests/, for the helpers
from helpers.training import tiny_config
from cloudstudio.io.dataset import load_transforms_json
from cloudstudio.nerf.data import RayDataset, model_similarity
from cloudstudio.nerf.trainer import Trainer
scene = load_transforms_json(sys.argv[2])
cfg = tiny_config(max_steps=10**6)
cfg.model.steps_per_save = 2
Trainer(cfg, RayDataset(scene, scene.train_indices, model_similarity(scene)), None, sys.argv[3]).run()
"""


@pytest.mark.slow  # a subprocess importing torch: ~6 s alone, much more on a busy machine
def test_a_killed_run_resumes_from_its_last_checkpoint(data, transforms, tmp_path) -> None:
    import signal
    import subprocess
    import sys
    import time

    train, _ = data
    model_dir = tmp_path / "model"
    tests_dir = str(Path(__file__).resolve().parents[1])
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WORKER, tests_dir, str(transforms), str(model_dir)])
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            summary = ckpt.read_summary(model_dir) if ckpt.has_checkpoint(model_dir) else None
            if summary is not None and summary["step"] >= 6:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the worker exited on its own"
        proc.send_signal(signal.SIGKILL)  # no chance to save anything more
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    t = Trainer(tiny_config(max_steps=10**6), train, None, model_dir)
    assert t.resume()
    assert t.step_count >= 6 and t.step_count % 2 == 0  # a periodic checkpoint, intact
    before = t.step_count
    assert not t.step().skipped and t.step_count == before + 1


def test_bf16_heads_are_recorded_in_the_checkpoint_and_used_on_resume_and_load(data, tmp_path) -> None:
    from cloudstudio.nerf.render_api import TrainedModel
    train, held = data
    cfg = tiny_config(max_steps=2)
    cfg.model.field.mlp_bf16 = ("density",)
    a = Trainer(cfg, train, held, tmp_path / "model")
    assert (a.model.field.bf16_density, a.model.field.bf16_color) == (True, False)
    a.run()
    saved = TrainConfig.from_json((tmp_path / "model" / ckpt.CONFIG_NAME).read_text())
    assert saved.model.field.mlp_bf16 == ("density",)
    state = ckpt.load_checkpoint(tmp_path / "model")
    assert TrainConfig.from_json(state["config_json"]).model.field.mlp_bf16 == ("density",)
    cfg4 = tiny_config(max_steps=4)
    cfg4.model.field.mlp_bf16 = ("density",)
    b = Trainer(cfg4, train, held, tmp_path / "model")
    assert b.resume() and b.step_count == 2 and b.model.field.bf16_density and not b.model.field.bf16_color
    assert math.isfinite(b.step().loss)
    tm = TrainedModel.load(tmp_path / "model", "cpu")
    assert tm.model.field.bf16_density and not tm.model.field.bf16_color
