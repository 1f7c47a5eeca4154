"""Labelling in a child process (io.child_process), as the editor's Segment button runs it.

Why a process: the pipeline's Open3D calls (TSDF fusion, RANSAC planes, DBSCAN) hold the GIL for
the whole call, 0.5 to 2 s each here, which froze the editor's window when labelling ran on one
of its threads.

Protocol (JSON lines on stdout, see io.child_process):
  ``{"event": "progress", "done": int, "total": int}`` views rendered so far;
  ``{"event": "kind", "kind": "room"|"object", "reason": str}`` which pipeline runs (``--kind auto``,
  the default, decides as `cloudstudio segment` does: segmentation.capture_kind);
  ``{"event": "done", "path": str, "kind": str}`` the labels saved (PanopticScene.save) under PROJECT/labels;
  ``{"event": "cancelled"}`` after a ``cancel`` command (or the parent going away);
  ``{"event": "error", "user": bool, "what": str, "fix": str, "detail": str}``.
Commands on stdin: ``cancel``. The labels are written only once complete (atomic), so a cancel
or a crash leaves the previous labels as they were.
Arguments: the project folder and ``--settings``, a ``LabelSettings`` JSON object (its defaults
are the editor's). The stage itself is segmentation.labelling, as for `cloudstudio segment`.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from cloudstudio.io.child_process import ChildProcess, JsonSettings, error_fields, protocol_stream, start_command_reader
from cloudstudio.segmentation.labelling import KINDS

EVENTS = ("progress", "kind", "done", "cancelled", "error")


@dataclass(frozen=True)
class LabelSettings(JsonSettings):
    """What the labelling process does and at what priority (sent to it as JSON); the only place
    these defaults live. ``kind``: one of labelling.KINDS; ``scale`` / ``max_views`` None: the
    views and render scale measured for that kind (segmentation.labelling); ``nice``: how far
    below the parent the process runs."""

    kind: str = "auto"
    scale: float | None = None
    max_views: int | None = None
    nice: int = 5

    def __post_init__(self) -> None:
        self.check_types()
        if self.kind not in KINDS:
            raise ValueError(f"LabelSettings.kind must be one of {KINDS}, got {self.kind!r}")
        if self.scale is not None and not self.scale > 0:
            raise ValueError(f"LabelSettings.scale must be positive, got {self.scale!r}")


def start(project: Path, log_path: Path, settings: LabelSettings = LabelSettings()) -> ChildProcess:
    """Start labelling ``project`` with ``settings``."""
    args = [str(project), "--settings", settings.to_json()]
    return ChildProcess.start("cloudstudio.segmentation.label_process", args, log_path)


def parse_event(line: str) -> dict:
    """One protocol line -> its event dict; ValueError for anything else."""
    ev = json.loads(line)
    if not isinstance(ev, dict) or ev.get("event") not in EVENTS:
        raise ValueError(f"not a labelling event: {line[:80]!r}")
    return ev


def child_main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cloudstudio.segmentation.label_process")
    parser.add_argument("project")
    parser.add_argument("--settings", type=LabelSettings.from_json, default=LabelSettings(),
                        help="LabelSettings JSON (default: its defaults)")
    args = parser.parse_args(argv)
    settings: LabelSettings = args.settings
    if settings.nice > 0 and hasattr(os, "nice"):
        os.nice(settings.nice)
    emit = protocol_stream()
    cancel = threading.Event()
    start_command_reader(lambda cmd: cancel.set() if cmd in ("cancel", "eof") else None)
    try:
        from cloudstudio.segmentation.labelling import make_source, require_model, resolve_kind, run_segment
        project = Path(args.project)
        require_model(project)
        from cloudstudio.nerf.edit.active import refuse_while_edited
        refuse_while_edited(project, "labelling")
        kind, reason = resolve_kind(settings.kind, project)
        emit("kind", kind=kind, reason=reason or f"--kind {kind}")
        src = make_source(project, kind, scale=settings.scale, max_views=settings.max_views, cancel=cancel,
                          on_view=lambda k, n: emit("progress", done=k, total=n))
        scene, _times = run_segment(src, kind)
        if cancel.is_set():
            emit("cancelled")
            return 0
        emit("done", path=str(scene.save(project)), kind=kind)
        return 0
    except InterruptedError:
        emit("cancelled")
        return 0
    except BaseException as exc:  # noqa: BLE001 - every failure must reach the parent
        emit("error", **error_fields(exc))
        return 1


if __name__ == "__main__":
    sys.exit(child_main())
