"""Image quality: PSNR and SSIM, and the held-out evaluation of a trained model.

Images are (H, W, 3) float arrays (numpy or torch) with values in [0, 1] (data range 1).
PSNR = -10 log10(MSE) in dB over all pixels and channels (inf for identical images).
SSIM is Wang et al. 2004 as skimage's ``structural_similarity(gaussian_weights=True, sigma=1.5,
use_sample_covariance=False, data_range=1)`` computes it: an 11x11 Gaussian window (sigma 1.5,
normalised to sum 1), K1 = 0.01, K2 = 0.03, C = (K * data_range)^2, the SSIM map evaluated only
where the window fits inside the image ("valid" region; skimage filters the whole image then
crops the same 5-pixel border), averaged over that region and the channels.
Hand-written in torch (a few lines; skimage is not a dependency) so it also runs on a GPU tensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

WIN = 11
SIGMA = 1.5
K1, K2 = 0.01, 0.03


def psnr_from_mse(mse: float) -> float:
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)


def _as_tensor(x) -> torch.Tensor:
    return x.detach().double() if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x), dtype=torch.float64)


def _check_pair(pred: torch.Tensor, target: torch.Tensor) -> None:
    if pred.shape != target.shape or pred.ndim != 3:
        raise ValueError(f"expected two (H, W, C) images of one shape, got {tuple(pred.shape)} and "
                         f"{tuple(target.shape)}")


def psnr(pred, target) -> float:
    """PSNR in dB of two (H, W, C) images in [0, 1]."""
    p, t = _as_tensor(pred), _as_tensor(target)
    _check_pair(p, t)
    return psnr_from_mse(float(torch.mean((p - t.to(p.device)) ** 2)))


def gaussian_window(size: int = WIN, sigma: float = SIGMA) -> torch.Tensor:
    """(size, size) float64 Gaussian normalised to sum 1."""
    r = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(r**2) / (2 * sigma**2))
    g = g / g.sum()
    return g[:, None] * g[None, :]


def ssim_map(pred, target, data_range: float = 1.0) -> torch.Tensor:
    """SSIM map (C, H - 10, W - 10) float64 of two (H, W, C) images (H, W >= 11)."""
    p, t = _as_tensor(pred), _as_tensor(target)
    _check_pair(p, t)
    if p.shape[0] < WIN or p.shape[1] < WIN:
        raise ValueError(f"SSIM needs images of at least {WIN}x{WIN} pixels, got {tuple(p.shape[:2])}")
    c = p.shape[2]
    x = p.permute(2, 0, 1)[None]  # (1, C, H, W)
    y = t.to(p.device).permute(2, 0, 1)[None]
    w = gaussian_window().to(p.device).expand(c, 1, WIN, WIN)

    def filt(z: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.conv2d(z, w, groups=c)

    mx, my = filt(x), filt(y)
    vx, vy, cxy = filt(x * x) - mx * mx, filt(y * y) - my * my, filt(x * y) - mx * my
    c1, c2 = (K1 * data_range) ** 2, (K2 * data_range) ** 2
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx * mx + my * my + c1) * (vx + vy + c2))
    return s[0]


def ssim(pred, target, data_range: float = 1.0) -> float:
    """Mean SSIM of two (H, W, C) images in [0, data_range]."""
    return float(ssim_map(pred, target, data_range).mean())


@dataclass
class ViewScores:
    psnr: list[float]
    ssim: list[float]
    # with keep_depth: each view's rendered median depth (H, W) float32, distance along the
    # pixel's ray in MODEL units (divide by the model's scale for capture units)
    depths: list[np.ndarray] | None = None
    # each view's PSNR after the least-squares gain per colour channel that maps the render onto
    # the photo (``exposure_gain``): how much of the error is the photo's exposure, which a
    # held-out view's average appearance embedding cannot know (nerfstudio evaluates without it)
    psnr_exposure_fit: list[float] = field(default_factory=list)
    gains: list[list[float]] = field(default_factory=list)

    @property
    def mean_psnr(self) -> float:
        return float(np.mean(self.psnr))

    @property
    def mean_ssim(self) -> float:
        return float(np.mean(self.ssim))

    @property
    def mean_psnr_exposure_fit(self) -> float:
        return float(np.mean(self.psnr_exposure_fit))


def evaluate_views(model, data, chunk: int | None = None, max_views: int | None = None,
                   keep_depth: bool = False, appearance_from=None) -> ViewScores:
    """PSNR and SSIM of every image of ``data`` (a RayDataset, usually the held-out views) rendered
    by ``model`` in eval mode; ``keep_depth`` also keeps each view's rendered depth. By default a
    view is rendered with the average appearance embedding (nerfstudio's eval); with
    ``appearance_from`` (the training RayDataset, same model frame) each view takes the appearance
    of its nearest training camera (nerf.model.nearest_training_image: a video's neighbouring
    frame, whose exposure it most likely shares)."""
    import contextlib

    from cloudstudio.nerf.model import appearance_of, nearest_training_image, render_in_chunks

    device = next(model.parameters()).device
    scores = ViewScores([], [], [] if keep_depth else None)
    for k in range(len(data) if max_views is None else min(max_views, len(data))):
        b = data.image_rays(k).to(device)
        like = (contextlib.nullcontext() if appearance_from is None else
                appearance_of(model, nearest_training_image(appearance_from.c2w, data.c2w[k])))
        with like:
            out = render_in_chunks(model, model.make_rays(b.origins, b.directions, None), chunk)
        intr = data.intrinsics[k]
        img = out.rgb.reshape(intr.height, intr.width, 3).clamp(0, 1)
        gt = data.image(k)
        scores.psnr.append(psnr(img, gt))
        scores.ssim.append(ssim(img, gt))
        gain = exposure_gain(img, gt)
        scores.gains.append([round(float(g), 4) for g in gain])
        scores.psnr_exposure_fit.append(psnr((img * torch.as_tensor(gain, dtype=img.dtype, device=img.device)).clamp(0, 1), gt))
        if keep_depth:
            scores.depths.append(out.depth.reshape(intr.height, intr.width).float().cpu().numpy())
    return scores


def exposure_gain(pred, target) -> np.ndarray:
    """(3,) per-channel gain g minimising |g * pred - target|^2 over the image (closed form
    sum(p t) / sum(p p)); 1 where a channel of ``pred`` is black. Two (H, W, 3) images in [0, 1]."""
    p = pred.detach().double().cpu().numpy() if isinstance(pred, torch.Tensor) else np.asarray(pred, np.float64)
    t = target.detach().double().cpu().numpy() if isinstance(target, torch.Tensor) else np.asarray(target, np.float64)
    num, den = (p * t).sum(axis=(0, 1)), (p * p).sum(axis=(0, 1))
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), 1.0)


def depth_errors(pred_z: list[np.ndarray], gt_z: list[np.ndarray]) -> dict:
    """Relative z-depth error of rendered views against ground truth, over the pixels where the
    ground truth has a surface (z > 0): {"depth_abs_rel_median": median |z - z_gt| / z_gt,
    "depth_abs_rel_mean", "depth_within_5pct": fraction with |z - z_gt| <= 0.05 z_gt,
    "depth_pixels"}. Non-finite predictions count as wrong (relative error inf)."""
    rel = []
    for z, g in zip(pred_z, gt_z):
        if z.shape != g.shape:
            raise ValueError(f"depth shapes differ: rendered {z.shape}, ground truth {g.shape}")
        ok = np.isfinite(g) & (g > 0)
        err = np.abs(np.where(np.isfinite(z), z, np.inf)[ok] - g[ok]) / g[ok]
        rel.append(err)
    r = np.concatenate(rel) if rel else np.zeros(0)
    if len(r) == 0:
        return {"depth_abs_rel_median": None, "depth_abs_rel_mean": None, "depth_within_5pct": None,
                "depth_pixels": 0}
    finite = r[np.isfinite(r)]
    return {"depth_abs_rel_median": float(np.median(r)),
            "depth_abs_rel_mean": float(finite.mean()) if len(finite) else None,
            "depth_within_5pct": float(np.mean(r <= 0.05)), "depth_pixels": int(len(r))}


def image_shift(pred, target, max_shift: int | None = None) -> tuple[float, float, float]:
    """Best-matching translation of ``pred`` against ``target`` (two (H, W, 3) images in [0, 1]):
    -> (dx, dy, residual), pixels: ``pred`` looks like ``target`` moved by (dx, dy) (positive dx:
    the render sits to the right of the photo, positive dy: below it). The centre of ``pred``
    (a margin of ``max_shift`` px cut off; default 2 % of the longer side, at least 4) is matched
    against ``target`` by OpenCV's matchTemplate (sum of squared grey differences at every integer
    shift within the margin), then refined to sub-pixel by a parabola through the minimum and its
    neighbours on each axis; ``residual`` is the RMS grey difference at the best integer shift.
    (Phase correlation, cv2.phaseCorrelate, was tried first: on a blurred render it misses shifts
    of 2-3 px by several pixels, so it cannot tell a blurry aligned field from a shifted one.)
    A field fitted with the right cameras renders its training views at |shift| well under 1 px.
    """
    import cv2

    def grey(x) -> np.ndarray:
        a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        return np.ascontiguousarray(a[..., :3].astype(np.float32).mean(axis=2))

    p, t = grey(pred), grey(target)
    if p.shape != t.shape or p.ndim != 2:
        raise ValueError(f"expected two images of one shape, got {p.shape} and {t.shape}")
    h, w = p.shape
    r = int(max_shift) if max_shift is not None else max(4, round(0.02 * max(h, w)))
    if r < 1 or 2 * r + 8 > min(h, w):
        raise ValueError(f"max_shift {r} does not fit images of {w}x{h}")
    cost = cv2.matchTemplate(t, p[r:h - r, r:w - r], cv2.TM_SQDIFF)  # (2r+1, 2r+1): cost[y, x]
    iy, ix = np.unravel_index(int(np.argmin(cost)), cost.shape)

    def refine(c: np.ndarray, i: int) -> float:
        if i <= 0 or i >= len(c) - 1:
            return 0.0
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        return float(0.5 * (c[i - 1] - c[i + 1]) / den) if den > 0 else 0.0

    # template at offset (ix, iy) in target matched pred's (r, r): pred = target moved by r - offset
    dx = r - (ix + refine(cost[iy, :], ix))
    dy = r - (iy + refine(cost[:, ix], iy))
    residual = float(np.sqrt(max(float(cost[iy, ix]), 0.0) / ((h - 2 * r) * (w - 2 * r))))
    return float(dx), float(dy), residual


def training_view_alignment(model, data, views: int = 3, chunk: int | None = None) -> dict:
    """Render the first ``views`` images of ``data`` (usually the TRAINING set: a field that fits
    must reproduce its own photos) and measure PSNR and the best shift against the photo
    (``image_shift``): {"psnr": [...], "shift_px": [[dx, dy], ...], "max_shift_px": max |shift|,
    "residual": [...]}."""
    from cloudstudio.nerf.model import render_in_chunks

    device = next(model.parameters()).device
    out = {"psnr": [], "shift_px": [], "residual": []}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for k in range(min(views, len(data))):
                b = data.image_rays(k).to(device)
                r = render_in_chunks(model, model.make_rays(b.origins, b.directions, None), chunk)
                intr = data.intrinsics[k]
                img = r.rgb.reshape(intr.height, intr.width, 3).clamp(0, 1).cpu().numpy()
                gt = data.image(k)
                dx, dy, res = image_shift(img, gt)
                out["psnr"].append(round(psnr(img, gt), 3))
                out["shift_px"].append([round(dx, 3), round(dy, 3)])
                out["residual"].append(round(res, 4))
    finally:
        model.train(was_training)
    out["max_shift_px"] = round(max((math.hypot(*s) for s in out["shift_px"]), default=0.0), 3)
    return out
