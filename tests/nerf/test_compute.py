"""The compute plan: how to compute on this machine (nerf/compute.py, nerf/calibrate.py,
nerf/kernels.py, nerf/machine.py, `cloudstudio doctor`)."""

from __future__ import annotations

import json
import os

import pytest
import torch
from cloudstudio.nerf import compute, kernels, raykernels
from cloudstudio.nerf.calibrate import MARGIN, calibrate, choose_plan
from cloudstudio.nerf.compute import ComputePlan, apply_plan, fixed_plan, plan_for
from cloudstudio.nerf.config import preset
from cloudstudio.nerf.model import NerfactoModel, render_in_chunks
from helpers.training import tiny_config


def tiny_model_config():
    """tests/helpers' tiny cpu-fast model with a 64-ray batch (a calibration round takes ms)."""
    cfg = tiny_config().model
    cfg.train_num_rays_per_batch = 64
    return cfg


@pytest.fixture
def calibrating(tmp_path, monkeypatch):
    """Calibration on, with a private, empty cache folder, on a machine whose load stays quiet
    (the load class is part of the cache key: a real load drifting across it would flake)."""
    from cloudstudio.nerf import machine

    monkeypatch.setattr(machine, "load_average", lambda: [0.0, 0.0, 0.0])
    monkeypatch.setenv("CLOUDSTUDIO_COMPUTE", "auto")
    monkeypatch.setenv("CLOUDSTUDIO_CACHE_DIR", str(tmp_path / "cache"))
    threads, mode = torch.get_num_threads(), kernels.mode()
    yield tmp_path / "cache"
    torch.set_num_threads(threads)
    kernels.set_mode(mode)


# ------------------------------------------------------------------------------ the plan
def test_plan_round_trips_and_refuses_nonsense() -> None:
    plan = ComputePlan(("color",), 1, 4096, "reference")
    assert ComputePlan.from_dict(json.loads(json.dumps(plan.to_dict()))) == plan
    with pytest.raises(ValueError, match="unknown MLP heads"):
        ComputePlan(("colour",))
    for bad in (dict(threads=-1), dict(render_chunk=0), dict(kernels="turbo")):
        with pytest.raises(ValueError):
            ComputePlan(**bad)


def test_presets_name_no_bf16_head_and_the_fixed_plan_follows_the_config() -> None:
    for name in ("nerfacto", "cpu-fast", "big"):
        assert preset(name).field.mlp_bf16 == ()
    cfg = preset("cpu-fast")
    assert fixed_plan(cfg) == ComputePlan((), 0, cfg.eval_num_rays_per_chunk, "fast")
    cfg.field.mlp_bf16 = ("density",)
    assert fixed_plan(cfg).mlp_bf16 == ("density",)


def test_apply_plan_sets_the_model_and_the_process_and_leaves_the_config() -> None:
    cfg = tiny_model_config()
    model = NerfactoModel(cfg, num_images=2)
    threads, mode = torch.get_num_threads(), kernels.mode()
    try:
        apply_plan(ComputePlan(("color",), 1, 333, "reference"), model)
        assert (model.field.bf16_density, model.field.bf16_color) == (False, True)
        assert model.cfg.eval_num_rays_per_chunk == 333 and torch.get_num_threads() == 1
        assert kernels.mode() == "reference" and not raykernels.usable(torch.zeros(4, 3))
        assert cfg.field.mlp_bf16 == ()  # the model's own config copy... and the caller's untouched
        torch.set_num_threads(threads)
        apply_plan(ComputePlan(("density",), 1, 64, "fast"), model, process=False)
        assert model.field.bf16_density and not model.field.bf16_color
        assert torch.get_num_threads() == threads and kernels.mode() == "reference"  # process left alone
    finally:
        torch.set_num_threads(threads)
        kernels.set_mode(mode)


def test_reference_kernels_give_the_fast_kernels_numbers() -> None:
    """The switch picks an implementation, never a result: a no-grad render is the same with
    the compiled hash grid, ray kernels and fused Linear as with pure torch."""
    torch.manual_seed(0)
    model = NerfactoModel(tiny_model_config(), num_images=2).eval()
    g = torch.Generator().manual_seed(1)
    d = torch.randn(200, 3, generator=g)
    rays = model.make_rays(torch.rand(200, 3, generator=g) * 0.2, d / d.norm(dim=-1, keepdim=True))
    fast = render_in_chunks(model, rays, 64)
    with kernels.using("reference"):
        ref = render_in_chunks(model, rays, 64)
    assert kernels.mode() == "fast"
    torch.testing.assert_close(fast.rgb, ref.rgb, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(fast.depth, ref.depth, atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="kernel mode"):
        kernels.set_mode("turbo")


# ------------------------------------------------------------------------------ the choice
@pytest.mark.parametrize("timings,expected", [
    # known answers: a variant must beat float32 by the 5 % margin to change the plan
    ({"float32": 100, "bf16:color": 96, "bf16:density": 101, "threads:1": 97, "kernels:reference": 600},
     ComputePlan((), 0, 1024, "fast")),
    ({"float32": 100, "bf16:color": 90, "bf16:density": 94.9, "threads:1": 120, "kernels:reference": 600},
     ComputePlan(("color", "density"), 0, 1024, "fast")),
    ({"float32": 100, "bf16:color": 500, "bf16:density": 300, "threads:1": 80, "kernels:reference": 600},
     ComputePlan((), 1, 1024, "fast")),  # an AVX2-only CPU under load
    ({"float32": 100, "bf16:color": 100, "bf16:density": 100, "kernels:reference": 90},
     ComputePlan((), 0, 1024, "reference")),  # one core: no threads variant was timed
])
def test_choose_plan_known_answers(timings, expected) -> None:
    plan, why = choose_plan(timings, cores=2, margin=MARGIN)
    assert plan == expected
    assert len(why) == len(plan.mlp_bf16) + (plan.threads == 1) + (plan.kernels == "reference")


def test_calibration_times_every_variant_within_its_budget_and_restores_the_process() -> None:
    threads, mode = torch.get_num_threads(), kernels.mode()
    result = calibrate(tiny_model_config(), budget_s=2.0)
    assert set(result.timings_ms) >= {"float32", "bf16:color", "bf16:density", "kernels:reference"}
    assert all(ms > 0 for ms in result.timings_ms.values())
    assert result.plan.render_chunk in (1024, 4096) and result.rounds >= 3
    assert result.seconds < 30  # the budget bounds the rounds after the 3 it always runs
    assert result.why and torch.get_num_threads() == threads and kernels.mode() == mode


# ------------------------------------------------------------------------------ the cache
def _fake_calibrations(monkeypatch, plan: ComputePlan) -> list:
    from cloudstudio.nerf import calibrate as cal
    calls = []

    def fake(cfg, *a, **k):
        calls.append(cfg)
        return cal.Calibration(plan, {"float32": 10.0}, ["fake"], 0.01, 3)
    monkeypatch.setattr(cal, "calibrate", fake)
    return calls


def test_plan_is_measured_once_per_machine_and_workload(calibrating, monkeypatch) -> None:
    calls = _fake_calibrations(monkeypatch, ComputePlan(("color",), 1, 4096))
    cfg = tiny_model_config()
    said = []
    assert plan_for(cfg, "cpu", report=said.append) == ComputePlan(("color",), 1, 4096)
    assert plan_for(cfg, "cpu", report=said.append) == ComputePlan(("color",), 1, 4096)
    assert len(calls) == 1 and "Calibrated" in said[0] and "measured on this machine" in said[1]
    other = tiny_model_config()
    other.train_num_rays_per_batch = 128  # another workload: measured on its own
    plan_for(other, "cpu", report=said.append)
    assert len(calls) == 2
    plan_for(cfg, "cpu", recalibrate=True, report=said.append)  # --calibrate
    assert len(calls) == 3
    doc = json.loads((calibrating / compute.CACHE_NAME).read_text())
    assert doc["version"] == compute.CACHE_VERSION and len(doc["entries"]) == 2
    entry = next(iter(doc["entries"].values()))
    assert entry["machine"]["cpu_model"] and entry["machine"]["torch"] == torch.__version__


def test_a_new_torch_or_isa_limit_calibrates_again(calibrating, monkeypatch) -> None:
    calls = _fake_calibrations(monkeypatch, ComputePlan())
    cfg = tiny_model_config()
    plan_for(cfg, "cpu", report=lambda s: None)
    monkeypatch.setenv("ATEN_CPU_CAPABILITY", "avx2")
    plan_for(cfg, "cpu", report=lambda s: None)
    monkeypatch.delenv("ATEN_CPU_CAPABILITY")
    monkeypatch.setattr(torch, "__version__", "9.9.9")
    plan_for(cfg, "cpu", report=lambda s: None)
    assert len(calls) == 3


def test_a_busy_and_a_quiet_machine_each_get_their_own_plan(calibrating, monkeypatch) -> None:
    from cloudstudio.nerf import machine

    calls = _fake_calibrations(monkeypatch, ComputePlan())
    cores = machine.usable_cores()
    cfg = tiny_model_config()
    plan_for(cfg, "cpu", report=lambda s: None)
    plan_for(cfg, "cpu", report=lambda s: None)
    assert len(calls) == 1
    monkeypatch.setattr(machine, "load_average", lambda: [cores * 1.0, 0.0, 0.0])  # busy now
    said = []
    plan_for(cfg, "cpu", report=said.append)
    plan_for(cfg, "cpu", report=said.append)
    assert len(calls) == 2 and "(busy)" in said[0] and "busy" in said[1]
    assert compute.load_class({"load": [0.74 * cores], "cores": cores}) == "quiet"
    assert compute.load_class({"load": [0.75 * cores], "cores": cores}) == "busy"
    assert compute.load_class({"load": None, "cores": cores}) == "quiet"


@pytest.mark.parametrize("garbage", [b"", b"{not json", b"[]", b'{"version": 1, "entries": {"k": 5}}',
                                     b'{"version": 99, "entries": {}}'])
def test_a_damaged_cache_is_measured_again_never_an_error(calibrating, monkeypatch, garbage) -> None:
    calls = _fake_calibrations(monkeypatch, ComputePlan())
    calibrating.mkdir(parents=True)
    (calibrating / compute.CACHE_NAME).write_bytes(garbage)
    assert plan_for(tiny_model_config(), "cpu", report=lambda s: None) == ComputePlan()
    assert len(calls) == 1
    assert json.loads((calibrating / compute.CACHE_NAME).read_text())["version"] == compute.CACHE_VERSION


def test_an_unwritable_cache_still_gives_a_plan(calibrating, monkeypatch, tmp_path) -> None:
    calls = _fake_calibrations(monkeypatch, ComputePlan(threads=1))
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("CLOUDSTUDIO_CACHE_DIR", str(blocker / "sub"))
    assert plan_for(tiny_model_config(), "cpu", report=lambda s: None) == ComputePlan(threads=1)
    assert len(calls) == 1


def test_loading_a_model_never_stops_to_measure(calibrating, monkeypatch) -> None:
    calls = _fake_calibrations(monkeypatch, ComputePlan(("color",), 1, 4096))
    cfg = tiny_model_config()
    cfg.field.mlp_bf16 = ("color",)  # an old checkpoint's config: bf16 would crawl on AVX2
    assert plan_for(cfg, "cpu", measure=False) == ComputePlan((), 0, cfg.eval_num_rays_per_chunk, "fast")
    assert not calls
    plan_for(cfg, "cpu", report=lambda s: None)  # a training measures and caches it
    assert plan_for(cfg, "cpu", measure=False) == ComputePlan(("color",), 1, 4096) and len(calls) == 1


def test_fixed_mode_never_calibrates(monkeypatch) -> None:
    monkeypatch.setenv("CLOUDSTUDIO_COMPUTE", "fixed")
    calls = _fake_calibrations(monkeypatch, ComputePlan(threads=1))
    cfg = tiny_model_config()
    assert plan_for(cfg, "cpu") == fixed_plan(cfg) and not calls


# ------------------------------------------------------------------------------ where it applies
@pytest.fixture(scope="module")
def data(tmp_path_factory):
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.dataset import load_transforms_json
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.data import RayDataset, model_similarity

    files = write_scene(tmp_path_factory.mktemp("s") / "room", "bench-room", n_views=6, width=48, height=36)
    scene = load_transforms_json(files.transforms)
    T = model_similarity(scene)
    return RayDataset(scene, scene.train_indices, T), RayDataset(scene, scene.test_indices, T)


def test_trainer_and_loaded_model_use_the_plan_not_the_saved_config(data, tmp_path) -> None:
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.render_api import TrainedModel
    from cloudstudio.nerf.trainer import TrainConfig, Trainer

    train, held = data
    cfg = TrainConfig.for_preset("cpu-fast", device="cpu", max_steps=2)
    cfg.model = tiny_model_config()
    cfg.model.steps_per_eval_batch = cfg.model.steps_per_save = 0
    threads = torch.get_num_threads()
    try:
        t = Trainer(cfg, train, held, tmp_path / "model", plan=ComputePlan(("color",), 1, 96))
        assert t.model.field.bf16_color and t.model.cfg.eval_num_rays_per_chunk == 96
        t.run()
        saved = TrainConfig.from_json((tmp_path / "model" / ckpt.CONFIG_NAME).read_text())
        assert saved.model.field.mlp_bf16 == () and saved.model.eval_num_rays_per_chunk == 1024
        assert Trainer(cfg, train, held).plan == fixed_plan(cfg.model)  # no plan: the config's
        tm = TrainedModel.load(tmp_path / "model", "cpu", plan=ComputePlan(("density",), 0, 77))
        assert tm.model.field.bf16_density and not tm.model.field.bf16_color
        assert tm.model.cfg.eval_num_rays_per_chunk == 77
        assert not TrainedModel.load(tmp_path / "model", "cpu", plan=None).model.field.bf16_density
    finally:
        torch.set_num_threads(threads)


# ------------------------------------------------------------------------------ doctor
def test_doctor_shows_the_machine_and_the_measured_plan(calibrating, monkeypatch, capsys) -> None:
    from cloudstudio.cli import main

    _fake_calibrations(monkeypatch, ComputePlan(("color",), 1, 4096))
    assert main(["doctor"]) == 0
    out = capsys.readouterr().out
    assert "CPU:" in out and "torch:" in out and "not measured on this machine yet" in out
    assert main(["doctor", "--calibrate"]) == 0
    out = capsys.readouterr().out
    assert "cpu-fast: bf16 heads color, threads 1, render chunk 4096" in out and "float32" in out
    assert main(["doctor", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["presets"]["cpu-fast"]["plan"] == ComputePlan(("color",), 1, 4096).to_dict()
    assert set(doc["machine"]["cpu_flags"]) >= {"avx2", "avx512f", "avx512_bf16", "amx_bf16"}


def test_machine_fingerprint_ignores_load_and_threads() -> None:
    from cloudstudio.nerf.machine import describe, fingerprint

    a = describe()
    b = dict(a, load=[9.0, 9.0, 9.0], torch_threads=a["torch_threads"] + 1)
    assert fingerprint(a) == fingerprint(b)
    assert fingerprint(a) != fingerprint(dict(a, torch_capability="AVX2"))
    assert fingerprint(a, {"x": 1}) != fingerprint(a, {"x": 2})
