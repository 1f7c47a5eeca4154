"""Keyframe selection for video: the sharpest frame of each motion-spaced window.

Input is a stream of small grey frames (uint8 (h, w), longest side ~320 px, see
``CaptureConfig.analysis_side``) fed in decode order with their 0-based frame index. Memory stays
bounded by one candidate window whatever the video length, because nothing older than the current
keyframe is kept.

How a keyframe is chosen:
- features (``cv2.goodFeaturesToTrack``) found on the current keyframe are tracked frame to frame
  with pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``); *motion* of a frame is the median
  displacement of the surviving features since the keyframe, in units of the image diagonal
  (scale-free, so one threshold fits every resolution); *tracked* is the fraction of the
  keyframe's features still alive (a proxy for overlap: features leave as the view leaves);
- a frame whose motion is at least ``min_motion`` is a candidate (enough parallax);
- the candidate window closes when motion passes ``max_motion``, tracking falls below
  ``min_track_fraction`` (overlap dropping), or it holds ``max_window`` frames; the EARLIEST
  candidate at least ``window_sharpness`` x as sharp as the window's sharpest becomes the next
  keyframe (earliest keeps the overlap between keyframes high — picking the sharpest left
  20-frame gaps in the beer video where SfM split the model in two — while blurred frames are
  still passed over), and the frames after it are re-tracked from it;
- a jump with no candidate (a cut, a whip pan) makes the last frame before it the keyframe, or
  the jumping frame itself when there is none, and counts as a tracking loss.

Sharpness is the variance of the Laplacian of the small grey frame (higher = sharper).

Also here: the video side of :mod:`cloudstudio.io.capture` (``probe_video``, ``extract_video``),
decoding with ``cv2.VideoCapture`` on the FFmpeg backend. Frame indices are decode order, 0-based.

Hand-written because OpenCV provides the pieces (LK flow, corners, Laplacian) but no selector.
Thresholds have no defaults here: they come from ``cloudstudio.io.capture.CaptureConfig``.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from cloudstudio.io import capture as C
from cloudstudio.io.errors import InputError

# Fewer live features than this and a median displacement means nothing.
_MIN_POINTS = 12
# Frame-to-frame motion at 320 px is a few px, so a 15 px window over 3 levels is ample; it
# costs half of OpenCV's 21 px / 20 iterations (1.0 vs 1.9 ms a call here, same keyframes).
_LK_PARAMS = dict(
    winSize=(15, 15),
    maxLevel=3,
    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03),
)


def sharpness(grey: np.ndarray) -> float:
    """Variance of the Laplacian of a grey uint8 image (h, w): higher means sharper."""
    return float(cv2.Laplacian(grey, cv2.CV_64F).var())


@dataclass(frozen=True)
class FrameScore:
    """Measurements of one frame relative to the keyframe it was tracked from.

    index: frame index in decode order; sharpness: see :func:`sharpness`; motion: median feature
    displacement / image diagonal (inf when tracking failed); tracked: fraction of the
    keyframe's features still tracked, in [0, 1].
    """

    index: int
    sharpness: float
    motion: float = 0.0
    tracked: float = 1.0


class _Tracker:
    """KLT tracks of the keyframe's corners through the following frames."""

    def __init__(self, key: np.ndarray, max_corners: int) -> None:
        pts = cv2.goodFeaturesToTrack(key, maxCorners=max_corners, qualityLevel=0.01,
                                      minDistance=max(3, min(key.shape) // 40), blockSize=7)
        self.origin = np.zeros((0, 2), np.float32) if pts is None else pts.reshape(-1, 2)
        self.current = self.origin.copy()
        self.alive = np.ones(len(self.origin), bool)
        self.previous = key
        self.diagonal = float(np.hypot(*key.shape[:2]))

    def update(self, frame: np.ndarray) -> tuple[float, float]:
        """Track into ``frame``; return (motion, tracked) as defined in :class:`FrameScore`."""
        n0 = len(self.origin)
        if self.alive.sum() < _MIN_POINTS:
            return float("inf"), float(self.alive.sum()) / max(n0, 1)
        idx = np.flatnonzero(self.alive)
        p1, status, _ = cv2.calcOpticalFlowPyrLK(self.previous, frame, self.current[idx], None,
                                                 **_LK_PARAMS)
        p1 = p1.reshape(-1, 2)
        h, w = frame.shape[:2]
        ok = (status.ravel() == 1) & (p1[:, 0] >= 0) & (p1[:, 1] >= 0) & (p1[:, 0] < w) & (
            p1[:, 1] < h)
        self.alive[idx[~ok]] = False
        self.current[idx[ok]] = p1[ok]
        self.previous = frame
        tracked = float(self.alive.sum()) / n0
        if self.alive.sum() < _MIN_POINTS:
            return float("inf"), tracked
        disp = np.linalg.norm(self.current[self.alive] - self.origin[self.alive], axis=1)
        return float(np.median(disp)) / self.diagonal, tracked


class KeyframeSelector:
    """Streaming selector; call :meth:`add` per frame, then :meth:`finish` once.

    Thread affinity: none (plain object, use from one thread).
    """

    def __init__(self, *, min_motion: float, max_motion: float, min_track_fraction: float,
                 max_window: int, max_corners: int, window_sharpness: float = 0.8) -> None:
        if not 0 < min_motion < max_motion:
            raise ValueError(f"need 0 < min_motion < max_motion, got {min_motion}, {max_motion}")
        self.min_motion = min_motion
        self.max_motion = max_motion
        self.min_track_fraction = min_track_fraction
        self.max_window = max(1, max_window)
        self.max_corners = max_corners
        self.window_sharpness = window_sharpness
        self.keys: list[FrameScore] = []
        self.tracking_losses = 0
        self._tracker: _Tracker | None = None
        # Frames since the first candidate (motion >= min_motion), oldest first.
        self._window: list[tuple[FrameScore, np.ndarray]] = []
        self._last: tuple[FrameScore, np.ndarray] | None = None  # newest frame seen since key

    def add(self, index: int, frame: np.ndarray, frame_sharpness: float) -> None:
        """Feed the next frame (grey uint8 (h, w), same size for every call)."""
        pending = deque([(index, frame, frame_sharpness)])
        while pending:
            self._step(*pending.popleft(), pending)

    def finish(self) -> list[FrameScore]:
        """Close the last window; return the keyframes in frame order."""
        while self._window:
            pending: deque = deque()
            self._close_window(pending)
            while pending:  # the frames after the chosen one may form one more window
                self._step(*pending.popleft(), pending)
        return self.keys

    def _set_key(self, score: FrameScore, frame: np.ndarray) -> None:
        self.keys.append(FrameScore(score.index, score.sharpness))
        self._tracker = _Tracker(frame, self.max_corners)
        self._window = []
        self._last = None

    def _step(self, index: int, frame: np.ndarray, sharp: float, pending: deque) -> None:
        if self._tracker is None:
            self._set_key(FrameScore(index, sharp), frame)
            return
        motion, tracked = self._tracker.update(frame)
        score = FrameScore(index, sharp, motion, tracked)
        if motion <= self.max_motion and tracked >= self.min_track_fraction:
            if self._window or motion >= self.min_motion:
                # From the first candidate on every frame is kept, so that the frames after
                # the chosen one can be re-tracked from it without a gap.
                self._window.append((score, frame))
                if len(self._window) >= self.max_window:
                    self._close_window(pending)
            else:
                self._last = (score, frame)
            return
        # This frame is past the window: choose from what came before it, then re-track it.
        pending.appendleft((index, frame, sharp))
        if self._window:
            self._close_window(pending)
        elif self._last is not None:  # no candidate in between: a jump
            self.tracking_losses += 1
            self._set_key(*self._last)
        else:  # the very next frame is already lost: it starts anew
            pending.popleft()
            self.tracking_losses += 1
            self._set_key(score, frame)

    def _close_window(self, pending: deque) -> None:
        candidates = [i for i, (s, _) in enumerate(self._window) if s.motion >= self.min_motion]
        sharpest = max(self._window[i][0].sharpness for i in candidates)
        best = next(i for i in candidates if self._window[i][0].sharpness >= self.window_sharpness * sharpest)
        rest = self._window[best + 1:]
        self._set_key(*self._window[best])
        # Frames after the new key must be measured again, relative to it, in order, ahead of
        # anything already pending (which is newer).
        pending.extendleft((s.index, f, s.sharpness) for s, f in reversed(rest))


def thin_uniform(n: int, budget: int) -> list[int]:
    """Indices of ``budget`` items spread evenly over ``range(n)``, first and last included.

    Example: thin_uniform(10, 4) -> [0, 3, 6, 9] (linspace 0..9 in 3 equal steps).
    """
    if budget >= n:
        return list(range(n))
    if budget <= 1:
        return [0][:budget]
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, budget)})


# ----------------------------------------------------------------------------------------- video

# First bytes of the containers FFmpeg reads (offset, magic); only used to word an error.
_CONTAINER_MAGIC = ((4, b"ftyp"), (4, b"moov"), (4, b"mdat"), (4, b"free"), (4, b"wide"),
                    (0, b"RIFF"), (0, b"\x1aE\xdf\xa3"), (0, b"OggS"), (0, b"FLV"),
                    (0, b"\x00\x00\x01\xba"), (0, b"0&\xb2u"), (188, b"\x47"))
# A video whose decodable frames fall short of its header by more than this is truncated.
_TRUNCATED_BELOW = 0.95


def _open(path: Path) -> cv2.VideoCapture:
    """Open with FFmpeg (never OpenCV's image-sequence reader); InputError if impossible."""
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    if cap.isOpened():
        return cap
    with open(path, "rb") as f:
        head = f.read(256)
    if not any(head[o:o + len(m)] == m for o, m in _CONTAINER_MAGIC):
        kind = "text" if head and all(32 <= b < 127 or b in (9, 10, 13) for b in head[:64]) \
            else "not a video format"
        raise InputError(f"'{path}' is not a video file (its contents are {kind}); it may be "
                         "another kind of file renamed.", "Choose the video as saved by the "
                         "camera (.mp4, .mov, .mkv, .webm, .avi).")
    raise InputError(f"'{path}' cannot be opened as a video: it is damaged or incomplete (a "
                     "copy cut short loses the index of an .mp4), or its codec is unsupported.",
                     "Copy the video from the camera again, or convert it to H.264 MP4.")


def _fourcc(cap: cv2.VideoCapture) -> str:
    code = int(cap.get(cv2.CAP_PROP_FOURCC)) & 0xFFFFFFFF
    return "".join(chr((code >> 8 * i) & 0xFF) for i in range(4)).strip("\x00 ").lower()


def _seek_read(cap: cv2.VideoCapture, pos: int) -> np.ndarray | None:
    """Frame ``pos`` or None; FFmpeg clamps a seek past the decodable end, so check where it
    landed (a little slack for variable frame rates)."""
    cap.set(cv2.CAP_PROP_POS_FRAMES, pos)
    ok, frame = cap.read()
    landed = cap.get(cv2.CAP_PROP_POS_FRAMES)
    return frame if ok and landed >= pos + 1 - max(2, 0.02 * pos) else None


def _count_decodable(path: Path) -> int:
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG)
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n


def _too_short(path: Path, n: int, n_header: int, cfg: "C.CaptureConfig") -> InputError:
    if n_header >= cfg.min_video_frames:
        return InputError(f"'{path}' is truncated: only {n} of its {n_header} frames can be "
                          "decoded.", "Copy the complete video from the camera again.")
    return InputError(f"'{path}' has {n} frame(s); 3D needs a moving camera and at least "
                      f"{cfg.min_video_frames} frames.", C.FILM_HINT)


def probe_video(path: Path, cfg: "C.CaptureConfig") -> "C.SourceInfo":
    """See :func:`cloudstudio.io.capture.probe` (seeks ``probe_samples`` frames)."""
    cap = _open(path)
    try:
        n_header = max(int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), 0)  # garbage < 0 for stills
        fps, codec = float(cap.get(cv2.CAP_PROP_FPS) or 0.0), _fourcc(cap)
        ok, first = cap.read()
        if not ok:
            raise InputError(f"No frame of '{path}' can be decoded (codec '{codec}').",
                             "Convert the video to H.264 MP4, or copy it again.")
        n, warnings = n_header, []
        if n_header < 2 or _seek_read(cap, n_header - 1) is None:
            n = _count_decodable(path)
            if n < _TRUNCATED_BELOW * n_header:
                if n < cfg.min_video_frames:
                    raise _too_short(path, n, n_header, cfg)
                warnings.append(f"'{path}' is truncated: only {n} of its {n_header} frames "
                                "can be decoded; using those.")
        if n < cfg.min_video_frames:
            raise _too_short(path, n, n_header, cfg)
        greys = [C.analysis_grey(first, cfg)]
        for pos in np.linspace(0, n - 1, cfg.probe_samples)[1:].round().astype(int):
            frame = _seek_read(cap, int(pos))
            if frame is not None:
                greys.append(C.analysis_grey(frame, cfg))
        reasons = [C.blank_reason(g, cfg) for g in greys]
        if all(reasons):
            raise C.blank_error(path, max(set(reasons), key=reasons.count))
    finally:
        cap.release()
    h, w = first.shape[:2]
    return C.SourceInfo(path=path, kind="video", n_frames=n, fps=fps, width=w, height=h,
                        codec=codec, duration_s=round(n / fps, 3) if fps > 0 else 0.0,
                        sizes=[(w, h)], warnings=warnings)


def _select(info: "C.SourceInfo", cfg: "C.CaptureConfig",
            progress) -> tuple[list[FrameScore], dict, float]:
    """Pass 1: decode every frame, analyse a small grey copy.

    Returns (keyframes, stats, median sharpness of the non-blank frames).
    """
    fps = min(max(info.fps, 1.0), 120.0) if info.fps > 0 else 30.0  # headers can be odd
    selector = KeyframeSelector(min_motion=cfg.min_motion, max_motion=cfg.max_motion,
                                min_track_fraction=cfg.min_track_fraction,
                                max_window=max(2, round(cfg.max_window_s * fps)),
                                max_corners=cfg.max_corners, window_sharpness=cfg.window_sharpness)
    cap, decoded, blank, sharp = _open(info.path), 0, [], []
    try:
        while True:
            ok, bgr = cap.read()
            if not ok:
                break
            grey = C.analysis_grey(bgr, cfg)
            reason = C.blank_reason(grey, cfg)
            if reason:
                blank.append(reason)
            else:
                sharp.append(sharpness(grey))
                selector.add(decoded, grey, sharp[-1])
            decoded += 1
            if progress and decoded % 10 == 0:
                progress(decoded, info.n_frames, "Selecting keyframes")
    finally:
        cap.release()
    if not sharp:
        raise C.blank_error(info.path, max(set(blank), key=blank.count) if blank else "flat")
    stats = {"frames_decoded": decoded, "frames_blank": len(blank),
             "tracking_losses": selector.tracking_losses, "sharpness_all": C.sharpness_stats(sharp),
             "analysis_size": list(grey.shape[::-1])}
    return selector.finish(), stats, float(np.median(sharp))


def _write(info: "C.SourceInfo", keys: list[FrameScore], out: Path, cfg: "C.CaptureConfig",
           progress) -> list[Path]:
    """Pass 2: decode again (grab only between keyframes), write keyframes at working size."""
    size = C.working_resolution(info.width, info.height, cfg.max_side)
    cap, frames, index = _open(info.path), [], 0
    try:
        while len(frames) < len(keys) and cap.grab():
            if index == keys[len(frames)].index:
                ok, bgr = cap.retrieve()
                if not ok:
                    break
                if bgr.shape[1::-1] != size:
                    bgr = cv2.resize(bgr, size, interpolation=cv2.INTER_AREA)
                frames.append(out / C.frame_name(len(frames), cfg))
                C.write_frame(frames[-1], bgr, cfg)
                if progress:
                    progress(len(frames), len(keys), "Writing keyframes")
            index += 1
    finally:
        cap.release()
    if len(frames) < len(keys):
        raise InputError(f"'{info.path}' stopped decoding at frame {index} on the second read.",
                         "Copy the video again (the file may be changing or damaged).")
    return frames


def extract_video(info: "C.SourceInfo", out: Path, cfg: "C.CaptureConfig",
                  progress) -> "C.CaptureResult":
    """See :func:`cloudstudio.io.capture.extract_keyframes`."""
    t0 = time.perf_counter()
    keys, stats, median = _select(info, cfg, progress)
    warnings = []
    decoded = stats["frames_decoded"]
    if decoded < _TRUNCATED_BELOW * info.n_frames and not any("truncated" in w
                                                               for w in info.warnings):
        if decoded < cfg.min_video_frames:
            raise _too_short(info.path, decoded, info.n_frames, cfg)
        warnings.append(f"'{info.path}' is truncated: only {decoded} of its {info.n_frames} "
                        "frames can be decoded; using those.")
    if len(keys) < cfg.min_images:
        raise InputError(f"The camera hardly moves in '{info.path}': only {len(keys)} distinct "
                         f"view(s) in {decoded} frames; 3D needs views from several places.",
                         C.FILM_HINT)
    stats["keyframes_selected"] = len(keys)
    if len(keys) > cfg.max_frames:
        keys = [keys[i] for i in thin_uniform(len(keys), cfg.max_frames)]
    t1 = time.perf_counter()
    frames = _write(info, keys, out, cfg, progress)
    blurry = [k.index for k in keys if k.sharpness < cfg.min_sharpness_ratio * median]
    if stats["frames_blank"]:
        warnings.append(f"{stats['frames_blank']} black or blank frame(s) were skipped.")
    if stats["tracking_losses"] > max(2, 0.1 * len(keys)):
        warnings.append(f"The view jumped {stats['tracking_losses']} times (fast turns or cuts)"
                        "; parts of the capture may not connect. Move slower next time.")
    warnings += C.blurry_warning(blurry, len(keys), "Move slower or add light when filming.")
    stats |= {"frames_kept": len(frames), "blurry_kept": len(blurry),
              "sharpness_kept": C.sharpness_stats([k.sharpness for k in keys]),
              "seconds_select": round(t1 - t0, 3),
              "seconds_write": round(time.perf_counter() - t1, 3)}
    size = C.working_resolution(info.width, info.height, cfg.max_side)
    return C.CaptureResult(frames, [k.index for k in keys], "video", [size] * len(frames),
                           stats, warnings)
