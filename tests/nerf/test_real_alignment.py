"""A real capture's training views render in place: the field trained with the product's own
defaults reproduces a training photo with a best-matching shift under 1 px (issue 24).

Before the pose-refinement rule followed the pixels trained on, cpu-fast refined the cameras of
every capture with an SfM error of 0.5 px or more; with a few rays per camera a step the
corrections random-walked and the training views rendered pixels off their photos (bench nerf
train_view_alignment: 1.3 px on real_estate_room, 12 px on indoor_hall at 600 steps). The beer
capture (phone video, COLMAP 0.75 px) is the real data the tests have.
"""

from __future__ import annotations

import pytest
from cloudstudio.bench.data import data_dir
from cloudstudio.io.dataset import load_colmap_model
from cloudstudio.nerf.data import RayDataset, model_similarity
from cloudstudio.nerf.evaluate import training_view_alignment
from cloudstudio.nerf.trainer import TrainConfig, Trainer

BEER = data_dir() / "beer"
pytestmark = pytest.mark.skipif(not (BEER / "sparse" / "0").is_dir(), reason="shared data folder not present")

STEPS = 300
SCALE = 0.25  # 180x320: the budget a test affords


@pytest.fixture(scope="module")
def beer():
    scene = load_colmap_model(BEER / "sparse" / "0", BEER / "images")
    T = model_similarity(scene)
    return RayDataset(scene, scene.train_indices, T, SCALE)


def _trained(data, pose: str | None):
    cfg = TrainConfig.for_preset("cpu-fast", device="cpu", max_steps=STEPS, early_stop=False, image_scale=SCALE)
    if pose is not None:
        cfg.model.fit.pose_refinement = pose
    cfg.model.steps_per_eval_batch = 0
    t = Trainer(cfg, data)
    t.run()
    return t


@pytest.mark.slow  # 300 cpu-fast steps on 180x320: about a minute idle, several under load
def test_training_views_render_within_a_pixel_of_their_photos(beer):
    t = _trained(beer, None)  # the preset's own "auto"
    assert not t.fit.pose_refinement, t.fit.reasons
    align = training_view_alignment(t.model, beer, views=3)
    print(f"\nbeer, {STEPS} steps at {SCALE}: {align}")
    assert align["max_shift_px"] <= 1.0, align
    assert min(align["psnr"]) > 17.5, align  # measured 18.5-18.9 dB
