"""PSNR and SSIM against known answers and an independent scipy reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
from cloudstudio.nerf.evaluate import (
    gaussian_window,
    psnr,
    psnr_from_mse,
    ssim,
    ssim_map,
)
from scipy import ndimage


def test_psnr_known_answers() -> None:
    a = np.full((4, 5, 3), 0.5)
    b = np.full((4, 5, 3), 0.6)
    # MSE = 0.1^2 = 0.01 -> -10 log10(0.01) = 20 dB
    assert math.isclose(psnr(a, b), 20.0, rel_tol=1e-12)
    assert psnr(a, a) == math.inf
    assert math.isclose(psnr_from_mse(1e-3), 30.0)


def test_ssim_of_identical_images_is_one() -> None:
    x = np.random.default_rng(0).random((20, 24, 3))
    assert math.isclose(ssim(x, x), 1.0, abs_tol=1e-12)


def test_ssim_of_constant_images_is_the_luminance_term() -> None:
    # constant x = a, y = b: every window has mu_x = a, mu_y = b and zero (co)variances, so
    # SSIM = (2ab + C1) / (a^2 + b^2 + C1) * (0 + C2) / (0 + C2), C1 = (0.01)^2 = 1e-4
    # a = 0.5, b = 0.25: (0.25 + 1e-4) / (0.3125 + 1e-4) = 0.2501 / 0.3126 = 0.800063979...
    a, b = np.full((11, 11, 1), 0.5), np.full((11, 11, 1), 0.25)
    assert math.isclose(ssim(a, b), 0.2501 / 0.3126, rel_tol=1e-12)
    assert ssim_map(np.zeros((15, 13, 2)), np.zeros((15, 13, 2))).shape == (2, 5, 3)  # valid region


def test_window_is_the_standard_gaussian() -> None:
    w = gaussian_window()
    assert w.shape == (11, 11) and math.isclose(float(w.sum()), 1.0, rel_tol=1e-12)
    # separable: centre / neighbour along one axis = exp(1 / (2 * 1.5^2)) = exp(2/9)
    assert math.isclose(float(w[5, 5] / w[5, 4]), math.exp(2 / 9), rel_tol=1e-12)


def _ssim_scipy(x: np.ndarray, y: np.ndarray) -> float:
    """skimage's algorithm with scipy: gaussian filter (truncate 3.5 -> radius 5), crop 5 px."""
    c1, c2 = 1e-4, 9e-4
    vals = []
    for c in range(x.shape[2]):
        f = lambda z: ndimage.gaussian_filter(z, 1.5, truncate=3.5, mode="reflect")
        a, b = x[..., c], y[..., c]
        mx, my = f(a), f(b)
        vx, vy, cxy = f(a * a) - mx * mx, f(b * b) - my * my, f(a * b) - mx * my
        s = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
        vals.append(s[5:-5, 5:-5].mean())
    return float(np.mean(vals))


@pytest.mark.parametrize("noise", [0.02, 0.2])
def test_ssim_matches_an_independent_scipy_reference(noise: float) -> None:
    rng = np.random.default_rng(1)
    x = ndimage.gaussian_filter(rng.random((32, 40, 3)), (2, 2, 0))  # some structure
    y = np.clip(x + noise * rng.standard_normal(x.shape), 0, 1)
    ref = _ssim_scipy(x, y)
    assert ref < 0.99  # the case is not trivial
    assert math.isclose(ssim(x, y), ref, rel_tol=1e-9)


def test_mismatched_or_tiny_images_are_refused() -> None:
    with pytest.raises(ValueError, match="shape"):
        ssim(np.zeros((12, 12, 3)), np.zeros((12, 13, 3)))
    with pytest.raises(ValueError, match="11x11"):
        ssim(np.zeros((8, 12, 3)), np.zeros((8, 12, 3)))


def test_depth_errors_known_answer() -> None:
    from cloudstudio.nerf.evaluate import depth_errors

    gt = np.array([[1.0, 2.0], [4.0, 0.0]], np.float32)  # 0: no surface, not counted
    pred = np.array([[1.01, 2.2], [np.nan, 7.0]], np.float32)
    e = depth_errors([pred], [gt])
    # relative errors 0.01, 0.1, inf (NaN prediction) -> median 0.1; within 5 %: 1 of 3
    assert e["depth_pixels"] == 3 and e["depth_abs_rel_median"] == pytest.approx(0.1, rel=1e-5)
    assert e["depth_within_5pct"] == pytest.approx(1 / 3)
    assert e["depth_abs_rel_mean"] == pytest.approx(0.055, rel=1e-4)  # over the finite ones
    assert depth_errors([], [])["depth_abs_rel_median"] is None
    with pytest.raises(ValueError, match="shapes"):
        depth_errors([pred], [gt[:1]])
