"""nerf.config.apply_overrides: the ``--set PATH=VALUE`` model settings of the benches."""

import pytest

from cloudstudio.io.errors import InputError
from cloudstudio.nerf.config import apply_overrides, preset


def test_values_are_parsed_by_the_field_type():
    cfg = apply_overrides(preset("cpu-fast"), [
        "fit.bounds=aabb", "near_plane=0.02", "sampler.num_proposal_samples_per_ray=128, 64",
        "optim.fields.lr_final=none", "field.use_appearance_embedding=off", "train_num_rays_per_batch=2048",
        "field.mlp_bf16=color"])
    assert cfg.fit.bounds == "aabb"
    assert cfg.near_plane == 0.02 and isinstance(cfg.near_plane, float)
    assert cfg.sampler.num_proposal_samples_per_ray == (128, 64)
    assert cfg.optim.fields.lr_final is None
    assert cfg.field.use_appearance_embedding is False
    assert cfg.train_num_rays_per_batch == 2048
    assert cfg.field.mlp_bf16 == ("color",)
    # a float field with an optional type takes a number again
    apply_overrides(cfg, ["optim.fields.lr_final=1e-3"])
    assert cfg.optim.fields.lr_final == pytest.approx(1e-3)


def test_the_preset_is_untouched_elsewhere():
    base, cfg = preset("cpu-fast"), apply_overrides(preset("cpu-fast"), ["fit.pose_refinement=off"])
    assert cfg.fit.pose_refinement == "off"
    cfg.fit.pose_refinement = base.fit.pose_refinement
    assert cfg == base


@pytest.mark.parametrize("text, words", [
    ("fit.bounds=box", "not one of"), ("nope=1", "no setting 'nope'"), ("fit.nope=1", "no setting 'fit.nope'"),
    ("near_plane=abc", "not a valid float"), ("near_plane=nan", "not a valid float"),
    ("fit=1", "group of settings"), ("near_plane", "PATH=VALUE"), ("=1", "PATH=VALUE"),
    ("field.use_appearance_embedding=maybe", "not a valid bool"), ("train_num_rays_per_batch=1.5", "not a valid int"),
    ("field.mlp_bf16=density,bogus", "not one of")])
def test_bad_settings_are_refused_with_the_reason(text, words):
    cfg = preset("cpu-fast")
    with pytest.raises(InputError, match=words.replace("(", r"\(")):
        apply_overrides(cfg, [text])
    assert cfg == preset("cpu-fast")
