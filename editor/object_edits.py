"""Object edits on a project: apply a delete, undo, redo, history (what `cloudstudio object` and
the editor call). It sits in editor/ because it joins the edit records (editor.commands), the
labels (segmentation) and the field (nerf.edit).

On disk, beside the base model (PROJECT/model, never written here)::

    PROJECT/edits/base/labels/          the labels before the first edit (segments.json, field.npz)
    PROJECT/edits/0001-delete-7/        one folder per applied edit, written whole (io.atomic_dir):
        checkpoint.pt                   the edited field (a state file: nerf.checkpoint)
        labels/                         the labels after the edit (the deleted segment gone)
        edit.json                       what the apply measured (DeleteReport.to_dict)

project.json: "edits" (editor.commands: the applied records, each with its "checkpoint") and
"edits_redo" (the undone records, next to redo last, so redo works across CLI runs).
PROJECT/labels/ always mirrors the top record's labels (or the base); it is brought in line at
the start of every command here, so a crash between the commit and the copy heals itself.

Commit point: project.json's save. A crash before it leaves an orphan edit folder (ignored, and
replaced by the next apply of that number) and the project at its last complete edit; after it,
only the labels copy is left, done by the next command. Undo and redo move records between the
two lists and copy labels: no training, the checkpoint before the edit is loaded as it was saved,
so the render is bit-exact. The project lock (io.project.project_lock) is held throughout, so an
edit and a training of the same project refuse each other.
Thread affinity: the caller's thread (the editor runs it in its job worker).
"""

from __future__ import annotations

import json
import re
import shutil
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudstudio.editor.commands import (DeleteObject, EditStack, load_edits, record_from_json, record_to_json,
                                         store_edits)
from cloudstudio.io.errors import InputError

EDITS_DIR, BASE = "edits", "base"
REDO_KEY = "edits_redo"
LABEL_FILES = ("segments.json", "field.npz")
SUPPORT_GAP = 0.05  # capture units: an object's bottom this close to a surface's top rests on it


class EditCancelled(Exception):
    """The re-optimisation was cancelled; nothing was written."""


@dataclass
class EditOutcome:
    record: DeleteObject
    name: str
    report: dict
    seconds: float


# ---------------------------------------------------------------- labels -> geometry

def fit_plane(points: np.ndarray, inside: np.ndarray):
    """nerf.edit.targets.Plane through points (K, 3) (least squares), normal towards ``inside``."""
    from cloudstudio.nerf.edit.targets import Plane

    c = points.mean(0)
    n = np.linalg.svd(points - c, full_matrices=False)[2][2]
    if (inside - c) @ n < 0:
        n = -n
    return Plane(n, float(-n @ c))


def _support(scene, seg_id: int, floor_h: float | None):
    """(name, top height, box) of what object ``seg_id`` rests on: the floor, another object whose
    top is within SUPPORT_GAP of its bottom under its centre, or (None, None, None)."""
    up = scene.up / np.linalg.norm(scene.up)
    box = scene.bbox(seg_id)
    bottom = float(np.min(scene.points(seg_id) @ up))
    if floor_h is not None and abs(bottom - floor_h) <= SUPPORT_GAP:
        return "floor", floor_h, None
    centre = box.mean(0)
    for s in scene.things():
        if s.id == seg_id or not len(scene.points(s.id)):
            continue
        other = scene.bbox(s.id)
        top = float(np.max(scene.points(s.id) @ up))
        under = ((centre[:2] >= other[0, :2]) & (centre[:2] <= other[1, :2])).all()
        if under and abs(bottom - top) <= SUPPORT_GAP:
            return s.name, top, other
    return None, None, None


def _floor_height(scene) -> float | None:
    up = scene.up / np.linalg.norm(scene.up)
    floor = [s.id for s in scene.segments.values() if s.cls == 1 and len(scene.points(s.id))]
    return float(np.median(np.concatenate([scene.points(k) for k in floor]) @ up)) if floor else None


def delete_region(scene, seg_id: int):
    """nerf.edit.targets.DeleteRegion of segment ``seg_id``: its box, the labels' lookup, the
    fused surface without it, planes of every floor / wall / ceiling segment and of the top of
    what it rests on (limited to that object's footprint)."""
    from cloudstudio.nerf.edit.targets import DeleteRegion, Plane

    f = scene.field
    inside = f.points.mean(0)
    planes = []
    for s in scene.segments.values():
        pts = scene.points(s.id)
        if s.cls in (1, 2, 3) and len(pts) >= 50:
            pl = fit_plane(pts, inside)
            planes.append(Plane(pl.normal, pl.offset, None, s.name))
    name, top, box = _support(scene, seg_id, _floor_height(scene))
    if box is not None:
        up = scene.up / np.linalg.norm(scene.up)
        ext = box.copy()
        planes.append(Plane(up, -top, ext, name))
    own = f.segment == seg_id
    return DeleteRegion(scene.bbox(seg_id), seg_id, f.lookup, f.points[~own & (f.segment > 0)], f.points[f.segment > 0],
                        planes, f.voxel, f.points[own])


def object_rows(scene, include_stuff: bool = False) -> list[dict]:
    """The objects of the labels: id, class (name), name, centre (3,), size (3,) of the box,
    support ("floor", another object's name, or None), in id order."""
    from cloudstudio.segmentation.scene import CLASS_NAMES

    floor_h = _floor_height(scene)
    rows = []
    for s in sorted(scene.segments.values(), key=lambda s: s.id):
        if (not s.thing and not include_stuff) or not len(scene.points(s.id)):
            continue
        box = scene.bbox(s.id)
        rows.append({"id": s.id, "class": CLASS_NAMES.get(s.cls, "?"), "name": s.name,
                     "centre": [round(float(v), 3) for v in box.mean(0)],
                     "size": [round(float(v), 3) for v in box[1] - box[0]],
                     "support": _support(scene, s.id, floor_h)[0] if s.thing else None})
    return rows


# ---------------------------------------------------------------- the stack on disk

def _stack(project) -> EditStack:
    done = load_edits(project)
    raw = project.doc.get(REDO_KEY, [])
    try:
        undone = tuple(record_from_json(r) for r in raw) if isinstance(raw, list) else ()
    except (ValueError, TypeError):
        undone = ()  # a damaged redo list only loses redo
    return EditStack(done.done, undone)


def _store(project, stack: EditStack) -> None:
    store_edits(project, stack)
    project.doc[REDO_KEY] = [record_to_json(r) for r in stack.undone]


def _labels_source(root: Path, stack: EditStack) -> Path | None:
    rel = stack.checkpoint
    if rel is not None:
        return (root / rel).parent / "labels"
    base = root / EDITS_DIR / BASE / "labels"
    return base if base.is_dir() else None


def sync_labels(root: Path, stack: EditStack, restore_base: bool = False) -> None:
    """Make PROJECT/labels the labels of the top applied record, file by file, atomically; with
    no edit applied, the base labels only when ``restore_base`` (an undo of the first edit): a
    `cloudstudio segment` run after undoing every edit is the user's and stays."""
    from cloudstudio.io.atomic import atomic_write_bytes

    if stack.checkpoint is None and not restore_base:
        return
    src = _labels_source(root, stack)
    if src is None:
        return
    for name in LABEL_FILES:
        data = (src / name).read_bytes()
        dest = root / "labels" / name
        if not dest.is_file() or dest.read_bytes() != data:
            dest.parent.mkdir(exist_ok=True)
            atomic_write_bytes(dest, data)


def _next_folder(root: Path, record: DeleteObject) -> str:
    numbers = [int(m.group(1)) for p in (root / EDITS_DIR).glob("*") if (m := re.match(r"(\d{4})-", p.name))]
    return f"{max(numbers, default=0) + 1:04d}-{record.op}-{record.object_id}"


def _open(project: Path | str):
    from cloudstudio.io.project import Project

    proj = Project.open(project)
    stack = _stack(proj)
    sync_labels(proj.root, stack)
    return proj, stack


# ---------------------------------------------------------------- commands

def _load_field(root: Path, device: str):
    """(state dict, TrainedModel, RayDataset) of the model the project shows now."""
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.data import RayDataset, load_project_scene
    from cloudstudio.nerf.edit.active import active_checkpoint
    from cloudstudio.nerf.export import require_model
    from cloudstudio.nerf.render_api import TrainedModel
    from cloudstudio.nerf.trainer import TrainConfig, resolve_device

    require_model(root)
    path = active_checkpoint(root) or root / "model" / ckpt.CHECKPOINT_NAME
    dev = resolve_device(device)
    state = ckpt.load_state_file(path, map_location=str(dev))
    tm = TrainedModel.from_state(state, dev, str(path))
    cfg = TrainConfig.from_json(state["config_json"], str(path))
    scene = load_project_scene(root)
    data = RayDataset(scene, scene.train_indices, tm.to_model, cfg.image_scale)
    if len(data) != int(state["num_images"]):
        from cloudstudio.io.errors import ProjectError
        raise ProjectError(f"The model '{path}' was trained on {state['num_images']} views, the project has "
                           f"{len(data)} now.", "Train the project again before editing it.")
    return state, tm, data


def delete_object(project: Path | str, seg_id: int, cfg=None, device: str = "cpu",
                  progress: Callable[[str, float, float], None] | None = None,
                  cancel: threading.Event | None = None) -> EditOutcome:
    """Delete labelled object ``seg_id`` from PROJECT's field and labels (module docstring).
    InputError for an unknown id, stuff, an object already deleted, no labels or no model;
    ProjectBusy while another process trains or edits it; EditCancelled when ``cancel`` stops
    the re-optimisation (nothing written)."""
    import time

    from cloudstudio.io.atomic import atomic_dir, atomic_write_json
    from cloudstudio.io.project import project_lock
    from cloudstudio.nerf import checkpoint as ckpt
    from cloudstudio.nerf.edit.delete import delete_from_field
    from cloudstudio.nerf.edit.reoptimise import ReoptConfig
    from cloudstudio.segmentation.object_export import check_object, load_labels

    if isinstance(seg_id, bool) or not isinstance(seg_id, (int, np.integer)):
        raise InputError(f"The object id {seg_id!r} is not a whole number.", "Use an id from `cloudstudio objects`.")
    seg_id = int(seg_id)
    t0 = time.perf_counter()
    root = Path(project)
    with project_lock(root, f"object delete {seg_id}"):
        proj, stack = _open(root)
        record = DeleteObject(seg_id)
        reason = record.why_not(stack.scene())
        if reason:
            raise InputError(f"Cannot delete: {reason}.", "See `cloudstudio object PROJECT history`.")
        scene = load_labels(root)
        check_object(scene, seg_id)
        seg = scene.segment(seg_id)
        if not seg.thing:
            raise InputError(f"Segment {seg_id} ({seg.name}) is part of the room, not an object.",
                             "Only objects can be deleted; see `cloudstudio objects`.")
        state, tm, data = _load_field(root, device)
        region = delete_region(scene, seg_id)
        with proj.stage("edit") as rec:  # a fresh Adam: it drifts less (nerf/edit/reoptimise.py)
            report, _targets = delete_from_field(tm.model, data, region, cfg or ReoptConfig(), tm.step, progress,
                                                 cancel)
            if report.reopt.reason == "cancelled":
                raise EditCancelled("the re-optimisation was cancelled; the project is unchanged")
            folder = _next_folder(root, record)
            base = root / EDITS_DIR / BASE
            (root / EDITS_DIR).mkdir(exist_ok=True)
            if stack.checkpoint is None:  # the labels before any edit (a new segment run included)
                with atomic_dir(base, replace=True) as tmp:
                    scene.save(tmp)
            after = load_labels(root)
            after.field.segment[after.field.segment == seg_id] = 0
            keep = after.field.segment > 0
            after.field.points, after.field.segment = after.field.points[keep], after.field.segment[keep]
            del after.segments[seg_id]
            after._sync()
            edited = {k: v for k, v in state.items() if k in ("config_json", "num_images", "to_model", "step",
                                                                "scene_fit", "train_seconds")}
            edited["model"] = {k: v.detach().cpu() if hasattr(v, "detach") else v
                               for k, v in tm.model.state_dict().items()}
            edited["edit"] = {"op": "delete", "object": seg_id, "report": report.to_dict()}
            with atomic_dir(root / EDITS_DIR / folder, replace=True) as tmp:
                ckpt.save_state_file(tmp / ckpt.CHECKPOINT_NAME, edited)
                after.save(tmp)
                atomic_write_json(tmp / "edit.json", {"op": "delete", "object": seg_id, "name": seg.name,
                                                      **report.to_dict()})
            rel = f"{EDITS_DIR}/{folder}/{ckpt.CHECKPOINT_NAME}"
            dropped = stack.undone
            new = EditStack(stack.done, ()).do(record).with_checkpoint(rel)
            rec.update({"op": "delete", "object": seg_id, **report.to_dict()})
            _store(proj, new)  # last: the stage's save is the commit
        sync_labels(root, new)
        for r in dropped:  # the redo list is gone: so are its models
            if r.checkpoint:
                shutil.rmtree((root / r.checkpoint).parent, ignore_errors=True)
    return EditOutcome(new.done[-1], seg.name, report.to_dict(), time.perf_counter() - t0)


def undo(project: Path | str) -> str:
    """Pop the newest applied edit (its checkpoint stays for redo); -> what was undone."""
    from cloudstudio.io.project import project_lock

    root = Path(project)
    with project_lock(root, "object undo"):
        proj, stack = _open(root)
        if not stack.can_undo:
            raise InputError("There is no edit to undo.", "See `cloudstudio object PROJECT history`.")
        new = stack.undo()
        _store(proj, new)
        proj.save()
        sync_labels(root, new, restore_base=True)
    return _describe(stack.done[-1])


def redo(project: Path | str) -> str:
    """Apply the most recently undone edit again from its saved checkpoint; -> what was redone."""
    from cloudstudio.io.project import project_lock

    root = Path(project)
    with project_lock(root, "object redo"):
        proj, stack = _open(root)
        if not stack.can_redo:
            raise InputError("There is no undone edit to redo.", "See `cloudstudio object PROJECT history`.")
        record = stack.undone[-1]
        if not record.checkpoint or not (root / record.checkpoint).is_file():
            raise InputError(f"The saved model of '{_describe(record)}' is missing.",
                             "Apply the edit again instead of redoing it.")
        new = stack.redo()
        _store(proj, new)
        proj.save()
        sync_labels(root, new)
    return _describe(record)


def history(project: Path | str) -> list[dict]:
    """[{index, op, object, checkpoint, state "applied" | "undone", seconds}] oldest first, the
    undone ones (next to redo first) after."""
    proj, stack = _open(project)
    rows = []
    for i, r in enumerate(stack.done):
        rows.append({"index": i + 1, **record_to_json(r), "state": "applied", **_measured(proj.root, r)})
    for r in reversed(stack.undone):
        rows.append({"index": None, **record_to_json(r), "state": "undone", **_measured(proj.root, r)})
    return rows


def _measured(root: Path, record) -> dict:
    if not record.checkpoint:
        return {}
    try:
        d = json.loads(((root / record.checkpoint).parent / "edit.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return {"name": d.get("name"), "reopt_seconds": d.get("reopt_seconds"), "changed_pixels": d.get("changed_pixels")}


def _describe(record) -> str:
    return f"{record.op} object {record.object_id}"
