"""Training rays from a SceneData: the images in memory, rays generated per batch in the model frame.

Frames: a SceneData is in CAPTURE coordinates; the field works in the MODEL frame of the 4x4
similarity ``to_model`` (x_model = s R x_capture + t; ``scene.metadata["normalization"]`` when the
project stored one, else ``scene.normalization()``), so the cameras lie within about [-1, 1]^3.
Ray directions are unit vectors, so a distance along a ray in model units is ``s`` times the
same distance in capture units (``RayDataset.scale``); ``to_capture`` is the inverse similarity
for exports.

Pixels: rays go through pixel centres (i + 0.5, j + 0.5), OpenCV camera axes (+z forward), as
``cloudstudio.io.cameras.pixel_rays``. Images with lens distortion are undistorted once at load
(``undistort_image``), after which their pinhole intrinsics are exact and a ray is one matrix
product, which is what makes drawing 4096 random rays per step cheap.

Storage: every image's pixels as one (n_pixels, 3) uint8 tensor (a quarter of float32's memory),
with per-image offsets; ``sample`` draws pixels uniformly over all training pixels (nerfstudio's
pixel sampler) from a torch.Generator, so a batch is reproducible from the generator's state.
Camera index k of a ray is the image's position in ``indices`` (what the appearance embedding and
the pose refinement of the model are indexed by).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from cloudstudio.io.cameras import Intrinsics, undistort_image
from cloudstudio.io.errors import InputError


@dataclass
class RayBatch:
    """origins, directions (n, 3) float32 model frame, unit directions; camera_indices (n,) int64;
    rgb (n, 3) float32 in [0, 1]."""

    origins: torch.Tensor
    directions: torch.Tensor
    camera_indices: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor | None = None  # (n,) sparse depth target in model units, 0 = none

    def to(self, device) -> RayBatch:
        return RayBatch(self.origins.to(device), self.directions.to(device), self.camera_indices.to(device),
                        self.rgb.to(device), None if self.depth is None else self.depth.to(device))


def load_project_scene(project: Path | str, holdout_every: int = 8):
    """The SceneData of a project (sfm/scene.json) or of a dataset folder holding transforms.json."""
    from cloudstudio.io.dataset import load_transforms_json
    from cloudstudio.io.scenefile import load_scene
    root = Path(project)
    if (root / "sfm" / "scene.json").is_file():
        return load_scene(root, holdout_every)
    if (root / "transforms.json").is_file():
        return load_transforms_json(root / "transforms.json")
    raise InputError(f"'{root}' has no cameras (neither sfm/scene.json nor transforms.json).",
                     "Run `cloudstudio ingest` or `cloudstudio import` to make a project first.")


def model_similarity(scene) -> np.ndarray:
    """(4, 4) capture -> model similarity: the project's stored one, else scene.normalization()."""
    stored = scene.metadata.get("normalization")
    return np.asarray(stored, np.float64).reshape(4, 4) if stored is not None else scene.normalization()


def camera_rays(intr: Intrinsics, c2w_model: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Pinhole rays of every pixel centre, row-major: (origins (H*W, 3), unit dirs (H*W, 3)) float32.

    ``intr`` must be distortion-free (the renderer draws ideal pinhole images)."""
    jj, ii = torch.meshgrid(torch.arange(intr.height, dtype=torch.float64),
                            torch.arange(intr.width, dtype=torch.float64), indexing="ij")
    return _pinhole_rays(ii.reshape(-1) + 0.5, jj.reshape(-1) + 0.5, torch.as_tensor(intr.K)[None],
                         torch.as_tensor(np.asarray(c2w_model, np.float64))[None])


def _pinhole_rays(u: torch.Tensor, v: torch.Tensor, K: torch.Tensor, c2w: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays at pixel positions (u, v) (n,) with per-ray or shared K (n|1, 3, 3), c2w (n|1, 4, 4)."""
    x = (u - K[:, 0, 2]) / K[:, 0, 0]
    y = (v - K[:, 1, 2]) / K[:, 1, 1]
    d_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)
    d = torch.einsum("nij,nj->ni", c2w[:, :3, :3], d_cam)
    d = d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)
    o = c2w[:, :3, 3].expand_as(d)
    return o.float().contiguous(), d.float().contiguous()


def sparse_depth_pixels(points: np.ndarray, intr: Intrinsics, c2w: np.ndarray, bin_px: int = 4,
                        tolerance: float = 1.1) -> tuple[np.ndarray, np.ndarray]:
    """(row-major pixel indices (k,), distances along the ray (k,)) of ``points`` (M, 3) seen by the
    pinhole camera (intr, c2w) in the points' frame; occlusion handled as ``attach_sparse_depth``."""
    cam = (points - c2w[:3, 3]) @ c2w[:3, :3]
    z = cam[:, 2]
    front = z > 1e-6
    cam, z = cam[front], z[front]
    u = intr.K[0, 0] * cam[:, 0] / z + intr.K[0, 2]
    v = intr.K[1, 1] * cam[:, 1] / z + intr.K[1, 2]
    ok = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    ui, vi, dist, zi = u[ok].astype(np.int64), v[ok].astype(np.int64), np.linalg.norm(cam[ok], axis=1), z[ok]
    if len(dist) == 0:
        return np.zeros(0, np.int64), np.zeros(0)
    bw, bh = intr.width // bin_px + 1, intr.height // bin_px + 1
    near = np.full((bh, bw), np.inf)  # nearest z-depth per bin (z, not distance: a fronto-parallel
    np.minimum.at(near, (vi // bin_px, ui // bin_px), zi)  # wall has one z across its bins)
    padded = np.pad(near, 1, constant_values=np.inf)
    near3 = np.min([padded[dy:dy + bh, dx:dx + bw] for dy in range(3) for dx in range(3)], axis=0)
    keep = zi <= tolerance * near3[vi // bin_px, ui // bin_px]
    pix, dist = vi[keep] * intr.width + ui[keep], dist[keep]
    order = np.lexsort((dist, pix))  # nearest first within each pixel
    pix, dist = pix[order], dist[order]
    first = np.ones(len(pix), bool)
    first[1:] = pix[1:] != pix[:-1]
    return pix[first], dist[first]


def _to_rgb8(im):
    """A PIL image as 8-bit RGB. 16-bit greyscale ("I;16*", "I") is scaled by 1/257 first: PIL's
    convert("RGB") clips such values at 255, so a 16-bit PNG would train as white. (PIL opens
    16-bit RGB PNGs already reduced to 8 bits.)"""
    from PIL import Image
    if im.mode.startswith("I;16") or im.mode == "I":
        a = np.asarray(im, dtype=np.float64) / 257.0
        im = Image.fromarray(np.clip(np.round(a), 0, 255).astype(np.uint8), "L")
    elif im.mode == "F":
        a = np.asarray(im, dtype=np.float64)
        a = a * 255.0 if a.size and np.nanmax(a) <= 1.0 else a
        im = Image.fromarray(np.clip(np.round(np.nan_to_num(a)), 0, 255).astype(np.uint8), "L")
    return im.convert("RGB")


def _read_rgb(path: Path, size: tuple[int, int] | None) -> np.ndarray:
    from PIL import Image
    try:
        with Image.open(path) as im:
            im = _to_rgb8(im)
            if size is not None and im.size != size:
                im = im.resize(size, Image.BILINEAR)
            return np.asarray(im, dtype=np.uint8)
    except (OSError, ValueError) as exc:
        raise InputError(f"Cannot read the image '{path}' ({exc}).", "Re-create or remove the image.") from exc


class RayDataset:
    """Posed images of one split, in the model frame (see module docstring).

    ``indices``: SceneData image indices in this set. ``image_scale``: images are resized by this
    factor at load (intrinsics scaled to match). Thread affinity: read-only after construction.
    """

    def __init__(self, scene, indices: list[int], to_model: np.ndarray, image_scale: float = 1.0) -> None:
        if not indices:
            raise InputError("The scene has no images in this split.", "Add images or change the train/test split.")
        self.indices = list(indices)
        self.image_scale = float(image_scale)
        self.to_model = np.asarray(to_model, np.float64)
        self.to_capture = np.linalg.inv(self.to_model)
        model_scene = scene.transformed(self.to_model)
        self.scale = float(np.cbrt(np.linalg.det(self.to_model[:3, :3])))
        self.c2w = model_scene.c2w[self.indices]  # (n, 4, 4) float64, model frame
        # what nerf/scenefit.py decides from: sparse points (model frame), pose quality
        self.points_model = None if model_scene.points is None else np.asarray(model_scene.points, np.float64)
        self.point_colors = scene.point_colors
        stats = scene.metadata.get("stats") or {}
        err = stats.get("reprojection_error_px") if isinstance(stats, dict) else None
        self.reprojection_error_px = None if err is None else float(err)
        src = scene.metadata.get("source")
        # a cloudstudio synthetic scene writes gt.json beside transforms.json: its poses are exact
        self.exact_poses = bool(src) and (Path(str(src)).parent / "gt.json").is_file()
        self.depth: torch.Tensor | None = None  # (n_pixels,) sparse depth targets, see attach_sparse_depth
        self.intrinsics: list[Intrinsics] = []
        pixels, offsets = [], [0]
        for i in self.indices:
            intr = scene.intrinsics[i]
            if image_scale != 1.0:
                intr = intr.scaled(image_scale)
            img = _read_rgb(scene.image_paths[i], (intr.width, intr.height))
            if intr.has_distortion:
                img, intr = undistort_image(img, intr)
            self.intrinsics.append(intr)
            pixels.append(torch.from_numpy(img.reshape(-1, 3).copy()))
            offsets.append(offsets[-1] + img.shape[0] * img.shape[1])
        self.pixels = torch.cat(pixels)  # (n_pixels, 3) uint8
        self.offsets = torch.tensor(offsets, dtype=torch.int64)  # (n + 1,)
        self.widths = torch.tensor([k.width for k in self.intrinsics], dtype=torch.int64)
        self._K = torch.as_tensor(np.stack([k.K for k in self.intrinsics]))  # (n, 3, 3) float64
        self._c2w = torch.as_tensor(self.c2w)

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def num_pixels(self) -> int:
        return int(self.offsets[-1])

    def rays_of_pixels(self, flat: torch.Tensor) -> RayBatch:
        """Rays of global pixel indices ``flat`` (n,) int64 into ``pixels``."""
        cam = torch.searchsorted(self.offsets, flat, right=True) - 1
        local = flat - self.offsets[cam]
        w = self.widths[cam]
        v, u = local // w, local % w
        o, d = _pinhole_rays(u.double() + 0.5, v.double() + 0.5, self._K[cam], self._c2w[cam])
        depth = None if self.depth is None else self.depth[flat]
        return RayBatch(o, d, cam, self.pixels[flat].float() / 255.0, depth)

    def attach_sparse_depth(self) -> int:
        """Sparse depth targets for depth-nerfacto: the sparse points projected into every image
        (the nearest point per pixel; a point whose z-depth is more than 10 % beyond the nearest one
        within 3x3 bins of 4x4 pixels counts as occluded and is dropped: on bench-room's 60k points
        that keeps 23 % of the pixels with a median error of 0.1 % and 0.4 % of them off by > 10 %;
        8x8 bins / 5 % kept 7 %, 1x1 / 5 % let 2.5 % through off by > 10 %); stored as ``depth`` (n_pixels,)
        float32 distances along the pixel's ray in model units, 0 where there is none. Returns the
        number of pixels with a target (0 without points)."""
        self.depth = torch.zeros(self.num_pixels, dtype=torch.float32)
        if self.points_model is None or len(self.points_model) == 0:
            return 0
        for k in range(len(self)):
            idx, dist = sparse_depth_pixels(self.points_model, self.intrinsics[k], self.c2w[k])
            self.depth[int(self.offsets[k]) + torch.from_numpy(idx)] = torch.from_numpy(dist.astype(np.float32))
        return int((self.depth > 0).sum())

    def sample(self, n: int, generator: torch.Generator | None = None) -> RayBatch:
        """``n`` rays drawn uniformly over all pixels (with replacement)."""
        return self.rays_of_pixels(torch.randint(0, self.num_pixels, (n,), generator=generator))

    def image(self, k: int) -> np.ndarray:
        """Image k of this set (H, W, 3) float32 in [0, 1] (after scaling and undistortion)."""
        intr = self.intrinsics[k]
        px = self.pixels[int(self.offsets[k]):int(self.offsets[k + 1])]
        return (px.float() / 255.0).reshape(intr.height, intr.width, 3).numpy()

    def image_rays(self, k: int) -> RayBatch:
        """Every pixel of image k, row-major."""
        return self.rays_of_pixels(torch.arange(int(self.offsets[k]), int(self.offsets[k + 1])))
