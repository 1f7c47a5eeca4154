"""Which project the editor opens, and the recent list on disk (atomic, damage-tolerant)."""

from __future__ import annotations

import json
from pathlib import Path

from cloudstudio.editor.ui import recent


def make_dataset(path: Path) -> Path:
    path.mkdir(parents=True)
    (path / "transforms.json").write_text("{}")
    return path


def test_remember_puts_last_first_without_duplicates(tmp_path: Path) -> None:
    f = tmp_path / "cfg" / "recent.json"
    a, b = make_dataset(tmp_path / "a"), make_dataset(tmp_path / "b")
    recent.remember(a, f)
    recent.remember(b, f)
    recent.remember(a, f)
    assert recent.load_recent(f) == [a.resolve(), b.resolve()]
    doc = json.loads(f.read_text())
    assert doc["format"] == "cloudstudio-recent" and doc["version"] == 1


def test_choose_project_order(tmp_path: Path) -> None:
    f = tmp_path / "recent.json"
    asked = tmp_path / "asked"
    assert recent.choose_project(asked, f, tmp_path) == asked
    assert recent.choose_project(None, f, tmp_path) is None             # nothing anywhere
    demo = make_dataset(tmp_path / "cloudstudio-demo" / "demo-project")
    make_dataset(tmp_path / "cloudstudio-demo" / "demo-room")
    assert recent.choose_project(None, f, tmp_path) == demo             # the demo project, not the room
    gone, kept = tmp_path / "gone", make_dataset(tmp_path / "kept")
    f.write_text(json.dumps({"projects": [str(gone), str(kept)]}))
    assert recent.choose_project(None, f, tmp_path) == kept             # skips a deleted project


def test_damaged_recent_file_is_empty(tmp_path: Path) -> None:
    f = tmp_path / "recent.json"
    f.write_text("{not json")
    assert recent.load_recent(f) == []
    recent.remember(make_dataset(tmp_path / "p"), f)                    # and is repaired
    assert len(recent.load_recent(f)) == 1


def test_config_dir_follows_xdg(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    assert recent.recent_path() == tmp_path / "cloudstudio" / "recent.json"
