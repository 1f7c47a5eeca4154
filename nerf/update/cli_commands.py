"""`cloudstudio update PROJECT NEW_SOURCE --dry-run`: place a new capture in a trained room and say
how much of it changed, without re-training (nerf/update/survey.py). Re-training the changed
parts is not implemented yet, so the command runs only with --dry-run and says so otherwise.
Heavy imports happen inside the command, so `--help` stays instant."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    """Add `update` to an argparse subparsers object."""
    p = sub.add_parser("update", help="place a new video / photos of a trained room and find what changed",
                       description="Register the keyframes of a new video or photo folder among the "
                       "project's cameras (all old cameras and intrinsics held fixed), render the "
                       "trained field at each new camera and measure the changed share of the new "
                       "views. Only --dry-run exists so far: the project is not changed.")
    p.add_argument("project", help="a trained project folder")
    p.add_argument("source", help="the new capture: a video file or a folder of photos")
    p.add_argument("--dry-run", action="store_true",
                   help="register and compare only; write nothing to the project (required for now)")
    p.add_argument("--json", help="also write the summary (per-view figures included) to this JSON file")
    p.add_argument("--force", action="store_true", help="replace an existing --json file")
    p.add_argument("--masks", help="write each new view's change mask (white = changed) as FRAME.png "
                   "into this new folder, outside the project")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_update)


def cmd_update(args: argparse.Namespace) -> int:
    from cloudstudio.io.errors import InputError
    from cloudstudio.io.progress_bars import StageBars
    from cloudstudio.io.project import check_output_file
    if not args.dry_run:
        raise InputError("`cloudstudio update` can only survey a new capture so far: re-training the "
                         "changed parts is not implemented yet.",
                         "Add --dry-run to place the new frames and see how much changed.")
    project = Path(args.project)
    out = check_output_file(Path(args.json), args.force, project) if args.json else None
    masks = _check_masks_folder(Path(args.masks), project) if args.masks else None
    from cloudstudio.nerf.update.survey import survey_update
    bars = StageBars(not args.quiet)
    try:
        survey = survey_update(project, Path(args.source), device=args.device, progress=bars)
    finally:
        bars.close()
    print("\n".join(survey.lines()))
    if out is not None:
        from cloudstudio.io.atomic import atomic_write_json
        out.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(out, survey.summary())
        print(f"Wrote {out}")
    if masks is not None:
        _write_masks(masks, survey)
        print(f"Wrote {len(survey.changes)} change masks to {masks}")
    return 0


def _check_masks_folder(folder: Path, project: Path) -> Path:
    """The --masks folder, refused (InputError) when it is not new or empty, or lies in the project."""
    import os

    from cloudstudio.io.errors import InputError
    real, proj = Path(os.path.realpath(folder)), Path(os.path.realpath(project))
    if real == proj or proj in real.parents:
        raise InputError(f"The masks folder '{folder}' is inside the project; a dry run writes "
                         "nothing there.", "Choose a folder outside the project.")
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise InputError(f"The masks folder '{folder}' already exists and is not empty.",
                         "Choose a new folder.")
    return folder


def _write_masks(folder: Path, survey) -> None:
    import cv2
    import numpy as np

    from cloudstudio.io.atomic import atomic_dir
    folder.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(folder, replace=folder.exists()) as tmp:
        for name, change in zip(survey.registration.names, survey.changes):
            cv2.imwrite(str(Path(tmp) / f"{Path(name).stem}.png"), change.mask.astype(np.uint8) * 255)
