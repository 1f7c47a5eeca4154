"""The nerfacto trainer: a headless job with a JSON config, step / pause / cancel / checkpoint / resume.

``TrainConfig`` (JSON-serialisable; it embeds the model's NerfactoConfig, whose
``max_num_iterations``, ``steps_per_eval_batch``, ``steps_per_save`` and ray batch size are the
schedule, so no default is written twice) fully describes a run; with the same config, data and
seed a run is reproducible, and one resumed from a checkpoint continues bit for bit as if it had
never stopped (parameters, optimiser and scheduler states, sampler counters and both RNG states
are saved; tested).

Robustness: a non-finite loss skips the step (no update, step count unchanged);
``max_nonfinite_in_a_row`` of them in a row roll the model back to the last good checkpoint
(PROJECT/model/checkpoint.pt, or an in-memory snapshot without a model folder) and re-seed the
batch RNG so the same batch is not drawn again; more than ``max_rollbacks`` raise TrainingDiverged.
Early stop: every ``steps_per_eval_batch`` steps the PSNR of a fixed set of held-out rays is
measured; the run stops when it has not improved by ``plateau_min_delta_db`` for
``plateau_patience`` evaluations. ``minutes`` bounds the total training time of the model (it
accumulates across resumes, like the step count).

Scene fit: the model is built from ``resolved_config(cfg.model, fit)`` where ``fit =
fit_scene(cfg.model, train_data)`` (nerf/scenefit.py: bounds, finest resolution, appearance
embedding, pose refinement, each "auto" decided from the data); ``cfg`` itself is saved unchanged,
the fit goes into every checkpoint ("scene_fit") and its summary, and a resume refuses a fit that
would build a different model. ``method="depth-nerfacto"`` attaches sparse SfM depth targets to the
training rays (``RayDataset.attach_sparse_depth``) for the model's depth loss.

Pixels: ``model.pixel_sampling.mode`` "uniform" (nerfstudio's, every preset's default) draws each
batch uniformly over the training pixels; "error" draws part of it from a running per-block error
map (nerf/pixel_sampler.py, saved in the checkpoint), which spends steps on thin parts the field
misses. Measured in nerf/pixel_sampler.py's docstring.

Callbacks: ``add_callback(CallbackPoint.BEFORE_STEP, fn)`` etc., ``fn(trainer, step)``; the model's
proposal annealing, update schedule and occupancy-grid updates are registered this way.
``mixed_precision`` is not applied: everything runs in float32 except the MLP heads named in
``model.field.mlp_bf16`` (CPU bf16 autocast, off by default; DESIGN section 4 asks for bf16, not
fp16, where mixed precision is used; its measured effect is in nerf/config.py's _cpu_fast).
Compute plan: ``Trainer(..., plan=ComputePlan)`` (nerf/compute.py; the stage entry point
``build_trainer`` passes the machine's calibrated one) sets how the model is computed here
(bf16 heads, threads, render chunk, kernels) without touching the saved config; no plan keeps
the config's own ``field.mlp_bf16`` and chunk.
Timing: ``run`` first calls ``warm_up`` (one untimed forward/backward that loads the C++ kernel),
so ``train_seconds`` and ``step_seconds`` hold training steps only.

Threads: ``run``/``step`` run on one worker thread (any); ``TrainControl.pause/resume/cancel`` may
be called from any thread; callbacks and ``on_progress`` run on the worker thread.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from cloudstudio.nerf import checkpoint as ckpt
from cloudstudio.nerf.config import DEPTH_NERFACTO_LOSS_MULT, METHODS, NerfactoConfig, config_from_dict, preset
from cloudstudio.nerf.data import RayBatch, RayDataset
from cloudstudio.nerf.evaluate import psnr_from_mse
from cloudstudio.nerf.model import NerfactoModel, render_in_chunks
from cloudstudio.nerf.optim import build_optimizers
from cloudstudio.nerf.pixel_sampler import ErrorMap
from cloudstudio.nerf.scenefit import SceneFit, fit_scene, resolved_config


@dataclass
class TrainConfig:
    preset: str = "nerfacto"
    method: Literal["nerfacto", "depth-nerfacto"] = "nerfacto"
    model: NerfactoConfig = field(default_factory=NerfactoConfig)
    seed: int = 0
    max_steps: int | None = None  # None: model.max_num_iterations
    minutes: float | None = None  # total training-time budget; None: no limit
    device: Literal["auto", "cpu", "cuda"] = "auto"
    image_scale: float = 1.0  # images resized by this factor at load
    eval_rays: int = 4096  # fixed held-out rays measured every model.steps_per_eval_batch steps
    early_stop: bool = True
    plateau_patience: int = 5  # evaluations without improvement before stopping
    plateau_min_delta_db: float = 0.05
    save_every_minutes: float = 5.0  # also save this often (model.steps_per_save can be far apart on a CPU)
    max_nonfinite_in_a_row: int = 3
    max_rollbacks: int = 5

    @classmethod
    def for_preset(cls, name: str, method: str = "nerfacto", **overrides) -> TrainConfig:
        """The preset's model; method "depth-nerfacto" adds depth-nerfacto's depth loss."""
        if method not in METHODS:
            from cloudstudio.io.errors import InputError
            raise InputError(f"unknown method {method!r}", f"use one of {', '.join(METHODS)}")
        model = preset(name)
        if method == "depth-nerfacto":
            model.losses.depth_loss_mult = DEPTH_NERFACTO_LOSS_MULT
        return cls(preset=name, method=method, model=model, **overrides)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "train config") -> TrainConfig:
        """Parse and check a saved config (config.json, a checkpoint's config_json); anything
        wrong with it is an InputError naming ``source``."""
        from cloudstudio.io.errors import InputError
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as exc:
            raise InputError(f"{source}: the training config is not valid JSON ({str(exc)[:200]}).",
                             CONFIG_FIX) from None
        try:
            return config_from_dict(cls, data, source)
        except (TypeError, ValueError, KeyError, AttributeError) as exc:  # a value no key check sees
            raise InputError(f"{source}: the training config holds a value it cannot use ({exc}).",
                             CONFIG_FIX) from None

    @property
    def total_steps(self) -> int:
        return self.model.max_num_iterations if self.max_steps is None else self.max_steps


CONFIG_FIX = "Train again from the start with `cloudstudio train PROJECT --fresh`."


class CallbackPoint(Enum):
    BEFORE_STEP = "before_step"
    AFTER_STEP = "after_step"
    AFTER_EVAL = "after_eval"
    AFTER_SAVE = "after_save"


class StopReason(Enum):
    MAX_STEPS = "max_steps"
    TIME_BUDGET = "time_budget"
    PLATEAU = "plateau"
    CANCELLED = "cancelled"


class TrainingDiverged(RuntimeError):
    """The loss stayed non-finite after every allowed rollback."""


class TrainControl:
    """Pause / resume / cancel for a running trainer (Events, so no polling; any thread)."""

    def __init__(self) -> None:
        self._cancel = threading.Event()
        self._running = threading.Event()
        self._running.set()

    def cancel(self) -> None:
        self._cancel.set()
        self._running.set()  # wake a paused worker so it can stop

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def wait_while_paused(self, timeout: float | None = None) -> bool:
        return self._running.wait(timeout)


@dataclass
class StepResult:
    step: int  # steps completed after this call
    loss: float
    psnr: float  # of this training batch (rgb term only)
    skipped: bool = False


@dataclass
class Progress:
    step: int
    total_steps: int
    loss: float
    psnr: float
    eval_psnr: float | None
    seconds: float
    eta_seconds: float
    rays_per_second: float


@dataclass
class TrainSummary:
    reason: StopReason
    steps: int
    seconds: float
    eval_psnr: float | None
    history: list[list[float]]  # [step, seconds, eval psnr]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        from cloudstudio.io.errors import InputError
        raise InputError("--device cuda was asked for, but this machine has no usable CUDA GPU.",
                         "Use --device auto or cpu.")
    return torch.device(name)


class Trainer:
    """Trains one NerfactoModel on ``train_data``; ``eval_data`` (held-out views) drives early stop."""

    def __init__(self, cfg: TrainConfig, train_data: RayDataset, eval_data: RayDataset | None = None,
                 model_dir: Path | str | None = None, control: TrainControl | None = None,
                 plan=None) -> None:
        self.cfg = cfg
        self.train_data, self.eval_data = train_data, eval_data
        self.model_dir = None if model_dir is None else Path(model_dir)
        self.control = control or TrainControl()
        self.device = resolve_device(cfg.device)
        torch.manual_seed(cfg.seed)  # parameter initialisation
        # cfg stays as the user gave it (what config.json keeps); the model is built from the
        # scene-fitted copy, and the fit itself is saved in every checkpoint (nerf/scenefit.py)
        self.fit = fit_scene(cfg.model, train_data)
        self.model_cfg = resolved_config(cfg.model, self.fit)
        if cfg.method == "depth-nerfacto":
            train_data.attach_sparse_depth()
        aabb = None if self.fit.aabb is None else torch.tensor(self.fit.aabb, dtype=torch.float32).reshape(2, 3)
        self.model = NerfactoModel(self.model_cfg, num_images=len(train_data), aabb=aabb).to(self.device)
        self.model.train()
        # how to compute (nerf/compute.py): None keeps what the config says, for this process too
        from cloudstudio.nerf.compute import apply_plan, fixed_plan
        self.plan = fixed_plan(self.model_cfg) if plan is None else plan
        if plan is not None:
            apply_plan(plan, self.model)
        self.optimizers = build_optimizers(self.model.param_groups(), cfg.model.optim)
        self.batch_rng = torch.Generator().manual_seed(cfg.seed)  # pixel choice (CPU: images live there)
        ps = cfg.model.pixel_sampling
        self.error_map = (ErrorMap(train_data.num_pixels, ps.block_px, ps.fraction, ps.ema)
                          if ps.mode == "error" else None)
        self.sample_rng = torch.Generator(device=self.device).manual_seed(cfg.seed + 1)  # jitter
        self.step_count, self.train_seconds = 0, 0.0
        self.best_psnr, self.evals_since_best, self.last_eval_psnr = -math.inf, 0, None
        self.nonfinite_in_a_row, self.rollbacks = 0, 0
        self.history: list[list[float]] = []
        self._callbacks: dict[CallbackPoint, list[Callable[[Trainer, int], None]]] = {p: [] for p in CallbackPoint}
        self.add_callback(CallbackPoint.BEFORE_STEP, lambda t, step: t.model.before_step(step))
        self.add_callback(CallbackPoint.AFTER_STEP, lambda t, step: t.model.after_step(step))
        self._eval_batch = self._fixed_eval_rays()
        self._recent = deque(maxlen=20)  # seconds of recent steps, for the ETA
        # wall and CPU (all threads of this process) seconds of every completed step of this session:
        # on a shared machine CPU seconds are the steadier measure
        self.step_seconds: list[float] = []
        self.step_cpu_seconds: list[float] = []
        # state_dict() holds the live tensors: the snapshot must be a copy
        self._snapshot = copy.deepcopy(self.state_dict()) if self.model_dir is None else None
        self._last_save_time = time.monotonic()
        self._warmed = False

    # ------------------------------------------------------------------ callbacks, state
    def add_callback(self, point: CallbackPoint, fn: Callable[[Trainer, int], None]) -> None:
        self._callbacks[point].append(fn)

    def _fire(self, point: CallbackPoint, step: int) -> None:
        for fn in self._callbacks[point]:
            fn(self, step)

    def _fixed_eval_rays(self) -> RayBatch:
        data = self.eval_data if self.eval_data is not None else self.train_data
        return data.sample(self.cfg.eval_rays, torch.Generator().manual_seed(self.cfg.seed + 12345))

    def state_dict(self) -> dict:
        """Everything a resume needs; only tensors, numbers, strings, lists and dicts."""
        return {
            "config_json": self.cfg.to_json(), "step": self.step_count, "train_seconds": self.train_seconds,
            "num_images": len(self.train_data), "to_model": self.train_data.to_model.tolist(),
            "scene_fit": self.fit.to_dict(), "model": self.model.state_dict(),
            "optimizers": {k: o.state_dict() for k, (o, _s) in self.optimizers.items()},
            "schedulers": {k: s.state_dict() for k, (_o, s) in self.optimizers.items()},
            "rng": {"batch": self.batch_rng.get_state(), "sample": self.sample_rng.get_state()},
            "error_map": None if self.error_map is None else self.error_map.state_dict(),
            "trainer": {"best_psnr": self.best_psnr if math.isfinite(self.best_psnr) else None,
                        "evals_since_best": self.evals_since_best, "last_eval_psnr": self.last_eval_psnr,
                        "rollbacks": self.rollbacks, "history": [list(h) for h in self.history]},
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        for k, (opt, sched) in self.optimizers.items():
            opt.load_state_dict(state["optimizers"][k])
            sched.load_state_dict(state["schedulers"][k])
        self.batch_rng.set_state(state["rng"]["batch"].cpu())
        self.sample_rng.set_state(state["rng"]["sample"].cpu())
        if self.error_map is not None and state.get("error_map") is not None:
            self.error_map.load_state_dict(state["error_map"])
        self.step_count, self.train_seconds = int(state["step"]), float(state["train_seconds"])
        tr = state["trainer"]
        self.best_psnr = -math.inf if tr["best_psnr"] is None else float(tr["best_psnr"])
        self.evals_since_best, self.last_eval_psnr = int(tr["evals_since_best"]), tr["last_eval_psnr"]
        self.rollbacks, self.history = int(tr["rollbacks"]), [list(h) for h in tr["history"]]

    def save(self) -> None:
        """Checkpoint now (to model_dir, else to the in-memory rollback snapshot)."""
        state = self.state_dict()
        if self.model_dir is None:
            self._snapshot = copy.deepcopy(state)
        else:
            ckpt.write_config(self.model_dir, self.cfg.to_json())
            ckpt.save_checkpoint(self.model_dir, state, {
                "step": self.step_count, "train_seconds": round(self.train_seconds, 3),
                "eval_psnr": self.last_eval_psnr, "preset": self.cfg.preset, "method": self.cfg.method,
                "scene_fit": self.fit.to_dict(),
                "to_model": self.train_data.to_model.tolist()})
        self._last_save_time = time.monotonic()
        self._fire(CallbackPoint.AFTER_SAVE, self.step_count)

    def resume(self) -> bool:
        """Load model_dir's checkpoint if there is one; True when resumed."""
        if self.model_dir is None or not ckpt.has_checkpoint(self.model_dir):
            return False
        state = ckpt.load_checkpoint(self.model_dir, map_location=str(self.device))
        same_frame = np.allclose(np.asarray(state["to_model"]), self.train_data.to_model, atol=1e-9)
        if int(state["num_images"]) != len(self.train_data) or not same_frame:
            from cloudstudio.io.errors import ProjectError
            raise ProjectError(f"The model in '{self.model_dir}' was trained on other cameras "
                               f"({state['num_images']} training views) than the project has now "
                               f"({len(self.train_data)}).", "Train again from the start with --fresh.")
        if "scene_fit" in state and not SceneFit.from_dict(state["scene_fit"]).same_model(self.fit):
            from cloudstudio.io.errors import ProjectError
            raise ProjectError(f"The model in '{self.model_dir}' was fitted to the scene differently "
                               f"({state['scene_fit']}) than it is now ({self.fit.to_dict()}).",
                               "Train again from the start with --fresh.")
        try:
            self.load_state_dict(state)
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError) as exc:
            from cloudstudio.io.errors import ProjectError
            raise ProjectError(f"The model checkpoint '{self.model_dir / ckpt.CHECKPOINT_NAME}' does not "
                               f"fit the model it describes ({str(exc)[:300]}).", CONFIG_FIX) from None
        return True

    def _rollback(self) -> None:
        self.rollbacks += 1
        if self.rollbacks > self.cfg.max_rollbacks:
            raise TrainingDiverged(f"the loss was not finite after {self.cfg.max_rollbacks} rollbacks "
                                   f"(step {self.step_count})")
        rollbacks = self.rollbacks
        if self.model_dir is not None and ckpt.has_checkpoint(self.model_dir):
            self.load_state_dict(ckpt.load_checkpoint(self.model_dir, map_location=str(self.device)))
        elif self._snapshot is not None:
            self.load_state_dict(copy.deepcopy(self._snapshot))
        else:
            raise TrainingDiverged("the loss is not finite and there is no checkpoint to roll back to")
        self.rollbacks = rollbacks
        self.batch_rng.manual_seed(self.cfg.seed + 7919 * rollbacks)  # do not redraw the same batches
        self.nonfinite_in_a_row = 0

    # ------------------------------------------------------------------ one step
    def _zero_grad(self) -> None:
        for opt, _s in self.optimizers.values():
            opt.zero_grad(set_to_none=True)

    def step(self) -> StepResult:
        """One optimisation step (or a skipped one when the loss is not finite)."""
        t0, c0 = time.perf_counter(), time.process_time()
        step = self.step_count
        self._fire(CallbackPoint.BEFORE_STEP, step)
        n = self.cfg.model.train_num_rays_per_batch
        if self.error_map is None:
            pixels, batch = None, self.train_data.sample(n, self.batch_rng).to(self.device)
        else:
            pixels = self.error_map.draw(n, self.batch_rng)
            batch = self.train_data.rays_of_pixels(pixels).to(self.device)
        rays = self.model.make_rays(batch.origins, batch.directions, batch.camera_indices)
        out = self.model(rays, generator=self.sample_rng)
        terms = self.model.losses(out, batch.rgb, batch.depth)
        loss = terms.total
        self._zero_grad()
        if not bool(torch.isfinite(loss)):
            self.nonfinite_in_a_row += 1
            if self.nonfinite_in_a_row >= self.cfg.max_nonfinite_in_a_row:
                self._rollback()
            self.train_seconds += time.perf_counter() - t0  # the budget counts wasted steps too
            return StepResult(self.step_count, float("nan"), float("nan"), skipped=True)
        self.nonfinite_in_a_row = 0
        if pixels is not None:
            self.error_map.update(pixels, ((out.rgb.detach() - batch.rgb) ** 2).mean(-1))
        loss.backward()
        for opt, sched in self.optimizers.values():
            opt.step()
            sched.step()
        self.step_count += 1
        self._fire(CallbackPoint.AFTER_STEP, step)
        dt = time.perf_counter() - t0
        self.train_seconds += dt
        self._recent.append(dt)
        self.step_seconds.append(dt)
        self.step_cpu_seconds.append(time.process_time() - c0)
        return StepResult(self.step_count, float(loss.detach()), psnr_from_mse(float(terms.rgb.detach())))

    def evaluate(self) -> float:
        """PSNR (dB) of the fixed held-out rays (eval mode: average appearance, no pose refinement)."""
        b = self._eval_batch.to(self.device)
        rays = self.model.make_rays(b.origins, b.directions, None)
        out = render_in_chunks(self.model, rays, self.model.cfg.eval_num_rays_per_chunk)
        return psnr_from_mse(float(torch.mean((out.rgb - b.rgb) ** 2)))

    def warm_up(self) -> float:
        """One untimed forward + backward of a full batch drawn from its own generator: loads (or
        JIT-builds) the C++ hash grid and makes the first allocations outside ``train_seconds``.
        Parameters, optimiser, RNG and schedule states are left exactly as they were (a resumed
        run stays bit-exact); ``run`` calls it once. Returns its seconds."""
        t0 = time.perf_counter()
        extra = self.model.get_extra_state()
        gen = torch.Generator().manual_seed(self.cfg.seed + 424242)
        batch = self.train_data.sample(self.cfg.model.train_num_rays_per_batch, gen).to(self.device)
        rays = self.model.make_rays(batch.origins, batch.directions, batch.camera_indices)
        out = self.model(rays, generator=torch.Generator(device=self.device).manual_seed(self.cfg.seed + 424243))
        terms = self.model.losses(out, batch.rgb, batch.depth)
        if bool(torch.isfinite(terms.total)):
            terms.total.backward()
        self._zero_grad()
        self.model.set_extra_state(extra)
        self._warmed = True
        return time.perf_counter() - t0

    # ------------------------------------------------------------------ the loop
    def _eval_and_check_plateau(self) -> bool:
        value = self.evaluate()
        self.last_eval_psnr = value
        self.history.append([self.step_count, round(self.train_seconds, 3), value])
        if value > self.best_psnr + self.cfg.plateau_min_delta_db:
            self.best_psnr, self.evals_since_best = value, 0
        else:
            self.evals_since_best += 1
        self._fire(CallbackPoint.AFTER_EVAL, self.step_count)
        return self.cfg.early_stop and self.evals_since_best >= self.cfg.plateau_patience

    def progress(self, last: StepResult) -> Progress:
        per_step = float(np.median(self._recent)) if self._recent else 0.0
        eta = per_step * max(self.cfg.total_steps - self.step_count, 0)
        if self.cfg.minutes is not None:
            eta = min(eta, max(self.cfg.minutes * 60 - self.train_seconds, 0.0))
        rays = self.cfg.model.train_num_rays_per_batch / per_step if per_step > 0 else 0.0
        return Progress(self.step_count, self.cfg.total_steps, last.loss, last.psnr, self.last_eval_psnr,
                        self.train_seconds, eta, rays)

    def _stop_reason(self) -> StopReason | None:
        if self.control.cancelled:
            return StopReason.CANCELLED
        if self.step_count >= self.cfg.total_steps:
            return StopReason.MAX_STEPS
        if self.cfg.minutes is not None and self.train_seconds >= self.cfg.minutes * 60:
            return StopReason.TIME_BUDGET
        return None

    def _after_good_step(self) -> StopReason | None:
        """Periodic evaluation (plateau check) and checkpoints."""
        m, reason = self.cfg.model, None
        if m.steps_per_eval_batch > 0 and self.step_count % m.steps_per_eval_batch == 0 \
                and self._eval_and_check_plateau():
            reason = StopReason.PLATEAU
        due = time.monotonic() - self._last_save_time > self.cfg.save_every_minutes * 60
        if (m.steps_per_save > 0 and self.step_count % m.steps_per_save == 0) or due:
            self.save()
        return reason

    def run(self, on_progress: Callable[[Progress], None] | None = None) -> TrainSummary:
        """Train until max steps, the time budget, a plateau or cancel; evaluate (when evaluation
        is on and it was not a cancel) and checkpoint at the end."""
        if self.model_dir is not None and not ckpt.has_checkpoint(self.model_dir):
            self.save()  # there is always a last good checkpoint to roll back to
        reason = self._stop_reason()
        if reason is None and not self._warmed:
            self.warm_up()
        while reason is None:
            self.control.wait_while_paused()
            if self.control.cancelled:
                reason = StopReason.CANCELLED
                break
            result = self.step()
            if not result.skipped:
                reason = self._after_good_step()
            if on_progress is not None:
                on_progress(self.progress(result))
            reason = reason or self._stop_reason()
        # a cancel means "stop now": the closing evaluation waits for the next run (Ctrl-C must
        # end `train` within 3 s, issue 21), the checkpoint does not
        if reason is not StopReason.CANCELLED and self.cfg.model.steps_per_eval_batch > 0 and (
                not self.history or self.history[-1][0] != self.step_count):
            self._eval_and_check_plateau()
        self.save()
        return TrainSummary(reason, self.step_count, self.train_seconds, self.last_eval_psnr,
                            [list(h) for h in self.history])
