"""The train panel's live plot, drawn into an RGB image with numpy (no matplotlib on the GUI thread).

``train_plot(steps, loss, psnr, width, height)`` returns (height, width, 3) uint8: loss on top
(log10 scale, the way a NeRF loss falls over decades) and PSNR below (dB, linear), each line
scaled to its own min..max with a thin frame. Lines are drawn by sampling each segment at one
point per pixel of its longest axis (a few thousand points at most), which is all a 300-px plot
needs; hand-written because matplotlib costs ~100 ms per figure and must not run on the GUI
thread. Pure function; any thread.
"""

from __future__ import annotations

import numpy as np

BACKGROUND = (30, 30, 30)
FRAME = (90, 90, 90)
LOSS_COLOUR = (240, 140, 60)
PSNR_COLOUR = (90, 180, 250)


def _line(img: np.ndarray, xs: np.ndarray, ys: np.ndarray, colour: tuple[int, int, int]) -> None:
    """Polyline through pixel coordinates (xs, ys) (floats, y down) drawn in place, clipped."""
    h, w = img.shape[:2]
    if len(xs) == 1:
        xs, ys = np.repeat(xs, 2), np.repeat(ys, 2)
    for x0, y0, x1, y1 in zip(xs[:-1], ys[:-1], xs[1:], ys[1:]):
        n = int(max(abs(x1 - x0), abs(y1 - y0))) + 2
        t = np.linspace(0.0, 1.0, n)
        px = np.round(x0 + (x1 - x0) * t).astype(int)
        py = np.round(y0 + (y1 - y0) * t).astype(int)
        ok = (px >= 0) & (px < w) & (py >= 0) & (py < h)
        img[py[ok], px[ok]] = colour


def _frame(img: np.ndarray) -> None:
    img[0, :] = img[-1, :] = FRAME
    img[:, 0] = img[:, -1] = FRAME


def series_image(x: np.ndarray, y: np.ndarray, width: int, height: int,
                 colour: tuple[int, int, int], log: bool = False) -> np.ndarray:
    """One series in its own box: x spans the width, y (min..max, or log10) the height."""
    img = np.empty((height, width, 3), np.uint8)
    img[:] = BACKGROUND
    _frame(img)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log else True)
    x, y = x[ok], y[ok]
    if len(x) == 0:
        return img
    if log:
        y = np.log10(y)
    pad = 3
    x0, x1 = float(x.min()), float(x.max())
    y0, y1 = float(y.min()), float(y.max())
    px = pad + (x - x0) / (x1 - x0 if x1 > x0 else 1.0) * (width - 1 - 2 * pad)
    if y1 > y0:
        py = pad + (y1 - y) / (y1 - y0) * (height - 1 - 2 * pad)
    else:
        py = np.full_like(y, (height - 1) / 2.0)
    _line(img, px, py, colour)
    return img


def train_plot(steps, loss, psnr, width: int = 280, height: int = 120) -> np.ndarray:
    """(height, width, 3) uint8: loss (log scale) above PSNR, sharing the step axis."""
    top = height // 2
    return np.concatenate([series_image(steps, loss, width, top, LOSS_COLOUR, log=True),
                           series_image(steps, psnr, width, height - top, PSNR_COLOUR)], axis=0)
