"""`cloudstudio export`: the whole scene or one labelled object as a point cloud or a mesh.

``add_parsers(subparsers)`` adds `export`; its ``func`` takes the parsed Namespace and returns
the exit status. Argument parsing and checking only: the whole-scene export is
nerf.export.export_scene, one object's segmentation.object_export.export_object (it needs the
labels, hence segmentation/). Heavy imports happen inside the functions (`--help` stays instant).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parsers(sub) -> None:
    """Add `export` to an argparse subparsers object."""
    from cloudstudio.nerf.export import ExportSettings  # light: numpy only

    d = ExportSettings()
    p = sub.add_parser("export", help="export the scene (or one object) as a point cloud or a mesh",
                       description="Bake the trained radiance field of PROJECT into a coloured point cloud "
                       "(PLY) or a mesh (OBJ, PLY, GLB), in the coordinates of the project's cameras. "
                       "With --object, only that labelled object (see `cloudstudio segment`).")
    p.add_argument("project", help="project folder with a trained model (`cloudstudio train`)")
    p.add_argument("--what", choices=("pointcloud", "mesh"), default="mesh", help="default mesh")
    p.add_argument("--format", dest="fmt", choices=("ply", "obj", "glb"), default=None,
                   help="file format (default: from -o's suffix, else ply)")
    p.add_argument("-o", "--out", default=None,
                   help="output file (default PROJECT/exports/scene-<what>.<format> or object-<ID>-...)")
    p.add_argument("--object", type=int, default=None, metavar="ID",
                   help="export only this object (ids: `cloudstudio segment` lists them)")
    p.add_argument("--views", type=int, default=d.views, help=f"training views to bake from (default {d.views}; 0 = all)")
    p.add_argument("--scale", type=float, default=d.scale,
                   help="render resolution factor (default: what the voxel size needs, at most 0.5)")
    p.add_argument("--voxel", type=float, default=None, help="voxel size in capture units (default: from extent)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=d.device)
    p.add_argument("--force", action="store_true",
                   help="replace an existing -o file (never the project's own files; the default files in "
                   "PROJECT/exports/ are always replaced)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_export)


def cmd_export(args: argparse.Namespace) -> int:
    from cloudstudio.io.export import check_export, format_of
    from cloudstudio.nerf.export import ExportSettings, export_scene
    from cloudstudio.segmentation.object_export import export_object

    fmt = args.fmt or (format_of(args.out) if args.out else "ply")
    check_export(args.what, fmt)
    from cloudstudio.io.errors import InputError
    if args.scale is not None and not 0 < args.scale <= 2:
        raise InputError(f"--scale {args.scale} is out of range.", "Use a factor above 0 and at most 2, "
                         "or leave it out to render at the resolution the voxel size needs.")
    if args.voxel is not None and not args.voxel > 0:
        raise InputError(f"--voxel {args.voxel} must be a positive size in capture units.",
                         "Leave it out to take it from the scene's extent.")
    if args.views is not None and args.views < 0:
        raise InputError(f"--views {args.views} is negative.", "Give a number of views, or 0 for all of them.")
    if args.out is not None:
        from cloudstudio.io.project import check_output_file
        check_output_file(Path(args.out), args.force, Path(args.project))
    settings = ExportSettings(views=args.views or None, scale=args.scale, voxel=args.voxel, device=args.device)
    from cloudstudio.io.progress_bars import StageBars
    bars = StageBars(not args.quiet)
    try:
        if args.object is None:
            out = export_scene(args.project, args.what, fmt, args.out, settings, bars)
        else:
            out = export_object(args.project, args.object, args.what, fmt, args.out, settings, bars)
    finally:
        bars.close()
    print(f"Wrote {out}")
    return 0
