"""Procedural textures for the synthetic rooms: SIFT-rich, seedable, never repeating.

Multi-octave value noise plus random blobs, strokes and checker patches drawn with OpenCV, on a
per-object palette. Written here because no library makes seedable, tile-free textures rich
enough for SfM; split from io.synthetic_room, which lays them out in texture atlases.
"""

from __future__ import annotations

import colorsys

import cv2
import numpy as np

PX_PER_M = 320.0  # ~3 mm texels: about one screen pixel at 2.5 m for 640 px and 70 deg


def _palette(rng: np.random.Generator, hue: float, sat: float, val: float) -> np.ndarray:
    """(6, 3) float RGB in [0, 255]: base, variant, accent, complement, dark, light."""
    hsv = [(hue, sat, val), (hue + 0.04, sat * 0.8, val * 0.8), (hue + rng.uniform(0.15, 0.35), 0.7, 0.85),
           (hue + 0.5, 0.6, 0.7), (hue, 0.5, 0.18), (hue, 0.08, 0.97)]
    return np.array([colorsys.hsv_to_rgb(h % 1.0, min(s, 1), min(v, 1)) for h, s, v in hsv]) * 255


def procedural_texture(h: int, w: int, rng: np.random.Generator, style: dict[str, float],
                       ppm: float = PX_PER_M) -> np.ndarray:
    """(h, w, 3) uint8 SIFT-rich texture at ``ppm`` texels per metre (feature sizes are in metres);
    ``style``: hue, sat, val, density (blobs per m^2 relative to 1.0)."""

    pal = _palette(rng, style["hue"], style["sat"], style["val"])

    def noise(cell_m: float) -> np.ndarray:
        c = max(cell_m * ppm, 2.0)
        g = rng.random((int(h / c) + 2, int(w / c) + 2), dtype=np.float32)
        return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)

    mix = noise(0.6)[..., None]
    bright = 0.85 + 0.5 * (noise(0.2) - 0.5) + 0.35 * (noise(0.05) - 0.5) + 0.2 * (noise(0.015) - 0.5)
    pal32 = pal.astype(np.float32)
    img = (pal32[0] + (pal32[1] - pal32[0]) * mix) * bright[..., None]
    img = np.clip(img, 0, 255, out=img).astype(np.uint8)
    area = h * w / ppm**2
    d = style.get("density", 1.0)
    _draw_blobs(img, rng, pal, int(area * 160 * d) + 3, ppm)
    _draw_strokes(img, rng, pal, int(area * 30 * d) + 1, ppm)
    _draw_checkers(img, rng, pal, int(area * 3 * d) + 1, ppm)
    return img


def _colours(rng: np.random.Generator, pal: np.ndarray, n: int) -> list[tuple[int, int, int]]:
    c = pal[rng.integers(len(pal), size=n)] * rng.uniform(0.75, 1.15, (n, 1)) + rng.normal(0, 12, (n, 3))
    return [tuple(v) for v in np.clip(c, 0, 255).astype(int).tolist()]


def _draw_blobs(img, rng, pal, n, ppm) -> None:

    h, w = img.shape[:2]
    xy = rng.random((n, 2)) * [w, h]
    axes = np.exp(rng.uniform(np.log(0.005), np.log(0.05), (n, 2))) * ppm
    ang = rng.uniform(0, 180, n)
    cols = _colours(rng, pal, n)
    xy, axes = xy.astype(int).tolist(), np.maximum(axes, 1).astype(int).tolist()
    for i in range(n):
        cv2.ellipse(img, xy[i], axes[i], float(ang[i]), 0, 360, cols[i], -1, cv2.LINE_AA)


def _draw_strokes(img, rng, pal, n, ppm) -> None:

    h, w = img.shape[:2]
    for _ in range(n):
        steps = rng.normal(0, 0.04 * ppm, (int(rng.integers(3, 7)), 2))
        pts = (rng.random(2) * [w, h] + np.cumsum(steps, 0)).astype(np.int32)
        thick = max(1, int(rng.uniform(0.003, 0.012) * ppm))
        cv2.polylines(img, [pts], False, _colours(rng, pal, 1)[0], thick, cv2.LINE_AA)


def _draw_checkers(img, rng, pal, n, ppm) -> None:

    h, w = img.shape[:2]
    for _ in range(n):
        k, cell = int(rng.integers(3, 6)), max(2, int(rng.uniform(0.015, 0.04) * ppm))
        x0, y0 = int(rng.integers(0, max(1, w - k * cell))), int(rng.integers(0, max(1, h - k * cell)))
        a, b = _colours(rng, pal[4:5], 1)[0], _colours(rng, pal[5:], 1)[0]
        for i in range(k):
            for j in range(k):
                p = (x0 + i * cell, y0 + j * cell)
                cv2.rectangle(img, p, (p[0] + cell - 1, p[1] + cell - 1), a if (i + j) % 2 else b, -1)
