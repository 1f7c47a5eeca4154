"""Rays and samples along them: the two small value types the sampler, field and renderer share.

Conventions: world/model coordinates of ``SceneData.normalization()``; ``directions`` are unit
vectors, so distances ``t`` along a ray are metric in model units. ``starts``/``ends`` are the
Euclidean bounds of each sample's interval; ``spacing_starts``/``spacing_ends`` are the same
bounds in the sampler's normalised spacing s in [0, 1] (what PDF resampling and the interlevel
and distortion losses work in, as nerfstudio does), and ``spacing_to_euclidean`` maps s -> t.
Shapes: n_rays rays, n_samples samples per ray.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch


@dataclass
class RayBundle:
    """origins, directions (n_rays, 3); nears, fars (n_rays,); camera_indices (n_rays,) int64 or None."""

    origins: torch.Tensor
    directions: torch.Tensor
    nears: torch.Tensor
    fars: torch.Tensor
    camera_indices: torch.Tensor | None = None

    def __post_init__(self) -> None:
        n = self.origins.shape[0]
        if self.origins.shape != (n, 3) or self.directions.shape != (n, 3):
            raise ValueError(f"origins/directions must be (n_rays, 3), got {tuple(self.origins.shape)}, "
                             f"{tuple(self.directions.shape)}")
        if self.nears.shape != (n,) or self.fars.shape != (n,):
            raise ValueError(f"nears/fars must be (n_rays,) = ({n},)")

    def __len__(self) -> int:
        return self.origins.shape[0]

    def __getitem__(self, idx) -> "RayBundle":
        cams = None if self.camera_indices is None else self.camera_indices[idx]
        return RayBundle(self.origins[idx], self.directions[idx], self.nears[idx], self.fars[idx], cams)


@dataclass
class RaySamples:
    """Samples of a RayBundle: starts/ends and spacing_starts/spacing_ends (n_rays, n_samples)."""

    rays: RayBundle
    starts: torch.Tensor
    ends: torch.Tensor
    spacing_starts: torch.Tensor
    spacing_ends: torch.Tensor
    spacing_to_euclidean: Callable[[torch.Tensor], torch.Tensor]

    @property
    def deltas(self) -> torch.Tensor:
        """Interval lengths (n_rays, n_samples)."""
        return self.ends - self.starts

    @property
    def midpoints(self) -> torch.Tensor:
        """Euclidean distance of each sample's centre (n_rays, n_samples)."""
        return 0.5 * (self.starts + self.ends)

    @property
    def spacing_bins(self) -> torch.Tensor:
        """Interval edges in spacing coordinates (n_rays, n_samples + 1)."""
        return torch.cat([self.spacing_starts, self.spacing_ends[..., -1:]], dim=-1)

    def positions(self) -> torch.Tensor:
        """Sample centres (n_rays, n_samples, 3)."""
        return self.rays.origins[:, None, :] + self.rays.directions[:, None, :] * self.midpoints[..., None]

    def directions(self) -> torch.Tensor:
        """Ray direction per sample (n_rays, n_samples, 3) (a broadcast view)."""
        return self.rays.directions[:, None, :].expand(*self.starts.shape, 3)
