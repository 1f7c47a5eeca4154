"""Ingest, first stage: a video or a folder of photos -> keyframes written to disk.

Outputs: ``out_dir/00000.jpg, 00001.jpg, ...`` (or ``.png``), RGB, 8 bit, in source order, each
at the *working resolution* (:func:`working_resolution`: longest side at most
``CaptureConfig.max_side`` px, even width and height, aspect kept, never upscaled). Photos keep
their own size (after EXIF orientation), so a folder of portrait and landscape photos gives two
sizes; ``CaptureResult.distinct_sizes`` lists them (SfM uses one camera per size).

Video (the decoding lives in :mod:`cloudstudio.io.keyframes`): decoded twice with
``cv2.VideoCapture`` (FFmpeg backend: H.264, HEVC, mp4v, VP9, ...).
Pass 1 analyses a small grey copy of every frame (``analysis_side`` px) and picks keyframes
(:mod:`cloudstudio.io.keyframes`: sharpest frame per motion-spaced window); pass 2 writes only
the chosen frames at the working resolution. Two passes keep memory at a few frames, whatever the
video length, for about one extra decode (~1-2 s for a 25 s 720p clip here).

Writing is atomic: frames go to a hidden temporary folder beside ``out_dir`` that is renamed to
``out_dir`` when complete, so a crash or a cancel (an exception raised from ``progress``) leaves
no half-written frames folder. User-input problems raise :class:`InputError` (the media) or
:class:`ProjectError` (the output folder), naming the file and saying what to do.
"""

from __future__ import annotations

import logging
import re
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Callable

import numpy as np

from cloudstudio.io.atomic import atomic_dir
from cloudstudio.io.errors import InputError, ProjectError

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")
_UNSUPPORTED_PHOTOS = (".heic", ".heif", ".dng", ".cr2", ".nef", ".arw")
_VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".mkv", ".webm", ".avi", ".3gp")  # for hints only
FILM_HINT = "Film a slow walk around the scene of 10-30 s, keeping it in view."
Progress = Callable[[int, int, str], None]


@dataclass
class CaptureConfig:
    """Settings of keyframe extraction; the only place their defaults live (JSON via to_dict).

    Motion values are fractions of the image diagonal; sharpness is the variance of the
    Laplacian of the analysis-size grey frame.
    """

    max_frames: int = 150  # keyframe budget; more are thinned uniformly
    max_side: int = 1280  # working resolution: longest side in px (never upscaled)
    min_sharpness_ratio: float = 0.5  # a keyframe below ratio x median sharpness is "blurry"
    window_sharpness: float = 0.8  # keyframe: earliest candidate this sharp relative to its window's best
    min_motion: float = 0.02  # a frame is a candidate from this much motion since the keyframe
    max_motion: float = 0.06  # ... and the window closes past it, so neighbours still overlap
    min_track_fraction: float = 0.6  # window also closes when fewer key features still track
    max_window_s: float = 1.0  # a window never spans more than this (slow pans)
    max_corners: int = 150  # features tracked per keyframe
    analysis_side: int = 320  # longest side of the grey copy used for selection, px
    min_video_frames: int = 10  # fewer decodable frames cannot make a 3D capture
    min_images: int = 3  # the fewest photos / keyframes SfM can do anything with
    min_frame_std: float = 4.0  # grey std (0-255) below which a frame is blank (covered lens)
    probe_samples: int = 8  # frames probe() seeks to when checking a video
    image_format: str = "jpg"  # "jpg" or "png"
    jpeg_quality: int = 95

    def __post_init__(self) -> None:
        if self.image_format not in ("jpg", "png"):
            raise ValueError(f"image_format must be 'jpg' or 'png', got {self.image_format!r}")
        if self.max_frames < 1 or self.max_side < 16 or self.analysis_side < 32:
            raise ValueError(f"invalid CaptureConfig {self}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "CaptureConfig":
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})


@dataclass
class SourceInfo:
    """What :func:`probe` found. For photos: fps 0, duration 0, codec = image format(s)."""

    path: Path
    kind: str  # "video" | "images"
    n_frames: int  # decodable frames (video) or readable photos
    fps: float
    width: int  # first frame / photo, after orientation
    height: int
    codec: str  # FourCC such as "h264", "hevc", "mp4v"; for photos e.g. "JPEG"
    duration_s: float
    image_paths: list[Path] = field(default_factory=list)  # photos, natural order
    sizes: list[tuple[int, int]] = field(default_factory=list)  # distinct (w, h), as shot
    warnings: list[str] = field(default_factory=list)


@dataclass
class CaptureResult:
    """Keyframes on disk. ``sizes[i]`` is (width, height) of ``frames[i]``."""

    frames: list[Path]
    source_indices: list[int | str]  # video frame index, or photo file name
    source_kind: str
    sizes: list[tuple[int, int]]
    stats: dict
    warnings: list[str]

    @property
    def distinct_sizes(self) -> list[tuple[int, int]]:
        return sorted(set(self.sizes))

    def to_dict(self) -> dict:
        return {"frames": [p.name for p in self.frames], "source_indices": self.source_indices,
                "source_kind": self.source_kind, "sizes": [list(s) for s in self.sizes],
                "stats": self.stats, "warnings": self.warnings}


def working_resolution(width: int, height: int, max_side: int) -> tuple[int, int]:
    """Size (w, h) to work at: longest side <= max_side, both even, aspect kept, no upscale.

    Example: (1920, 1440, 1280) -> (1280, 960); (801, 601, 1280) -> (800, 600) (even, not up).
    """
    if width < 2 or height < 2:
        raise ValueError(f"image too small: {width}x{height}")
    scale = min(1.0, max_side / max(width, height))
    w2 = min(width - width % 2, max(2, 2 * round(width * scale / 2)))
    h2 = min(height - height % 2, max(2, 2 * round(height * scale / 2)))
    return int(w2), int(h2)


def natural_key(name: str) -> list:
    """Sort key where digit runs compare as numbers: 'img2' < 'img10'."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


# ----------------------------------------------------------------------------------------- probe

def probe(path: str | Path, config: CaptureConfig | None = None) -> SourceInfo:
    """Check that ``path`` (a video file or a folder of photos) can make a capture.

    Cheap: a video is opened and ``probe_samples`` frames are decoded by seeking (a full decode
    only when the end cannot be reached: truncation); photo headers are read, not pixels.
    Raises InputError naming the file for every unusable input.
    """
    cfg = config or CaptureConfig()
    path = Path(path).expanduser()
    if not path.exists():
        raise InputError(f"'{path}' does not exist.",
                         "Check the path; pick the video file or the folder of photos.")
    if path.is_dir():
        return _probe_images(path, cfg)
    if path.stat().st_size == 0:
        raise InputError(f"'{path}' is empty (0 bytes).",
                         "The copy probably failed: copy the video from the phone again.")
    if path.suffix.lower() in IMAGE_EXTENSIONS + _UNSUPPORTED_PHOTOS:
        raise InputError(f"'{path}' is a single photo; one photo cannot make a 3D scene.",
                         f"Choose the folder holding {cfg.min_images} or more overlapping "
                         "photos, or a video.")
    from cloudstudio.io.keyframes import probe_video
    return probe_video(path, cfg)


# --------------------------------------------------------------------------------------- extract

def extract_keyframes(source: str | Path | SourceInfo, out_dir: str | Path,
                      config: CaptureConfig | None = None,
                      progress: Progress | None = None) -> CaptureResult:
    """Pick keyframes from a video or photo folder and write them to ``out_dir``.

    ``out_dir`` must not exist or be empty (ProjectError otherwise). ``progress(done, total,
    message)`` is called from this thread during each phase (video: "Selecting keyframes" over
    all frames, then "Writing keyframes"); raising from it cancels, leaving nothing behind.
    """
    cfg = config or CaptureConfig()
    info = source if isinstance(source, SourceInfo) else probe(source, cfg)
    out_dir = Path(out_dir).expanduser().absolute()
    _check_out_dir(out_dir)
    t0 = time.perf_counter()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    with atomic_dir(out_dir, replace=True) as tmp:  # replaces at most an empty folder
        if info.kind == "video":
            from cloudstudio.io.keyframes import extract_video
            result = extract_video(info, tmp, cfg, progress)
        else:
            result = _extract_images(info, tmp, cfg, progress)
    result.frames = [out_dir / p.name for p in result.frames]
    result.warnings = info.warnings + result.warnings
    result.stats["seconds"] = round(time.perf_counter() - t0, 3)
    log.info("capture %s: %d of %d frames kept in %.2f s -> %s", info.path,
             result.stats["frames_kept"], result.stats["frames_decoded"],
             result.stats["seconds"], out_dir)
    for w in result.warnings:
        log.warning("capture %s: %s", info.path, w)
    return result


def _check_out_dir(out_dir: Path) -> None:
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ProjectError(f"The frames folder '{out_dir}' already exists and is not empty.",
                           "Choose a new folder, or delete the old frames first.")


# ------------------------------------------------------------------------------ shared helpers

def frame_name(i: int, cfg: CaptureConfig) -> str:
    return f"{i:05d}.{cfg.image_format}"


def write_frame(path: Path, bgr: np.ndarray, cfg: CaptureConfig) -> None:
    """Write a BGR uint8 image (h, w, 3) as high-quality JPEG (4:4:4) or PNG."""
    import cv2
    if cfg.image_format == "jpg":
        params = [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality,
                  cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3]
    if not cv2.imwrite(str(path), bgr, params):
        raise OSError(f"could not write {path}")


def analysis_grey(bgr: np.ndarray, cfg: CaptureConfig) -> np.ndarray:
    """Small grey copy (uint8, longest side ``analysis_side``) used for every measurement."""
    import cv2
    h, w = bgr.shape[:2]
    w2, h2 = working_resolution(w, h, cfg.analysis_side)
    grey = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
    return cv2.resize(grey, (w2, h2), interpolation=cv2.INTER_AREA) if (w2, h2) != (w, h) \
        else grey


def blank_reason(grey: np.ndarray, cfg: CaptureConfig) -> str | None:
    """Why a frame carries no picture ('black', 'flat') or None when it does."""
    if float(grey.std()) >= cfg.min_frame_std:
        return None
    return "black" if float(grey.mean()) < 20.0 else "flat"


def blank_error(path: Path, reason: str) -> InputError:
    if reason == "black":
        return InputError(f"'{path}' is black: the lens was covered or it was too dark.",
                          "Uncover the lens, turn the lights on and film again.")
    return InputError(f"'{path}' shows one flat colour and no scene: the lens may have been "
                      "covered.", "Point the camera at the scene and film again.")


def sharpness_stats(values: list[float]) -> dict:
    if not values:
        return {}
    v = np.asarray(values, float)
    return {"min": round(float(v.min()), 2), "median": round(float(np.median(v)), 2),
            "max": round(float(v.max()), 2)}


def blurry_warning(names: list, total: int, advice: str) -> list[str]:
    """A warning when many keyframes are blurry (below min_sharpness_ratio x median)."""
    if not names or len(names) < max(2, 0.2 * total):
        return []
    shown = ", ".join(str(n) for n in names[:10]) + (" ..." if len(names) > 10 else "")
    return [f"{len(names)} of {total} kept frames are blurry ({shown}). {advice}"]


def count_sizes(sizes: list[tuple[int, int]]) -> dict[str, int]:
    return {f"{w}x{h}": n for (w, h), n in sorted(Counter(sizes).items())}


# ---------------------------------------------------------------------------------------- photos

_ROTATED = (5, 6, 7, 8)  # EXIF orientations that swap width and height


def _probe_images(folder: Path, cfg: CaptureConfig) -> SourceInfo:
    """Headers only: which photos open, their oriented sizes and formats (natural order)."""
    from PIL import Image
    files = sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")),
                   key=lambda p: natural_key(p.name))
    candidates = [p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS]
    if not candidates:
        other = [p.name for p in files if p.suffix.lower() in _UNSUPPORTED_PHOTOS]
        videos = [p.name for p in files if p.suffix.lower() in _VIDEO_EXTENSIONS]
        raise InputError(f"The folder '{folder}' holds no photos ("
                         + ", ".join(e.lstrip(".") for e in IMAGE_EXTENSIONS) + ")"
                         + (f"; {len(other)} file(s) such as {other[0]} are HEIC/RAW, which "
                            "cannot be read." if other else "."),
                         f"Choose the video file itself ({videos[0]})." if videos else
                         "Export the photos as JPEG, or choose a video file instead.")
    readable, bad, sizes, formats = [], [], [], set()
    for p in candidates:
        try:
            with Image.open(p) as im:
                (w, h), fmt = im.size, im.format
                orientation = im.getexif().get(0x0112, 1)
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError):
            bad.append(p.name)
            continue
        readable.append(p)
        sizes.append((h, w) if orientation in _ROTATED else (w, h))
        formats.add(fmt or p.suffix.lstrip(".").upper())
    if len(readable) < cfg.min_images:
        raise InputError(
            f"The folder '{folder}' has {len(readable)} readable photo(s); 3D needs at least "
            f"{cfg.min_images}" + (f" (unreadable: {', '.join(bad)})." if bad else "."),
            f"Add more overlapping photos of the scene (20-100 work best). {FILM_HINT}")
    warnings = [_skipped_warning(folder, bad)] if bad else []
    return SourceInfo(path=folder, kind="images", n_frames=len(readable), fps=0.0,
                      width=sizes[0][0], height=sizes[0][1], codec="+".join(sorted(formats)),
                      duration_s=0.0, image_paths=readable, sizes=sorted(set(sizes)),
                      warnings=warnings)


def _skipped_warning(folder: Path, names: list[str]) -> str:
    return f"Skipped {len(names)} unreadable file(s) in '{folder}': {', '.join(names)}."


def _load_photo(path: Path, max_side: int) -> np.ndarray:
    """RGB uint8 (h, w, 3), EXIF orientation applied, at the working resolution."""
    import cv2
    from PIL import Image, ImageOps
    with Image.open(path) as im:
        rotated = im.getexif().get(0x0112, 1) in _ROTATED
        tw, th = working_resolution(*(im.size[::-1] if rotated else im.size), max_side)
        if im.format == "JPEG":  # decode at a reduced DCT scale when it is >= 2x too big
            im.draft("RGB", (th, tw) if rotated else (tw, th))
        rgb = np.asarray(ImageOps.exif_transpose(im).convert("RGB"))
    if rgb.shape[1::-1] != (tw, th):  # INTER_AREA: the anti-aliased downscale, as for video
        rgb = cv2.resize(rgb, (tw, th), interpolation=cv2.INTER_AREA)
    return rgb


def _extract_images(info: SourceInfo, out: Path, cfg: CaptureConfig,
                    progress: Progress | None) -> CaptureResult:
    from cloudstudio.io.keyframes import sharpness, thin_uniform
    t0 = time.perf_counter()
    paths, warnings = list(info.image_paths), []
    if len(paths) > cfg.max_frames:
        paths = [paths[i] for i in thin_uniform(len(paths), cfg.max_frames)]
        warnings.append(f"{len(info.image_paths)} photos exceed the budget of {cfg.max_frames}"
                        f": using {len(paths)} spread evenly.")
    frames, names, sizes, sharp, bad, blank = [], [], [], [], [], []
    for i, p in enumerate(paths):
        try:
            rgb = _load_photo(p, cfg.max_side)
        except (OSError, ValueError, SyntaxError):  # truncated or corrupt pixel data
            bad.append(p.name)
            continue
        bgr = np.ascontiguousarray(rgb[..., ::-1])
        grey = analysis_grey(bgr, cfg)
        if blank_reason(grey, cfg):
            blank.append(p.name)
            continue
        frames.append(out / frame_name(len(frames), cfg))
        write_frame(frames[-1], bgr, cfg)
        names.append(p.name)
        sizes.append((rgb.shape[1], rgb.shape[0]))
        sharp.append(sharpness(grey))
        if progress:
            progress(i + 1, len(paths), "Writing photos")
    if bad:
        warnings.append(_skipped_warning(info.path, bad))
    if blank:
        warnings.append(f"Skipped {len(blank)} blank (black or flat) photo(s): "
                        f"{', '.join(blank)}.")
    if len(frames) < cfg.min_images:
        raise InputError(f"Only {len(frames)} usable photo(s) in '{info.path}'"
                         + (f" (unreadable: {', '.join(bad)})" if bad else "")
                         + f"; 3D needs at least {cfg.min_images}.",
                         "Add more overlapping photos of the scene (20-100 work best).")
    median = float(np.median(sharp))
    blurry = [n for n, s in zip(names, sharp) if s < cfg.min_sharpness_ratio * median]
    warnings += blurry_warning(blurry, len(frames), "Retake them holding the phone still.")
    stats = {"frames_decoded": len(paths) - len(bad), "frames_kept": len(frames),
             "frames_unreadable": len(bad), "frames_blank": len(blank),
             "sharpness_kept": sharpness_stats(sharp), "blurry_kept": len(blurry),
             "sizes": count_sizes(sizes), "seconds_write": round(time.perf_counter() - t0, 3)}
    return CaptureResult(frames, names, "images", sizes, stats, warnings)
