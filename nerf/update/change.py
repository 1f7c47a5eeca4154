"""What changed in a room: per new view, the pixels where the new photo disagrees with the old
field rendered at the new camera (issue 20).

For each registered new view (``io/register.py``: the pose is in the old, frozen frame):

1. render the old field there (``render_api.render_view``: rgb, distance along the ray,
   accumulation); pixels the field covers (accumulation >= ``min_accumulation``) and the photo
   does not saturate are *comparable*;
2. colour: a per-image affine colour map ``new ~ A @ [old, 1]`` (A (3, 4)) fitted by least
   squares on the comparable pixels, refitted ``fit_rounds`` times on the pixels whose residual is
   within the inlier threshold (trimmed least squares), so a global exposure / white-balance
   change of the new capture is absorbed and a changed region does not bend the fit; residual =
   Euclidean RGB distance of the photo to the mapped render, both blurred by ``blur_sigma_px`` so
   sub-pixel pose error and the field's softness do not make edges look changed; a second,
   coarse residual (both blurred by ``seed_sigma_px``) seeds the changed regions: a field's
   errors on fine texture average out there, a changed object's colour does not;
3. depth (optional): a depth the new views agree on, e.g. the new frames' triangulated points
   (``Registration.observed``: sparse), against the field's; relative difference
   |d_new - d_old| / d_old, each observation dilated to a ``depth_radius_px`` disc;
4. thresholds from the image's own residuals: median + ``k_mad`` x 1.4826 x MAD over the
   comparable pixels, never below the ``*_floor`` (quantisation and rendering noise; with an exact
   render the MAD is ~0 and the floor alone decides); hysteresis: a pixel of the coarse residual
   over its threshold seeds a region that grows through pixels of the fine residual over
   ``weak_ratio`` x the fine threshold (and a disagreeing depth observation seeds one too);
5. morphological cleanup (OpenCV): opening with a ``open_px`` disc (specks and one-pixel edge
   lines), closing with ``close_px`` (holes), components under ``min_region_fraction`` of the image
   dropped.

Not here yet (the rest of issue 20): the photometric pose refinement against the frozen field,
the vote across views in 3D, and the re-training of the changed rays.

Shapes: images (H, W, 3) float32 in [0, 1] (uint8 accepted); depth (H, W) float32 distance along
the ray in capture units, NaN = unknown; masks (H, W) bool. Thread affinity: the caller's thread
(``change_masks`` renders on it).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

_MAD = 1.4826  # MAD -> standard deviation for a normal distribution


@dataclass
class ChangeConfig:
    """How a new view is compared with the old field; the only place these defaults live."""

    min_accumulation: float = 0.9    # field pixels at least this opaque are compared
    saturated: float = 0.995         # photo pixels with a channel at or above this are not compared
    blur_sigma_px: float = 1.0       # both images blurred before the (fine) colour residual
    seed_sigma_px: float = 3.0       # ... and this much for the coarse residual that seeds regions
    fit_rounds: int = 3              # trimmed least-squares rounds of the colour map
    k_mad: float = 6.0               # threshold = median + k_mad * 1.4826 * MAD ...
    colour_floor: float = 0.08       # ... never below this (RGB distance, 0..sqrt 3)
    depth_floor: float = 0.1         # ... nor this (relative depth difference)
    weak_ratio: float = 0.6          # hysteresis: a region grows through pixels over ratio x threshold
    depth_radius_px: int = 3         # a sparse depth observation speaks for a disc this wide
    open_px: int = 1                 # opening disc radius (px; 0: none)
    close_px: int = 2                # closing disc radius (px; 0: none)
    min_region_fraction: float = 0.002  # changed components smaller than this share are dropped


@dataclass
class ViewChange:
    """One view's comparison. mask (H, W) bool changed; fraction: mask's share of the image;
    colour_map (3, 4); residual (H, W) float32 colour residual (NaN where not comparable);
    threshold: the colour threshold used; comparable (H, W) bool; depth_changed: how many sparse
    depth observations disagreed (None without depth)."""

    mask: np.ndarray
    fraction: float
    colour_map: np.ndarray
    residual: np.ndarray
    threshold: float
    comparable: np.ndarray
    depth_changed: int | None = None
    stats: dict = field(default_factory=dict)


def _as_float(rgb: np.ndarray) -> np.ndarray:
    rgb = np.asarray(rgb)
    out = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)
    if out.ndim != 3 or out.shape[2] != 3:
        raise ValueError(f"an image must be (H, W, 3), got {out.shape}")
    return out


def robust_threshold(values: np.ndarray, k: float, floor: float) -> float:
    """max(floor, median + k * 1.4826 * MAD) of ``values`` (1-D, finite).

    Known answer: values 0, 1, 2, 3, 100 -> median 2, MAD 1 -> 2 + 2 * 1.4826 = 4.965 for k=2.
    """
    v = np.asarray(values, np.float64)
    if v.size == 0:
        return float(floor)
    med = float(np.median(v))
    mad = float(np.median(np.abs(v - med)))
    return max(float(floor), med + k * _MAD * mad)


def fit_colour_map(old: np.ndarray, new: np.ndarray, use: np.ndarray, rounds: int = 3,
                   k: float = 3.0) -> np.ndarray:
    """A (3, 4) with new ~ A @ [old, 1], least squares on pixels ``use`` (H, W) bool, refitted
    ``rounds`` - 1 times on the pixels whose residual is under robust_threshold(k) of the last fit.
    The identity map when fewer than 12 pixels are usable."""
    A = np.hstack([np.eye(3), np.zeros((3, 1))])
    x = old[use].astype(np.float64)
    y = new[use].astype(np.float64)
    if len(x) < 12:
        return A
    X = np.hstack([x, np.ones((len(x), 1))])
    keep = np.ones(len(x), bool)
    for _ in range(max(1, rounds)):
        if keep.sum() < 12:
            break
        A = np.linalg.lstsq(X[keep], y[keep], rcond=None)[0].T
        r = np.linalg.norm(X @ A.T - y, axis=1)
        keep = r <= robust_threshold(r[keep], k, 1e-6)
    return A


def _disc(radius: int) -> np.ndarray:
    import cv2
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))


def hysteresis(strong: np.ndarray, weak: np.ndarray) -> np.ndarray:
    """The 8-connected components of ``weak | strong`` that hold a ``strong`` pixel; (H, W) bool."""
    import cv2
    n, lab = cv2.connectedComponents((weak | strong).astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[np.unique(lab[strong])] = True
    keep[0] = False
    return keep[lab]


def cleanup(mask: np.ndarray, config: ChangeConfig) -> np.ndarray:
    """Opening, closing, then components under min_region_fraction of the image dropped."""
    import cv2
    m = mask.astype(np.uint8)
    if config.open_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _disc(config.open_px))
    if config.close_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _disc(config.close_px))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    keep = stats[:, cv2.CC_STAT_AREA] >= config.min_region_fraction * mask.size
    keep[0] = False
    return keep[lab]


def _depth_evidence(new_depth: np.ndarray, old_depth: np.ndarray, config: ChangeConfig
                    ) -> tuple[np.ndarray, int]:
    """(changed (H, W) bool: discs round the depth observations that disagree, count of those)."""
    import cv2
    known = np.isfinite(new_depth) & (old_depth > 0)
    if not known.any():
        return np.zeros(old_depth.shape, bool), 0
    rel = np.abs(new_depth[known] - old_depth[known]) / old_depth[known]
    bad = np.zeros(old_depth.shape, np.uint8)
    hit = rel > robust_threshold(rel, config.k_mad, config.depth_floor)
    bad[tuple(np.argwhere(known)[hit].T)] = 1
    if config.depth_radius_px > 0:
        bad = cv2.dilate(bad, _disc(config.depth_radius_px))
    return bad.astype(bool), int(hit.sum())


def change_mask(new_rgb: np.ndarray, old_rgb: np.ndarray, old_depth: np.ndarray,
                old_accumulation: np.ndarray, new_depth: np.ndarray | None = None,
                config: ChangeConfig | None = None) -> ViewChange:
    """Compare one new photo with the old field's render at its pose (module docstring).

    Args:
        new_rgb, old_rgb: (H, W, 3) in [0, 1] (or uint8); old_depth, old_accumulation: (H, W).
        new_depth: (H, W) distance along the ray the new views measured there, NaN = unknown.
    """
    import cv2
    config = config or ChangeConfig()
    new, old = _as_float(new_rgb), _as_float(old_rgb)
    if new.shape != old.shape:
        raise ValueError(f"photo {new.shape} and render {old.shape} differ in size")
    comparable = (np.asarray(old_accumulation) >= config.min_accumulation) \
        & (new.max(axis=2) < config.saturated)
    blurred = [(cv2.GaussianBlur(new, (0, 0), sigma), cv2.GaussianBlur(old, (0, 0), sigma)) if sigma > 0
               else (new, old) for sigma in (config.blur_sigma_px, config.seed_sigma_px)]
    A = fit_colour_map(blurred[0][1], blurred[0][0], comparable, config.fit_rounds)

    def residual_of(photo: np.ndarray, render: np.ndarray) -> np.ndarray:
        mapped = render.reshape(-1, 3) @ A[:, :3].T + A[:, 3]
        return np.linalg.norm(photo.reshape(-1, 3) - mapped, axis=1).reshape(photo.shape[:2]).astype(np.float32)

    residual, coarse = residual_of(*blurred[0]), residual_of(*blurred[1])
    thr = robust_threshold(residual[comparable], config.k_mad, config.colour_floor)
    strong = comparable & (coarse > robust_threshold(coarse[comparable], config.k_mad, config.colour_floor))
    weak = comparable & (residual > config.weak_ratio * thr)
    depth_changed = None
    if new_depth is not None:
        bad, depth_changed = _depth_evidence(np.asarray(new_depth, np.float64),
                                             np.asarray(old_depth, np.float64), config)
        strong |= bad
    mask = cleanup(hysteresis(strong, weak), config)
    residual[~comparable] = np.nan
    return ViewChange(mask, float(mask.mean()), A, residual, float(thr), comparable, depth_changed,
                      {"comparable_fraction": float(comparable.mean())})


def sparse_depth(uv: np.ndarray, xyz: np.ndarray, c2w: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 distance along the ray of points xyz (K, 3) seen at pixels uv (K, 2)
    (corner origin) by the camera c2w; NaN where nothing was seen."""
    out = np.full(shape, np.nan, np.float32)
    if len(uv) == 0:
        return out
    col = np.floor(uv[:, 0]).astype(int)
    row = np.floor(uv[:, 1]).astype(int)
    ok = (col >= 0) & (col < shape[1]) & (row >= 0) & (row < shape[0])
    out[row[ok], col[ok]] = np.linalg.norm(xyz[ok] - c2w[:3, 3], axis=1)
    return out


def change_masks(tm, registration, config: ChangeConfig | None = None, use_depth: bool = True,
                 progress: Callable[[int, int], None] | None = None,
                 cancel: threading.Event | None = None) -> list[ViewChange] | None:
    """One ViewChange per registered new frame of ``registration`` (io.register.Registration),
    rendering the old field ``tm`` (render_api.TrainedModel) at each new pose; None if cancelled.
    ``use_depth``: the frames' triangulated points (Registration.observed) as sparse new depth."""
    from cloudstudio.io.cameras import undistort_image
    from cloudstudio.nerf.render_api import render_view
    from PIL import Image
    out = []
    for k, (path, intr, c2w) in enumerate(zip(registration.frames, registration.intrinsics, registration.c2w)):
        view = render_view(tm, intr, c2w, cancel=cancel)
        if view is None:
            return None
        with Image.open(path) as im:
            photo = np.asarray(im.convert("RGB"))
        if intr.has_distortion:  # the render is the ideal pinhole image of intr
            photo, _ = undistort_image(photo, intr)
        depth = None
        if use_depth and k < len(registration.observed):
            uv, xyz = registration.observed[k]
            if intr.has_distortion:
                import cv2
                uv = cv2.undistortPoints(uv.reshape(-1, 1, 2), intr.K, intr.dist, P=intr.K).reshape(-1, 2)
            depth = sparse_depth(uv, xyz, c2w, photo.shape[:2])
        out.append(change_mask(photo, view.rgb, view.depth, view.accumulation, depth, config))
        if progress:
            progress(k + 1, len(registration.frames))
    return out


def changed_fraction(changes: Sequence[ViewChange]) -> float:
    """Changed share of all the views' pixels together."""
    total = sum(c.mask.size for c in changes)
    return float(sum(c.mask.sum() for c in changes) / total) if total else 0.0
