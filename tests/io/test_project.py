"""Project folders: create/open/save, validation of damaged and newer files, atomic writes, logs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from cloudstudio.io.atomic import atomic_dir, atomic_write_json
from cloudstudio.io.errors import ProjectError
from cloudstudio.io.project import SCHEMA_VERSION, Project, check_writable_parent


def test_create_open_round_trip(tmp_path: Path) -> None:
    p = Project.create(tmp_path / "my room ñ", source={"path": "/x/video.mp4", "kind": "video"})
    for sub in ("frames", "sfm", "model", "labels", "exports", "logs"):
        assert (p.root / sub).is_dir()
    p.doc["settings"]["preset"] = "cpu-fast"
    p.save()
    q = Project.open(tmp_path / "my room ñ")
    assert q.doc["settings"] == {"preset": "cpu-fast"}
    assert q.doc["schema_version"] == SCHEMA_VERSION
    assert q.doc["source"]["kind"] == "video"


def test_existing_nonempty_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "proj").mkdir()
    (tmp_path / "proj" / "keep.txt").write_text("user data")
    with pytest.raises(ProjectError, match="already exists"):
        Project.create(tmp_path / "proj")
    assert (tmp_path / "proj" / "keep.txt").read_text() == "user data"


@pytest.mark.parametrize("content, message", [
    ("{not json", "damaged"),
    ("[1, 2]", "not a JSON object"),
    ('{"schema_version": 1}', "'app_version' is missing"),
    (b"\xff\xfe\x00garbage", "damaged"),
])
def test_damaged_file_is_refused(tmp_path: Path, content, message: str) -> None:
    p = Project.create(tmp_path / "p")
    path = p.root / "project.json"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(ProjectError, match=message):
        Project.open(p.root)


def test_newer_schema_is_refused(tmp_path: Path) -> None:
    p = Project.create(tmp_path / "p")
    doc = json.loads((p.root / "project.json").read_text())
    doc["schema_version"] = SCHEMA_VERSION + 1
    (p.root / "project.json").write_text(json.dumps(doc))
    with pytest.raises(ProjectError, match="newer cloudstudio"):
        Project.open(p.root)


def test_not_a_project(tmp_path: Path) -> None:
    with pytest.raises(ProjectError, match="not a cloudstudio project"):
        Project.open(tmp_path)


def test_stage_records_timing_and_errors_in_log(tmp_path: Path) -> None:
    p = Project.create(tmp_path / "p")
    with p.stage("capture") as rec:
        rec["frames_kept"] = 12
    with pytest.raises(RuntimeError):
        with p.stage("sfm"):
            raise RuntimeError("matcher exploded")
    doc = Project.open(p.root).doc
    assert doc["stages"]["capture"]["ok"] is True and doc["stages"]["capture"]["frames_kept"] == 12
    assert doc["stages"]["sfm"]["ok"] is False and "matcher exploded" in doc["stages"]["sfm"]["error"]
    p.close_log()
    log = (p.root / "logs" / "cloudstudio.log").read_text()
    assert "stage capture: done" in log and "stage sfm: failed" in log and "Traceback" in log


def test_a_failed_run_keeps_the_last_good_runs_record(tmp_path: Path) -> None:
    p = Project.create(tmp_path / "p")
    with p.stage("train") as rec:
        rec["steps"] = 2000
    for _ in range(2):  # two failures in a row: the good record survives both
        with pytest.raises(KeyboardInterrupt):
            with p.stage("train") as rec:
                rec["steps"] = 5
                raise KeyboardInterrupt
    train = Project.open(p.root).doc["stages"]["train"]
    assert train["ok"] is False and train["steps"] == 5
    assert train["last_ok"]["ok"] is True and train["last_ok"]["steps"] == 2000 and "last_ok" not in train["last_ok"]
    p.close_log()


def test_atomic_write_keeps_old_file_when_serialisation_fails(tmp_path: Path) -> None:
    path = tmp_path / "a.json"
    atomic_write_json(path, {"ok": 1})
    with pytest.raises(ValueError):
        atomic_write_json(path, {"bad": float("nan")})  # NaN is not JSON: refused, old file intact
    assert json.loads(path.read_text()) == {"ok": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["a.json"]  # no temp file left behind


def test_atomic_dir_failure_leaves_nothing_and_replace_keeps_old_until_done(tmp_path: Path) -> None:
    target = tmp_path / "out"
    with pytest.raises(KeyError):
        with atomic_dir(target) as tmp:
            (tmp / "half.txt").write_text("x")
            raise KeyError("boom")
    assert list(tmp_path.iterdir()) == []
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(FileExistsError):
        with atomic_dir(target):
            pass
    with pytest.raises(KeyError):
        with atomic_dir(target, replace=True) as tmp:
            raise KeyError("boom")
    assert (target / "old.txt").read_text() == "old"
    with atomic_dir(target, replace=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert sorted(f.name for f in target.iterdir()) == ["new.txt"]
    assert sorted(f.name for f in tmp_path.iterdir()) == ["out"]


def test_read_only_folder_is_detected(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if os.geteuid() == 0:
            pytest.skip("root ignores permission bits; tests/io/test_ingest.py checks this as 'nobody'")
        with pytest.raises(ProjectError, match="Cannot write"):
            check_writable_parent(ro / "project")
    finally:
        ro.chmod(0o755)


def test_atomic_files_get_ordinary_permissions(tmp_path: Path) -> None:
    from cloudstudio.io import atomic
    atomic_write_json(tmp_path / "x.json", {"a": 1})
    # 0666 minus the process umask (022 -> 0644), not mkstemp's private 0600
    assert (tmp_path / "x.json").stat().st_mode & 0o777 == 0o666 & ~atomic._UMASK
