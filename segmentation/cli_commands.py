"""`cloudstudio segment`: argparse subcommand (the stage itself is segmentation.labelling).

``add_parsers(subparsers)`` adds `segment`; it sets ``func`` (parsed Namespace -> exit status).
Heavy imports (open3d, cv2) happen inside the command so `--help` stays instant.

segment: PROJECT with a trained radiance field (PROJECT/model) is segmented from depth and colour
RENDERED from the field (segmentation.nerf_source; --scale and --max-views set the speed), with
one progress line per rendered view on stderr; a synthetic scene folder (it holds gt.json) may
instead fuse its ground-truth depth with --gt-depth. Labels are written to PROJECT/labels/.
--proposer MODULE:FUNCTION plugs a user's own 2D model into the 2D-boundary split
(segmentation.proposals). --kind object segments a capture of one object (segmentation.object_centric:
the main object apart from its support, sizes relative to the capture) instead of a room; the
default --kind auto decides from the cameras and the scene points (segmentation.capture_kind).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    """Add `segment` to an argparse subparsers object."""
    from cloudstudio.segmentation.labelling import DEFAULT_VIEWS, KINDS  # light

    p = sub.add_parser("segment", help="3D-consistent panoptic labels (floor, walls, objects) of a project",
                       description="Fuse depth into a surface, find floor/walls/ceiling and objects, and "
                       "save labels that are the same in every view under PROJECT/labels/.")
    p.add_argument("project", help="trained project folder (or a synthetic scene folder with --gt-depth)")
    p.add_argument("--kind", choices=KINDS, default="auto",
                   help="room: floor, walls, ceiling and furniture, in metres (a room walked through); "
                        "object: one object and what it stands on, sizes relative to the capture "
                        "(a phone walked round a cup or a figurine; any scale); auto (default): object "
                        "when the cameras circle one point with the scene inside their ring, else room")
    p.add_argument("--gt-depth", action="store_true",
                   help="fuse the ground-truth depth of a synthetic scene folder instead of rendering")
    p.add_argument("--scale", type=float, default=None,
                   help="render at this fraction of the capture size (default: views of about 320x240 "
                   "pixels for a room, 160x120 for an object)")
    p.add_argument("--max-views", type=int, default=None,
                   help=f"use at most this many views (default {DEFAULT_VIEWS} rendered, all with --gt-depth)")
    p.add_argument("--voxel", type=float, default=None, help="TSDF voxel size in scene units (default: from the extent)")
    p.add_argument("--no-split", action="store_true", help="do not split objects along 2D boundaries")
    p.add_argument("--proposer", default=None, metavar="MODULE:FUNCTION",
                   help="your own local 2D segmentation model for the 2D boundaries: a function taking an "
                        "(H, W, 3) uint8 image and returning (H, W) integer region ids, named as "
                        "MODULE:FUNCTION or path/to/file.py:FUNCTION (its module is imported, i.e. run). "
                        "Default: OpenCV graph segmentation")
    p.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu", help="rendering device")
    p.set_defaults(func=cmd_segment)


def cmd_segment(args: argparse.Namespace) -> int:
    import sys
    import time

    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.labelling import (
        make_source,
        require_model,
        resolve_kind,
        run_segment,
        segment_config,
    )

    project = Path(args.project)
    proposer = None
    if getattr(args, "proposer", None):
        from cloudstudio.segmentation.proposals import load_proposer

        if args.no_split:
            raise InputError("--proposer and --no-split contradict each other: the proposer's regions "
                             "are only used to split objects.", "Leave one of them out.")
        if getattr(args, "kind", "auto") == "object":
            raise InputError("--proposer works with --kind room only: an object capture is not split "
                             "along 2D boundaries.", "Leave --proposer out, or segment it as a room.")
        proposer = load_proposer(args.proposer)  # before any rendering: a bad name fails at once
    if not args.gt_depth:
        import torch

        torch.set_num_threads(min(2, torch.get_num_threads()))  # leave the other cores alone
    t0 = time.perf_counter()
    if not args.gt_depth:
        require_model(project)  # before anything is read
        from cloudstudio.nerf.edit.active import refuse_while_edited
        refuse_while_edited(project, "labelling")
    kind, reason = resolve_kind(getattr(args, "kind", "auto"), project)
    if reason:
        print(f"Segmenting as {'one object' if kind == 'object' else 'a room'}: {reason}.", file=sys.stderr)
    if kind == "object" and proposer is not None:
        raise InputError("--proposer works with --kind room only, and this capture is one object: it is not "
                         "split along 2D boundaries.", "Leave --proposer out, or pass --kind room.")
    progress = lambda k, n: print(f"\rRendering depth: view {k}/{n}", end="\n" if k == n else "",
                                  file=sys.stderr, flush=True)
    src = make_source(project, kind, args.gt_depth, args.scale, args.max_views, args.device, progress)
    cfg = segment_config(args.gt_depth, args.voxel, split=not args.no_split)
    print("Fusing depth, finding the main object and what it stands on..." if kind == "object" else
          "Fusing depth, finding floor, walls and objects...", file=sys.stderr, flush=True)
    scene, times = run_segment(src, kind, cfg, proposer)
    out = scene.save(project)
    for s in sorted(scene.segments.values(), key=lambda s: s.id):
        print(f"{s.id:4d}  {s.name}")
    print(f"{len(scene)} segments in {time.perf_counter() - t0:.1f} s; labels written to {out}")
    return 0
