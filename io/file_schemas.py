"""Declared schemas of the project's own files, checked whenever one is loaded.

io/validate.py does the same for the dataset formats `import` accepts; this module covers what
cloudstudio itself writes into a project, because a project folder can be damaged (a crash of
another tool, a bad copy, hand edits) or handed over by someone else:

- ``project.json``: :class:`ProjectDocument` (schema_version, app_version, created, source,
  settings, stages, edits), `check_project_document`; a newer schema is refused first;
- ``sfm/scene.json``: :class:`SceneFile` (frames, intrinsics, c2w 4x4 finite, one of each per
  frame; up not zero; normalization 4x4); io/scenefile.py checks sfm/points.ply's header;
- ``labels/segments.json``: :class:`LabelsFile` (format, version, voxel, up, segments: ids unique
  and in 1..MAX_SEGMENT_ID, class 0..255, colour 3 x 0..255, visible) and ``labels/field.npz``'s
  arrays (`check_label_arrays`: points (M, 3) finite, segment (M,) integer ids);
- ``model/checkpoint.pt``'s metadata: :class:`CheckpointMeta` (format, config_json, step,
  num_images, to_model 4x4 finite, model a state dict); the tensors themselves are checked when
  they are put into the model (a shape that does not fit is a ProjectError there);
- ``model/checkpoint.json``: :class:`CheckpointSummary`.

Every problem becomes one ProjectError naming the file, the field and what is expected, plus
what to do; no loader lets a pydantic, json, numpy or torch exception out. Thread affinity: pure
functions, any thread.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cloudstudio.io.errors import ProjectError

MAX_SEGMENT_ID = 1 << 20  # the scene keeps a per-id table: bounded, not whatever a file claims
MAX_LABEL_POINTS = 50_000_000
MAX_PROJECT_FILE_BYTES = 64 * 1024 * 1024

Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
Count = Annotated[int, Field(strict=True, ge=0)]
Text = Annotated[str, Field(strict=True, max_length=100_000)]


def _first_problem(exc: ValidationError) -> str:
    err = exc.errors()[0]
    where = ".".join(str(p) for p in err["loc"]) or "the document"
    if err["type"] == "missing":
        return f"'{where}' is missing"
    got = repr(err.get("input"))
    got = got if len(got) <= 60 else got[:57] + "..."
    return f"'{where}': {err['msg'].rstrip('.')} (got {got})"


def damaged(path: Path | str, what: str, problem: str, fix: str) -> ProjectError:
    """The one error shape of this module: the file, what is wrong, what to do."""
    return ProjectError(f"The {what} '{path}' is damaged: {problem}.", fix)


def read_json(path: Path | str, what: str, fix: str, max_bytes: int = MAX_PROJECT_FILE_BYTES) -> Any:
    """Parsed JSON of one of the project's files; ProjectError when it cannot be read, is larger
    than `max_bytes`, is not UTF-8 or not JSON (including NaN / Infinity, which no writer of
    ours produces, and nesting too deep to parse)."""
    import json

    path = Path(path)
    try:
        size = path.stat().st_size
        if size > max_bytes:
            raise damaged(path, what, f"{size} bytes, more than such a file ever holds", fix)
        text = path.read_text(encoding="utf-8")
        return json.loads(text, parse_constant=_no_constant)
    except OSError as exc:
        raise ProjectError(f"The {what} '{path}' cannot be read ({exc.strerror or exc}).", fix) from None
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        raise damaged(path, what, f"not valid JSON ({str(exc)[:200] or type(exc).__name__})", fix) from None


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


# ------------------------------------------------------------------------- project.json
PROJECT_FIX = "Restore it from a backup, or ingest the capture again."


class ProjectDocument(BaseModel):
    model_config = ConfigDict(extra="allow")
    schema_version: Annotated[int, Field(strict=True, ge=1)]
    app_version: Text
    created: Text
    modified: Text | None = None
    source: dict[str, Any]
    settings: dict[str, Any]
    stages: dict[str, dict[str, Any]]
    edits: list[Any]


def check_project_document(doc: Any, path: Path | str, newest: int, app_version: str) -> None:
    """ProjectError unless `doc` is a project document this version (schema `newest`) reads."""
    if not isinstance(doc, dict):
        raise damaged(path, "project file", f"not a JSON object (it holds a {type(doc).__name__})",
                      PROJECT_FIX)
    version = doc.get("schema_version")
    if isinstance(version, int) and not isinstance(version, bool) and version > newest:
        raise ProjectError(f"The project '{path}' was made by a newer cloudstudio (schema {version}; "
                           f"this is {app_version}, schema {newest}).", "Update cloudstudio to open it.")
    try:
        ProjectDocument.model_validate(doc)
    except ValidationError as exc:
        raise damaged(path, "project file", _first_problem(exc), PROJECT_FIX) from None


# ------------------------------------------------------------------------- sfm/scene.json
SCENE_FIX = "Run `cloudstudio ingest` (or `import`) again to recompute the cameras."
Row4 = tuple[Finite, Finite, Finite, Finite]
Matrix4 = tuple[Row4, Row4, Row4, Row4]


class SceneFile(BaseModel):
    """sfm/scene.json (io/scenefile.py): one name, intrinsics dict and c2w per frame."""

    model_config = ConfigDict(extra="allow")
    schema_: Annotated[int, Field(strict=True, ge=0, alias="schema")] = 0
    frames: Annotated[list[Annotated[str, Field(strict=True, min_length=1, max_length=4096)]],
                      Field(min_length=1, max_length=1_000_000)]
    intrinsics: list[dict[str, Any]]
    c2w: list[Matrix4]
    up: tuple[Finite, Finite, Finite]
    normalization: Matrix4
    stats: dict[str, Any] = {}

    @field_validator("up")
    @classmethod
    def _up_not_zero(cls, v):
        if not any(v):
            raise ValueError("the up vector is zero")
        return v

    def model_post_init(self, _context: Any) -> None:
        if not len(self.frames) == len(self.intrinsics) == len(self.c2w):
            raise ValueError(f"{len(self.frames)} frames, {len(self.intrinsics)} intrinsics and "
                             f"{len(self.c2w)} c2w: one of each per frame")


def parse_scene_file(doc: Any, path: Path | str, newest: int) -> SceneFile:
    """scene.json's parsed JSON -> SceneFile, or ProjectError (a newer schema says so)."""
    if isinstance(doc, dict) and isinstance(doc.get("schema"), int) and doc["schema"] > newest:
        raise ProjectError(f"'{path}' was written by a newer cloudstudio.", "Update cloudstudio.")
    if not isinstance(doc, dict):
        raise damaged(path, "camera file", f"not a JSON object (it holds a {type(doc).__name__})",
                      SCENE_FIX)
    try:
        return SceneFile.model_validate(doc)
    except ValidationError as exc:
        raise damaged(path, "camera file", _first_problem(exc), SCENE_FIX) from None
    except ValueError as exc:  # model_post_init
        raise damaged(path, "camera file", str(exc), SCENE_FIX) from None


# ------------------------------------------------------------------------- labels
LABELS_FIX = "Run `cloudstudio segment PROJECT` again to recompute them."
LABELS_VERSION = 1
Byte = Annotated[int, Field(strict=True, ge=0, le=255)]


class SegmentRecord(BaseModel):
    model_config = ConfigDict(extra="allow", populate_by_name=True)
    id: Annotated[int, Field(strict=True, ge=1, le=MAX_SEGMENT_ID)]
    cls: Byte = Field(alias="class")
    name: Annotated[str, Field(strict=True, max_length=1000)]
    colour: tuple[Byte, Byte, Byte]
    visible: Annotated[bool, Field(strict=True)] = True


class LabelsFile(BaseModel):
    model_config = ConfigDict(extra="allow")
    format: Literal["cloudstudio-labels"]
    version: Annotated[int, Field(strict=True, ge=1, le=LABELS_VERSION)]
    voxel: Positive
    up: tuple[Finite, Finite, Finite] | None = None
    segments: Annotated[list[SegmentRecord], Field(max_length=MAX_SEGMENT_ID)]

    @field_validator("up")
    @classmethod
    def _up_not_zero(cls, v):
        if v is not None and not any(v):
            raise ValueError("the up vector is zero")
        return v

    @field_validator("segments")
    @classmethod
    def _unique_ids(cls, v):
        ids = [s.id for s in v]
        if len(set(ids)) != len(ids):
            raise ValueError("two segments share an id")
        return v


def parse_labels(meta: Any, path: Path | str) -> LabelsFile:
    """segments.json's parsed JSON -> LabelsFile, or ProjectError (a newer version says so)."""
    if isinstance(meta, dict) and isinstance(meta.get("version"), int) and meta["version"] > LABELS_VERSION:
        raise ProjectError(f"The labels '{path}' were written by a newer cloudstudio "
                           f"(version {meta['version']}).", "Update cloudstudio to open them.")
    try:
        return LabelsFile.model_validate(meta)
    except ValidationError as exc:
        raise damaged(path, "labels file", _first_problem(exc), LABELS_FIX) from None


def check_label_arrays(points: np.ndarray, segment: np.ndarray, path: Path | str) -> None:
    """field.npz's arrays: points (M, 3) finite numbers, segment (M,) integer ids in
    0..MAX_SEGMENT_ID (0: unlabelled)."""
    problem = None
    if points.dtype.kind not in "fiu" or points.ndim != 2 or points.shape[1] != 3:
        problem = f"'points' must be an (M, 3) array of numbers, not {points.dtype} {points.shape}"
    elif segment.dtype.kind not in "iu" or segment.shape != (len(points),):
        problem = (f"'segment' must be ({len(points)},) integer ids, one per point, "
                   f"not {segment.dtype} {segment.shape}")
    elif len(points) > MAX_LABEL_POINTS:
        problem = f"{len(points)} points, more than {MAX_LABEL_POINTS}"
    elif not np.isfinite(points).all():
        problem = "'points' holds NaN or infinite coordinates"
    elif len(segment) and (segment.min() < 0 or segment.max() > MAX_SEGMENT_ID):
        problem = f"'segment' holds ids outside 0..{MAX_SEGMENT_ID}"
    if problem:
        raise damaged(path, "label field", problem, LABELS_FIX)


# ------------------------------------------------------------------------- checkpoints
MODEL_FIX = "Train again from the start with `cloudstudio train PROJECT --fresh`."


class CheckpointMeta(BaseModel):
    """The metadata keys every reader of a checkpoint relies on (the others are the trainer's)."""

    model_config = ConfigDict(extra="allow", arbitrary_types_allowed=True)
    format: Annotated[int, Field(strict=True, ge=0)] = 0
    config_json: Annotated[str, Field(strict=True, min_length=2, max_length=10_000_000)]
    step: Count
    num_images: Annotated[int, Field(strict=True, ge=1, le=1_000_000)]
    to_model: tuple[tuple[Finite, Finite, Finite, Finite], tuple[Finite, Finite, Finite, Finite],
                    tuple[Finite, Finite, Finite, Finite], tuple[Finite, Finite, Finite, Finite]]
    model: dict[str, Any]
    scene_fit: dict[str, Any] | None = None

    @field_validator("model")
    @classmethod
    def _tensors(cls, v):
        import torch
        bad = next((k for k, t in v.items() if not isinstance(t, torch.Tensor)
                    and not str(k).endswith("_extra_state")), None)  # a module's own extra state
        if bad is not None:
            raise ValueError(f"entry {bad!r} of the model state is not a tensor")
        return v


def check_checkpoint_state(state: Any, path: Path | str, newest: int) -> None:
    """ProjectError unless `state` (a weights-only torch.load) has the keys and types a
    checkpoint of format <= `newest` has."""
    if not isinstance(state, dict):
        raise damaged(path, "model checkpoint", f"not a dict of tensors and numbers (it holds a {type(state).__name__})",
                      MODEL_FIX)
    fmt = state.get("format", 0)
    if isinstance(fmt, int) and fmt > newest:
        raise ProjectError(f"'{path}' was written by a newer cloudstudio.", "Update cloudstudio.")
    try:
        CheckpointMeta.model_validate(state)
    except ValidationError as exc:
        raise damaged(path, "model checkpoint", _first_problem(exc), MODEL_FIX) from None


class CheckpointSummary(BaseModel):
    model_config = ConfigDict(extra="allow")
    step: Count
    train_seconds: Annotated[float, Field(strict=True, allow_inf_nan=False, ge=0)] | None = None
    eval_psnr: Finite | None = None
    preset: Text | None = None
    method: Text | None = None


def parse_summary(doc: Any, path: Path | str) -> dict[str, Any]:
    """checkpoint.json's parsed JSON, checked; -> the dict."""
    try:
        CheckpointSummary.model_validate(doc)
    except ValidationError as exc:
        raise damaged(path, "checkpoint summary", _first_problem(exc), MODEL_FIX) from None
    return doc
