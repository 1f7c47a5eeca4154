"""The editor's document model: small evented state that knows nothing of the GUI.

Fields (one event per field, napari-style): ``project`` (io.project.Project or None), ``jobs``
(tuple of jobs.JobStatus), ``camera`` (CameraView), ``selection`` (frozenset of object ids),
``preset`` (a nerf preset name), ``language`` (an i18n language), ``edits``
(commands.EditStack). Views subscribe to a field (or to all) and redraw from the value; a remote
camera mirror (editor.session) is one more subscriber of ``camera``.

Events: assigning a field emits one :class:`Changed` (field, old, new) to that field's
subscribers, then to the all-field subscribers, in subscription order. Assigning a value equal
to the current one emits nothing (``project`` compares by identity: two Project objects are two
documents even when their contents match). A subscriber that assigns another field does not
re-enter: the new event is queued and delivered after the current one reached everybody, so
every subscriber sees events in the order the values changed. A subscriber's exception (a bug
in a view) propagates to the assigner; the value stays assigned, and the rest of that event's
subscribers and any queued events are skipped.

Thread affinity: the state belongs to the thread that created it (the GUI main thread).
Assigning from any other thread raises RuntimeError — workers post through jobs.Bridge instead,
and this check is what makes "nothing touches state from a worker" testable. Reads are safe from
any thread only in the sense that values are immutable.

Camera: ``c2w`` in the project convention (io.cameras: camera-to-world, OpenCV axes), flattened
row-major to 16 floats so the value is hashable and compares exactly; ``fov_y_deg`` is the
vertical field of view, independent of the viewport size.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from cloudstudio.editor import i18n
from cloudstudio.editor.commands import IDENTITY, EditStack
from cloudstudio.editor.jobs import JobEvent, JobStatus, apply_event, without
from cloudstudio.nerf.config import PRESET_NAMES
from cloudstudio.nerf.training import CPU_PRESET

Subscriber = Callable[["Changed"], None]


@dataclass(frozen=True)
class Changed:
    field: str
    old: Any
    new: Any


@dataclass(frozen=True)
class CameraView:
    """The viewport camera: c2w (16 floats, row-major, OpenCV axes) and vertical FOV in degrees."""

    c2w: tuple[float, ...] = IDENTITY
    fov_y_deg: float = 60.0

    def __post_init__(self) -> None:
        if len(self.c2w) != 16 or not all(math.isfinite(v) for v in self.c2w):
            raise ValueError(f"c2w must be 16 finite floats, got {self.c2w!r}")
        if tuple(self.c2w[12:]) != (0.0, 0.0, 0.0, 1.0):
            raise ValueError(f"c2w last row must be 0 0 0 1, got {self.c2w[12:]}")
        if not 0.0 < self.fov_y_deg < 180.0:
            raise ValueError(f"fov_y_deg must be in (0, 180), got {self.fov_y_deg}")

    @classmethod
    def from_matrix(cls, c2w: Any, fov_y_deg: float = 60.0) -> CameraView:
        """From a (4,4) array-like (numpy or nested lists)."""
        rows = [list(map(float, row)) for row in c2w]
        if len(rows) != 4 or any(len(r) != 4 for r in rows):
            raise ValueError("c2w must be 4x4")
        return cls(tuple(v for r in rows for v in r), float(fov_y_deg))

    def matrix(self) -> list[list[float]]:
        """Nested 4x4 list (wrap in numpy.array(...) where needed)."""
        return [list(self.c2w[4 * i:4 * i + 4]) for i in range(4)]


def _check_preset(value: Any) -> str:
    if value not in PRESET_NAMES:
        raise ValueError(f"unknown preset {value!r}; one of {PRESET_NAMES}")
    return value


def _check_language(value: Any) -> str:
    if value not in i18n.LANGUAGES:
        raise ValueError(f"unknown language {value!r}; one of {i18n.LANGUAGES}")
    return value


def _check_type(kind: type | tuple[type, ...], name: str) -> Callable[[Any], Any]:
    def check(value: Any) -> Any:
        if not isinstance(value, kind):
            raise TypeError(f"{name} must be {kind}, got {type(value).__name__}")
        return value
    return check


def _check_jobs(value: Any) -> tuple[JobStatus, ...]:
    value = tuple(value)
    if not all(isinstance(v, JobStatus) for v in value):
        raise TypeError("jobs must be JobStatus values")
    return value


def _check_selection(value: Iterable[int]) -> frozenset[int]:
    value = frozenset(value)
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        raise TypeError(f"selection must hold int object ids, got {sorted(value, key=repr)}")
    return value


def _check_project(value: Any) -> Any:
    from cloudstudio.io.project import (
        Project,  # light, but only needed when a project is set
    )
    if value is not None and not isinstance(value, Project):
        raise TypeError(f"project must be a Project or None, got {type(value).__name__}")
    return value


# field name -> (coerce/validate, compare by identity)
_FIELDS: dict[str, tuple[Callable[[Any], Any], bool]] = {
    "project": (_check_project, True),
    "jobs": (_check_jobs, False),
    "camera": (_check_type(CameraView, "camera"), False),
    "selection": (_check_selection, False),
    "preset": (_check_preset, False),
    "language": (_check_language, False),
    "edits": (_check_type(EditStack, "edits"), False),
}
FIELDS = tuple(_FIELDS)


class _Field:
    """Descriptor: reading returns the value, assigning goes through EditorState._assign."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, obj: EditorState | None, owner: type | None = None) -> Any:
        return self if obj is None else obj._values[self.name]

    def __set__(self, obj: EditorState, value: Any) -> None:
        obj._assign(self.name, value)


class EditorState:
    """The evented document model (see the module docstring for events and thread affinity)."""

    project = _Field()
    jobs = _Field()
    camera = _Field()
    selection = _Field()
    preset = _Field()
    language = _Field()
    edits = _Field()

    def __init__(self, *, preset: str = CPU_PRESET, language: str = i18n.DEFAULT_LANGUAGE,
                 camera: CameraView | None = None) -> None:
        self._owner = threading.get_ident()
        self._values: dict[str, Any] = {
            "project": None, "jobs": (), "camera": camera or CameraView(),
            "selection": frozenset(), "preset": _check_preset(preset),
            "language": _check_language(language), "edits": EditStack()}
        self._subscribers: dict[str | None, list[Subscriber]] = {name: [] for name in FIELDS}
        self._subscribers[None] = []
        self._pending: list[Changed] = []
        self._emitting = False

    # ---- subscriptions ---------------------------------------------------------------------
    def subscribe(self, field: str | None, fn: Subscriber) -> Callable[[], None]:
        """Call ``fn(Changed)`` when `field` changes (None: any field). Returns an unsubscriber."""
        if field is not None and field not in _FIELDS:
            raise KeyError(f"no state field {field!r}; fields are {FIELDS}")
        self._subscribers[field].append(fn)

        def unsubscribe() -> None:
            if fn in self._subscribers[field]:
                self._subscribers[field].remove(fn)
        return unsubscribe

    # ---- mutation --------------------------------------------------------------------------
    def _assign(self, name: str, value: Any) -> None:
        if threading.get_ident() != self._owner:
            raise RuntimeError(f"EditorState.{name} assigned from thread "
                               f"{threading.current_thread().name!r}, not the thread that owns "
                               "the state; post the change through the jobs bridge instead")
        check, by_identity = _FIELDS[name]
        value = check(value)
        old = self._values[name]
        if old is value or (not by_identity and old == value):
            return
        self._values[name] = value
        self._pending.append(Changed(name, old, value))
        if self._emitting:
            return  # the outer _assign's loop delivers it after the current event
        self._emitting = True
        try:
            while self._pending:
                event = self._pending.pop(0)
                for fn in [*self._subscribers[event.field], *self._subscribers[None]]:
                    fn(event)
        finally:
            self._pending.clear()
            self._emitting = False

    def update(self, **values: Any) -> None:
        """Assign several fields; events follow in the order of the keyword arguments."""
        for name, value in values.items():
            if name not in _FIELDS:
                raise KeyError(f"no state field {name!r}; fields are {FIELDS}")
            setattr(self, name, value)

    # ---- helpers the controller uses -------------------------------------------------------
    def apply_job_event(self, event: JobEvent) -> None:
        """Fold one jobs.JobEvent into ``jobs`` (the JobRunner's on_event, main thread)."""
        self.jobs = apply_event(self.jobs, event)

    def dismiss_job(self, job_id: int) -> None:
        self.jobs = without(self.jobs, job_id)

    def job(self, job_id: int) -> JobStatus | None:
        return next((s for s in self.jobs if s.job_id == job_id), None)
