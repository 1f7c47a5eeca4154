"""Deleting an object from a trained project end to end (editor.object_edits, the CLI): a tiny field
of a small synthetic living room (tests/helpers: tiny_config, labels from the generator's exact
geometry), the chair deleted, its box emptied, the rest of the room kept, undo bit-exact, bad
input and a crash changing nothing."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import time

import numpy as np
import pytest
import torch
from cloudstudio.editor import object_edits as oe
from cloudstudio.io.errors import InputError
from cloudstudio.io.project import ProjectBusy
from cloudstudio.nerf.edit.reoptimise import ChangedPixels, ReoptConfig
from cloudstudio.nerf.edit.targets import box_rectangle
from cloudstudio.nerf.evaluate import psnr_from_mse
from helpers.edit_rooms import trained_room

CHAIR = 2  # chair_east of room-living-1, standing on the floor
STEPS = ReoptConfig(max_steps=40, max_seconds=120, empty_batch=1024)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A trained, labelled project (never changed: tests edit copies)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    torch.set_num_threads(min(2, torch.get_num_threads()))
    return trained_room(tmp_path_factory.mktemp("edit"))[1]


@pytest.fixture()
def project(trained, tmp_path):
    dest = tmp_path / "p"
    shutil.copytree(trained, dest)
    return dest


def _renders(project, views: int = 6):
    from cloudstudio.nerf.export import load_trained, project_cameras
    from cloudstudio.nerf.render_api import render_view

    tm = load_trained(project, "cpu")
    cams = project_cameras(project, views)
    return tm, cams, [render_view(tm, intr, c2w) for intr, c2w in cams]


def _object_density(tm, points) -> float:
    """Median field density at an object's labelled surface samples (K, 3) more than 3 cm above
    the floor (model frame density, capture-frame points)."""
    p = points[points[:, 2] > 0.03] @ tm.to_model[:3, :3].T + tm.to_model[:3, 3]
    with torch.no_grad():
        return float(tm.model.field.density(torch.from_numpy(p).float())[0].median())


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_delete_empties_the_box_keeps_the_rest_and_the_labels_follow(project) -> None:
    from cloudstudio.segmentation.object_export import load_labels

    labels = load_labels(project)
    box, chair = labels.bbox(CHAIR), labels.points(CHAIR)
    base_model = _digest(project / "model" / "checkpoint.pt")
    tm0, cams, before = _renders(project)
    dens0 = _object_density(tm0, chair)
    out = oe.delete_object(project, CHAIR, STEPS)
    assert out.report["changed_pixels"] > 300 and out.report["reopt_steps"] == STEPS.max_steps
    tm1, _cams, after = _renders(project)
    dens1 = _object_density(tm1, chair)
    assert dens1 < 0.2 * dens0, (dens0, dens1)
    # drift: the pixels away from the chair's box (grown by 8 px) barely change
    mse = []
    for (intr, c2w), b, a in zip(cams, before, after):
        keep = np.ones((intr.height, intr.width), bool)
        rect = box_rectangle(box, intr, c2w, margin=8)
        if rect is not None:
            keep[rect[0]:rect[1], rect[2]:rect[3]] = False
        mse.append(((a.rgb - b.rgb)[keep] ** 2).mean())
    assert psnr_from_mse(float(np.mean(mse))) > 30.0, psnr_from_mse(float(np.mean(mse)))
    # the base model is untouched; the edit has its own checkpoint, recorded in project.json
    assert _digest(project / "model" / "checkpoint.pt") == base_model
    doc = json.loads((project / "project.json").read_text())
    assert doc["edits"] == [{"op": "delete", "object": CHAIR, "checkpoint": out.record.checkpoint}]
    assert (project / out.record.checkpoint).is_file() and doc["stages"]["edit"]["ok"]
    assert CHAIR not in load_labels(project).segments
    assert CHAIR not in [r["id"] for r in oe.object_rows(load_labels(project))]


def test_undo_restores_the_pre_edit_render_bit_exactly_and_redo_the_edit(project) -> None:
    labels = {n: (project / "labels" / n).read_bytes() for n in oe.LABEL_FILES}
    _tm, _cams, before = _renders(project)
    oe.delete_object(project, CHAIR, ReoptConfig(max_steps=5))
    _tm, _cams, edited = _renders(project)
    assert not np.array_equal(edited[0].rgb, before[0].rgb) or not np.array_equal(edited[3].rgb, before[3].rgb)
    t0 = time.perf_counter()
    assert oe.undo(project) == f"delete object {CHAIR}"
    assert time.perf_counter() - t0 < 2.0
    _tm, _cams, undone = _renders(project)
    for b, u in zip(before, undone):
        np.testing.assert_array_equal(u.rgb, b.rgb)
        np.testing.assert_array_equal(u.depth, b.depth)
    assert {n: (project / "labels" / n).read_bytes() for n in oe.LABEL_FILES} == labels
    assert [r["state"] for r in oe.history(project)] == ["undone"]
    oe.redo(project)
    _tm, _cams, redone = _renders(project)
    for e, r in zip(edited, redone):
        np.testing.assert_array_equal(r.rgb, e.rgb)
    with pytest.raises(InputError, match="no undone edit"):
        oe.redo(project)


def _unchanged(project, doc_bytes: bytes) -> None:
    assert (project / "project.json").read_bytes() == doc_bytes
    assert not list(project.glob("edits/0*"))


def test_bad_input_is_refused_and_changes_nothing(project) -> None:
    doc = (project / "project.json").read_bytes()
    with pytest.raises(InputError, match="no object 99"):
        oe.delete_object(project, 99)
    with pytest.raises(InputError, match="part of the room"):
        oe.delete_object(project, 101)
    with pytest.raises(InputError, match="whole number"):
        oe.delete_object(project, float("nan"))
    with pytest.raises(InputError, match="no edit to undo"):
        oe.undo(project)
    _unchanged(project, doc)
    with pytest.raises(ValueError, match="finite"):
        ChangedPixels(torch.zeros(1, dtype=torch.int64), torch.full((1, 3), float("nan")), torch.zeros(1))
    shutil.rmtree(project / "labels")
    with pytest.raises(InputError, match="cloudstudio segment"):
        oe.delete_object(project, CHAIR)
    _unchanged(project, doc)


def test_a_training_holds_the_project_so_an_edit_waits(project) -> None:
    doc = (project / "project.json").read_bytes()
    with open(project / ".cloudstudio.lock", "a+") as f:  # what a training in another process holds
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        f.write("train by process 1")
        f.flush()
        with pytest.raises(ProjectBusy, match="busy"):
            oe.delete_object(project, CHAIR, ReoptConfig(max_steps=1))
    _unchanged(project, doc)


def test_a_crash_during_apply_leaves_the_last_complete_edit(project, monkeypatch) -> None:
    from cloudstudio.nerf import checkpoint

    first = oe.delete_object(project, CHAIR, ReoptConfig(max_steps=2))
    doc = (project / "project.json").read_bytes()
    labels = {n: (project / "labels" / n).read_bytes() for n in oe.LABEL_FILES}

    def crash(*_a, **_k):
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint, "save_state_file", crash)
    with pytest.raises(OSError, match="disk full"):
        oe.delete_object(project, 3, ReoptConfig(max_steps=2))
    stack = json.loads((project / "project.json").read_text())
    assert stack["edits"] == json.loads(doc)["edits"]  # still the first edit, nothing of the second
    assert not stack["stages"]["edit"]["ok"] and stack["stages"]["edit"]["last_ok"]["object"] == CHAIR
    assert {n: (project / "labels" / n).read_bytes() for n in oe.LABEL_FILES} == labels
    assert sorted(p.name for p in (project / "edits").iterdir()) == ["0001-delete-2", "base"]
    assert (project / first.record.checkpoint).is_file()


def test_cli_lists_deletes_and_undoes(project, capsys) -> None:
    from cloudstudio.cli import main

    assert main(["objects", str(project), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    chair = next(r for r in rows if r["id"] == CHAIR)
    assert chair["class"] == "chair" and chair["support"] == "floor" and len(chair["size"]) == 3
    assert next(r for r in rows if r["name"] == "box_0")["support"] == "table"
    assert main(["object", str(project), "delete", str(CHAIR), "--steps", "3", "-q"]) == 0
    out = capsys.readouterr().out
    assert f"Deleted object {CHAIR} (chair_east)" in out and "Re-optimised in" in out
    assert main(["object", str(project), "delete", str(CHAIR), "--steps", "3", "-q"]) == 2
    assert "already deleted" in capsys.readouterr().err
    assert main(["object", str(project), "history"]) == 0
    assert "applied" in capsys.readouterr().out
    # training or labelling now would work on the room before the edit and hide it: refused
    before = (project / "project.json").read_bytes()
    for cmd in (["train", str(project), "--max-steps", "1", "-q"], ["segment", str(project)]):
        assert main(cmd) == 2
        err = capsys.readouterr().err
        assert "1 applied edit" in err and "undo" in err, err
    assert (project / "project.json").read_bytes() == before
    assert main(["object", str(project), "undo"]) == 0
    assert "Undid: delete object 2" in capsys.readouterr().out
    from cloudstudio.nerf.edit.active import applied_edits, refuse_while_edited
    assert applied_edits(project) == 0
    refuse_while_edited(project, "training")  # nothing to hide any more: allowed
    assert main(["objects", str(project), "--json"]) == 0
    assert CHAIR in [r["id"] for r in json.loads(capsys.readouterr().out)]
