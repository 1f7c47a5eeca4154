"""Which training pixels a step draws: uniformly (nerfstudio's), or guided by an error map.

Error-guided sampling (instant-ngp's "error map", here on the CPU): the map keeps, for every
block of ``block_px`` consecutive pixels of the concatenated training images (row-major, so a
block is a 1 x block_px strip of one row; at an image's last column it runs on into the next
row), a running mean of the squared RGB error of the rays drawn from it. A step draws
``fraction`` of its rays in proportion to the map (a block, then a pixel uniformly inside it)
and the rest uniformly, so every pixel keeps at least (1 - fraction) of its uniform rate and no
block's value goes stale for long. Losses are not reweighted: the point is to spend more steps
on what the field still gets wrong (a lamp's 3 cm pole, edges), as instant-ngp does.

Measured here (cpu-fast, fraction 0.5, blocks of 16 px; each pair ran at the same time, one
core each, load 3-4, one run per side, so +-0.3 dB is within seed-to-seed spread):

| scene, budget                          | uniform           | error             |
|----------------------------------------|-------------------|-------------------|
| bench-room, 5 min (bench nerf)         | 29.11 dB, 1955 it | 29.36 dB, 1939 it |
| room-shelf_wall-0, 2500 steps (eval)   | 31.78 dB          | 31.97 dB          |
| cup, 3 min (bench nerf)                | 20.59 dB, 788 it  | 19.39 dB, 730 it  |

On room-shelf_wall-0 at 2500 steps the lamp's 3 cm pole holds more of its rays' weight: the share
of its pixels in four training views whose ray puts > 0.5 of its weight within 5 cm of the
true depth rose from 0.33-0.42 to 0.40-0.58. On the cup (an object in front of a busy, distant
background) the map chases the background and loses 1.2 dB at 3 minutes. Nor does it help the
rooms' labels reliably: 5-minute cpu-fast fields trained alone on the machine, then `cloudstudio
bench panoptic --source nerf --minutes 5 --no-sweep`: room-shelf_wall-0 PQ 0.886 uniform (4854
steps, lamp IoU 0.51) vs 0.918 error (4516 steps, 0.67), but room-touching-0 0.908 uniform (4508
steps, lamp 0.79) vs 0.782 error (4672 steps, lamp 0.49, under the 0.5 a match needs). So it
stays a switch (``--pixels error``); every preset keeps nerfstudio's uniform draw.

Why by hand: nerfstudio has no error-guided pixel sampler, and instant-ngp's lives in CUDA
inside its trainer. ``reference_block_means`` is the plain loop the vectorised update is
tested against.

Thread affinity: the trainer's thread. The map is part of the trainer's checkpoint, so a resumed
run draws the same batches as an uninterrupted one.
"""

from __future__ import annotations

import math

import torch

# torch.multinomial takes at most 2**24 categories; a bigger capture gets bigger blocks
MAX_BLOCKS = 1 << 24


class ErrorMap:
    """Running squared error per pixel block over ``num_pixels`` pixels (see the module docstring).

    ``fraction`` in [0, 1]: the share of each batch drawn from the map; ``ema`` in (0, 1]: the
    weight of a batch's mean error in a block's new value. The map starts empty: until the first
    ``update`` every ray is drawn uniformly.
    """

    def __init__(self, num_pixels: int, block_px: int = 16, fraction: float = 0.5, ema: float = 0.5) -> None:
        if num_pixels < 1:
            raise ValueError(f"num_pixels must be >= 1, got {num_pixels}")
        if block_px < 1:
            raise ValueError(f"block_px must be >= 1, got {block_px}")
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {fraction}")
        if not 0.0 < ema <= 1.0:
            raise ValueError(f"ema must be in (0, 1], got {ema}")
        self.num_pixels = int(num_pixels)
        self.block_px = max(int(block_px), math.ceil(num_pixels / MAX_BLOCKS))
        self.num_blocks = math.ceil(num_pixels / self.block_px)
        self.fraction, self.ema = float(fraction), float(ema)
        self.error = torch.zeros(self.num_blocks, dtype=torch.float32)  # (num_blocks,) squared error
        self.started = False

    def draw(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """(n,) int64 global pixel indices: ``n - k`` uniform, then ``k = round(fraction * n)`` by error."""
        k = round(self.fraction * n) if self.started else 0
        uniform = torch.randint(0, self.num_pixels, (n - k,), generator=generator)
        if k == 0:
            return uniform
        weights = self.error + 1e-12  # a block whose error is 0 can still be drawn uniformly
        blocks = torch.multinomial(weights, k, replacement=True, generator=generator)
        inside = torch.randint(0, self.block_px, (k,), generator=generator)
        guided = (blocks * self.block_px + inside).clamp_(max=self.num_pixels - 1)
        return torch.cat([uniform, guided])

    def update(self, pixels: torch.Tensor, sq_error: torch.Tensor) -> None:
        """Fold in one batch: ``pixels`` (n,) int64 as ``draw`` gave them, ``sq_error`` (n,) float
        (mean over RGB of the squared error of each ray; any device). Non-finite errors are ignored."""
        pixels, sq_error = pixels.detach().cpu().long(), sq_error.detach().float().cpu()
        ok = torch.isfinite(sq_error)
        pixels, sq_error = pixels[ok], sq_error[ok]
        if pixels.numel() == 0:
            return
        blocks = pixels // self.block_px
        sums = torch.zeros(self.num_blocks, dtype=torch.float32).index_add_(0, blocks, sq_error)
        counts = torch.bincount(blocks, minlength=self.num_blocks)
        hit = counts > 0
        means = sums[hit] / counts[hit]
        if not self.started:  # every block starts at the first batch's mean: unseen is average
            self.error.fill_(float(means.mean()))
            self.started = True
        self.error[hit] = (1.0 - self.ema) * self.error[hit] + self.ema * means

    def state_dict(self) -> dict:
        return {"error": self.error.clone(), "started": self.started, "block_px": self.block_px}

    def load_state_dict(self, state: dict) -> None:
        error = state["error"]
        if int(state["block_px"]) != self.block_px or error.shape != self.error.shape:
            raise ValueError(f"error map of {error.shape[0]} blocks of {state['block_px']} px does not fit "
                             f"{self.num_blocks} blocks of {self.block_px} px")
        self.error = error.detach().float().cpu().clone()
        self.started = bool(state["started"])


def reference_block_means(pixels: list[int], sq_error: list[float], block_px: int) -> dict[int, float]:
    """{block: mean squared error} of one batch, by a plain loop (the reference for ``update``)."""
    acc: dict[int, list[float]] = {}
    for p, e in zip(pixels, sq_error):
        if math.isfinite(e):
            acc.setdefault(p // block_px, []).append(e)
    return {b: sum(v) / len(v) for b, v in acc.items()}
