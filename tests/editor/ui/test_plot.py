"""The numpy plot: lines land where the arithmetic says, empty and degenerate input draw a frame."""

from __future__ import annotations

import numpy as np
from cloudstudio.editor.ui.plot import (
    BACKGROUND,
    FRAME,
    LOSS_COLOUR,
    PSNR_COLOUR,
    series_image,
    train_plot,
)


def test_rising_line_goes_bottom_left_to_top_right() -> None:
    img = series_image([0, 1], [0.0, 1.0], 50, 20, (255, 0, 0))
    # pad 3: x from 3 to 46, y from 16 (low) to 3 (high)
    assert tuple(img[16, 3]) == (255, 0, 0) and tuple(img[3, 46]) == (255, 0, 0)
    assert tuple(img[3, 3]) == BACKGROUND and tuple(img[16, 46]) == BACKGROUND
    assert tuple(img[0, 10]) == FRAME and tuple(img[10, 0]) == FRAME


def test_log_scale_puts_decades_evenly() -> None:
    # loss 1, 0.1, 0.01 at steps 0, 1, 2: log10 = 0, -1, -2, a straight line: the middle point
    # lands at the middle row (y = 3 + 0.5 * (40 - 1 - 6) = 19.5 -> 20 or 19)
    img = series_image([0, 1, 2], [1.0, 0.1, 0.01], 41, 40, (0, 255, 0), log=True)
    column = np.flatnonzero((img[:, 20] == (0, 255, 0)).all(axis=1))
    assert set(column) & {19, 20}


def test_train_plot_stacks_loss_over_psnr_and_skips_nan() -> None:
    img = train_plot([1, 2, 3], [0.5, float("nan"), 0.1], [10.0, 12.0, 15.0], 60, 40)
    assert img.shape == (40, 60, 3) and img.dtype == np.uint8
    top, bottom = img[:20], img[20:]
    assert (top == LOSS_COLOUR).all(axis=2).any() and not (top == PSNR_COLOUR).all(axis=2).any()
    assert (bottom == PSNR_COLOUR).all(axis=2).any() and not (bottom == LOSS_COLOUR).all(axis=2).any()
    empty = train_plot([], [], [], 60, 40)
    assert not (empty == LOSS_COLOUR).all(axis=2).any()
