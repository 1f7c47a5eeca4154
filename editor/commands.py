"""Non-destructive scene edits (DESIGN.md section 6): edit records, their effect, undo and redo.

The document keeps the base model plus an ordered stack of edit records; nothing is edited in
place. A record is a command value: ``record.apply(scene) -> scene`` folds it into
:class:`SceneEdits` (which objects are gone, where moved ones are, which meshes were added), and
undo is "the fold of every record but the last" — the same thing the nerf side does when it
rolls back to the checkpoint made before the edit — so there is no inverse to get wrong.

Records (JSON form in project.json's ``"edits"`` list, one object each, keys exactly these):
- ``{"op": "delete", "object": k}``: remove object k (a panoptic instance id, or an added id);
- ``{"op": "move", "object": k, "transform": T}``: move object k by the rigid 4x4 T, applied on
  the left in the model frame (new placement = T @ old placement);
- ``{"op": "add", "object": k, "name": s, "mesh": m, "transform": T}``: insert a mesh with the
  affine T (rotation, positive scale, translation); m is a project-relative POSIX path
  (``"assets/chair.glb"``) or ``"primitive:box" | "primitive:sphere" | "primitive:cylinder"``;
- every record may carry ``"checkpoint"``: the project-relative model checkpoint written once the
  nerf side applied the edit (absent until then).
T is a nested 4x4 list, row-major, last row 0 0 0 1, model-frame units. Unknown ops or keys,
wrong types, non-rigid moves, unsafe paths (absolute, ``..``) and sequences that cannot happen
(moving a deleted object) are refused with a ProjectError naming the file and the record.

Only applied records are saved; the redo list lives for the session. Thread affinity: all values
are immutable; any thread may use them (the EditorState that holds the stack is main-thread).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import PurePosixPath
from typing import Any, ClassVar

import numpy as np

from cloudstudio.io.errors import ProjectError

PRIMITIVES = ("box", "sphere", "cylinder")
IDENTITY = tuple(float(i == j) for i in range(4) for j in range(4))
_RIGID_TOL = 1e-6  # |R^T R - I| allowed for a move: float round-off of composed rotations
_FIX = "Restore project.json from a backup, or remove the broken entry from its \"edits\" list."


def _transform(value: Any, rigid: bool) -> tuple[float, ...]:
    m = np.asarray(value, dtype=np.float64)
    if m.shape == (16,):
        m = m.reshape(4, 4)
    if m.shape != (4, 4) or not np.isfinite(m).all():
        raise ValueError("the transform is not a 4x4 matrix of finite numbers")
    if not np.array_equal(m[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("the transform's last row is not 0 0 0 1")
    r = m[:3, :3]
    if rigid:
        if np.abs(r.T @ r - np.eye(3)).max() > _RIGID_TOL or np.linalg.det(r) < 0:
            raise ValueError("a move must be a rotation and a translation (no scale, no mirror)")
    elif np.linalg.det(r) <= 0:
        raise ValueError("the transform mirrors or flattens the object (determinant <= 0)")
    return tuple(float(v) for v in m.reshape(16))


def _object_id(value: Any) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise ValueError(f"object id {value!r} is not a non-negative integer")
    return value


def _relative_path(value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} {value!r} is not a path")
    p = PurePosixPath(value)
    if p.is_absolute() or ".." in p.parts or "\\" in value or ":" in p.parts[0]:
        raise ValueError(f"{what} {value!r} must be a path inside the project folder")
    return value


def _mesh(value: Any) -> str:
    if isinstance(value, str) and value.startswith("primitive:"):
        if value.split(":", 1)[1] not in PRIMITIVES:
            raise ValueError(f"unknown primitive {value!r}; one of {', '.join(PRIMITIVES)}")
        return value
    return _relative_path(value, "mesh")


def compose(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, ...]:
    """a @ b for two row-major flattened 4x4 transforms."""
    return tuple(float(v) for v in (np.reshape(a, (4, 4)) @ np.reshape(b, (4, 4))).reshape(16))


@dataclass(frozen=True)
class SceneEdits:
    """What the applied records amount to. `placements`: object id -> 4x4 (flattened) transform
    from the object's captured (or inserted) place to its current one; absent = identity."""

    deleted: frozenset[int] = frozenset()
    placements: Mapping[int, tuple[float, ...]] = field(default_factory=dict)
    added: Mapping[int, AddObject] = field(default_factory=dict)
    used_ids: frozenset[int] = frozenset()  # ids ever added (an id is never reused)

    def placement(self, object_id: int) -> tuple[float, ...]:
        return self.placements.get(object_id, IDENTITY)


@dataclass(frozen=True)
class DeleteObject:
    object_id: int
    checkpoint: str | None = None
    op: ClassVar[str] = "delete"
    _keys: ClassVar[frozenset[str]] = frozenset({"object"})

    def __post_init__(self) -> None:
        _object_id(self.object_id)
        if self.checkpoint is not None:
            _relative_path(self.checkpoint, "checkpoint")

    def why_not(self, scene: SceneEdits) -> str | None:
        return f"object {self.object_id} is already deleted" if self.object_id in scene.deleted else None

    def apply(self, scene: SceneEdits) -> SceneEdits:
        return replace(scene, deleted=scene.deleted | {self.object_id})

    def fields(self) -> dict[str, Any]:
        return {"object": self.object_id}

    def describe(self, tr: Callable[..., str], names: Mapping[int, str]) -> str:
        return tr("edit.delete", object=names.get(self.object_id, f"#{self.object_id}"))


@dataclass(frozen=True)
class MoveObject:
    object_id: int
    transform: tuple[float, ...]
    checkpoint: str | None = None
    op: ClassVar[str] = "move"
    _keys: ClassVar[frozenset[str]] = frozenset({"object", "transform"})

    def __post_init__(self) -> None:
        _object_id(self.object_id)
        object.__setattr__(self, "transform", _transform(self.transform, rigid=True))
        if self.checkpoint is not None:
            _relative_path(self.checkpoint, "checkpoint")

    def why_not(self, scene: SceneEdits) -> str | None:
        return f"object {self.object_id} was deleted and cannot move" if self.object_id in scene.deleted else None

    def apply(self, scene: SceneEdits) -> SceneEdits:
        moved = compose(self.transform, scene.placement(self.object_id))
        return replace(scene, placements={**scene.placements, self.object_id: moved})

    def fields(self) -> dict[str, Any]:
        return {"object": self.object_id, "transform": _nested(self.transform)}

    def describe(self, tr: Callable[..., str], names: Mapping[int, str]) -> str:
        return tr("edit.move", object=names.get(self.object_id, f"#{self.object_id}"))


@dataclass(frozen=True)
class AddObject:
    object_id: int
    name: str
    mesh: str
    transform: tuple[float, ...] = IDENTITY
    checkpoint: str | None = None
    op: ClassVar[str] = "add"
    _keys: ClassVar[frozenset[str]] = frozenset({"object", "name", "mesh", "transform"})

    def __post_init__(self) -> None:
        _object_id(self.object_id)
        if not isinstance(self.name, str) or not self.name.strip() or len(self.name) > 200:
            raise ValueError(f"name {self.name!r} must be 1 to 200 characters")
        _mesh(self.mesh)
        object.__setattr__(self, "transform", _transform(self.transform, rigid=False))
        if self.checkpoint is not None:
            _relative_path(self.checkpoint, "checkpoint")

    def why_not(self, scene: SceneEdits) -> str | None:
        return f"object id {self.object_id} was already used" if self.object_id in scene.used_ids else None

    def apply(self, scene: SceneEdits) -> SceneEdits:
        return replace(scene, added={**scene.added, self.object_id: self},
                       used_ids=scene.used_ids | {self.object_id},
                       placements={**scene.placements, self.object_id: self.transform})

    def fields(self) -> dict[str, Any]:
        return {"object": self.object_id, "name": self.name, "mesh": self.mesh,
                "transform": _nested(self.transform)}

    def describe(self, tr: Callable[..., str], names: Mapping[int, str]) -> str:
        return tr("edit.add", name=self.name)


EditRecord = DeleteObject | MoveObject | AddObject
_BY_OP: dict[str, type] = {c.op: c for c in (DeleteObject, MoveObject, AddObject)}


def _nested(t: tuple[float, ...]) -> list[list[float]]:
    return [list(t[4 * i:4 * i + 4]) for i in range(4)]


def record_to_json(record: EditRecord) -> dict[str, Any]:
    out = {"op": record.op, **record.fields()}
    if record.checkpoint is not None:
        out["checkpoint"] = record.checkpoint
    return out


def record_from_json(item: Any) -> EditRecord:
    """One record from its JSON form; ValueError or TypeError saying what is wrong."""
    if not isinstance(item, dict):
        raise TypeError(f"it is a {type(item).__name__}, not an object")
    cls = _BY_OP.get(item.get("op"))  # type: ignore[arg-type]
    if cls is None:
        raise ValueError(f"unknown op {item.get('op')!r} (known: {', '.join(_BY_OP)})")
    keys = set(item) - {"op"}
    missing, extra = cls._keys - keys, keys - cls._keys - {"checkpoint"}
    if missing or extra:
        raise ValueError(f"{cls.op!r} needs exactly the keys {sorted(cls._keys)} (+ optional "
                         f"'checkpoint'); missing {sorted(missing)}, unexpected {sorted(extra)}")
    return cls(**{("object_id" if k == "object" else k): v for k, v in item.items() if k != "op"})


@dataclass(frozen=True)
class EditStack:
    """Applied records (oldest first) and the redo list (next to redo last). An immutable value:
    every operation returns a new stack, so EditorState.edits emits one event per edit."""

    done: tuple[EditRecord, ...] = ()
    undone: tuple[EditRecord, ...] = ()

    def scene(self) -> SceneEdits:
        """The fold of the applied records over the base scene."""
        scene = SceneEdits()
        for record in self.done:
            scene = record.apply(scene)
        return scene

    @property
    def can_undo(self) -> bool:
        return bool(self.done)

    @property
    def can_redo(self) -> bool:
        return bool(self.undone)

    def do(self, record: EditRecord) -> EditStack:
        """Apply `record`; clears the redo list. ValueError when it cannot apply (a UI bug)."""
        reason = record.why_not(self.scene())
        if reason:
            raise ValueError(f"cannot {record.op}: {reason}")
        return EditStack(self.done + (record,), ())

    def undo(self) -> EditStack:
        if not self.done:
            raise ValueError("nothing to undo")
        return EditStack(self.done[:-1], self.undone + (self.done[-1],))

    def redo(self) -> EditStack:
        if not self.undone:
            raise ValueError("nothing to redo")
        return EditStack(self.done + (self.undone[-1],), self.undone[:-1])

    def with_checkpoint(self, checkpoint: str) -> EditStack:
        """The top record marked as applied by the nerf side, its model saved at `checkpoint`."""
        if not self.done:
            raise ValueError("no edit to attach a checkpoint to")
        return EditStack(self.done[:-1] + (replace(self.done[-1], checkpoint=checkpoint),), self.undone)

    @property
    def checkpoint(self) -> str | None:
        """The model to show now: the newest applied record's checkpoint (None = base model).

        Undo therefore lands on the checkpoint made before the undone edit."""
        return next((r.checkpoint for r in reversed(self.done) if r.checkpoint), None)

    def to_json(self) -> list[dict[str, Any]]:
        """project.json's "edits" list (applied records only)."""
        return [record_to_json(r) for r in self.done]

    @classmethod
    def from_json(cls, items: Any, source: str = "project.json") -> EditStack:
        """Rebuild from project.json's "edits"; ProjectError naming `source` and the entry."""
        if not isinstance(items, list):
            raise ProjectError(f"The project file '{source}' is damaged: \"edits\" is not a list.", _FIX)
        stack = cls()
        for i, item in enumerate(items):
            try:
                record = record_from_json(item)
                stack = stack.do(record)
            except (ValueError, TypeError) as exc:
                raise ProjectError(f"The project file '{source}' is damaged: edit {i + 1} of "
                                   f"{len(items)} is invalid ({exc}).", _FIX) from exc
        return stack


def load_edits(project: Any) -> EditStack:
    """The edit stack of an open io.project.Project."""
    return EditStack.from_json(project.doc.get("edits", []), str(project.root / "project.json"))


def store_edits(project: Any, stack: EditStack) -> None:
    """Put `stack` into the project document; the caller saves (Project's thread affinity)."""
    project.doc["edits"] = stack.to_json()
