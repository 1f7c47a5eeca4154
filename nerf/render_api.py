"""Render a trained model from any camera: whole frames in chunks, or progressively (1/8 .. 1).

Inputs are in CAPTURE coordinates and the cloudstudio.io.cameras convention (c2w (4, 4) float64,
OpenCV axes, pixel-corner origin, ``Intrinsics``), what the CLI's --view/--pose and the editor
hold; the pose is taken into the model frame with the checkpoint's similarity ``to_model``.
Lens distortion is ignored: the renderer draws the ideal pinhole image of ``intr``.

Outputs (``RenderedView``): rgb (H, W, 3) float32 in [0, 1]; depth (H, W) float32, nerfacto's
median depth as a DISTANCE ALONG THE RAY in capture units (model depth / scale; not z-depth:
multiply by the ray's cos angle to the optical axis for that); accumulation (H, W) float32 in
[0, 1]. A chunked render equals a whole-image one (tested); chunk size only bounds memory.

Thread affinity: rendering runs on the caller's thread. A ``TrainedModel`` is a snapshot
(``from_trainer`` copies the weights), so a viewer thread can render while a trainer thread keeps
training its own model; never render the trainer's live model from another thread (eval mode
would leak into its training step). ``cancel`` (a threading.Event) is checked between chunks.
"""

from __future__ import annotations

import copy
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.data import camera_rays
from cloudstudio.nerf.model import NerfactoModel, render_in_chunks

PROGRESSIVE_FRACTIONS = (1 / 8, 1 / 4, 1 / 2, 1.0)


@dataclass
class RenderedView:
    rgb: np.ndarray
    depth: np.ndarray
    accumulation: np.ndarray


@dataclass
class TrainedModel:
    """A model in eval mode with the capture -> model similarity it was trained in."""

    model: NerfactoModel
    to_model: np.ndarray  # (4, 4)
    step: int = 0

    @property
    def scale(self) -> float:
        """Model units per capture unit."""
        return float(np.cbrt(np.linalg.det(self.to_model[:3, :3])))

    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @classmethod
    def load(cls, model_dir: Path | str, device: str = "auto", plan="auto") -> TrainedModel:
        """The latest checkpoint of model_dir (PROJECT/model). ``plan``: "auto" renders with this
        machine's ComputePlan (nerf/compute.py: bf16 heads and render chunk; the process's
        threads are left alone), None with the checkpoint config's own settings."""
        from cloudstudio.nerf.trainer import resolve_device
        dev = resolve_device(device)
        tm = cls.from_state(ckpt.load_checkpoint(model_dir, map_location=str(dev)), dev,
                            f"{model_dir}/{ckpt.CHECKPOINT_NAME}")
        return tm.with_plan(plan, device)

    @classmethod
    def load_file(cls, path: Path | str, device: str = "auto", plan="auto") -> TrainedModel:
        """A model state file (a checkpoint, or a training process's snapshot, nerf.train_process)."""
        from cloudstudio.nerf.trainer import resolve_device
        dev = resolve_device(device)
        return cls.from_state(ckpt.load_state_file(path, map_location=str(dev)), dev, str(path)).with_plan(plan, device)

    def with_plan(self, plan="auto", device: str = "auto") -> TrainedModel:
        """Apply ``plan`` ("auto": this machine's cached plan for this model's config on
        ``device``, float32 heads when none is cached yet: loading a model never stops to time
        the machine; None: nothing) to the model (not the process); -> self."""
        if plan is None:
            return self
        from cloudstudio.nerf.compute import apply_plan, plan_for
        if isinstance(plan, str):
            plan = plan_for(self.model.cfg, device, measure=False)
        apply_plan(plan, self.model, process=False)
        return self

    @classmethod
    def from_state(cls, state: dict, dev: torch.device, where: str) -> TrainedModel:
        """From a state dict holding config_json, num_images, to_model, step, model (and
        scene_fit); ``where`` names its file in error messages."""
        from cloudstudio.io.errors import ProjectError
        from cloudstudio.io.file_schemas import MODEL_FIX, check_checkpoint_state
        from cloudstudio.nerf.trainer import TrainConfig
        check_checkpoint_state(state, where, ckpt.FORMAT)  # also for states not read from a file
        cfg = TrainConfig.from_json(state["config_json"], where)
        from cloudstudio.nerf.scenefit import SceneFit, nerfacto_fit, resolved_config
        try:  # a checkpoint whose tensors do not fit the model its own config describes
            fit = SceneFit.from_dict(state["scene_fit"]) if state.get("scene_fit") is not None else nerfacto_fit(cfg.model)
            aabb = None if fit.aabb is None else torch.tensor(fit.aabb, dtype=torch.float32).reshape(2, 3)
            model = NerfactoModel(resolved_config(cfg.model, fit), num_images=int(state["num_images"]), aabb=aabb)
            model.load_state_dict(state["model"])
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError) as exc:
            raise ProjectError(f"The model checkpoint '{where}' does not fit the model it describes "
                               f"({str(exc)[:300]}).", MODEL_FIX) from None
        to_model = np.asarray(state["to_model"], np.float64)
        if abs(np.linalg.det(to_model[:3, :3])) < 1e-12:
            raise ProjectError(f"The model checkpoint '{where}' is damaged: its capture -> model "
                               "transform is singular.", MODEL_FIX)
        return cls(model.to(dev).eval(), to_model, int(state["step"]))

    @classmethod
    def from_trainer(cls, trainer) -> TrainedModel:
        """A snapshot of a trainer's current model (safe to render on another thread)."""
        model = copy.deepcopy(trainer.model).eval()
        return cls(model, trainer.train_data.to_model.copy(), trainer.step_count)

    def pose_to_model(self, c2w: np.ndarray) -> np.ndarray:
        """Capture-frame c2w (4, 4) -> model-frame c2w (rotation kept rigid, centre moved)."""
        c2w = np.asarray(c2w, np.float64)
        if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
            raise ValueError(f"c2w must be a finite (4, 4) matrix, got shape {c2w.shape}")
        T = self.to_model
        out = np.eye(4)
        out[:3, :3] = (T[:3, :3] / self.scale) @ c2w[:3, :3]
        out[:3, 3] = T[:3, :3] @ c2w[:3, 3] + T[:3, 3]
        return out


def render_view(tm: TrainedModel, intr: Intrinsics, c2w: np.ndarray, chunk: int | None = None,
                cancel: threading.Event | None = None, quality: str = "full") -> RenderedView | None:
    """Render the camera (intr, capture-frame c2w); None when ``cancel`` was set meanwhile.
    ``quality`` "preview" takes fewer samples per ray (``NerfactoModel.sample_counts``; a cheaper,
    slightly softer image for a moving viewport), "full" the trained configuration."""
    intr = intr.without_distortion()
    o, d = camera_rays(intr, tm.pose_to_model(c2w))
    dev = tm.device
    rays = tm.model.make_rays(o.to(dev), d.to(dev))
    chunk = chunk or tm.model.cfg.eval_num_rays_per_chunk
    rgb, depth, acc = [], [], []
    for i in range(0, len(rays), chunk):
        if cancel is not None and cancel.is_set():
            return None
        out = render_in_chunks(tm.model, rays[i:i + chunk], chunk, quality)
        rgb.append(out.rgb)
        depth.append(out.depth)
        acc.append(out.accumulation)
    h, w = intr.height, intr.width
    return RenderedView(torch.cat(rgb).clamp(0, 1).reshape(h, w, 3).float().cpu().numpy(),
                        (torch.cat(depth) / tm.scale).reshape(h, w).float().cpu().numpy(),
                        torch.cat(acc).reshape(h, w).float().cpu().numpy())


def progressive_sizes(intr: Intrinsics, fractions=PROGRESSIVE_FRACTIONS) -> list[tuple[int, int]]:
    """(width, height) of each progressive pass (at least 1x1)."""
    return [(max(1, round(intr.width * f)), max(1, round(intr.height * f))) for f in fractions]


def progressive_render(tm: TrainedModel, intr: Intrinsics, c2w: np.ndarray, fractions=PROGRESSIVE_FRACTIONS,
                       chunk: int | None = None, cancel: threading.Event | None = None
                       ) -> Iterator[tuple[float, RenderedView]]:
    """Yield (fraction, view) coarse to fine; stops early (no more yields) once ``cancel`` is set,
    so a viewer whose camera moved can start over at 1/8."""
    for f, (w, h) in zip(fractions, progressive_sizes(intr, fractions)):
        small = intr.scaled(w / intr.width, h / intr.height)
        view = render_view(tm, small, c2w, chunk, cancel)
        if view is None:
            return
        yield f, view
