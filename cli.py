"""The `cloudstudio` command line: every stage the editor runs, as a subcommand.

Kept import-light: each subcommand imports its module when it runs, so `cloudstudio --help`
answers instantly. User-input problems (cloudstudio.io.errors.UserError) print what went wrong
and what to do, and exit with status 2; Ctrl-C exits 130 within 3 s and leaves no half-written
project (io.interrupt: a command stuck in a native call is ended at the deadline; every write is
atomic).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path
from typing import Callable, Sequence

from cloudstudio import __version__
from cloudstudio.io.progress_bars import StageBars

EPILOG = """Typical use:
  cloudstudio demo                         build the demo room and reconstruct its cameras
  cloudstudio ingest room.mp4 -o myroom    phone video (or photo folder) -> project
  cloudstudio bench sfm --scene synthetic --json sfm.json
"""


def _cmd_ingest(args: argparse.Namespace) -> int:
    from cloudstudio.io.capture import CaptureConfig
    from cloudstudio.io.ingest import ingest
    from cloudstudio.io.sfm import SfMConfig
    bars = StageBars(not args.quiet)
    try:
        summary = ingest(args.source, args.out, overwrite=args.overwrite,
                         capture_config=CaptureConfig(max_frames=args.max_frames, max_side=args.max_side),
                         sfm_config=SfMConfig(max_image_side=args.sfm_side), progress=bars)
    finally:
        bars.close()
    print("\n".join(summary.lines()))
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from cloudstudio.editor.workflow import print_result, run_demo_flow
    from cloudstudio.nerf.trainer import TrainControl
    bars = StageBars(not args.quiet)
    train_bar = _TrainBar(args.minutes, not args.quiet)
    control, stage = TrainControl(), {"now": "rest"}
    try:
        # as in `train`: Ctrl-C while training stops after the step and saves, then the demo ends
        with _ctrl_c_cancels(control, lambda: stage["now"] == "train"):
            result = run_demo_flow(Path(args.out), minutes=args.minutes, rebuild=args.rebuild,
                                   exports=not args.no_export, progress=bars, control=control,
                                   on_train_progress=train_bar,
                                   on_stage=lambda name: stage.__setitem__("now", name))
    finally:
        bars.close()
        train_bar.close()
    print_result(result)
    if control.cancelled:
        print("Stopped by Ctrl-C: the model is saved; `cloudstudio demo` again resumes it.", file=sys.stderr)
        return 130
    if args.no_gui:
        return 0
    return _open_editor(result.project, args.lang)


@contextlib.contextmanager
def _ctrl_c_cancels(control, training: Callable[[], bool]):
    """For the block: a Ctrl-C while ``training()`` cancels `control` (the training stops after
    its step and saves; what follows is skipped), any other Ctrl-C (or a second one) raises
    KeyboardInterrupt. Main thread only."""
    import signal
    import threading

    def on_sigint(signum, frame):
        if control.cancelled or not training():
            raise KeyboardInterrupt
        print("\nStopping after this step and saving (Ctrl-C again to abort)...", file=sys.stderr)
        control.cancel()

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, on_sigint)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _TrainBar:
    """tqdm bar over the training-time budget, fed with nerf.trainer.Progress (main thread)."""

    def __init__(self, minutes: float, enabled: bool) -> None:
        self.total, self.enabled, self.bar = max(1, round(minutes * 60)), enabled, None

    def __call__(self, p) -> None:
        if not self.enabled:
            return
        if self.bar is None:
            from tqdm import tqdm
            self.bar = tqdm(total=self.total, desc="Training the field", unit="s", file=sys.stderr,
                            dynamic_ncols=True, bar_format="{l_bar}{bar}| {n:.0f}/{total} s [{postfix}]")
        self.bar.n = min(self.total, round(p.seconds))
        post = {"step": p.step, "psnr": f"{p.psnr:.1f}"}
        if p.eval_psnr is not None:
            post["held-out"] = f"{p.eval_psnr:.1f} dB"
        self.bar.set_postfix(post, refresh=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _open_editor(project: Path | None, lang: str = "en") -> int:
    """Open the editor window, or explain why it cannot open (no display / no GUI)."""
    import os
    if not os.environ.get("DISPLAY") and not os.environ.get("WAYLAND_DISPLAY"):
        print("No display was found, so the editor window was not opened. On a desktop run "
              "`cloudstudio edit" + (f" {project}" if project else "") + "`.", file=sys.stderr)
        return 0
    from cloudstudio.editor.ui.app import run_editor
    return run_editor(project, lang=lang)


def _cmd_synth(args: argparse.Namespace) -> int:
    from cloudstudio.io.synthetic import named_scene, write_scene
    spec = named_scene(args.scene)
    bars = StageBars(not args.quiet)
    try:
        written = write_scene(Path(args.out), spec, progress=lambda d, t, *_: bars("render", d, t))
    finally:
        bars.close()
    print(f"Wrote synthetic scene '{args.scene}' to {getattr(written, 'root', args.out)}")
    return 0


def _cmd_import(args: argparse.Namespace) -> int:
    from cloudstudio.io.importer import import_dataset
    bars = StageBars(not getattr(args, "quiet", False))
    try:
        out = import_dataset(Path(args.source), Path(args.out), Path(args.images) if args.images else None,
                             overwrite=args.overwrite, triangulate=args.triangulate, progress=bars)
    finally:
        bars.close()
    print(f"Imported {args.source} into the project {out}")
    return 0


def _cmd_cameras(args: argparse.Namespace) -> int:
    from cloudstudio.io.importer import export_cameras
    from cloudstudio.io.project import check_output_file
    if args.format == "transforms":
        check_output_file(Path(args.out), args.force, Path(args.project))
    dest = export_cameras(Path(args.project), Path(args.out), args.format)
    print(f"Wrote the cameras of {args.project} to {dest}")
    return 0


def _add_bench(sub) -> None:
    """`cloudstudio bench ...`: the benchmarks register their own subcommands (bench/cli.py).
    This is the one place the product reaches bench, and only here, when the parser is built; a
    package installed without bench/ simply has no `bench` command."""
    try:
        from cloudstudio.bench.cli import add_parsers
    except ModuleNotFoundError as exc:
        if exc.name not in ("cloudstudio.bench", "cloudstudio.bench.cli"):
            raise
        return
    add_parsers(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cloudstudio", formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EPILOG,
        description="Phone video of a room -> cameras, radiance field, labels, edits and exports.")
    parser.add_argument("--version", action="version", version=f"cloudstudio {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # the defaults live in the stages' own dataclasses and modules (light imports: no torch)
    from cloudstudio.editor.workflow import DEMO_MINUTES
    from cloudstudio.io.capture import CaptureConfig
    from cloudstudio.io.sfm import SfMConfig
    capture, sfm = CaptureConfig(), SfMConfig()

    p = sub.add_parser("ingest", help="video or photo folder -> new project with cameras",
                       description="Pick sharp keyframes from a video (H.264, HEVC, mp4v, VP9 ...) or "
                       "take a folder of photos, find the camera positions (pycolmap) and write a "
                       "project folder.")
    p.add_argument("source", help="a video file or a folder of photos")
    p.add_argument("-o", "--out", required=True, help="project folder to create (must not exist)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing project (only once the new one is complete)")
    p.add_argument("--max-frames", type=int, default=capture.max_frames,
                   help=f"keyframe budget (default {capture.max_frames})")
    p.add_argument("--max-side", type=int, default=capture.max_side, help="working resolution, longest side px")
    p.add_argument("--sfm-side", type=int, default=sfm.max_image_side, help="longest side px used for SIFT")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_ingest)

    p = sub.add_parser("import", help="project from a transforms.json, COLMAP model or LLFF poses",
                       description="Make a project from posed images another tool produced "
                       "(nerfstudio / instant-ngp transforms.json, a COLMAP sparse model folder, or "
                       "LLFF poses_bounds.npy). Its cameras are kept as they are; when it has no sparse points, they are "
                       "triangulated from those cameras (pycolmap) for depth-supervised training.")
    p.add_argument("source", help="transforms.json (or its folder), COLMAP sparse/0 folder, poses_bounds.npy")
    p.add_argument("-o", "--out", required=True, help="project folder to create")
    p.add_argument("--images", help="image folder for COLMAP/LLFF (default: the usual place beside it)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing project")
    tri = p.add_mutually_exclusive_group()
    tri.add_argument("--triangulate", dest="triangulate", action="store_const", const=True, default=None,
                     help="a dataset without sparse points must get them from its cameras (an error if too "
                     "few result); by default they are triangulated when missing and a failure only warns")
    tri.add_argument("--no-triangulate", dest="triangulate", action="store_const", const=False,
                     help="never triangulate sparse points (training then has no depth supervision)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("cameras", help="export a project's cameras (transforms.json or COLMAP)")
    p.add_argument("project", help="project folder")
    p.add_argument("-o", "--out", required=True, help="transforms.json path, or a new folder for COLMAP")
    p.add_argument("--format", choices=("transforms", "colmap"), default="transforms")
    p.add_argument("--force", action="store_true", help="replace an existing transforms.json (never the project's own files)")
    p.set_defaults(func=_cmd_cameras)

    p = sub.add_parser("demo", help="the built-in demo room: cameras, a trained field, exports (no input needed)",
                       description="Render the built-in demo room, find its cameras from the video, train the "
                       "radiance field (cpu-fast) for a few minutes, export a point cloud and a mesh, and open "
                       "the editor on it. A second run reuses what the first one made.")
    p.add_argument("--out", default="cloudstudio-demo", help="folder for the demo (default ./cloudstudio-demo)")
    p.add_argument("--minutes", type=float, default=DEMO_MINUTES,
                   help=f"total training time in minutes (default {DEMO_MINUTES:g}; 0 = cameras only); a second "
                   "run reuses the model and trains only up to that total")
    p.add_argument("--rebuild", action="store_true", help="render and ingest the demo room again")
    p.add_argument("--no-export", action="store_true", help="skip the point cloud and mesh exports")
    p.add_argument("--lang", choices=("en", "es"), default="en", help="editor language (default en)")
    p.add_argument("--no-gui", action="store_true", help="never open a window")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("synth", help="render a synthetic ground-truth room (frames, video, masks)")
    p.add_argument("scene", help="demo, bench-room, or room-<layout>-<seed>")
    p.add_argument("-o", "--out", required=True, help="folder to write")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_synth)

    _add_bench(sub)
    from cloudstudio.nerf.cli_commands import add_parsers as add_nerf
    add_nerf(sub)
    from cloudstudio.nerf.update.cli_commands import add_parsers as add_update
    add_update(sub)
    from cloudstudio.nerf.doctor_cli import add_parsers as add_doctor
    add_doctor(sub)
    from cloudstudio.segmentation.cli_commands import add_parsers as add_segment
    add_segment(sub)
    from cloudstudio.segmentation.export_cli import add_parsers as add_export
    add_export(sub)
    from cloudstudio.editor.edit_cli import add_parsers as add_edit
    add_edit(sub)
    from cloudstudio.editor.session.cli_commands import add_parsers as add_session
    add_session(sub)
    from cloudstudio.editor.ui.cli_commands import add_parsers as add_editor
    add_editor(sub)
    return parser


OWN_CTRL_C = ("host", "join", "edit")  # commands without io.interrupt's deadline


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `cloudstudio` console script; returns the exit status."""
    import os
    # Idle OpenMP threads must sleep, not spin: spinning made Open3D's TSDF integration ~130x
    # slower on a loaded 2-core machine (measured in segmentation). Set before torch/open3d load.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    from cloudstudio.io.errors import UserError
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] | None = getattr(args, "func", None)
    if func is None:  # bare `cloudstudio`: the editor on a desktop, the help text in a terminal
        if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
            code = _open_editor(None)
            if code != 2:  # 2: no window could open after all
                return code
        parser.print_help()
        return 0
    from cloudstudio.io.interrupt import install as stop_on_ctrl_c
    # Ctrl-C: exit 130 within 3 s, whatever the command is doing; the sessions and the editor
    # run until the user stops them and take their own time to say goodbye
    deadline = contextlib.nullcontext() if args.command in OWN_CTRL_C else stop_on_ctrl_c()
    try:
        with deadline:
            return func(args)
    except UserError as exc:
        print(f"\nError: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nCancelled. Nothing half-finished was left behind.", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
