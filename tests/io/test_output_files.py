"""Commands that write one file (cameras, render, export -o) never overwrite a user's file
without --force, and never write over the project's own files even with it."""

from __future__ import annotations

from pathlib import Path

import pytest
from cloudstudio.io.errors import InputError
from cloudstudio.io.project import OverwriteRefused, check_output_file


def test_a_new_file_may_be_written(tmp_path: Path) -> None:
    assert check_output_file(tmp_path / "new.png") == tmp_path / "new.png"
    assert check_output_file(tmp_path / "missing" / "parent.png") == tmp_path / "missing" / "parent.png"


def test_an_existing_file_needs_force(tmp_path: Path) -> None:
    f = tmp_path / "keyframe.png"
    f.write_bytes(b"the user's")
    with pytest.raises(OverwriteRefused, match="--force"):
        check_output_file(f)
    assert check_output_file(f, force=True) == f
    assert f.read_bytes() == b"the user's"  # checking writes nothing
    with pytest.raises(OverwriteRefused, match="not a file"):
        check_output_file(tmp_path, force=True)


@pytest.mark.parametrize("own", ["project.json", "frames/00001.png", "sfm/scene.json", "model/checkpoint.pt",
                                 "labels/segments.json", "logs/cloudstudio.log", "model"])
def test_the_projects_own_files_are_never_written(tmp_path: Path, own: str) -> None:
    project = tmp_path / "p"
    target = project / own
    target.parent.mkdir(parents=True, exist_ok=True)
    if not target.suffix:
        target.mkdir(exist_ok=True)
    else:
        target.write_bytes(b"precious")
    for force in (False, True):
        with pytest.raises(OverwriteRefused, match="project's own"):
            check_output_file(target, force, project)
    link = tmp_path / "innocent.json"
    link.symlink_to(target)
    with pytest.raises(OverwriteRefused, match="project's own"):
        check_output_file(link, True, project)  # a symlink into the project counts as the project
    assert issubclass(OverwriteRefused, InputError)


def test_exports_may_be_written_inside_the_project(tmp_path: Path) -> None:
    project = tmp_path / "p"
    (project / "exports").mkdir(parents=True)
    assert check_output_file(project / "exports" / "mine.ply", project=project)


def test_the_cameras_command_refuses_to_overwrite(tmp_path: Path, capsys) -> None:
    from cloudstudio.cli import main

    project = tmp_path / "p"
    project.mkdir()
    (project / "project.json").write_text("{}")
    target = tmp_path / "transforms.json"
    target.write_text("the user's dataset")
    assert main(["cameras", str(project), "-o", str(target)]) == 2
    assert "already exists" in capsys.readouterr().err and target.read_text() == "the user's dataset"
    assert main(["cameras", str(project), "-o", str(project / "project.json"), "--force"]) == 2
    assert (project / "project.json").read_text() == "{}"
