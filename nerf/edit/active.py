"""Which model a project shows now: the newest applied edit's checkpoint, else the base model.

project.json's "edits" list (editor/commands.py format) holds the applied edit records oldest
first; a record the nerf side has applied carries "checkpoint", a project-relative path to the
edited field's state file (PROJECT/edits/NNNN-op-ID/checkpoint.pt). Undo pops a record, so the
newest remaining checkpoint (or PROJECT/model/checkpoint.pt) is what render and export load.
Read here without editor/ (the layering: nerf reads the JSON, editor owns the records).
"""

from __future__ import annotations

import json
from pathlib import Path


def active_checkpoint(project: Path | str) -> Path | None:
    """The edited field's state file to load for PROJECT, or None for the base model (no
    project.json, no applied edit with a checkpoint). A named file that is missing, or a path that
    leaves the project, is a ProjectError (never silently the base model)."""
    from cloudstudio.io.errors import ProjectError

    root = Path(project)
    path = root / "project.json"
    checkpoints = _checkpoints(root)
    if not checkpoints:
        return None
    rel = checkpoints[-1]  # the newest applied edit's
    target = (root / rel).resolve()
    if root.resolve() not in target.parents or not target.is_file():
        raise ProjectError(f"The edit checkpoint '{rel}' named in '{path}' is missing or outside the "
                           "project.", "Undo that edit (`cloudstudio object PROJECT undo`) or restore "
                           "the project's edits folder.")
    return target


def applied_edits(project: Path | str) -> int:
    """How many applied edits with a checkpoint PROJECT shows (0 without project.json)."""
    return len(_checkpoints(Path(project)))


def _checkpoints(root: Path) -> list[str]:
    """The project-relative checkpoints of the applied edits in project.json, oldest first ([]
    without the file; a damaged one is reported by Project.open where it matters)."""
    path = root / "project.json"
    if not path.is_file():
        return []
    try:
        edits = json.loads(path.read_text(encoding="utf-8")).get("edits", [])
    except (OSError, ValueError, AttributeError):
        return []
    return [r["checkpoint"] for r in (edits if isinstance(edits, list) else [])
            if isinstance(r, dict) and isinstance(r.get("checkpoint"), str) and r["checkpoint"]]


def refuse_while_edited(project: Path | str, action: str) -> None:
    """ProjectError when PROJECT shows applied edits: training continues the base model and
    labelling writes the base labels, so either would silently hide the user's edits (the edit
    stack keeps its own field and labels; issue 19)."""
    n = applied_edits(project)
    if n:
        from cloudstudio.io.errors import ProjectError
        raise ProjectError(f"'{project}' shows {n} applied edit{'s' if n != 1 else ''} (cloudstudio object "
                           f"{project} history); {action} works on the room before the edits and would hide them.",
                           f"Undo the edits first (cloudstudio object {project} undo, once per edit; redo brings "
                           "them back), or work on a copy of the project folder.")
