"""Which project the editor opens: the one asked for, else the last one, else the demo, else none.

The last project is remembered in ``$XDG_CONFIG_HOME/cloudstudio/recent.json`` (default
``~/.config/cloudstudio``): ``{"format": "cloudstudio-recent", "version": 1, "projects": [paths,
most recent first]}``, written atomically. A missing or damaged file is treated as empty (it is a
convenience, never a reason not to start). GUI-free; thread affinity: main thread (file writes).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from cloudstudio.io.atomic import atomic_write_json

MAX_RECENT = 10
DEMO_FOLDER = "cloudstudio-demo"  # `cloudstudio demo`'s default --out


def config_dir() -> Path:
    base = os.environ.get("XDG_CONFIG_HOME") or os.path.join(os.path.expanduser("~"), ".config")
    return Path(base) / "cloudstudio"


def recent_path() -> Path:
    return config_dir() / "recent.json"


def load_recent(path: Path | None = None) -> list[Path]:
    """Remembered projects, most recent first (missing or damaged file: [])."""
    path = path or recent_path()
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        return [Path(p) for p in doc["projects"] if isinstance(p, str)]
    except (OSError, ValueError, KeyError, TypeError):
        return []


def remember(project: Path, path: Path | None = None) -> None:
    """Put `project` first in the recent list (atomic write; errors are not fatal to the caller)."""
    path = path or recent_path()
    project = Path(project).resolve()
    items = [project] + [p for p in load_recent(path) if p.resolve() != project]
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, {"format": "cloudstudio-recent", "version": 1,
                             "projects": [str(p) for p in items[:MAX_RECENT]]})


def is_project(path: Path) -> bool:
    """A folder the editor can show: a project (sfm/scene.json) or a dataset (transforms.json)."""
    return (path / "sfm" / "scene.json").is_file() or (path / "transforms.json").is_file()


def demo_project(cwd: Path | None = None) -> Path | None:
    """The demo project `cloudstudio demo` writes (./cloudstudio-demo/<project>), if present."""
    root = (cwd or Path.cwd()) / DEMO_FOLDER
    for candidate in (root / "demo-project", root):
        if is_project(candidate):
            return candidate
    if root.is_dir():
        for child in sorted(root.iterdir()):
            if child.is_dir() and is_project(child):
                return child
    return None


def choose_project(asked: Path | None, recent_file: Path | None = None, cwd: Path | None = None) -> Path | None:
    """The project to open: `asked`; else the most recent that still exists; else the demo; else None."""
    if asked is not None:
        return Path(asked)
    for p in load_recent(recent_file):
        if is_project(p):
            return p
    return demo_project(cwd)
