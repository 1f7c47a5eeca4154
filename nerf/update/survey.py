"""The first half of an update (issue 20), as one read-only step: a new capture registered into a
trained project's frozen frame (``io/register.py``) and compared with its field
(``nerf/update/change.py``). ``cloudstudio update --dry-run`` prints it; nothing in the project
is written (the keyframes and COLMAP's work go to a temporary folder that is removed).

Not here yet: the photometric refinement of the new poses, the vote across views in 3D, the
re-training of the changed rays, the labels and the undo of a whole update.

Thread affinity: :func:`survey_update` blocks the calling thread (CLI main thread or a job worker).
"""

from __future__ import annotations

import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

StageProgress = Callable[[str, int, int], None]


@dataclass
class UpdateSurvey:
    """What a new capture would change. registration: io.register.Registration; changes: one
    nerf.update.change.ViewChange per registered frame; old_cameras_moved: max |change| of the
    project's old c2w between before and after (0.0: they are only read)."""

    project: Path
    source: Path
    registration: object
    changes: list
    old_cameras_moved: float
    model_step: int
    seconds: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        from cloudstudio.nerf.update.change import changed_fraction
        reg = self.registration.summary()
        views = [{"frame": n, "changed_fraction": round(c.fraction, 5),
                  "colour_threshold": round(c.threshold, 4),
                  "reprojection_error_px": round(float(e), 4)}
                 for n, c, e in zip(self.registration.names, self.changes,
                                    self.registration.reprojection_error_px)]
        return {"project": str(self.project), "source": str(self.source), "model_step": self.model_step,
                **{k: reg[k] for k in ("new_frames", "registered", "unregistered",
                                       "reprojection_error_px_median", "reprojection_error_px_max")},
                "old_cameras_moved": self.old_cameras_moved,
                "old_cameras_colmap_rounding": reg["old_cameras_moved"],
                "changed_fraction": round(changed_fraction(self.changes), 5), "views": views,
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()}}

    def lines(self) -> list[str]:
        s = self.summary()
        return [f"Project:             {s['project']} (field at step {s['model_step']})",
                f"New capture:         {s['source']}",
                f"New frames placed:   {s['registered']} of {s['new_frames']}",
                f"Reprojection error:  median {s['reprojection_error_px_median']:.3f} px, "
                f"max {s['reprojection_error_px_max']:.3f} px",
                f"Old cameras moved:   {s['old_cameras_moved']:g} (held fixed)",
                f"Changed:             {100 * s['changed_fraction']:.2f} % of the new views' pixels",
                "Seconds:             " + ", ".join(f"{k} {v:.1f}" for k, v in s["seconds"].items()),
                "Dry run: the project was not changed."]


def load_shown_model(project: Path, device: str = "auto"):
    """The field the project shows now (the newest applied edit's, else model/); ProjectError when
    it has none."""
    from cloudstudio.io.errors import ProjectError
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.edit.active import active_checkpoint
    from cloudstudio.nerf.render_api import TrainedModel
    edited = active_checkpoint(project)
    if edited is not None:
        return TrainedModel.load_file(edited, device)
    if not ckpt.has_checkpoint(project / "model"):
        raise ProjectError(f"The project '{project}' has no trained field to compare with.",
                           f"Run `cloudstudio train {project}` first.")
    return TrainedModel.load(project / "model", device)


def survey_update(project: Path | str, source: Path | str, register_config=None, change_config=None,
                  device: str = "auto", progress: StageProgress | None = None,
                  cancel: threading.Event | None = None) -> UpdateSurvey | None:
    """Register ``source`` (a video or photo folder) into ``project`` and compare it with the
    project's field; None when ``cancel`` was set (checked after the registration and between
    the views' renders; raising from ``progress`` stops the registration too). Reads the project
    only.

    Raises:
        InputError: the capture cannot be read or does not fit the room; ProjectError: no cameras
        or no trained field.
    """
    from cloudstudio.io.project import Project
    from cloudstudio.io.register import register_source
    from cloudstudio.io.scenefile import load_scene
    from cloudstudio.nerf.update.change import change_masks
    project, source = Path(project).expanduser(), Path(source).expanduser()
    Project.open(project)  # a damaged or newer project is refused before any work
    before = load_scene(project).c2w.copy()
    tm = load_shown_model(project, device)  # no field: refused before the long registration
    seconds: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="cloudstudio-update-") as work:
        t0 = time.perf_counter()
        reg = register_source(project, source, Path(work), config=register_config, progress=progress)
        seconds["register"] = time.perf_counter() - t0
        if cancel is not None and cancel.is_set():  # registration itself stops only when
            return None                             # ``progress`` raises, as in ingest
        t0 = time.perf_counter()
        changes = change_masks(tm, reg, change_config,
                               progress=(lambda d, t: progress("compare", d, t)) if progress else None,
                               cancel=cancel)
        seconds["compare"] = time.perf_counter() - t0
    if changes is None:
        return None
    after = load_scene(project).c2w
    moved = float(np.abs(after - before).max()) if after.shape == before.shape else float("inf")
    return UpdateSurvey(project, source, reg, changes, moved, tm.step, seconds)
