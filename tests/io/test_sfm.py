"""SfM on real photos with ground truth, pair selection, and the failure diagnosis."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from cloudstudio.bench.data import data_dir
from cloudstudio.io.errors import ReconstructionError
from cloudstudio.io.sfm import SfMConfig, pair_list, run_sfm

DATA = data_dir()
FOUNTAIN = DATA / "strecha" / "fountain-P11"


def test_pair_list_known_answer() -> None:
    # n=4, overlap=2: each frame with its next two -> (0,1)(0,2)(1,2)(1,3)(2,3)
    assert pair_list(4, 2) == [(0, 1), (0, 2), (1, 2), (1, 3), (2, 3)]
    assert pair_list(4, 10) == [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    assert pair_list(1, 3) == []


def test_loop_pairs_only_link_true_revisits() -> None:
    # A circle of 12 cameras (radius 1 m) looking outward at points 2 m further out: frame 11 comes
    # back beside frame 0 (30 deg apart, centres 0.52 m) -> with overlap 2 the revisit pair (0, 11)
    # is far apart in time (gap 11) but close in pose; the opposite frames 0 and 6 are never paired.
    from cloudstudio.io.sfm import loop_pairs
    c2w = []
    for k in range(12):
        a = 2 * np.pi * k / 12
        m = np.eye(4)
        z = np.array([np.cos(a), np.sin(a), 0.0])
        y = np.array([0.0, 0.0, -1.0])
        m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = np.cross(y, z), y, z, z
        c2w.append(m)
    c2w = np.array(c2w)
    pts = np.array([3 * m[:3, 2] for m in c2w])
    # camera 0 sees the points of frames 0, +-1, +-2 at depths 2, 3cos30-1 = 1.60, 3cos60-1 = 0.5:
    # median 1.60 m; limit 0.4 x 1.60 = 0.64 m admits neighbours (2 sin 15 = 0.52 m), not 1.0 m ones
    pairs = loop_pairs(c2w, list(range(12)), pts,
                       SfMConfig(overlap=2, loop_max_angle_deg=31, loop_max_distance=0.4))
    assert pairs == [(0, 11)]


def _downscaled(src: Path, dst: Path, side: int) -> list[Path]:
    dst.mkdir()
    out = []
    for p in sorted(src.glob("*.jpg")):
        im = cv2.imread(str(p))
        s = side / max(im.shape[:2])
        small = cv2.resize(im, (round(im.shape[1] * s), round(im.shape[0] * s)), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(dst / p.name), small, [cv2.IMWRITE_JPEG_QUALITY, 95])
        out.append(dst / p.name)
    return out


@pytest.mark.skipif(not FOUNTAIN.is_dir(), reason="shared data not present")
def test_fountain_registers_all_with_small_pose_error(tmp_path: Path) -> None:
    from cloudstudio.bench.sfm import pose_errors, read_strecha_camera
    frames = _downscaled(FOUNTAIN / "images", tmp_path / "frames", 768)
    res = run_sfm(frames, tmp_path / "sfm", SfMConfig(max_features=2048), kind="images")
    assert res.registered == 11 and res.total == 11
    gt = np.array([read_strecha_camera(FOUNTAIN / "gt_dense_cameras" / f"{n}.camera") for n in res.names])
    rot, cen = pose_errors(res.c2w, gt)
    assert rot < 0.5 and cen < 0.01, (rot, cen)  # at 768 px; the benchmark runs full working size
    assert res.reprojection_error < 1.0
    # intrinsics in frame pixels: Strecha fx = 2759.48 at 3072 px -> 689.9 at 768 px
    assert abs(res.intrinsics[0].fx - 2759.48 * 768 / 3072) < 0.02 * 690
    assert (tmp_path / "sfm" / "sparse" / "0" / "cameras.bin").is_file()


def test_textureless_frames_are_explained(tmp_path: Path) -> None:
    frames = []
    for i in range(5):
        img = np.full((240, 320, 3), 128 + i, np.uint8)
        frames.append(tmp_path / f"{i:05d}.png")
        cv2.imwrite(str(frames[-1]), img)
    with pytest.raises(ReconstructionError, match="almost no detail"):
        run_sfm(frames, tmp_path / "sfm", kind="video")


def test_pure_rotation_is_explained(tmp_path: Path) -> None:
    # Views of one image under pure camera rotation are related by H = K R K^-1: no parallax.
    rng = np.random.default_rng(0)
    base = cv2.resize(rng.integers(0, 255, (60, 80, 3), dtype=np.uint8), (640, 480), interpolation=cv2.INTER_NEAREST)
    base = cv2.GaussianBlur(base, (3, 3), 0)
    K = np.array([[400.0, 0, 320], [0, 400, 240], [0, 0, 1]])
    frames = []
    for i in range(8):
        R, _ = cv2.Rodrigues(np.array([0.0, np.radians(2.0 * i), 0.0]))
        warped = cv2.warpPerspective(base, K @ R @ np.linalg.inv(K), (640, 480), borderMode=cv2.BORDER_REFLECT)
        frames.append(tmp_path / f"{i:05d}.png")
        cv2.imwrite(str(frames[-1]), warped)
    with pytest.raises(ReconstructionError) as info:
        run_sfm(frames, tmp_path / "sfm", kind="video")
    assert "turned on the spot" in str(info.value) or "do not connect" in str(info.value)


def test_too_few_frames(tmp_path: Path) -> None:
    with pytest.raises(ReconstructionError, match="at least 3"):
        run_sfm([tmp_path / "a.png"], tmp_path / "sfm")


def test_parallax_ratio_known_answer() -> None:
    # Two cameras 1 m apart on x, both looking down +z at points 2 m away: ratio 1 / 2 = 0.5.
    from cloudstudio.io.sfm import SfMResult, parallax_ratio
    c2w = np.stack([np.eye(4), np.eye(4)])
    c2w[1, 0, 3] = 1.0
    pts = np.array([[0.5, 0.0, 2.0], [0.4, 0.1, 2.0], [0.6, -0.1, 2.0]], np.float32)
    res = SfMResult(names=["a", "b"], intrinsics=[], c2w=c2w, points=pts, colors=np.zeros((3, 3), np.uint8),
                    point_errors=np.zeros(3, np.float32), total=2, reprojection_error=0.0)
    assert parallax_ratio(res) == pytest.approx(0.5)
