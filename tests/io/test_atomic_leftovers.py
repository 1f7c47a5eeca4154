"""io.atomic: what a killed writer leaves is cleaned by the next write of the same target."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from cloudstudio.io.atomic import atomic_dir, atomic_write_bytes, clean_stale


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_leftovers_of_a_dead_writer_go_and_a_live_writers_stay(tmp_path: Path) -> None:
    dead, live = _dead_pid(), os.getppid()
    target = tmp_path / "scene.json"
    for name in (f".scene.json.{dead}.abc.tmp", f".scene.json.{live}.def.tmp"):
        (tmp_path / name).write_text("half")
    (tmp_path / f".scene.json.partial-{dead}-xyz").mkdir()
    (tmp_path / f".scene.json.partial-{dead}-xyz" / "f").write_text("half")
    (tmp_path / ".other.json.1.x.tmp").write_text("not ours")
    atomic_write_bytes(target, b"{}")
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == sorted([".other.json.1.x.tmp", f".scene.json.{live}.def.tmp", "scene.json"])
    assert target.read_bytes() == b"{}"


def test_an_old_folder_whose_target_is_missing_is_put_back(tmp_path: Path) -> None:
    dead = _dead_pid()
    old = tmp_path / f".project.old-{dead}"
    old.mkdir()
    (old / "project.json").write_text("the user's project")
    assert clean_stale(tmp_path / "project") == [old]
    assert (tmp_path / "project" / "project.json").read_text() == "the user's project"
    # with the target present, the old copy is deleted instead
    old.mkdir()
    with atomic_dir(tmp_path / "project", replace=True) as tmp:
        (tmp / "project.json").write_text("new")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["project"]
    assert (tmp_path / "project" / "project.json").read_text() == "new"


def test_temporary_names_carry_the_writers_pid(tmp_path: Path) -> None:
    with atomic_dir(tmp_path / "out") as tmp:
        assert tmp.name.startswith(f".out.partial-{os.getpid()}-")
        assert clean_stale(tmp_path / "out") == []  # our own, alive: untouched
        assert tmp.is_dir()


def test_missing_parent_folders_are_made_and_nothing_is_left_on_failure(tmp_path: Path) -> None:
    """`ingest video -o new/folder/room` (and the benches' WORK/room_video) must not fail on a
    parent that does not exist yet."""
    target = tmp_path / "new" / "folder" / "room"
    with atomic_dir(target) as tmp:
        (tmp / "project.json").write_text("{}")
    assert (target / "project.json").read_text() == "{}"
    other = tmp_path / "other" / "room"
    try:
        with atomic_dir(other):
            raise RuntimeError("boom")
    except RuntimeError:
        pass
    assert not other.exists() and list((tmp_path / "other").iterdir()) == []
