"""`cloudstudio bench SUITE ...`: every benchmark suite's argparse wiring, in one place.

cli.py calls ``add_parsers(sub)`` (its top-level subparsers) from ``build_parser``; that is the
only way in from the product, and no product module imports cloudstudio.bench. Each suite's
module (bench/<suite>.py) does the work in its ``main(args)``; those with their own
``add_parser`` (hashgrid, nerf, nerf-lockstep, calibration, export) are called from here, the
others' arguments are defined below. Import-light: each suite's module loads only its parser
here (standard library and numpy), its heavy imports happen inside ``main`` when it runs.
"""

from __future__ import annotations

import argparse


def add_parsers(sub) -> None:
    """Add `bench` and all its suites to the CLI's top-level subparsers."""
    p = sub.add_parser("bench", help="benchmarks: speed against error")
    bsub = p.add_subparsers(dest="suite", metavar="SUITE", required=True)
    p.set_defaults(func=_cmd_bench)
    add_bench_parsers(bsub)


def add_bench_parsers(bsub) -> None:
    """Add every suite to the `bench` subparsers (in the order `cloudstudio bench --help` lists)."""
    add_sfm_parser(bsub)
    from cloudstudio.bench.hashgrid import add_parser as add_hashgrid
    add_hashgrid(bsub)
    from cloudstudio.bench.nerf import add_parser as add_nerf
    add_nerf(bsub)
    from cloudstudio.bench.nerf_lockstep import add_parser as add_lockstep
    add_lockstep(bsub)
    from cloudstudio.bench.calibration import add_parser as add_calibration
    add_calibration(bsub)
    add_panoptic_parsers(bsub)
    from cloudstudio.bench.export import add_bench_parser as add_export
    add_export(bsub)
    from cloudstudio.bench.edit import add_parser as add_edit
    add_edit(bsub)
    add_session_parser(bsub)
    add_editor_parser(bsub)


def _cmd_bench(args: argparse.Namespace) -> int:
    """The suites whose parser sets no ``func`` of its own."""
    if args.suite == "sfm":
        from cloudstudio.bench.sfm import main as bench_sfm
        return bench_sfm(args)
    if args.suite == "hashgrid":
        from cloudstudio.bench.hashgrid import main as bench_hashgrid
        return bench_hashgrid(args)
    raise SystemExit(f"unknown benchmark suite {args.suite}")


def add_sfm_parser(bsub) -> None:
    """Add `sfm` (bench/sfm.py)."""
    b = bsub.add_parser("sfm", help="SfM registered fraction and pose error against time")
    b.add_argument("--scene", required=True,
                   help="synthetic, fountain-P11, Herz-Jesus-P8, beer or room_video")
    b.add_argument("--json", help="write the figures to this JSON file")
    b.add_argument("--data", default=None, help="folder of the shared data (default ../shared/data)")
    b.add_argument("--work", default=None, help="keep working files here (default: a temp folder)")
    b.add_argument("--max-side", type=int, default=None, help="working resolution (default: ingest's)")
    b.add_argument("--sfm-side", type=int, default=None, help="SIFT resolution (default: ingest's)")
    b.add_argument("--first-octave", type=int, choices=(-1, 0), default=None,
                   help="SIFT first octave: -1 upsamples 2x first (default: 0 for video, -1 for photos)")
    b.add_argument("--refine-pp", choices=("yes", "no"), default=None,
                   help="refine the principal point in bundle adjustment (default: photos yes, video no)")


def add_panoptic_parsers(bsub) -> None:
    """Add `panoptic` (bench/panoptic.py) and `panoptic-real` (bench/panoptic_real.py)."""
    b = bsub.add_parser("panoptic", help="PQ^scene, SQ, RQ, mIoU against time on synthetic rooms")
    b.add_argument("--scene", required=True, help="room-<layout>-<seed>, demo or bench-room")
    b.add_argument("--json", help="write the figures to this JSON file")
    b.add_argument("--work", default=None, help="keep the rendered scene here (default: a temp folder)")
    b.add_argument("--source", choices=("gt", "nerf"), default="gt",
                   help="gt: fuse ground-truth depth; nerf: train the room, then fuse rendered depth")
    b.add_argument("--minutes", type=float, default=3.0,
                   help="--source nerf: training budget in minutes (cpu-fast; a model in --work is resumed)")
    b.add_argument("--max-steps", type=int, default=None,
                   help="--source nerf: a step budget instead (also stops at --minutes; not load-dependent)")
    b.add_argument("--method", choices=("nerfacto", "depth-nerfacto"), default=None,
                   help="--source nerf: the training method (default: depth-nerfacto, the rooms have points)")
    b.add_argument("--scale", type=float, default=None,
                   help="--source nerf: render at this fraction of the capture size (default: the bench's)")
    b.add_argument("--score-scale", type=float, default=None,
                   help="--source nerf: score the test views at this fraction of the capture size "
                        "(default 1: their own resolution)")
    b.add_argument("--no-sweep", action="store_true", help="skip the speed-vs-error table")
    b.set_defaults(func=_cmd_panoptic)

    r = bsub.add_parser("panoptic-real", help="the main object of a real capture (cup, beer, figurine) apart "
                        "from its support: masks of two views and what can be measured without ground truth")
    r.add_argument("--capture", choices=("cup", "beer", "figurine", "all"), default="all")
    r.add_argument("--work", required=True, help="projects are imported and trained here (reused on a rerun)")
    r.add_argument("--minutes", type=float, default=3.0, help="training budget per capture (cpu-fast)")
    r.add_argument("--image-scale", type=float, default=0.25, help="train on images resized by this factor")
    r.set_defaults(func=_cmd_panoptic_real)


def _cmd_panoptic(args: argparse.Namespace) -> int:
    from cloudstudio.bench.panoptic import main
    return main(args)


def _cmd_panoptic_real(args: argparse.Namespace) -> int:
    from cloudstudio.bench.panoptic_real import main
    return main(args)


def add_session_parser(bsub) -> None:
    """Add `session` (bench/session.py)."""
    b = bsub.add_parser("session", help="session join time, pose latency, scene rate, rejoin")
    b.add_argument("--viewers", type=int, default=3, help="number of viewers (default 3)")
    b.add_argument("--nat", choices=("cone", "symmetric"),
                   help="through the NAT lab built in network namespaces (needs root, iptables, coturn)")
    b.add_argument("--json", help="write the figures to this JSON file")
    b.add_argument("--seconds", type=float, default=10.0,
                   help="pose streaming time measured (default 10)")
    b.add_argument("--scene-mb", type=float, default=8.0, help="scene package size (default 8)")
    b.set_defaults(func=_cmd_session)


def _cmd_session(args: argparse.Namespace) -> int:
    from cloudstudio.bench.session import main
    return main(args)


def add_editor_parser(bsub) -> None:
    """Add `editor` (bench/editor.py)."""
    b = bsub.add_parser("editor", help="editor: main-loop stalls, proxy redraw rate, rest-to-field time, memory")
    b.add_argument("project", help="project folder to open (e.g. the demo project)")
    b.add_argument("--json", default="bench/results/editor.json", help="write the figures here")
    b.add_argument("--train-seconds", type=float, default=60.0, help="how long to train while measuring")
    b.add_argument("--screenshots", default="bench/results",
                   help="folder for editor-en.png / editor-es.png")
    b.add_argument("--field-size", type=int, default=320, help="longest side of the full field render")
    b.add_argument("--work", default=None, help="copy the project here first (default: a temp folder)")
    b.add_argument("--stall-traces", default=None, metavar="FILE",
                   help="write every thread's stack here whenever the main loop stalls > 100 ms")
    b.set_defaults(func=_cmd_editor)


def _cmd_editor(args: argparse.Namespace) -> int:
    from cloudstudio.bench.editor import main
    return main(args)
