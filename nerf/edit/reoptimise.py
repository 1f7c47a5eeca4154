"""Masked re-optimisation: a short fine-tune of a trained field where an edit changed it.

Generic over what changed (a delete, a move, an update from a new capture): the input is a set
of CHANGED PIXELS of the training views with their new targets (``ChangedPixels``) and a set of
points whose density must go (``empty``, e.g. samples inside a deleted object's box). Every step
draws a batch of ``batch_rays`` rays, ``changed_fraction`` of them from the changed pixels and the
rest from the UNCHANGED pixels of the training images (the replay that anchors the rest of the
scene: their target is the capture itself, so what the edit did not touch keeps being fitted to
what was captured), and minimises

    mse(rgb, target) over both parts
  + depth_mult * DS-NeRF depth loss (nerf.losses.ds_nerf_depth_loss, every level) on changed rays
    with a depth target, + expected_depth_mult * |expected depth - target| / target there
  + anchor_depth_mult * |expected depth - the field's own before the edit| / it on replay rays
    (a frozen copy renders it: the geometry the edit did not touch stays where it was)
  + nerfacto's interlevel and distortion terms (the proposal samplers follow the new geometry)
  + empty_mult * mean log(1 + density) of the field and of the proposal networks at those of
    ``empty_batch`` drawn ``empty`` points whose density is above ``empty_threshold`` (air is
    left alone: its cells share hash entries with the rest of the room).

Only field and proposal parameters move; camera refinement stays as trained. The optimiser is a
fresh Adam at ``lr``, or (``optimizers``) the training's own with the checkpoint's moments and
schedule (``warm_optimizers``). The fresh one at 3e-3 drifts less: on `cloudstudio bench edit
--scene room-living-1 --size 160 120 --max-steps 300 --reopt-steps 60 --test-views 3` the drift
outside the edit was 1.54 dB with it and 3.80 dB with the warm one (whose lr is still ~1e-2 there);
fresh at 1e-3 1.80 dB; without the depth terms 3.7 dB (floaters). With 20 % changed rays: 1.21 dB;
+ the replay depth anchor at 0.1: 0.88 dB, 0.5: 0.47 dB, 1.0 (the default): 0.38 dB, 2.0: 0.41 dB;
at 1.0 psnr_inside 24.8 dB against 14.4 dB unedited, depth abs rel inside 1.1 %. One-off runs on a loaded machine, not kept as
results (a 300-step field at 160x120, not the issue's 5-minute 320x240 fields). The
run stops at ``max_steps``, after ``max_seconds`` or when ``cancel`` is set; the model is changed
in place (the caller keeps the state it started from: nerf.edit never writes over a checkpoint).

Units: the model frame of the RayDataset (depth targets in model units along unit rays).
Thread affinity: the caller's thread; ``progress`` runs on it; ``cancel`` may be set from any.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

# torch loads inside the functions: the CLI reads ReoptConfig's defaults while building `--help`


@dataclass
class ChangedPixels:
    """flat (P,) int64 global pixel indices into RayDataset.pixels; rgb (P, 3) float32 [0, 1]
    targets; depth (P,) float32 model-unit ray distances, 0 = no depth target."""

    flat: torch.Tensor
    rgb: torch.Tensor
    depth: torch.Tensor

    def __post_init__(self) -> None:
        import torch

        p = self.flat.shape[0]
        if self.flat.shape != (p,) or self.rgb.shape != (p, 3) or self.depth.shape != (p,):
            raise ValueError(f"changed pixels need flat (P,), rgb (P, 3), depth (P,); got "
                             f"{tuple(self.flat.shape)}, {tuple(self.rgb.shape)}, {tuple(self.depth.shape)}")
        if not (torch.isfinite(self.rgb).all() and torch.isfinite(self.depth).all()):
            raise ValueError("changed pixel targets must be finite")

    def __len__(self) -> int:
        return int(self.flat.shape[0])


@dataclass
class ReoptConfig:
    max_steps: int = 400
    max_seconds: float = 90.0
    batch_rays: int | None = None  # None: the model's train_num_rays_per_batch
    changed_fraction: float = 0.2
    lr: float = 3e-3  # only without the training's optimisers (see the module docstring)
    depth_mult: float = 1e-2  # depth-nerfacto's DS-NeRF weight (nerf/config.py DEPTH_NERFACTO_LOSS_MULT)
    depth_sigma: float | None = None  # None: the model's losses.depth_sigma
    expected_depth_mult: float = 0.1
    empty_mult: float = 0.1
    empty_batch: int = 4096
    empty_threshold: float = 1.0  # model-unit density below which a point counts as empty already
    anchor_depth_mult: float = 1.0  # replay rays: |expected depth - the field's before the edit| / it
    seed: int = 0


@dataclass
class ReoptProgress:
    step: int
    max_steps: int
    seconds: float
    loss: float
    eta_seconds: float


@dataclass
class ReoptResult:
    steps: int
    seconds: float
    reason: str  # "max_steps" | "time_budget" | "cancelled" | "nothing_changed"
    final_loss: float | None
    changed_pixels: int


def _unchanged_sampler(num_pixels: int, changed):
    """draw(n, generator) -> (n,) global pixel indices outside ``changed``."""
    import torch

    keep = torch.ones(num_pixels, dtype=torch.bool)
    keep[changed] = False
    pool = torch.nonzero(keep).squeeze(1)
    return lambda n, g: pool[torch.randint(0, len(pool), (n,), generator=g)]


def _step_loss(model, data, changed: ChangedPixels, empty: torch.Tensor | None, cfg: ReoptConfig,
               n_changed: int, n_replay: int, draw_replay, gen, sample_gen, device, frozen=None):
    import torch

    from cloudstudio.nerf.losses import ds_nerf_depth_loss

    pick = torch.randint(0, max(len(changed), 1), (n_changed,), generator=gen)
    flat = torch.cat([changed.flat[pick], draw_replay(n_replay, gen)])
    batch = data.rays_of_pixels(flat).to(device)
    target = torch.cat([changed.rgb[pick].to(device), batch.rgb[n_changed:]])
    depth = torch.cat([changed.depth[pick], torch.zeros(n_replay)]).to(device)
    rays = model.make_rays(batch.origins, batch.directions, batch.camera_indices)
    out = model(rays, generator=sample_gen)
    terms = model.losses(out, target)  # rgb mse + interlevel + distortion (+ camera regulariser)
    loss = terms.rgb + terms.interlevel + terms.distortion
    has = depth > 0
    if has.any():
        sigma = cfg.depth_sigma if cfg.depth_sigma is not None else model.cfg.losses.depth_sigma
        levels = [ds_nerf_depth_loss(w, depth, s.midpoints, s.deltas, sigma)
                  for w, s in zip(out.weights_list, out.samples_list)]
        loss = loss + cfg.depth_mult * torch.stack(levels).mean()
        rel = (out.expected_depth[has] - depth[has]).abs() / depth[has]
        loss = loss + cfg.expected_depth_mult * rel.mean()
    if frozen is not None and n_replay:
        from cloudstudio.nerf.model import render_in_chunks

        replay = rays[n_changed:]
        anchor = render_in_chunks(frozen, type(replay)(replay.origins, replay.directions, replay.nears,
                                                       replay.fars, None)).expected_depth
        ok = anchor > 0
        rel = (out.expected_depth[n_changed:][ok] - anchor[ok]).abs() / anchor[ok]
        loss = loss + cfg.anchor_depth_mult * rel.mean()
    if empty is not None and len(empty):
        pts = empty[torch.randint(0, len(empty), (cfg.empty_batch,), generator=gen)].to(device)
        dens = [model.field.density(pts)[0]] + [net(pts) for net in model.proposal_networks]
        # only where there is density to remove: the region's cells share hash entries with the
        # whole room, and Adam would turn even the tiny gradients of empty air into full steps there
        terms = [(torch.log1p(d) * (d.detach() > cfg.empty_threshold)).mean() for d in dens]
        loss = loss + cfg.empty_mult * torch.stack(terms).sum()
    return loss


def warm_optimizers(model, state: dict):
    """The training's optimisers of ``model`` (nerf.optim.build_optimizers over its param groups,
    the TrainConfig in ``state["config_json"]``) with ``state``'s moments and schedules loaded;
    None when the state file holds none (or they do not fit this model)."""
    if not isinstance(state.get("optimizers"), dict) or not isinstance(state.get("schedulers"), dict):
        return None
    from cloudstudio.nerf.optim import build_optimizers
    from cloudstudio.nerf.trainer import TrainConfig

    cfg = TrainConfig.from_json(state["config_json"])
    groups = {k: v for k, v in model.param_groups().items() if k in ("fields", "proposal_networks")}
    opts = build_optimizers(groups, cfg.model.optim)
    try:
        for name, (opt, sched) in opts.items():
            opt.load_state_dict(state["optimizers"][name])
            sched.load_state_dict(state["schedulers"][name])
    except (KeyError, ValueError, RuntimeError):
        return None
    return opts


def optimizer_state(optimizers) -> dict:
    """{"optimizers": {...}, "schedulers": {...}} of ``warm_optimizers``' result (to save with an
    edited field, so the next edit continues from it)."""
    return {"optimizers": {k: o.state_dict() for k, (o, _s) in optimizers.items()},
            "schedulers": {k: s.state_dict() for k, (_o, s) in optimizers.items()}}


def reoptimise(model, data, changed: ChangedPixels, empty: torch.Tensor | None = None,
               cfg: ReoptConfig = ReoptConfig(), progress: Callable[[ReoptProgress], None] | None = None,
               cancel: threading.Event | None = None, start_step: int = 0, optimizers=None) -> ReoptResult:
    """Fine-tune ``model`` (a NerfactoModel, changed in place) on ``data`` (the RayDataset it was
    trained on) towards ``changed`` while emptying ``empty`` (Q, 3) model-frame points; see the
    module docstring. ``start_step`` is the model's training step (the proposal schedule's
    position). Returns the run's ReoptResult; the model is left in eval mode."""
    import torch

    t0 = time.perf_counter()
    if len(changed) == 0 and (empty is None or len(empty) == 0):
        return ReoptResult(0, 0.0, "nothing_changed", None, 0)
    if not 0.0 < cfg.changed_fraction < 1.0:
        raise ValueError(f"changed_fraction must be in (0, 1), got {cfg.changed_fraction}")
    if empty is not None and not torch.isfinite(empty).all():
        raise ValueError("the points to empty must be finite")
    device = next(model.parameters()).device
    n = cfg.batch_rays or model.cfg.train_num_rays_per_batch
    n_changed = round(n * cfg.changed_fraction) if len(changed) else 0
    draw_replay = _unchanged_sampler(data.num_pixels, changed.flat)
    if optimizers is None:
        params = list(model.field.parameters()) + list(model.proposal_networks.parameters())
        steppers = [(torch.optim.Adam(params, lr=cfg.lr, eps=1e-15), None)]
    else:
        steppers = [optimizers[k] for k in ("fields", "proposal_networks") if k in optimizers]
    gen = torch.Generator().manual_seed(cfg.seed)
    sample_gen = torch.Generator(device=device).manual_seed(cfg.seed + 1)
    frozen = None
    if cfg.anchor_depth_mult > 0:  # the geometry before the edit anchors the replay rays
        import copy

        frozen = copy.deepcopy(model).eval()
        for p in frozen.parameters():
            p.requires_grad_(False)
    model.train()
    step, reason, last, recent = 0, "max_steps", None, []
    try:
        while step < cfg.max_steps:
            if cancel is not None and cancel.is_set():
                reason = "cancelled"
                break
            elapsed = time.perf_counter() - t0
            if elapsed >= cfg.max_seconds:
                reason = "time_budget"
                break
            ts = time.perf_counter()
            model.before_step(start_step + step)
            loss = _step_loss(model, data, changed, empty, cfg, n_changed, n - n_changed, draw_replay, gen,
                              sample_gen, device, frozen)
            for opt, _sched in steppers:
                opt.zero_grad(set_to_none=True)
            if bool(torch.isfinite(loss)):
                loss.backward()
                for opt, sched in steppers:
                    opt.step()
                    if sched is not None:
                        sched.step()
                last = float(loss.detach())
            model.after_step(start_step + step)
            step += 1
            recent = (recent + [time.perf_counter() - ts])[-20:]
            if progress is not None:
                per = sorted(recent)[len(recent) // 2]
                eta = min(per * (cfg.max_steps - step), max(cfg.max_seconds - (time.perf_counter() - t0), 0.0))
                progress(ReoptProgress(step, cfg.max_steps, time.perf_counter() - t0, last or float("nan"), eta))
    finally:
        model.eval()
    return ReoptResult(step, time.perf_counter() - t0, reason, last, len(changed))
