"""nerf.convergence: training that stops improving while it fits badly is told so, with the cause."""

from __future__ import annotations

import copy
import os
from types import SimpleNamespace

import numpy as np
import pytest
from cloudstudio.nerf.convergence import ConvergenceWatch, diagnose, diagnose_numbers
from helpers.training import tiny_config


def _feed(watch, evals, train_psnr):
    watch.observe_batch(train_psnr)
    watch.train_psnr = train_psnr
    return [watch.observe(s, p) for s, p in evals]


def test_a_flat_held_out_psnr_with_a_bad_fit_is_said_once():
    w = ConvergenceWatch()
    said = _feed(w, [(100, 12.0), (200, 13.5), (300, 13.8), (400, 13.9), (500, 13.9), (600, 13.95), (700, 14.0)], 12.5)
    # 500: best of (200, 500] is 13.9, best up to 200 is 13.5 -> +0.4 dB, still rising; 600: 13.95 - 13.8 < 0.3
    assert said == [False, False, False, False, False, True, False]


def test_rising_or_well_fitted_training_is_left_alone():
    rising = ConvergenceWatch()
    assert not any(_feed(rising, [(s, 10 + s / 100) for s in range(100, 1100, 100)], 15.0))
    fitted = ConvergenceWatch()  # flat, but the training views already fit well: a converged run
    assert not any(_feed(fitted, [(s, 25.0) for s in range(100, 1100, 100)], 28.0))
    early = ConvergenceWatch(min_steps=1000)
    assert not any(_feed(early, [(s, 13.0) for s in range(100, 1000, 100)], 12.0))


def test_non_finite_values_are_ignored():
    w = ConvergenceWatch()
    w.observe_batch(float("nan"))
    assert w.train_psnr is None
    assert w.observe(500, float("inf")) is False and w.evals == []


@pytest.mark.parametrize("shift, coverage, pose, cause, words", [
    (3.2, 0.4, True, "cameras", "pose_refinement=off"),
    (3.2, 0.4, False, "cameras", "ingest"),
    (0.3, 0.4, True, "undertrained", "--image-scale 0.25"),
    (0.3, 5.0, True, "capture", "Film again")])
def test_the_cause_follows_the_measurements(shift, coverage, pose, cause, words):
    d = diagnose_numbers(shift, 12.4, coverage, 13.9, 12.4, 866, pose, 0.5)
    assert d.cause == cause and words in d.message
    assert "13.9 dB" in d.message and "866 steps" in d.message


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.dataset import load_transforms_json
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.data import RayDataset, model_similarity
    t = write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=12, width=96, height=72).transforms
    scene = load_transforms_json(t)
    T = model_similarity(scene)
    return RayDataset(scene, scene.train_indices, T), RayDataset(scene, scene.test_indices, T)


def test_check_evaluates_and_diagnoses_a_trainer(data):
    """End to end on a real (tiny) trainer: a watch that finds any run stuck renders a training
    view and names a cause; wrong intrinsics (cx off by 3 px) are found as a shifted view."""
    from cloudstudio.nerf.trainer import Trainer
    train, held = data
    t = Trainer(tiny_config(max_steps=150), train, held)
    watch = ConvergenceWatch(every=50, min_steps=100, window=100, flat_db=99.0, fit_db=99.0)
    said = []
    t.run(lambda p: said.append(watch.check(t, p)))
    msgs = [m for m in said if m]
    assert len(msgs) == 1 and "not converging" in msgs[0]
    assert [s for s, _p in watch.evals] == [50, 100, 150]
    # the same field seen through cameras whose principal point is 3 px off
    shifted = copy.copy(train)
    shifted._K = train._K.clone()
    shifted._K[:, 0, 2] += 3.0
    msg = diagnose(SimpleNamespace(model=t.model, train_data=shifted, cfg=t.cfg, step_count=150, fit=t.fit),
                   [(150, 14.0)], 13.0)
    assert "px off its photo" in msg, msg
    shift = float(msg.split(" px off")[0].split()[-1])
    assert 2.0 < shift < 3.9, msg
