"""Edit records and the EditStack: do/undo/redo, folding, JSON round trips, damaged documents."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cloudstudio.editor import i18n
from cloudstudio.editor.commands import (
    IDENTITY,
    AddObject,
    DeleteObject,
    EditStack,
    MoveObject,
    SceneEdits,
    load_edits,
    record_from_json,
    store_edits,
)
from cloudstudio.io.errors import ProjectError
from cloudstudio.io.project import Project


def translation(x: float, y: float, z: float) -> tuple[float, ...]:
    return (1.0, 0.0, 0.0, x, 0.0, 1.0, 0.0, y, 0.0, 0.0, 1.0, z, 0.0, 0.0, 0.0, 1.0)


def rot_z(deg: float) -> tuple[float, ...]:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return (c, -s, 0.0, 0.0, s, c, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)


def sample_stack() -> EditStack:
    s = EditStack()
    s = s.do(DeleteObject(3))
    s = s.do(MoveObject(5, translation(1, 0, 0)))
    s = s.do(AddObject(1000, "chair", "assets/chair.glb",
                       (0.5, 0, 0, 2, 0, 0.5, 0, 0, 0, 0, 0.5, 0, 0, 0, 0, 1)))
    return s.do(MoveObject(5, rot_z(90)))


def test_fold_composes_moves_left_multiplied() -> None:
    scene = sample_stack().scene()
    assert scene.deleted == {3}
    assert set(scene.added) == {1000} and scene.added[1000].name == "chair"
    # Object 5: first translated by (1,0,0), then rotated 90 deg about z: Rz @ T moves the
    # object's origin (0,0,0) -> (1,0,0) -> (cos90*1, sin90*1, 0) = (0, 1, 0).
    m = np.reshape(scene.placement(5), (4, 4))
    np.testing.assert_allclose(m @ [0, 0, 0, 1], [0, 1, 0, 1], atol=1e-12)
    assert scene.placement(7) == IDENTITY       # never moved


def test_do_undo_redo_round_trip() -> None:
    full = sample_stack()
    scenes = []
    s = full
    while s.can_undo:
        scenes.append(s.scene())
        s = s.undo()
    assert s.done == () and len(s.undone) == 4 and s.scene() == SceneEdits()
    for expected in reversed(scenes):
        s = s.redo()
        assert s.scene() == expected
    assert s == full and not s.can_redo


def test_new_command_clears_redo() -> None:
    s = sample_stack().undo().undo()
    assert len(s.undone) == 2
    s2 = s.do(DeleteObject(9))
    assert s2.undone == () and not s2.can_redo
    assert [r.op for r in s2.done] == ["delete", "move", "delete"]
    with pytest.raises(ValueError, match="nothing to redo"):
        s2.redo()
    with pytest.raises(ValueError, match="nothing to undo"):
        EditStack().undo()


def test_impossible_sequences_refused() -> None:
    s = EditStack().do(DeleteObject(3))
    with pytest.raises(ValueError, match="already deleted"):
        s.do(DeleteObject(3))
    with pytest.raises(ValueError, match="was deleted and cannot move"):
        s.do(MoveObject(3, translation(0, 1, 0)))
    s = EditStack().do(AddObject(7, "box", "primitive:box")).do(DeleteObject(7))
    with pytest.raises(ValueError, match="already used"):
        s.do(AddObject(7, "box again", "primitive:box"))  # ids are never reused, even when deleted


def test_json_round_trip_through_project_file(tmp_path) -> None:
    stack = sample_stack().with_checkpoint("model/edit-0004.pt")
    project = Project.create(tmp_path / "p")
    store_edits(project, stack)
    project.save()
    reopened = Project.open(tmp_path / "p")
    loaded = load_edits(reopened)
    assert loaded == EditStack(stack.done)      # redo list is session-only, not saved
    assert loaded.checkpoint == "model/edit-0004.pt"
    assert reopened.doc["edits"][0] == {"op": "delete", "object": 3}
    assert reopened.doc["edits"][1]["transform"][0] == [1.0, 0.0, 0.0, 1.0]
    project.close_log()


def test_checkpoint_of_undo_is_the_one_before() -> None:
    s = EditStack().do(DeleteObject(1)).with_checkpoint("model/e1.pt")
    s = s.do(DeleteObject(2)).with_checkpoint("model/e2.pt")
    assert s.checkpoint == "model/e2.pt"
    assert s.undo().checkpoint == "model/e1.pt"
    assert s.undo().undo().checkpoint is None   # back to the base model
    assert s.undo().redo().checkpoint == "model/e2.pt"


GOOD_MOVE = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize("items, needle", [
    ("not a list", '"edits" is not a list'),
    ([42], "edit 1 of 1 is invalid (it is a int"),
    ([{"op": "explode", "object": 1}], "unknown op 'explode'"),
    ([{"op": "delete"}], "missing ['object']"),
    ([{"op": "delete", "object": 1, "colour": "red"}], "unexpected ['colour']"),
    ([{"op": "delete", "object": "1"}], "not a non-negative integer"),
    ([{"op": "delete", "object": True}], "not a non-negative integer"),
    ([{"op": "delete", "object": -4}], "not a non-negative integer"),
    ([{"op": "move", "object": 1, "transform": [[1, 0], [0, 1]]}], "not a 4x4"),
    ([{"op": "move", "object": 1, "transform": [[2, 0, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0],
                                                [0, 0, 0, 1]]}], "rotation and a translation"),
    ([{"op": "move", "object": 1, "transform": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                [0, 0, 1, 1]]}], "last row"),
    ([{"op": "move", "object": 1, "transform": [[float("nan")] * 4] * 4}], "finite"),
    ([{"op": "move", "object": 1, "transform": {"a": 1}}], "invalid"),
    ([{"op": "add", "object": 9, "name": "x", "mesh": "../../etc/passwd", "transform": GOOD_MOVE}],
     "inside the project folder"),
    ([{"op": "add", "object": 9, "name": "x", "mesh": "/abs/chair.glb", "transform": GOOD_MOVE}],
     "inside the project folder"),
    ([{"op": "add", "object": 9, "name": "x", "mesh": "primitive:teapot", "transform": GOOD_MOVE}],
     "unknown primitive"),
    ([{"op": "add", "object": 9, "name": "", "mesh": "primitive:box", "transform": GOOD_MOVE}],
     "1 to 200 characters"),
    ([{"op": "delete", "object": 1, "checkpoint": "/tmp/x.pt"}], "inside the project folder"),
    ([{"op": "delete", "object": 1}, {"op": "move", "object": 1, "transform": GOOD_MOVE}],
     "edit 2 of 2 is invalid (cannot move: object 1 was deleted"),
])
def test_damaged_edits_rejected_with_clear_error(items, needle) -> None:
    with pytest.raises(ProjectError) as info:
        EditStack.from_json(items, source="/p/project.json")
    text = str(info.value)
    assert "'/p/project.json' is damaged" in text and needle in text, text
    assert "backup" in info.value.fix


def test_damaged_project_file_on_open(tmp_path) -> None:
    project = Project.create(tmp_path / "p")
    project.doc["edits"] = [{"op": "move", "object": 2, "transform": "up a bit"}]
    project.save()
    project.close_log()
    with pytest.raises(ProjectError, match="edit 1 of 1 is invalid"):
        load_edits(Project.open(tmp_path / "p"))


def test_records_json_exact_and_flat_transform_accepted() -> None:
    rec = record_from_json({"op": "add", "object": 4, "name": "lamp", "mesh": "primitive:cylinder",
                            "transform": list(translation(0, 0, 2))})
    assert rec == AddObject(4, "lamp", "primitive:cylinder", translation(0, 0, 2))
    assert json.loads(json.dumps(EditStack((rec,)).to_json())) == [
        {"op": "add", "object": 4, "name": "lamp", "mesh": "primitive:cylinder",
         "transform": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 2.0],
                       [0.0, 0.0, 0.0, 1.0]]}]


def test_mirror_add_rejected_and_composed_rotation_stays_rigid() -> None:
    with pytest.raises(ValueError, match="mirrors"):
        AddObject(1, "m", "primitive:box", (-1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1))
    s = EditStack()
    for _ in range(36):                          # 36 x 10 degrees of float round-off
        s = s.do(MoveObject(1, rot_z(10)))
    np.testing.assert_allclose(np.reshape(s.scene().placement(1), (4, 4)), np.eye(4), atol=1e-9)


def test_describe_uses_names_and_locale() -> None:
    es = i18n.translator("es")
    assert DeleteObject(3).describe(es, {3: "sofá"}) == "eliminar sofá"
    assert MoveObject(8, IDENTITY).describe(i18n.translator("en"), {}) == "move #8"
    assert AddObject(1, "chair", "primitive:box").describe(es, {}) == "añadir chair"
