"""Ingest: a video or photo folder -> a new project with cameras and sparse points.

Stages (each logged with its timing in the project's log and recorded in project.json):
capture (keyframes) -> sfm (pycolmap) -> scene (up vector, normalisation, scene.json).
The whole project is built in a temporary sibling folder and renamed into place only when every
stage succeeded, so a failure, Ctrl-C or crash never leaves a half-written project, and an
existing project is replaced only when `overwrite` is asked for (and only after the new one is
complete). The log of a failed run is kept in the user's state folder and named in the error.
Thread affinity: `ingest` blocks the calling thread (CLI main thread or an editor job worker).
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cloudstudio.io.atomic import atomic_dir
from cloudstudio.io.errors import UserError

StageProgress = Callable[[str, int, int], None]


@dataclass
class IngestSummary:
    """What ingest did, for the CLI summary and the editor."""

    project: Path
    source: Path
    source_kind: str
    frames_decoded: int
    frames_kept: int
    frames_registered: int
    reprojection_error_px: float
    points: int
    seconds: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        total = sum(self.seconds.values())
        out = [f"Project:            {self.project}",
               f"Source:             {self.source} ({self.source_kind})",
               f"Frames kept:        {self.frames_kept} of {self.frames_decoded} decoded",
               f"Frames registered:  {self.frames_registered} of {self.frames_kept} "
               f"({100.0 * self.frames_registered / max(1, self.frames_kept):.0f} %)",
               f"Reprojection error: {self.reprojection_error_px:.3f} px",
               f"Sparse points:      {self.points}",
               "Seconds per stage:  " + ", ".join(f"{k} {v:.1f}" for k, v in self.seconds.items())
               + f" (total {total:.1f})"]
        out += [f"Warning: {w}" for w in self.warnings]
        return out


def state_dir() -> Path:
    """Per-user folder for logs of failed runs ($XDG_STATE_HOME/cloudstudio)."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "cloudstudio"


def ingest(source: Path | str, out: Path | str, overwrite: bool = False, capture_config=None,
           sfm_config=None, progress: StageProgress | None = None, cancel=None) -> IngestSummary:
    """Make a project at `out` from the video or photo folder `source`.

    Args:
        progress: progress(stage, done, total) with stage in "capture:<phase>" (e.g.
            "capture:Selecting keyframes"), "features", "matching", "mapping"; raising from it
            cancels cleanly.
    Raises:
        InputError / ProjectError / ReconstructionError (all UserError) with what to do.
    """
    from cloudstudio.io import capture
    from cloudstudio.io.project import Project, check_output_folder, check_writable_parent
    source, out = Path(source).expanduser(), Path(out).expanduser()
    info = capture.probe(source, capture_config)  # bad input fails before anything is written
    replace = check_output_folder(out, [source, Path(info.path)], overwrite)
    check_writable_parent(out)
    if replace and not any(out.iterdir()):
        out.rmdir()
        replace = False
    project = None
    try:
        with atomic_dir(out, replace=replace) as tmp:
            project = Project.create(tmp, source={"path": str(source.resolve()), "kind": info.kind})
            summary = _run_stages(project, info, capture_config, sfm_config, progress, cancel)
            project.close_log()
    except BaseException as exc:
        kept = _keep_failed_log(project)
        if isinstance(exc, UserError) and kept:
            exc.fix = f"{exc.fix} (Details: {kept})".strip()
        raise
    summary.project = out
    return summary


def _run_stages(project, info, capture_config, sfm_config, progress, cancel) -> IngestSummary:
    from cloudstudio.io import capture
    from cloudstudio.io.sfm import run_sfm
    frames_dir = project.frames_dir
    frames_dir.rmdir()  # capture builds it atomically itself
    with project.stage("capture") as rec:
        cap = capture.extract_keyframes(info, frames_dir, capture_config,
                                        (lambda d, t, m: progress(f"capture:{m}", d, t)) if progress else None)
        rec.update(frames_decoded=cap.stats.get("frames_decoded"), frames_kept=len(cap.frames),
                   warnings=cap.warnings, sizes=[list(s) for s in cap.distinct_sizes],
                   frames={p.name: src for p, src in zip(cap.frames, cap.source_indices)})
    with project.stage("sfm") as rec:
        res = run_sfm(cap.frames, project.sfm_dir, sfm_config, kind=info.kind, progress=progress,
                      cancel=cancel)
        rec.update(registered=res.registered, total=res.total, models=res.n_models,
                   loop_pairs=res.loop_pairs,
                   reprojection_error_px=round(res.reprojection_error, 4), points=len(res.points),
                   seconds_by_step={k: round(v, 2) for k, v in res.seconds.items()})
    with project.stage("scene") as rec:
        up, norm = scene_frame(res)
        from cloudstudio.io.scenefile import save_scene
        stats = {"registered": res.registered, "total": res.total,
                 "reprojection_error_px": res.reprojection_error}
        save_scene(project.sfm_dir, res, up, norm, stats)
        rec.update(up=up.tolist())
    secs = {k: project.doc["stages"][k]["seconds"] for k in ("capture", "sfm", "scene")}
    secs = {"capture": secs["capture"], **{k: round(v, 2) for k, v in res.seconds.items()},
            "scene": secs["scene"]}
    warnings = list(cap.warnings)
    if res.registered < 0.9 * res.total:
        warnings.append(f"only {res.registered} of {res.total} frames registered; the unregistered "
                        "ones are ignored (film more slowly or with more overlap for better coverage)")
    return IngestSummary(project=project.root, source=Path(info.path), source_kind=info.kind,
                         frames_decoded=int(cap.stats.get("frames_decoded", len(cap.frames))),
                         frames_kept=len(cap.frames), frames_registered=res.registered,
                         reprojection_error_px=res.reprojection_error, points=len(res.points),
                         seconds=secs, warnings=warnings)


def scene_frame(res) -> tuple[np.ndarray, np.ndarray]:
    """(up (3,), normalization (4,4)) for an SfMResult, via SceneData's own rules."""
    from cloudstudio.io.dataset import SceneData, estimate_up
    up = estimate_up(res.c2w)
    scene = SceneData(image_paths=[Path(n) for n in res.names], intrinsics=res.intrinsics, c2w=res.c2w,
                      points=res.points, point_colors=res.colors, up=up, train_indices=[],
                      test_indices=[], metadata={})
    return up, scene.normalization()


def _keep_failed_log(project) -> str:
    if project is None or not project.log_path.exists():
        return ""
    try:
        project.close_log()
        dest = state_dir() / f"failed-ingest-{time.strftime('%Y%m%d-%H%M%S')}.log"
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(project.log_path, dest)
        return str(dest)
    except OSError:
        return ""
