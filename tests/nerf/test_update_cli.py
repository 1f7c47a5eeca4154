"""`cloudstudio update PROJECT NEW_SOURCE --dry-run` (nerf/update/cli_commands.py, issue 20):
places a second walk through a trained synthetic room, reports the figures and the changed
share, and writes nothing to the project; a capture of something else, a project without a
field and a run without --dry-run are refused with status 2."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from cloudstudio.cli import main
from cloudstudio.io.synthetic import Remove

from helpers.update_rooms import new_capture, old_project


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from cloudstudio.nerf.training import build_trainer

    from helpers.training import tiny_config
    base = tmp_path_factory.mktemp("update-cli")
    files, proj = old_project(base)
    build_trainer(proj, tiny_config(max_steps=2), plan=None).run()  # saves model/checkpoint.pt
    return base, files, proj


def test_dry_run_reports_and_changes_nothing(trained, capsys) -> None:
    base, files, proj = trained
    new = new_capture(base / "walk2", files.gt, n=6, seed=5, edit=Remove(7), gain=(1.1, 1.0, 0.92))
    before = _tree_digest(proj)
    out = base / "survey.json"
    masks = base / "masks"
    assert main(["update", str(proj), str(new.folder), "--dry-run", "--json", str(out), "--masks",
                 str(masks), "-q"]) == 0
    text = capsys.readouterr().out
    assert "New frames placed:   6 of 6" in text and "Dry run: the project was not changed." in text
    s = json.loads(out.read_text())
    assert s["registered"] == 6 and s["old_cameras_moved"] == 0.0 and len(s["views"]) == 6
    assert s["old_cameras_colmap_rounding"] <= 1e-12 and s["reprojection_error_px_max"] < 1.0
    assert 0.0 <= s["changed_fraction"] <= 1.0 and np.isfinite(s["changed_fraction"])
    assert _tree_digest(proj) == before
    import cv2
    written = sorted(masks.glob("*.png"))
    assert [p.stem for p in written] == [Path(v["frame"]).stem for v in s["views"]]
    assert cv2.imread(str(written[0]), cv2.IMREAD_UNCHANGED).shape == (120, 160)
    # a masks folder inside the project is refused before any work
    assert main(["update", str(proj), str(new.folder), "--dry-run", "--masks", str(proj / "m"), "-q"]) == 2
    assert "inside the project" in capsys.readouterr().err
    assert _tree_digest(proj) == before


def test_refusals(trained, capsys, tmp_path) -> None:
    import cv2
    _base, _files, proj = trained
    before = _tree_digest(proj)
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(0)
    for i in range(6):
        cv2.imwrite(str(noise / f"{i:05d}.png"),
                    cv2.GaussianBlur(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8), (3, 3), 0))
    assert main(["update", str(proj), str(noise), "--dry-run", "-q"]) == 2
    assert "does not fit the project's room: 0 of 6" in capsys.readouterr().err
    assert main(["update", str(proj), str(noise), "-q"]) == 2  # no --dry-run: not implemented yet
    assert "re-training the changed parts is not implemented yet" in capsys.readouterr().err
    assert _tree_digest(proj) == before
    _f, bare = old_project(tmp_path / "bare")  # cameras but no field
    assert main(["update", str(bare), str(noise), "--dry-run", "-q"]) == 2
    assert "has no trained field" in capsys.readouterr().err
