"""Tests of cloudstudio.io.capture / io.keyframes: video or photos -> keyframes on disk.

Test videos are made on the fly with cv2.VideoWriter ('mp4v', 'FFV1'; OpenCV cannot encode H.264
here) from a synthetic collage with a sliding crop, so there is real image motion. Real captures
come from the shared data folder (cloudstudio.bench.data.data_dir: $CLOUDSTUDIO_DATA or
../shared/data) and are read in place.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from cloudstudio.bench.data import data_dir
from cloudstudio.io.capture import (CaptureConfig, extract_keyframes, natural_key, probe,
                                    working_resolution)
from cloudstudio.io.errors import InputError, ProjectError
from cloudstudio.io.keyframes import KeyframeSelector, sharpness, thin_uniform

DATA = data_dir()
real_data = pytest.mark.skipif(not (DATA / "beer").is_dir(), reason="shared data folder not present")
W, H = 320, 240  # test video size; also the analysis size, so motions are in these pixels


def collage(h: int = 600, w: int = 900, seed: int = 0) -> np.ndarray:
    """BGR uint8 (h, w, 3): random filled rectangles and circles: corners and sharp edges."""
    rng = np.random.default_rng(seed)
    img = np.full((h, w, 3), 90, np.uint8)
    for _ in range(400):
        c = tuple(int(v) for v in rng.integers(0, 256, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        if rng.random() < 0.5:
            cv2.rectangle(img, (x, y), (x + int(rng.integers(5, 40)), y + int(rng.integers(5, 40))),
                          c, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(3, 20)), c, -1)
    return img


def sliding(n: int, step: float, blur_unless_every: int = 0) -> list[np.ndarray]:
    """n crops (H, W) of the collage moving right by `step` px per frame; optionally every frame
    whose index is not a multiple of `blur_unless_every` is Gaussian-blurred."""
    canvas = collage()
    out = []
    for i in range(n):
        x = int(round(i * step))
        f = np.ascontiguousarray(canvas[100:100 + H, x:x + W])
        if blur_unless_every and i % blur_unless_every:
            f = cv2.GaussianBlur(f, (0, 0), 2.5)
        out.append(f)
    return out


def write_video(path: Path, frames: list[np.ndarray], fourcc: str = "mp4v", fps: float = 10):
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for f in frames:
        vw.write(f)
    vw.release()
    return path


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(float) - b.astype(float)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


# ------------------------------------------------------------------------------ known answers

def test_working_resolution_known_answers():
    assert working_resolution(1920, 1440, 1280) == (1280, 960)  # x 2/3
    assert working_resolution(4032, 3024, 1280) == (1280, 960)  # x 1280/4032; 3024*0.3175 = 960
    assert working_resolution(720, 1280, 1280) == (720, 1280)  # already fits: unchanged
    assert working_resolution(100, 50, 1280) == (100, 50)  # never upscaled
    assert working_resolution(801, 601, 1280) == (800, 600)  # made even by rounding down
    assert working_resolution(1000, 333, 500) == (500, 166)  # 333 * 0.5 = 166.5 -> 2*round(83.25)


def test_thin_uniform_and_natural_key():
    assert thin_uniform(10, 4) == [0, 3, 6, 9]  # linspace(0, 9, 4) = 0, 3, 6, 9
    assert thin_uniform(5, 3) == [0, 2, 4]
    assert thin_uniform(3, 10) == [0, 1, 2]
    assert sorted(["img10.png", "img2.png", "IMG1.png"], key=natural_key) == \
        ["IMG1.png", "img2.png", "img10.png"]


def test_config_json_round_trip():
    cfg = CaptureConfig(max_frames=7, image_format="png")
    assert CaptureConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError):
        CaptureConfig(image_format="gif")


def test_sharpness_prefers_sharp_over_blurred():
    img = cv2.cvtColor(collage(), cv2.COLOR_BGR2GRAY)
    blurred = cv2.GaussianBlur(img, (0, 0), 2.0)
    assert sharpness(img) > 5 * sharpness(blurred)


# ---------------------------------------------------------------------------------- selection

def _selector(**kw):
    cfg = CaptureConfig()
    args = dict(min_motion=cfg.min_motion, max_motion=cfg.max_motion,
                min_track_fraction=cfg.min_track_fraction, max_window=30,
                max_corners=cfg.max_corners)
    return KeyframeSelector(**(args | kw))


def test_selector_spacing_follows_motion_thresholds():
    # 2 px/frame, diagonal 400 px: min_motion 0.02 = 8 px = 4 frames, max_motion 0.06 = 24 px
    # = 12 frames, so consecutive keyframes are 4 to 12 frames apart.
    sel = _selector()
    for i, f in enumerate(sliding(80, 2.0)):
        g = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
        sel.add(i, g, sharpness(g))
    gaps = np.diff([k.index for k in sel.finish()])
    assert len(gaps) >= 80 // 12 and gaps.min() >= 4 and gaps.max() <= 12, gaps
    assert sel.tracking_losses == 0


def test_selector_restarts_after_a_cut():
    before = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in sliding(20, 2.0)]
    other = cv2.cvtColor(collage(seed=7), cv2.COLOR_BGR2GRAY)
    after = [np.ascontiguousarray(other[50:50 + H, 2 * i:2 * i + W]) for i in range(20)]
    sel = _selector()
    for i, g in enumerate(before + after):
        sel.add(i, g, sharpness(g))
    keys = [k.index for k in sel.finish()]
    assert sel.tracking_losses >= 1 and 20 in keys and max(keys) > 25, keys


def test_selection_picks_the_sharp_frames(tmp_path):
    # 2 px/frame = 0.005 diagonal (diag 400 px): a window from 0.02 to 0.06 spans ~8 frames, so
    # each holds at least one of the sharp frames (every 4th).
    video = write_video(tmp_path / "blurry.mp4", sliding(60, 2.0, blur_unless_every=4))
    res = extract_keyframes(video, tmp_path / "frames")
    assert len(res.frames) >= 4
    assert all(i % 4 == 0 for i in res.source_indices), res.source_indices
    assert res.stats["blurry_kept"] == 0


def test_static_video_is_refused_slow_gives_few_moving_gives_more(tmp_path):
    static = write_video(tmp_path / "static.mp4", sliding(40, 0.0))
    with pytest.raises(InputError, match="hardly moves") as e:
        extract_keyframes(static, tmp_path / "s")
    assert "static.mp4" in str(e.value) and "10-30 s" in str(e.value)
    # 40 frames x 1 px = 40 px = 0.1 diagonal vs 40 x 5 px = 200 px = 0.5 diagonal.
    slow = extract_keyframes(write_video(tmp_path / "slow.mp4", sliding(40, 1.0)), tmp_path / "a")
    fast = extract_keyframes(write_video(tmp_path / "fast.mp4", sliding(40, 5.0)), tmp_path / "b")
    assert 3 <= len(slow.frames) <= 6
    assert len(fast.frames) >= 2 * len(slow.frames)
    # Consecutive keyframes are at least min_motion apart: 0.02 * 400 px = 8 px = 2 frames at 5 px.
    assert np.diff(fast.source_indices).min() >= 2
    assert fast.stats["frames_decoded"] == 40 and fast.stats["tracking_losses"] == 0


def test_budget_caps_and_written_frames_are_the_chosen_ones(tmp_path):
    frames = sliding(40, 5.0)
    video = write_video(tmp_path / "v.mp4", frames)
    ticks = []
    res = extract_keyframes(video, tmp_path / "f", CaptureConfig(max_frames=5, max_side=160),
                            progress=lambda d, t, m: ticks.append((d, t, m)))
    assert len(res.frames) == 5 and res.stats["keyframes_selected"] > 5
    assert res.source_indices[0] == 0 and res.source_indices == sorted(res.source_indices)
    assert [p.name for p in res.frames] == [f"{i:05d}.jpg" for i in range(5)]
    assert res.sizes == [(160, 120)] * 5 and res.distinct_sizes == [(160, 120)]
    small = [cv2.resize(f, (160, 120), interpolation=cv2.INTER_AREA) for f in frames]
    for path, idx in zip(res.frames, res.source_indices):
        img = cv2.imread(str(path))
        assert img.shape == (120, 160, 3)
        scores = [psnr(img, s) for s in small]
        assert int(np.argmax(scores)) == idx and scores[idx] > 25
    assert ("Writing keyframes" in {m for _, _, m in ticks}) and ticks[-1][:2] == (5, 5)


# ------------------------------------------------------------------------------------ outputs

def test_out_dir_refused_when_not_empty_and_nothing_left_on_cancel(tmp_path):
    video = write_video(tmp_path / "v.mp4", sliding(30, 4.0))
    out = tmp_path / "proj" / "frames"
    out.mkdir(parents=True)
    (out / "old.jpg").write_bytes(b"x")
    with pytest.raises(ProjectError, match="not empty"):
        extract_keyframes(video, out)
    (out / "old.jpg").unlink()  # an empty folder is fine

    def cancel(done, total, message):
        if message == "Writing keyframes":
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        extract_keyframes(video, out, progress=cancel)
    assert sorted(p.name for p in (tmp_path / "proj").iterdir()) == ["frames"]
    assert list(out.iterdir()) == []
    res = extract_keyframes(video, out)
    assert sorted(out.iterdir()) == res.frames and len(res.frames) >= 3


# ------------------------------------------------------------------------------ error cases

def _raises(path, fragment, config=None):
    with pytest.raises(InputError) as e:
        extract_keyframes(path, path.parent / "frames_out", config)
    msg = str(e.value)
    assert path.name in msg and fragment in msg, msg
    assert not (path.parent / "frames_out").exists()
    return msg


def test_missing_empty_and_non_video_files(tmp_path):
    _raises(tmp_path / "nowhere.mp4", "does not exist")
    (tmp_path / "empty.mp4").write_bytes(b"")
    _raises(tmp_path / "empty.mp4", "empty (0 bytes)")
    (tmp_path / "notes.mp4").write_text("shopping list\n" * 50)
    assert "text" in _raises(tmp_path / "notes.mp4", "is not a video file")
    (tmp_path / "noise.mov").write_bytes(np.random.default_rng(1).bytes(5000))
    _raises(tmp_path / "noise.mov", "is not a video file")
    cv2.imwrite(str(tmp_path / "one.jpg"), collage(60, 80))
    _raises(tmp_path / "one.jpg", "single photo")


def test_videos_that_cannot_be_used(tmp_path):
    # An .mp4 cut short loses its index (OpenCV writes it at the end): it cannot be opened.
    data = write_video(tmp_path / "full.mp4", sliding(30, 4.0)).read_bytes()
    (tmp_path / "cut.mp4").write_bytes(data[: len(data) // 2])
    _raises(tmp_path / "cut.mp4", "cannot be opened as a video")
    _raises(write_video(tmp_path / "single.mp4", sliding(1, 0.0)), "10-30 s")
    black = [np.zeros((H, W, 3), np.uint8)] * 20
    assert "lens" in _raises(write_video(tmp_path / "black.mp4", black), "is black")
    grey = [np.full((H, W, 3), 128, np.uint8)] * 20
    _raises(write_video(tmp_path / "grey.mp4", grey), "flat colour")


def test_truncated_video_used_with_warning_or_refused(tmp_path):
    data = write_video(tmp_path / "v.avi", sliding(60, 4.0), fourcc="FFV1").read_bytes()
    (tmp_path / "half.avi").write_bytes(data[: len(data) // 2])
    info = probe(tmp_path / "half.avi")
    assert 20 <= info.n_frames <= 35 and "truncated" in info.warnings[0]  # ~29 of 60 decode
    res = extract_keyframes(info, tmp_path / "f")
    assert res.stats["frames_decoded"] == info.n_frames
    assert any("half.avi" in w and "truncated" in w for w in res.warnings)
    assert max(res.source_indices) < info.n_frames
    (tmp_path / "stub.avi").write_bytes(data[: len(data) // 12])  # ~4 frames left
    _raises(tmp_path / "stub.avi", "truncated")


@real_data
def test_truncated_real_h264(tmp_path):
    data = (DATA / "beer" / "Beer.mp4").read_bytes()  # index at the front, so it still opens
    (tmp_path / "beer_half.mp4").write_bytes(data[: len(data) // 2])
    info = probe(tmp_path / "beer_half.mp4")
    assert 300 < info.n_frames < 400 and "of its 706 frames" in info.warnings[0]


def test_photo_folders_that_cannot_be_used(tmp_path):
    empty = tmp_path / "nothing"
    empty.mkdir()
    (empty / "readme.txt").write_text("hi")
    _raises(empty, "holds no photos")
    heic = tmp_path / "iphone"
    heic.mkdir()
    (heic / "IMG_0001.HEIC").write_bytes(b"\0" * 100)
    _raises(heic, "HEIC")
    two = tmp_path / "two"
    two.mkdir()
    for i in range(2):
        cv2.imwrite(str(two / f"{i}.png"), collage(60, 80, seed=i))
    (two / "broken.jpg").write_bytes(b"not a jpeg")
    assert "broken.jpg" in _raises(two, "2 readable photo(s)")


# ----------------------------------------------------------------------------------- photos

def test_photos_exif_orientation_mixed_sizes_skips_and_order(tmp_path):
    folder = tmp_path / "photos"
    folder.mkdir()
    stored = np.full((40, 60, 3), 200, np.uint8)  # stored landscape 60x40 ...
    stored[:10, :10] = (255, 0, 0)  # ... red block top-left (RGB)
    exif = Image.Exif()
    exif[0x0112] = 6  # display = stored rotated 90 degrees clockwise
    Image.fromarray(stored).save(folder / "p1.jpg", exif=exif, quality=98)
    for name, (w, h) in [("p2.png", (80, 60)), ("p10.png", (60, 80))]:
        cv2.imwrite(str(folder / name), cv2.resize(collage(seed=3), (w, h)))
    (folder / "p3.jpg").write_bytes(b"garbage")
    info = probe(folder)
    assert [p.name for p in info.image_paths] == ["p1.jpg", "p2.png", "p10.png"]
    assert info.sizes == [(40, 60), (60, 80), (80, 60)] and "p3.jpg" in info.warnings[0]
    res = extract_keyframes(info, tmp_path / "f", CaptureConfig(max_side=1280))
    assert res.source_indices == ["p1.jpg", "p2.png", "p10.png"]
    assert res.sizes == [(40, 60), (80, 60), (60, 80)]  # each photo keeps its own shape
    assert res.distinct_sizes == [(40, 60), (60, 80), (80, 60)]
    rotated = cv2.imread(str(res.frames[0]))[..., ::-1]
    assert rotated.shape == (60, 40, 3)
    # 90 degrees clockwise: the stored top-left corner is now the top-right corner.
    assert rotated[:8, -8:].mean(axis=(0, 1)) == pytest.approx((255, 0, 0), abs=25)
    assert rotated[:8, :8].mean(axis=(0, 1)) == pytest.approx((200, 200, 200), abs=25)
    assert any("p3.jpg" in w for w in res.warnings)
    half = extract_keyframes(folder, tmp_path / "g", CaptureConfig(max_side=40))
    assert half.sizes == [(26, 40), (40, 30), (30, 40)]  # 40x60 * 2/3 = 26.7x40 -> 26 (even)


def test_photos_over_budget_thinned_and_truncated_jpeg_skipped(tmp_path):
    folder = tmp_path / "many"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"{i}.jpg"), collage(60, 80, seed=i))
    res = extract_keyframes(folder, tmp_path / "f", CaptureConfig(max_frames=3))
    # linspace(0, 5, 3) = 0, 2.5, 5 -> rounds to 0, 2, 5
    assert res.source_indices == ["0.jpg", "2.jpg", "5.jpg"]
    assert any("exceed the budget" in w for w in res.warnings)
    data = (folder / "4.jpg").read_bytes()
    (folder / "4.jpg").write_bytes(data[: len(data) // 3])  # header fine, pixels cut short
    res = extract_keyframes(folder, tmp_path / "g")
    assert res.source_indices == ["0.jpg", "1.jpg", "2.jpg", "3.jpg", "5.jpg"]
    assert res.stats["frames_unreadable"] == 1 and any("4.jpg" in w for w in res.warnings)
    assert json.loads(json.dumps(res.to_dict()))["source_indices"][-1] == "5.jpg"


# --------------------------------------------------------------------------------- real data

@real_data
def test_real_videos_probe():
    beer = probe(DATA / "beer" / "Beer.mp4")
    assert (beer.kind, beer.codec, beer.n_frames, beer.width, beer.height) == \
        ("video", "h264", 706, 720, 1280)
    assert beer.duration_s == pytest.approx(23.5, abs=0.1) and beer.warnings == []  # 706 / 30
    fig = probe(DATA / "figurine" / "my_video.mp4")
    assert (fig.codec, fig.n_frames, fig.width, fig.height) == ("hevc", 823, 720, 720)
    assert fig.duration_s == pytest.approx(27.5, abs=0.1)


def _check_real_video(path: Path, out: Path, n_frames: int, size: tuple[int, int]):
    t0 = time.perf_counter()
    res = extract_keyframes(path, out)
    seconds = time.perf_counter() - t0
    print(f"{path.name}: {res.stats['frames_decoded']} decoded, {len(res.frames)} kept, "
          f"{seconds:.1f} s ({res.stats})")
    assert res.stats["frames_decoded"] == n_frames
    # Sensible for SfM/NeRF: a keyframe every ~0.2-0.6 s of a 20-30 s walk, within budget.
    assert 40 <= len(res.frames) <= 150
    assert res.source_indices == sorted(set(res.source_indices))
    assert np.diff(res.source_indices).max() < n_frames / 5  # no big hole in the coverage
    assert res.stats["tracking_losses"] <= 2 and res.distinct_sizes == [size]
    for p in res.frames[:: len(res.frames) // 3]:
        assert cv2.imread(str(p)).shape[1::-1] == size
    assert seconds < 60  # target <= 15 s on the 2-core machine; measured ~4-7 s
    return res


@real_data
@pytest.mark.slow  # 4-5 s alone, ~10 s with the 2 cores shared
def test_beer_h264_keyframes(tmp_path):
    _check_real_video(DATA / "beer" / "Beer.mp4", tmp_path / "f", 706, (720, 1280))


@real_data
@pytest.mark.slow
def test_figurine_hevc_keyframes(tmp_path):
    _check_real_video(DATA / "figurine" / "my_video.mp4", tmp_path / "f", 823, (720, 720))


@real_data
@pytest.mark.slow
def test_room_video_keyframes(tmp_path):
    _check_real_video(DATA / "room_video" / "room.mp4", tmp_path / "f", 1091, (848, 364))


@real_data
@pytest.mark.slow
def test_mouse_photos_mixed_orientation(tmp_path):
    res = extract_keyframes(DATA / "mouse" / "images", tmp_path / "f")
    # 39 landscape 1920x1440 and 20 portrait 1440x1920 photos, scaled by 2/3 to <= 1280 px.
    assert len(res.frames) == 59 and res.warnings == []
    assert res.stats["sizes"] == {"1280x960": 39, "960x1280": 20}
    assert all(cv2.imread(str(p)).shape[1::-1] == s for p, s in zip(res.frames[:5], res.sizes))
