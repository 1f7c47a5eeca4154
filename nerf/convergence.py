"""Tell the user early when training is not converging, and why (issue 24).

A real room that does not fit (cameras a field cannot line up with, images too large for the
steps a CPU affords) used to spend its whole budget at a flat held-out PSNR. ``ConvergenceWatch``
looks at held-out PSNR as training goes and says once, as soon as it can tell, that the field has
stopped improving while it still fits its own training views badly; ``diagnose`` then names the
likely cause from measurements, not guesses:

* a training view rendered at its own camera is SHIFTED against its photo (nerf.evaluate
  ``image_shift`` > ``SHIFT_PX``): the cameras are off (pose refinement moving them, wrong
  intrinsics, a bad SfM);
* it is aligned but blurry and each training pixel has been drawn fewer than ``COVERAGE`` times:
  the images are large for the steps this machine affords (a smaller ``--image-scale`` or a
  longer budget);
* otherwise: the capture itself (moving people, exposure changes, motion blur, reflections).

``observe`` is pure (numbers in, verdict out; unit-tested); ``check`` evaluates the trainer's
fixed held-out rays every ``every`` steps (outside ``train_seconds``, as the trainer's own
evaluations) and calls ``diagnose`` once. Thread affinity: the training thread (it renders with
the trainer's model between steps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

SHIFT_PX = 1.0     # a training view off by more than this many pixels: the cameras are wrong
COVERAGE = 1.0     # training pixels drawn fewer times than this on average: undertrained for its size


@dataclass
class ConvergenceWatch:
    """Held-out PSNR flat while the training batches fit badly -> not converging.

    ``every``: steps between the watch's own held-out evaluations; ``min_steps``: never before;
    ``window``: steps over which held-out PSNR must rise by at least ``flat_db`` dB;
    ``fit_db``: training-batch PSNR (exponential mean) below which the fit counts as bad.
    """

    every: int = 100
    min_steps: int = 300
    window: int = 300
    flat_db: float = 0.3
    fit_db: float = 22.0
    ema: float = 0.05
    evals: list[tuple[int, float]] = field(default_factory=list)  # (step, held-out PSNR dB)
    train_psnr: float | None = None
    said: bool = False

    def observe_batch(self, psnr: float) -> None:
        """Feed one training batch's PSNR (dB)."""
        if psnr is None or not math.isfinite(psnr):
            return
        self.train_psnr = psnr if self.train_psnr is None else (1 - self.ema) * self.train_psnr + self.ema * psnr

    def observe(self, step: int, eval_psnr: float) -> bool:
        """Feed a held-out PSNR at ``step``; True once (the first time) training looks stuck:
        at least ``min_steps`` steps, evaluations spanning ``window`` steps, the best held-out
        PSNR of the last ``window`` steps less than ``flat_db`` above the best before them, and
        the training batches' PSNR below ``fit_db``."""
        if eval_psnr is None or not math.isfinite(eval_psnr):
            return False
        self.evals.append((int(step), float(eval_psnr)))
        if self.said or step < self.min_steps or self.train_psnr is None or self.train_psnr >= self.fit_db:
            return False
        before = [p for s, p in self.evals if s <= step - self.window]
        recent = [p for s, p in self.evals if s > step - self.window]
        if not before or len(recent) < 2:
            return False
        if max(recent) - max(before) < self.flat_db:
            self.said = True
            return True
        return False

    def check(self, trainer, progress) -> str | None:
        """Call from the training progress callback: feeds the batch PSNR, evaluates every
        ``every`` steps; -> the message once training is found stuck, else None."""
        self.observe_batch(progress.psnr)
        if self.said or progress.step % self.every != 0 or trainer.eval_data is None:
            return None
        h = trainer.history  # the trainer's own evaluation of this step, when it just made one
        value = h[-1][2] if h and h[-1][0] == progress.step else trainer.evaluate()
        if self.observe(progress.step, value):
            return diagnose(trainer, self.evals, self.train_psnr)
        return None


@dataclass
class Diagnosis:
    """What ``diagnose`` measured. shift_px: the worst training view's |shift|; view_psnr: its
    PSNR; coverage: training pixels drawn per pixel so far; cause: "cameras", "undertrained" or
    "capture"."""

    cause: str
    shift_px: float
    view_psnr: float
    coverage: float
    message: str


def diagnose_numbers(shift_px: float, view_psnr: float, coverage: float, eval_psnr: float,
                     train_psnr: float, steps: int, pose_refinement: bool, image_scale: float) -> Diagnosis:
    """The cause and the message from the measured numbers (pure)."""
    head = (f"Training is not converging: held-out PSNR has stayed near {eval_psnr:.1f} dB and the "
            f"training views fit only {train_psnr:.1f} dB after {steps} steps.")
    if shift_px > SHIFT_PX:
        why = (f"A training view renders {shift_px:.1f} px off its photo, so the field cannot line up with "
               "the cameras.")
        fix = ("Pose refinement is moving the cameras: train again with it off (`--set "
               "fit.pose_refinement=off`)." if pose_refinement else
               "The camera poses or lens parameters are wrong: run `cloudstudio ingest` again on the "
               "capture (or check the imported cameras).")
        return Diagnosis("cameras", shift_px, view_psnr, coverage, f"{head} {why} {fix}")
    if coverage < COVERAGE:
        smaller = max(0.125, round(image_scale / 2, 3))
        why = (f"The training views line up with their photos but each pixel has been drawn only "
               f"{coverage:.2f} times: the images are large for the steps this machine affords.")
        fix = f"Train with `--image-scale {smaller:g}` or give it more time."
        return Diagnosis("undertrained", shift_px, view_psnr, coverage, f"{head} {why} {fix}")
    why = ("The cameras line up and the field has seen every pixel, so the capture itself is hard: "
           "moving people or objects, changing exposure, motion blur or reflections.")
    fix = "Film again slowly in steady light, or leave out the frames that show movement."
    return Diagnosis("capture", shift_px, view_psnr, coverage, f"{head} {why} {fix}")


def diagnose(trainer, evals: list[tuple[int, float]], train_psnr: float | None) -> str:
    """Measure one training view's alignment and the pixel coverage; -> the message."""
    from cloudstudio.nerf.evaluate import training_view_alignment

    align = training_view_alignment(trainer.model, trainer.train_data, views=1,
                                    chunk=trainer.model.cfg.eval_num_rays_per_chunk)
    drawn = trainer.step_count * trainer.cfg.model.train_num_rays_per_batch
    coverage = drawn / max(1, trainer.train_data.num_pixels)
    d = diagnose_numbers(align["max_shift_px"], align["psnr"][0] if align["psnr"] else float("nan"), coverage,
                         max(p for _s, p in evals), train_psnr if train_psnr is not None else float("nan"),
                         trainer.step_count, bool(trainer.fit.pose_refinement), float(trainer.cfg.image_scale))
    return d.message
