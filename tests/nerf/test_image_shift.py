"""nerf.evaluate.image_shift: the best-matching shift of a render against its photo."""

import cv2
import numpy as np
import pytest

from cloudstudio.nerf.evaluate import image_shift


def _texture(h=200, w=260, seed=0, blur=2.0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur(rng.random((h, w, 3)).astype(np.float32), (0, 0), blur)


def _moved(img, dx, dy):
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, m, img.shape[1::-1], flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("dx, dy", [(0.0, 0.0), (3.0, -2.0), (1.5, -0.7), (-0.3, 0.4), (-4.0, 5.0)])
def test_known_shifts_are_found_to_a_tenth_of_a_pixel(dx, dy):
    photo = _texture()
    crop = (slice(20, 180), slice(20, 240))
    got = image_shift(_moved(photo, dx, dy)[crop], photo[crop], max_shift=8)
    assert got[0] == pytest.approx(dx, abs=0.1) and got[1] == pytest.approx(dy, abs=0.1)


def test_a_blurred_render_still_gives_its_shift():
    """A young field renders blurry: the shift must not come out of the blur (phase correlation
    was off by pixels here)."""
    photo = _texture(blur=1.5)
    render = cv2.GaussianBlur(_moved(photo, 2.0, 1.0), (0, 0), 3.0)
    dx, dy, residual = image_shift(render, photo)
    assert dx == pytest.approx(2.0, abs=0.25) and dy == pytest.approx(1.0, abs=0.25)
    assert residual > 0


def test_identical_images_have_zero_shift_and_residual():
    photo = _texture()
    assert image_shift(photo, photo) == pytest.approx((0.0, 0.0, 0.0), abs=2e-3)


def test_a_shift_beyond_the_search_window_is_not_reported_as_small():
    """Beyond ``max_shift`` the answer sits at the window's edge: never a false "aligned"."""
    photo = _texture()
    dx, _dy, _r = image_shift(_moved(photo, 9.0, 0.0), photo, max_shift=4)
    assert dx >= 4.0 - 1e-6


def test_shapes_must_match():
    with pytest.raises(ValueError, match="one shape"):
        image_shift(np.zeros((50, 60, 3)), np.zeros((50, 61, 3)))
    with pytest.raises(ValueError, match="does not fit"):
        image_shift(np.zeros((20, 20, 3)), np.zeros((20, 20, 3)), max_shift=8)


def test_exposure_gain_is_the_least_squares_gain_per_channel():
    from cloudstudio.nerf.evaluate import exposure_gain, psnr
    render = _texture()
    photo = render * np.array([0.7, 1.0, 1.25], np.float32)
    gain = exposure_gain(render, photo)
    np.testing.assert_allclose(gain, [0.7, 1.0, 1.25], rtol=1e-5)
    assert psnr(render * gain, photo) > 80
    black = np.zeros_like(render)
    np.testing.assert_array_equal(exposure_gain(black, photo), [1.0, 1.0, 1.0])
