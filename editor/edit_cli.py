"""`cloudstudio objects` and `cloudstudio object`: list a project's objects, delete one, undo, redo,
history (editor.object_edits does the work; ``add_parsers(subparsers)`` adds both commands).

objects PROJECT [--json] [--all]: id, class, name, centre, size (capture units) and support of
every labelled object (``--all``: floor, walls and ceiling too).
object PROJECT delete ID [--steps N] [--seconds S] [--device D]: delete the object from the field
(its targets, then the masked re-optimisation within the budget) and from the labels; prints what
changed and how long the re-optimisation took. object PROJECT undo | redo | history.
Heavy imports (torch, cv2) happen inside the commands so `--help` stays instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser("objects", help="list a segmented project's objects (id, class, name, centre, size, support)")
    p.add_argument("project", help="project folder with labels (`cloudstudio segment`)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--all", action="store_true", help="include the floor, walls and ceiling")
    p.set_defaults(func=cmd_objects)

    p = sub.add_parser("object", help="edit one object of a project: delete it, undo, redo, history",
                       description="Edit the room: `delete ID` removes an object from the radiance field (its "
                       "hole filled with what other views saw behind it, else the floor / wall / table "
                       "planes, then a short re-optimisation of the changed pixels) and from the labels. "
                       "Every edit is kept with its own model; undo and redo switch models, never retrain.")
    p.add_argument("project", help="trained and segmented project folder")
    ops = p.add_subparsers(dest="op", metavar="OP", required=True)
    d = ops.add_parser("delete", help="delete object ID")
    d.add_argument("id", type=int, help="object id (see `cloudstudio objects`)")
    from cloudstudio.nerf.edit.reoptimise import ReoptConfig  # light: dataclasses and torch-free names only
    cfg = ReoptConfig()
    d.add_argument("--steps", type=int, default=cfg.max_steps,
                   help=f"re-optimisation steps at most (default {cfg.max_steps})")
    d.add_argument("--seconds", type=float, default=cfg.max_seconds,
                   help=f"re-optimisation time budget in seconds (default {cfg.max_seconds:g})")
    d.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress lines")
    ops.add_parser("undo", help="undo the newest edit (restores the model before it, no training)")
    ops.add_parser("redo", help="redo the most recently undone edit")
    h = ops.add_parser("history", help="the applied and undone edits")
    h.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_object)


def cmd_objects(args: argparse.Namespace) -> int:
    from cloudstudio.editor.object_edits import _open, object_rows
    from cloudstudio.segmentation.object_export import load_labels

    _open(args.project)  # labels in line with the edits
    rows = object_rows(load_labels(args.project), include_stuff=args.all)
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("No objects in the labels.")
        return 0
    fmt = "{:>4}  {:<8} {:<18} {:>22} {:>20}  {}"
    print(fmt.format("id", "class", "name", "centre (x y z)", "size (x y z)", "support"))
    for r in rows:
        print(fmt.format(r["id"], r["class"], r["name"][:18], " ".join(f"{v:6.2f}" for v in r["centre"]),
                         " ".join(f"{v:5.2f}" for v in r["size"]), r["support"] or "-"))
    return 0


def _progress(quiet: bool):
    if quiet:
        return None
    last = {}

    def tell(stage: str, done: float, total: float) -> None:
        label = "Finding the hole's depth and colour: view" if stage == "targets" else "Re-optimising: step"
        step = max(1.0, total / 20)  # about twenty lines a stage
        if done < total and done - last.get(stage, -step) < step:
            return
        last[stage] = done
        print(f"{label} {int(done)}/{int(total)}", file=sys.stderr, flush=True)

    return tell


def cmd_object(args: argparse.Namespace) -> int:
    from cloudstudio.editor import object_edits as oe
    from cloudstudio.io.errors import InputError

    project = Path(args.project)
    if args.op == "delete":
        import torch

        from cloudstudio.nerf.edit.reoptimise import ReoptConfig

        if args.steps < 1 or not (0 < args.seconds <= 3600):
            raise InputError(f"--steps must be at least 1 and --seconds in (0, 3600]; got {args.steps}, "
                             f"{args.seconds}.", "Use e.g. --steps 400 --seconds 90.")
        torch.set_num_threads(min(2, torch.get_num_threads()))
        out = oe.delete_object(project, args.id, ReoptConfig(max_steps=args.steps, max_seconds=args.seconds),
                               args.device, _progress(args.quiet))
        r = out.report
        print(f"Deleted object {args.id} ({out.name}): {r['changed_pixels']} pixels changed in {r['views']} "
              f"training views (depth: {r['depth_from_surface']} from other views' surface, "
              f"{r['depth_from_planes']} from planes; colour: {r['colour_reprojected']} from other views, "
              f"{r['colour_inpainted']} inpainted).")
        print(f"Re-optimised in {r['reopt_seconds']:.1f} s ({r['reopt_steps']} steps, stopped: {r['reopt_stop']}); "
              f"targets {r['targets_seconds']:.1f} s; {out.seconds:.1f} s in all. Model: {out.record.checkpoint}")
        return 0
    if args.op == "undo":
        print(f"Undid: {oe.undo(project)} (the model before it is shown again).")
        return 0
    if args.op == "redo":
        print(f"Redid: {oe.redo(project)}.")
        return 0
    rows = oe.history(project)
    if getattr(args, "json", False):
        print(json.dumps(rows, indent=2))
        return 0
    if not rows:
        print("No edits.")
    for r in rows:
        idx = f"{r['index']:3d}" if r["index"] is not None else "  -"
        extra = f", re-optimised {r['reopt_seconds']:.1f} s" if r.get("reopt_seconds") is not None else ""
        print(f"{idx}  {r['op']} object {r['object']}{' (' + r['name'] + ')' if r.get('name') else ''}  "
              f"[{r['state']}{extra}]")
    return 0
