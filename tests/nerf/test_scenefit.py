"""Scene fitting (nerf/scenefit.py) on hand-built camera/point sets with known answers, and the
ray-box interval of the bounded mode."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.nerf.config import preset
from cloudstudio.nerf.model import ray_box_interval
from cloudstudio.nerf.scenefit import SceneFit, exposure_gains, fit_scene, nerfacto_fit, resolved_config


def _look_at(centre, target) -> np.ndarray:
    """c2w (4, 4) OpenCV axes: +z towards target."""
    z = np.asarray(target, float) - centre
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z], axis=1)
    m[:3, 3] = centre
    return m


def _data(centres, targets, points, colors=None, images=None, exact=False, err=None, f=100.0, size=(64, 48)):
    intr = Intrinsics(width=size[0], height=size[1], fx=f, fy=f, cx=size[0] / 2, cy=size[1] / 2)
    c2w = np.stack([_look_at(np.asarray(c, float), t) for c, t in zip(centres, targets)])
    return _D(c2w=c2w, intrinsics=[intr] * len(c2w), points_model=np.asarray(points, float),
              point_colors=colors, image=(lambda k: images[k]), exact_poses=exact,
              reprojection_error_px=err, n=len(c2w))


class _D(SimpleNamespace):
    """The attributes of a RayDataset that scenefit reads."""

    def __len__(self) -> int:
        return self.n


def _auto_cfg():
    cfg = preset("cpu-fast")
    cfg.fit.bounds = cfg.fit.appearance = cfg.fit.pose_refinement = "auto"
    return cfg


def _room(rng):
    """Points on the walls of the box [-1, 1] x [-0.8, 0.8] x [-0.3, 0.3], cameras inside looking out."""
    pts = rng.uniform([-1, -0.8, -0.3], [1, 0.8, 0.3], (4000, 3))
    axis = rng.integers(0, 3, 4000)
    half = np.array([1.0, 0.8, 0.3])
    pts[np.arange(4000), axis] = np.sign(rng.standard_normal(4000)) * half[axis]
    centres = rng.uniform([-0.5, -0.4, -0.1], [0.5, 0.4, 0.1], (12, 3))
    targets = centres + rng.standard_normal((12, 3)) * [1, 1, 0.1]
    return centres, targets, pts


def test_an_inside_out_capture_gets_a_padded_box_and_an_object_capture_contraction() -> None:
    rng = np.random.default_rng(0)
    centres, targets, pts = _room(rng)
    fit = fit_scene(_auto_cfg(), _data(centres, targets, pts, exact=True))
    assert fit.bounds == "aabb"
    lo, hi = np.array(fit.aabb[:3]), np.array(fit.aabb[3:])
    # box of points and cameras = the walls (percentile 1..99 of wall points reaches ~ the walls),
    # padded by 5 % of its size + 1e-3: x half-size 1 -> 1 + 0.05 * 2 + 0.001 = 1.101
    np.testing.assert_allclose(hi, [1.101, 0.881, 0.331], atol=2e-3)
    np.testing.assert_allclose(lo, -hi, atol=2e-3)
    # object capture: points in a small ball, cameras on a sphere of radius 3 looking at it
    obj = rng.standard_normal((2000, 3)) * 0.2
    ring = np.array([[3 * np.cos(a), 3 * np.sin(a), 0.5] for a in np.linspace(0, 2 * np.pi, 12, endpoint=False)])
    fit = fit_scene(_auto_cfg(), _data(ring, np.zeros((12, 3)), obj, exact=True))
    assert fit.bounds == "contract" and fit.aabb is None and "0%" in fit.reasons["bounds"]


def test_footprint_resolution_is_the_extent_over_the_pixel_footprint() -> None:
    # one camera at the origin looking along +x at points 2 units away: footprint = 2 / f = 0.02
    # model units; contracted extent 4 -> 4 / 0.02 = 200 cells (within [4 * 16, 1024])
    pts = np.stack([np.full(500, 2.0), np.linspace(-0.3, 0.3, 500), np.zeros(500)], axis=1)
    data = _data([[0.0, 0, 0]], [[1.0, 0, 0]], pts, exact=True, f=100.0)
    cfg = _auto_cfg()
    cfg.fit.bounds, cfg.fit.max_res = "contract", "footprint"
    fit = fit_scene(cfg, data)
    assert fit.max_res == 200, fit.reasons
    cfg.field.grid.max_res = 128  # the config's max_res caps it
    assert fit_scene(cfg, data).max_res == 128


def test_exposure_gain_is_measured_per_image_and_switches_the_appearance_embedding() -> None:
    rng = np.random.default_rng(1)
    pts = np.stack([np.full(400, 2.0), rng.uniform(-0.5, 0.5, 400), rng.uniform(-0.4, 0.4, 400)], axis=1)
    grey = np.full((400, 3), 128, np.uint8)
    base = np.full((48, 64, 3), 128 / 255, np.float32)
    cams, tg = [[0.0, 0, 0]] * 4, [[1.0, 0, 0]] * 4
    gains = [1.0, 1.3, 0.8, 1.0]
    varied = _data(cams, tg, pts, grey, [base * g for g in gains], exact=True)
    np.testing.assert_allclose(exposure_gains(varied), gains, rtol=1e-5)
    assert fit_scene(_auto_cfg(), varied).appearance  # std of log gains 0.19 > 0.03
    steady = _data(cams, tg, pts, grey, [base] * 4, exact=True)
    fit = fit_scene(_auto_cfg(), steady)
    assert not fit.appearance and "0.000" in fit.reasons["appearance"]


@pytest.mark.parametrize("exact,err,expected", [(True, None, False), (False, 0.3, False), (False, 1.2, True),
                                                (False, None, False)])
def test_pose_refinement_follows_pose_quality(exact, err, expected) -> None:
    rng = np.random.default_rng(0)
    centres, targets, pts = _room(rng)
    fit = fit_scene(_auto_cfg(), _data(centres, targets, pts, exact=exact, err=err))
    assert fit.pose_refinement is expected
    assert resolved_config(_auto_cfg(), fit).camera_opt.mode == ("SO3xR3" if expected else "off")


@pytest.mark.parametrize("err, scale, expected", [(1.6, 1.0, True), (1.6, 0.5, False), (0.9, 1.0, False),
                                               (2.4, 0.5, True)])
def test_pose_refinement_judges_the_error_in_the_pixels_trained_on(err, scale, expected) -> None:
    """An SfM error of 1.6 px on the full images is 0.8 px on images trained at half size: the
    cameras are good enough there, and refinement would only add its own noise (issue 24)."""
    rng = np.random.default_rng(0)
    centres, targets, pts = _room(rng)
    data = _data(centres, targets, pts, err=err)
    data.image_scale = scale
    fit = fit_scene(_auto_cfg(), data)
    assert fit.pose_refinement is expected
    assert f"{err:.3f} px" in fit.reasons["pose_refinement"]


def test_nerfacto_is_fitted_as_nerfacto_and_the_fit_round_trips() -> None:
    rng = np.random.default_rng(0)
    centres, targets, pts = _room(rng)
    cfg = preset("nerfacto")
    fit = fit_scene(cfg, _data(centres, targets, pts, exact=True))
    assert fit.same_model(nerfacto_fit(cfg))
    assert resolved_config(cfg, fit) == cfg
    auto = fit_scene(_auto_cfg(), _data(centres, targets, pts, exact=True))
    back = SceneFit.from_dict(auto.to_dict())
    assert back == auto and back.same_model(auto) and not back.same_model(fit)
    r = resolved_config(_auto_cfg(), auto)
    # no point colours to measure exposure with: the embedding stays on (nerfacto's default)
    assert (r.scene_contraction, r.sampler.initial_sampler, r.field.use_appearance_embedding) == ("none", "uniform", True)
    assert "no coloured sparse points" in auto.reasons["appearance"]


def test_ray_box_interval_known_answers() -> None:
    box = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    o = torch.tensor([[0.0, 0, 0], [-3, 0, 0], [-3, 5, 0], [0.5, 0.5, 0.5]])
    d = torch.tensor([[1.0, 0, 0], [1, 0, 0], [1, 0, 0], [0, 0, -1]])
    near, far = ray_box_interval(o, d, box, 0.05)
    # inside: near plane .. exit at x = 1; outside: enter at 2, leave at 4; a miss (y = 5): a
    # 1e-3 interval at its clamped entry; straight down from z = 0.5: exits at z = -1 -> 1.5
    torch.testing.assert_close(near, torch.tensor([0.05, 2.0, 2.0, 0.05]))
    torch.testing.assert_close(far, torch.tensor([1.0, 4.0, 2.001, 1.5]))
    assert torch.isfinite(near).all() and torch.isfinite(far).all()
