"""`cloudstudio segment` and `cloudstudio bench panoptic`: argparse subcommands.

``add_parsers(subparsers)`` adds `segment`; ``add_bench_parser(bench_subparsers)`` adds `panoptic`
to cli.py's bench suites. Each sets ``func`` (parsed Namespace -> exit status). Heavy imports
(open3d, cv2) happen inside the commands so `--help` stays instant.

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

# --kind room: 12 views of about 320x240 pixels (a lamp's 3 cm pole is 2-3 pixels wide there,
# under one at 0.4 of that; `bench panoptic --source nerf` measures PQ against render size)
DEFAULT_VIEWS, ROOM_PIXELS = 12, 320 * 240
# --kind object: what `bench panoptic-real` measured on cup, beer and figurine (16 views of about
# 160x120 pixels, depth median-filtered 5x5)
OBJECT_VIEWS, OBJECT_PIXELS, OBJECT_MEDIAN_PX = 16, 160 * 120, 5


def add_parsers(sub) -> None:
    """Add `segment` to an argparse subparsers object."""
    p = sub.add_parser("segment", help="3D-consistent panoptic labels (floor, walls, objects) of a project",
                       description="Fuse depth into a surface, find floor/walls/ceiling and objects, and "
                       "save labels that are the same in every view under PROJECT/labels/.")
    p.add_argument("project", help="trained project folder (or a synthetic scene folder with --gt-depth)")
    p.add_argument("--kind", choices=("auto", "room", "object"), default="auto",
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


def add_bench_parser(bsub) -> None:
    """Add `panoptic` to cli.py's `bench` suite subparsers."""
    b = bsub.add_parser("panoptic", help="PQ^scene, SQ, RQ, mIoU against time on synthetic rooms")
    b.add_argument("--scene", required=True, help="room-<layout>-<seed>, demo or bench-room")
    b.add_argument("--json", help="write the figures to this JSON file")
    b.add_argument("--work", default=None, help="keep the rendered scene here (default: a temp folder)")
    b.add_argument("--source", choices=("gt", "nerf"), default="gt",
                   help="gt: fuse ground-truth depth; nerf: train the room, then fuse rendered depth")
    b.add_argument("--minutes", type=float, default=3.0,
                   help="--source nerf: training budget in minutes (cpu-fast; a model in --work is resumed)")
    b.add_argument("--scale", type=float, default=None,
                   help="--source nerf: render at this fraction of the capture size (default: the bench's)")
    b.add_argument("--score-scale", type=float, default=None,
                   help="--source nerf: score the test views at this fraction of the capture size "
                        "(default 1: their own resolution)")
    b.add_argument("--no-sweep", action="store_true", help="skip the speed-vs-error table")
    b.set_defaults(func=cmd_bench_panoptic)

    r = bsub.add_parser("panoptic-real", help="the main object of a real capture (cup, beer, figurine) apart "
                        "from its support: masks of two views and what can be measured without ground truth")
    r.add_argument("--capture", choices=("cup", "beer", "figurine", "all"), default="all")
    r.add_argument("--work", required=True, help="projects are imported and trained here (reused on a rerun)")
    r.add_argument("--minutes", type=float, default=3.0, help="training budget per capture (cpu-fast)")
    r.add_argument("--image-scale", type=float, default=0.25, help="train on images resized by this factor")
    r.set_defaults(func=cmd_bench_panoptic_real)


def resolve_kind(kind: str, project: Path):
    """-> (kind "room"|"object", reason or None): ``kind`` itself unless it is "auto"
    (segmentation.capture_kind decides from the cameras and the SfM points)."""
    if kind != "auto":
        return kind, None
    from cloudstudio.segmentation.capture_kind import decide_for_project

    d = decide_for_project(project)
    return d.kind, d.reason


def require_model(project: Path) -> None:
    """InputError (what to do) unless ``project`` holds a trained radiance field."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.nerf import checkpoint as ckpt

    if not ckpt.has_checkpoint(project / "model"):
        hint = (" or pass --gt-depth to fuse its ground-truth depth" if (project / "gt.json").is_file() else "")
        raise InputError(f"'{project}' has no trained radiance field (no checkpoint in {project / 'model'}).",
                         f"Train it first (cloudstudio train {project} --preset cpu-fast){hint}.")


def make_source(project: Path, kind: str, gt_depth: bool = False, scale: float | None = None,
                max_views: int | None = None, device: str = "cpu", on_view=None, cancel=None):
    """The depth source `segment` (and the editor's Segment button) fuses for ``kind``."""
    if gt_depth:
        from cloudstudio.segmentation.fusion import SyntheticDepthSource

        return SyntheticDepthSource(project, "train", max_views=max_views)
    require_model(project)
    from cloudstudio.segmentation.nerf_source import NerfDepthSource

    if kind == "object":
        src = NerfDepthSource(project, scale=1.0, max_views=max_views or OBJECT_VIEWS, on_view=on_view,
                              device=device, median_px=OBJECT_MEDIAN_PX, cancel=cancel)
        src.scale = scale or default_scale(src, OBJECT_PIXELS)
        return src
    src = NerfDepthSource(project, scale=1.0, max_views=max_views or DEFAULT_VIEWS, on_view=on_view,
                          device=device, cancel=cancel)
    src.scale = scale or default_scale(src, ROOM_PIXELS)
    return src


def default_scale(src, pixels: int) -> float:
    """The render scale giving ``src``'s first view about ``pixels`` pixels (see scale_for)."""
    intr0 = src.scene.intrinsics[src.indices[0]]
    return scale_for(intr0.width, intr0.height, pixels)


def scale_for(width: int, height: int, pixels: int) -> float:
    """The factor that brings a width x height image to about ``pixels`` pixels, at most 1."""
    return min(1.0, (pixels / (width * height)) ** 0.5)


def run_segment(src, kind: str, cfg=None, proposer=None):
    """-> (PanopticScene, times) of ``src`` by the room or the object-centred pipeline."""
    if kind == "object":
        from cloudstudio.segmentation.object_centric import segment_object_centric

        return segment_object_centric(src, src.c2w[src.indices])
    from cloudstudio.segmentation.pipeline import segment

    return segment(src, src.c2w[src.indices], cfg, proposer=proposer)


def cmd_segment(args: argparse.Namespace) -> int:
    import dataclasses
    import sys
    import time

    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.fusion import FusionConfig
    from cloudstudio.segmentation.pipeline import SegmentConfig, rendered_depth_config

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
    kind, reason = resolve_kind(getattr(args, "kind", "auto"), project)
    if reason:
        print(f"Segmenting as {'one object' if kind == 'object' else 'a room'}: {reason}.", file=sys.stderr)
    if kind == "object" and proposer is not None:
        raise InputError("--proposer works with --kind room only, and this capture is one object: it is not "
                         "split along 2D boundaries.", "Leave --proposer out, or pass --kind room.")
    progress = lambda k, n: print(f"\rRendering depth: view {k}/{n}", end="\n" if k == n else "",
                                  file=sys.stderr, flush=True)
    src = make_source(project, kind, args.gt_depth, args.scale, args.max_views, args.device, progress)
    base = SegmentConfig() if args.gt_depth else rendered_depth_config()
    cfg = dataclasses.replace(base, fusion=FusionConfig(voxel=args.voxel),
                              split=dataclasses.replace(base.split, enabled=not args.no_split))
    print("Fusing depth, finding the main object and what it stands on..." if kind == "object" else
          "Fusing depth, finding floor, walls and objects...", file=sys.stderr, flush=True)
    scene, times = run_segment(src, kind, cfg, proposer)
    out = scene.save(project)
    for s in sorted(scene.segments.values(), key=lambda s: s.id):
        print(f"{s.id:4d}  {s.name}")
    print(f"{len(scene)} segments in {time.perf_counter() - t0:.1f} s; labels written to {out}")
    return 0


def cmd_bench_panoptic(args: argparse.Namespace) -> int:
    from cloudstudio.bench.panoptic import main

    return main(args)


def cmd_bench_panoptic_real(args: argparse.Namespace) -> int:
    from cloudstudio.bench.panoptic_real import main

    return main(args)
