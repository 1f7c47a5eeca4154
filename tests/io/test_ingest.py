"""Ingest end to end: a good capture becomes a project; every bad input is a clear error that
leaves no half-written project and never touches what the user already had."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudstudio.bench.data import data_dir
from cloudstudio.cli import main
from cloudstudio.io.errors import InputError, ProjectError, ReconstructionError, UserError
from cloudstudio.io.ingest import ingest
from cloudstudio.io.project import Project

DATA = data_dir()
FOUNTAIN = DATA / "strecha" / "fountain-P11" / "images"


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 10.0) -> Path:
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def _textured(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    big = cv2.resize(rng.integers(0, 255, (120, 320, 3), dtype=np.uint8), (1280, 480), interpolation=cv2.INTER_LINEAR)
    return [np.ascontiguousarray(big[:, 8 * i: 8 * i + 320][:240]) for i in range(n)]


def _assert_nothing_written(out: Path, parent_before: set[str]) -> None:
    assert not out.exists()
    assert set(os.listdir(out.parent)) == parent_before, "temporary folders were left behind"


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    (tmp_path / "out").mkdir()
    return tmp_path


def _bad(source: Path, out: Path, exc_type: type[UserError], match: str) -> None:
    before = set(os.listdir(out.parent))
    with pytest.raises(exc_type, match=match):
        ingest(source, out)
    _assert_nothing_written(out, before)


def test_missing_file(workdir: Path) -> None:
    _bad(workdir / "nope.mp4", workdir / "out" / "p", InputError, "nope.mp4")


def test_not_a_video(workdir: Path) -> None:
    fake = workdir / "notes.mp4"
    fake.write_text("this is a shopping list, not a video\n" * 50)
    _bad(fake, workdir / "out" / "p", InputError, "notes.mp4")


def test_zero_length(workdir: Path) -> None:
    empty = workdir / "empty.mp4"
    empty.write_bytes(b"")
    _bad(empty, workdir / "out" / "p", InputError, "empty.mp4")


def test_truncated_video(workdir: Path) -> None:
    good = _write_video(workdir / "good.mp4", _textured(40))
    data = good.read_bytes()
    cut = workdir / "cut.mp4"
    cut.write_bytes(data[: len(data) // 3])  # mp4v writes its index (moov) at the end: unreadable
    _bad(cut, workdir / "out" / "p", InputError, "cut.mp4")


def test_one_frame_video(workdir: Path) -> None:
    one = _write_video(workdir / "one.mp4", _textured(1))
    _bad(one, workdir / "out" / "p", InputError, "one.mp4")


def test_all_black_frames(workdir: Path) -> None:
    black = _write_video(workdir / "black.mp4", [np.zeros((240, 320, 3), np.uint8)] * 30)
    _bad(black, workdir / "out" / "p", InputError, "black.mp4")


def test_textureless_room(workdir: Path) -> None:
    # a smooth gradient that slides: bright enough to pass as a picture, but no features for SIFT
    x = np.linspace(60, 200, 640)[None, :, None]
    ramp = np.repeat(np.repeat(x, 240, 0), 3, 2).astype(np.uint8)
    frames = [np.ascontiguousarray(ramp[:, 4 * i: 4 * i + 320]) for i in range(40)]
    _bad(_write_video(workdir / "wall.mp4", frames), workdir / "out" / "p", UserError, "detail|texture")


def test_existing_project_is_never_overwritten_silently(workdir: Path) -> None:
    out = workdir / "out" / "p"
    out.mkdir()
    (out / "precious.txt").write_text("client's notes")
    video = _write_video(workdir / "v.mp4", _textured(20))
    with pytest.raises(ProjectError, match="already exists"):
        ingest(video, out)
    assert (out / "precious.txt").read_text() == "client's notes"
    assert main(["ingest", str(video), "-o", str(out), "-q"]) == 2
    assert (out / "precious.txt").read_text() == "client's notes"


def test_failed_overwrite_keeps_the_old_project(workdir: Path) -> None:
    out = workdir / "out" / "p"
    out.mkdir()
    (out / "precious.txt").write_text("old project")
    black = _write_video(workdir / "black.mp4", [np.zeros((240, 320, 3), np.uint8)] * 30)
    with pytest.raises(InputError):
        ingest(black, out, overwrite=True)
    assert (out / "precious.txt").read_text() == "old project"


def test_read_only_output_folder(workdir: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root to switch to the unprivileged user 'nobody'")
    if not shutil.which("setpriv"):
        pytest.skip("setpriv (util-linux) not installed")
    as_nobody = ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable]
    probe = subprocess.run([*as_nobody, "-c", "import cloudstudio.cli"], capture_output=True, timeout=120)
    if probe.returncode != 0:  # e.g. a checkout under a private (0700) temporary folder
        pytest.skip("'nobody' cannot read this checkout's installed package")
    base = Path(tempfile.mkdtemp(prefix="cs-ro-", dir="/tmp"))
    try:
        base.chmod(0o755)
        video = _write_video(base / "v.mp4", _textured(20))
        video.chmod(0o644)
        ro = base / "read only"
        ro.mkdir(mode=0o555)
        ro.chmod(0o555)
        cmd = [*as_nobody, "-m", "cloudstudio.cli", "ingest", str(video), "-o", str(ro / "p"), "-q"]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env={**os.environ, "HOME": str(base)})
        assert proc.returncode == 2, proc.stderr
        assert "Cannot write" in proc.stderr and "What to do" in proc.stderr
        assert list(ro.iterdir()) == []
    finally:
        shutil.rmtree(base, ignore_errors=True)


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason="shared data not present")
def test_photos_of_mixed_sizes_in_a_path_with_spaces_and_accents(workdir: Path, capsys) -> None:
    src = workdir / "my photos ñ é"
    src.mkdir()
    for k, p in enumerate(sorted(FOUNTAIN.glob("*.jpg"))):
        im = cv2.imread(str(p))
        side = 640 if k % 2 == 0 else 560  # two sizes: two self-calibrated cameras
        s = side / max(im.shape[:2])
        cv2.imwrite(str(src / p.name), cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)),
                                                  interpolation=cv2.INTER_AREA))
    out = workdir / "out" / "salón 1"
    assert main(["ingest", str(src), "-o", str(out), "-q"]) == 0
    text = capsys.readouterr().out
    assert "Frames registered:  11 of 11" in text and "Reprojection error" in text
    project = Project.open(out)
    assert project.doc["stages"]["sfm"]["registered"] == 11
    scene = json.loads((out / "sfm" / "scene.json").read_text())
    widths = sorted({k["width"] for k in scene["intrinsics"]})
    assert widths == [560, 640]
    # focal lengths of the two cameras scale with their size (same lens): 560/640 = 0.875
    f = {k["width"]: k["fx"] for k in scene["intrinsics"]}
    assert f[560] / f[640] == pytest.approx(0.875, rel=0.03)
    assert (out / "sfm" / "points.ply").stat().st_size > 1000
    log = (out / "logs" / "cloudstudio.log").read_text()
    assert "stage capture: done" in log and "stage sfm: done" in log


@pytest.mark.skipif(not (DATA / "cup" / "sparse" / "0").is_dir(), reason="shared data not present")
def test_import_colmap_then_export_transforms_round_trip(workdir: Path) -> None:
    from cloudstudio.io.dataset import load_colmap_model, load_transforms_json
    out = workdir / "out" / "cup"
    assert main(["import", str(DATA / "cup" / "sparse" / "0"), "-o", str(out)]) == 0
    ref = load_colmap_model(DATA / "cup" / "sparse" / "0", DATA / "cup" / "images")
    assert len(list((out / "frames").iterdir())) == 77
    tj = workdir / "out" / "cup.json"
    assert main(["cameras", str(out), "-o", str(tj)]) == 0
    back = load_transforms_json(tj)
    np.testing.assert_allclose(back.c2w, ref.c2w, atol=1e-9)
    assert back.intrinsics[0] == ref.intrinsics[0]
    assert main(["import", str(workdir / "nothing-here"), "-o", str(workdir / "out" / "x")]) == 2
