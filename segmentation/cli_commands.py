"""`cloudstudio segment` and `cloudstudio bench panoptic`: argparse subcommands.

``add_parsers(subparsers)`` adds `segment`; ``add_bench_parser(bench_subparsers)`` adds `panoptic`
to cli.py's bench suites. Each sets ``func`` (parsed Namespace -> exit status). Heavy imports
(open3d, cv2) happen inside the commands so `--help` stays instant.

segment: for now PROJECT must be a synthetic scene folder (it has gt.json), whose ground-truth
depth is fused; projects with a trained radiance field need the rendered-depth source, which is
not wired yet and says so. Labels are written to PROJECT/labels/.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    """Add `segment` to an argparse subparsers object."""
    p = sub.add_parser("segment", help="3D-consistent panoptic labels (floor, walls, objects) of a project",
                       description="Fuse depth into a surface, find floor/walls/ceiling and objects, and "
                       "save labels that are the same in every view under PROJECT/labels/.")
    p.add_argument("project", help="project folder (for now: a synthetic scene folder from `cloudstudio synth`)")
    p.add_argument("--voxel", type=float, default=None, help="TSDF voxel size in scene units (default: from the extent)")
    p.add_argument("--max-views", type=int, default=None, help="use at most this many views (faster)")
    p.set_defaults(func=cmd_segment)


def add_bench_parser(bsub) -> None:
    """Add `panoptic` to cli.py's `bench` suite subparsers."""
    b = bsub.add_parser("panoptic", help="PQ^scene, SQ, RQ, mIoU against time on synthetic rooms")
    b.add_argument("--scene", required=True, help="room-<layout>-<seed>, demo or bench-room")
    b.add_argument("--json", help="write the figures to this JSON file")
    b.add_argument("--work", default=None, help="keep the rendered scene here (default: a temp folder)")
    b.add_argument("--no-sweep", action="store_true", help="skip the speed-vs-error table")
    b.set_defaults(func=cmd_bench_panoptic)


def cmd_segment(args: argparse.Namespace) -> int:
    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.fusion import FusionConfig, SyntheticDepthSource
    from cloudstudio.segmentation.pipeline import SegmentConfig, segment

    project = Path(args.project)
    if not (project / "gt.json").is_file():
        raise InputError(f"'{project}' has no depth to segment yet.",
                         "Segmenting a trained project (rendered depth) is not available yet; "
                         "pass a synthetic scene folder written by `cloudstudio synth`.")
    src = SyntheticDepthSource(project, "train", max_views=args.max_views)
    scene, times = segment(src, src.c2w[src.indices], SegmentConfig(fusion=FusionConfig(voxel=args.voxel)))
    out = scene.save(project)
    for s in sorted(scene.segments.values(), key=lambda s: s.id):
        print(f"{s.id:4d}  {s.name}")
    print(f"{len(scene)} segments in {sum(times.values()):.1f} s; labels written to {out}")
    return 0


def cmd_bench_panoptic(args: argparse.Namespace) -> int:
    from cloudstudio.bench.panoptic import main

    return main(args)
