"""`cloudstudio bench edit`: delete an object from a trained synthetic room, scored against the
generator's ground truth of the room without it (io.synthetic.render_edited).

A scene is rendered by name ("room-<layout>-<seed>", 320x240 unless ``--size``), its field trained
or resumed in ``--work`` (bench.panoptic.train_room: cpu-fast, ``--minutes`` / ``--max-steps`` in
total, so a rerun does not retrain), segmented from the field (segmentation.labelling, the
`segment` defaults), and the bench's object (``--object NAME``, default per layout below) is
matched to the labelled segment holding most of its ground-truth box's label samples. The delete
is the product's (nerf.edit.delete.delete_from_field with editor.object_edits.delete_region), from
targets to the re-optimised field; "seconds" is that apply time.

Scoring on the TEST views that see the object (ground-truth instance mask of the unedited room):
"inside" = the object's pixels there; psnr_inside = edited field vs the ground truth without the
object, psnr_inside_unedited = the field before the edit vs the same ground truth (what doing
nothing scores), depth_abs_rel_inside = median |z - z_gt| / z_gt of the edited field there;
"outside" = the pixels beyond the object's mask grown by 8 px: psnr_outside_before (field before
vs ground truth), psnr_outside_after (edited field vs ground truth without the object),
drift_outside_db = before - after. "sweep": psnr_inside (and seconds) at re-optimisation step
budgets, measured along the one run (``--no-sweep`` leaves it out); its renders are not counted in
the sweep's seconds but do count against ``--reopt-seconds`` (the run's own clock).

JSON keys (read by scripted checks): scene, op, object, segment, psnr_inside, psnr_inside_unedited,
depth_abs_rel_inside, psnr_outside_before, psnr_outside_after, drift_outside_db, silhouette_iou
(None for delete), seconds, peak_rss_gb, train, apply, sweep, test_views, loadavg (+ machine).
Only ``--op delete`` exists yet.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

DEFAULT_OBJECT = {"living": "chair_east", "bedroom": "chair", "touching": "side_table", "table_top": "box_0",
                  "chair_under_table": "chair_out", "shelf_wall": "table"}
SWEEP_STEPS = (25, 50, 100, 200)
GROW_OUTSIDE_PX = 8


def add_parser(bsub) -> None:
    b = bsub.add_parser("edit", help="delete an object from a trained room, scored against the ground truth")
    b.add_argument("--scene", required=True, help="room-<layout>-<seed>")
    b.add_argument("--op", choices=("delete",), default="delete", help="the edit (only delete so far)")
    b.add_argument("--object", default=None, help="ground-truth object name (default: per layout)")
    b.add_argument("--minutes", type=float, default=5.0, help="training budget of the field (default 5)")
    b.add_argument("--max-steps", type=int, default=None, help="training steps at most (a quick check)")
    b.add_argument("--reopt-steps", type=int, default=None, help="re-optimisation steps (default ReoptConfig's)")
    b.add_argument("--reopt-seconds", type=float, default=None, help="re-optimisation time budget")
    b.add_argument("--lr", type=float, default=None, help="re-optimisation learning rate (default ReoptConfig's)")
    b.add_argument("--changed-fraction", type=float, default=None,
                   help="share of each batch drawn from the changed pixels (default ReoptConfig's)")
    b.add_argument("--reopt", action="append", default=[], metavar="FIELD=VALUE",
                   help="set a nerf.edit.reoptimise.ReoptConfig field (repeatable), e.g. depth_mult=0")
    b.add_argument("--warm-adam", action="store_true",
                   help="re-optimise with the training's optimiser (its moments and schedule) instead of a "
                        "fresh Adam at --lr (the product's choice)")
    b.add_argument("--size", type=int, nargs=2, default=(320, 240), metavar=("W", "H"))
    b.add_argument("--test-views", type=int, default=4, help="score on at most this many test views")
    b.add_argument("--no-sweep", action="store_true", help="no budget sweep")
    b.add_argument("--work", default=None, help="keep the scene, field and labels here (reused next time)")
    b.add_argument("--json", default=None, help="output JSON (default bench/results/edit-<scene>-<op>.json)")
    b.set_defaults(func=main)


def _psnr(a, b, mask) -> float | None:
    import numpy as np

    from cloudstudio.nerf.evaluate import psnr_from_mse

    return None if not mask.any() else round(psnr_from_mse(float(np.mean((a[mask] - b[mask]) ** 2))), 3)


def match_segment(scene, aabb) -> int:
    """The thing segment with the most label samples inside the ground-truth box ``aabb`` (2, 3)."""
    import numpy as np

    lo, hi = np.asarray(aabb) - 0.02, np.asarray(aabb)[1] + 0.02
    best, count = 0, 0
    for s in scene.things():
        p = scene.points(s.id)
        n = int((((p >= lo[0]) & (p <= hi)).all(1)).sum())
        if n > count:
            best, count = s.id, n
    if not best:
        raise SystemExit("no labelled object lies in the ground-truth object's box")
    return best


def _test_cases(scene_dir: Path, gt_id: int, n: int):
    """[(index, intr, c2w, truth views (rgb, z, inst) with and without the object)] of up to n
    test views whose ground truth shows the object."""
    import numpy as np

    from cloudstudio.io.cameras import Intrinsics
    from cloudstudio.io.synthetic import Remove, render_edited, render_views, room_from_gt

    gt = json.loads((scene_dir / "gt.json").read_text())
    room = room_from_gt(scene_dir / "gt.json")
    intr = Intrinsics.from_dict(gt["intrinsics"])
    c2w = np.asarray(gt["c2w"])[gt["test_indices"]]
    before = render_views(room, c2w, intr)
    seen = [k for k in range(len(c2w)) if (before.instance[k] == gt_id).sum() > 20]
    seen = sorted(seen, key=lambda k: -(before.instance[k] == gt_id).sum())[:n]
    after = render_edited(room, c2w[seen], intr, Remove(gt_id))
    return intr, [(c2w[k], before.instance[k] == gt_id, after.rgb[j].astype(np.float32) / 255, after.depth[j],
                   before.rgb[k].astype(np.float32) / 255) for j, k in enumerate(seen)]


def _score(tm, intr, cases) -> dict:
    import cv2
    import numpy as np

    from cloudstudio.io.geometry import distance_to_z
    from cloudstudio.nerf.render_api import render_view

    out = {"inside": [], "outside": [], "depth": []}
    for c2w, mask, rgb_edit, z_edit, _rgb in cases:
        v = render_view(tm, intr, c2w)
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((2 * GROW_OUTSIDE_PX + 1,) * 2, np.uint8)) > 0
        out["inside"].append((v.rgb, rgb_edit, mask))
        out["outside"].append((v.rgb, rgb_edit, ~grown))
        z = distance_to_z(v.depth, intr)
        ok = mask & (z_edit > 0)
        out["depth"].append(np.abs(z[ok] - z_edit[ok]) / z_edit[ok])
    return out


def _pooled(pairs) -> float | None:
    import numpy as np

    a = np.concatenate([p[0][p[2]] for p in pairs]) if pairs else np.zeros((0, 3))
    b = np.concatenate([p[1][p[2]] for p in pairs]) if pairs else np.zeros((0, 3))
    return _psnr(a, b, np.ones(len(a), bool))


def main(args) -> int:
    import copy
    import dataclasses
    import resource

    import numpy as np
    import torch

    from cloudstudio.bench.panoptic import train_room
    from cloudstudio.editor.object_edits import delete_region
    from cloudstudio.io.synthetic import named_scene, write_scene
    from cloudstudio.nerf.data import RayDataset, load_project_scene
    from cloudstudio.nerf.edit.delete import delete_from_field
    from cloudstudio.nerf.edit.reoptimise import ReoptConfig
    from cloudstudio.nerf.render_api import TrainedModel
    from cloudstudio.segmentation.labelling import make_source, run_segment, segment_config

    torch.set_num_threads(min(2, torch.get_num_threads()))
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    cfg = named_scene(args.scene)
    name = args.object or DEFAULT_OBJECT.get(cfg.layout)
    work = Path(args.work or tempfile.mkdtemp(prefix="cloudstudio-bench-edit-"))
    scene_dir = work / args.scene
    if not (scene_dir / "gt.json").is_file():
        write_scene(scene_dir, args.scene, width=args.size[0], height=args.size[1], overwrite=True)
    gt = json.loads((scene_dir / "gt.json").read_text())
    obj = next((o for o in gt["objects"] if o["name"] == name), None)
    if obj is None:
        raise SystemExit(f"{args.scene} has no object {name!r}; one of {[o['name'] for o in gt['objects']]}")
    train = train_room(scene_dir, args.minutes, log=log, max_steps=args.max_steps)
    labels_dir = scene_dir / "labels"
    if not (labels_dir / "segments.json").is_file():
        t = time.perf_counter()
        labels, _times = run_segment(make_source(scene_dir, "room"), "room", segment_config())
        labels.save(scene_dir)
        log(f"segmented in {time.perf_counter() - t:.1f} s")
    from cloudstudio.segmentation.scene import PanopticScene

    labels = PanopticScene.load(scene_dir)
    seg = match_segment(labels, obj["aabb"])
    intr, cases = _test_cases(scene_dir, obj["id"], args.test_views)
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.edit.reoptimise import warm_optimizers

    state = ckpt.load_checkpoint(scene_dir / "model")
    tm = TrainedModel.from_state(state, torch.device("cpu"), str(scene_dir / "model"))
    optimizers = warm_optimizers(tm.model, state) if args.warm_adam else None
    base = copy.deepcopy(tm.model.state_dict())
    sc = load_project_scene(scene_dir)
    data = RayDataset(sc, sc.train_indices, tm.to_model)
    before = _score(tm, intr, cases)
    reopt = ReoptConfig()
    reopt.max_steps = args.reopt_steps or reopt.max_steps
    reopt.max_seconds = args.reopt_seconds or reopt.max_seconds
    reopt.lr = args.lr or reopt.lr
    reopt.changed_fraction = args.changed_fraction or reopt.changed_fraction
    for item in args.reopt:
        key, _, value = item.partition("=")
        if not hasattr(reopt, key) or key.startswith("_"):
            raise SystemExit(f"--reopt {item}: ReoptConfig has no field {key!r}")
        setattr(reopt, key, type(getattr(reopt, key) or 0.0)(value))
    sweep, budgets = [], [s for s in SWEEP_STEPS if s < reopt.max_steps] if not args.no_sweep else []
    t0 = time.perf_counter()
    paused = [0.0]

    def on_progress(stage, done, total):  # the sweep scores along the run, its time not counted
        if stage == "reoptimise" and int(done) in budgets:
            tp = time.perf_counter()
            inside = _score(tm, intr, cases)["inside"]  # eval renders; the training mode comes back
            sweep.append({"reopt_steps": int(done), "psnr_inside": _pooled(inside),
                          "seconds": round(tp - t0 - paused[0], 1)})
            paused[0] += time.perf_counter() - tp

    report, _targets = delete_from_field(tm.model, data, delete_region(labels, seg), reopt, tm.step, on_progress,
                                         optimizers=optimizers)
    seconds = time.perf_counter() - t0 - paused[0]
    after = _score(tm, intr, cases)
    sweep.append({"reopt_steps": report.reopt.steps, "psnr_inside": _pooled(after["inside"]),
                  "seconds": round(seconds, 1)})
    tm.model.load_state_dict(base)
    out_b, out_a = _pooled(before["outside"]), _pooled(after["outside"])
    depth = np.concatenate(after["depth"]) if after["depth"] else np.zeros(0)
    rec = {"scene": args.scene, "op": args.op, "object": name, "segment": seg,
           "psnr_inside": _pooled(after["inside"]), "psnr_inside_unedited": _pooled(before["inside"]),
           "depth_abs_rel_inside": round(float(np.median(depth)), 4) if len(depth) else None,
           "psnr_outside_before": out_b, "psnr_outside_after": out_a,
           "drift_outside_db": None if out_b is None or out_a is None else round(out_b - out_a, 3),
           "silhouette_iou": None, "seconds": round(seconds, 1),
           "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),
           "train": train, "apply": report.to_dict(), "reopt": dataclasses.asdict(reopt),
           "optimiser": "fresh adam" if optimizers is None else "training's (warm)", "sweep": sweep,
           "test_views": len(cases)}
    load = Path("/proc/loadavg")
    rec["loadavg"] = load.read_text().split()[:3] if load.is_file() else []
    print(json.dumps({k: v for k, v in rec.items() if k not in ("train", "apply", "sweep")}, indent=1))
    results = Path(__file__).resolve().parent / "results"
    path = Path(args.json) if args.json else results / f"edit-{args.scene}-{args.op}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine

    path.write_text(json.dumps(with_machine(rec), indent=2, default=float) + "\n")
    log(f"wrote {path}")
    return 0
