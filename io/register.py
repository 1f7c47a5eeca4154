"""Place the keyframes of a NEW capture in a project's existing, frozen camera frame (pycolmap).

The update of a trained room (issue 20) renders the old field at the new views, so the new
cameras must sit in the old capture frame, exactly: re-running SfM on the new frames gives a
drifted, differently scaled frame, and then everything looks changed. Every old camera and the
old intrinsics are held fixed; only the new cameras are estimated. pycolmap does the work:

1. ``pycolmap.extract_features`` for the old frames (the project's ``frames/``) and the new
   keyframes into one fresh database, under one image root (``old/`` and ``new/`` symlinks).
   Each distinct old ``Intrinsics`` becomes a COLMAP camera with our model and params
   (``cameras.intrinsics_to_colmap``), and the new frames SHARE the old camera of their size, so
   no intrinsics are estimated (a new size with the old aspect ratio gets the old intrinsics
   scaled; any other size is refused: it is another camera or setting).
2. ``pycolmap.match_image_pairs`` on an explicit pair list: old x old neighbours (for the old
   points), new x new neighbours, and new x old (every old frame, or an evenly spaced subset so at
   most ``max_new_old_pairs`` pairs are matched: time stays bounded on long captures).
3. The old cameras as a ``pycolmap.Reconstruction`` at their exact poses
   (``cameras.c2w_to_colmap_matrix``), then ``pycolmap.triangulate_points`` (poses and
   intrinsics fixed) for the old points, as ``io/triangulate.py`` does for imports.
4. ``pycolmap.incremental_mapping`` CONTINUING that reconstruction (``input_path``) with
   ``fix_existing_frames`` and no intrinsics refinement: COLMAP's own PnP registration (2D-3D
   matches to the old points, RANSAC, pose refinement), triangulation of the new tracks, and
   local / global bundle adjustment in which the old frames are constant.

The pycolmap steps live in ``io/register_colmap.py``. Nothing is written by hand but the bookkeeping, because pycolmap 4 offers all of it (the
``incremental_mapping(..., input_path)`` continuation is the COLMAP ``mapper --input_path``
with ``Mapper.fix_existing_frames``). What is checked here rather than trusted: after mapping,
every old camera's ``cam_from_world`` must equal the one given up to rounding (``_check_frozen``:
1e-12; pycolmap re-normalises quaternions when it reads a model back, which moved the last bit
of a few, 4.4e-16; beyond that it is a RuntimeError: a library change, not the user's fault), and
the old poses handed back are the project's own array, never re-derived, so they stay
bit-identical. A capture of which too few frames register (it
shows another room, or too little texture, or shares no view with the old capture) is refused
with an InputError saying so; nothing outside ``work_dir`` is written either way.

Shapes and units: ``c2w`` (N, 4, 4) float64 camera-to-world, OpenCV axes, the project's capture
frame and units (``cloudstudio.io.cameras``); reprojection errors in pixels of the new frames.
Thread affinity: :func:`register_capture` blocks its calling thread (the CLI's or a job worker).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.errors import InputError
from cloudstudio.io.register_colmap import (extract, link_images, match, old_reconstruction,
                                            pairs_to_match, pipeline_options)

StageProgress = Callable[[str, int, int], None]
_log = logging.getLogger(__name__)


@dataclass
class RegisterConfig:
    """How to register a new capture; the only place these defaults live."""

    max_image_side: int = 1280         # SIFT runs on frames downscaled to this longest side (px)
    max_features: int = 4096
    sift_first_octave: int | None = None  # None: -1 (upsample) up to 800 px, else 0
    old_overlap: int = 8               # old x old: each old frame with its next this many
    new_overlap: int = 8               # new x new: each new frame with its next this many
    max_new_old_pairs: int = 3000      # new x old pairs matched at most (old frames subsampled)
    min_registered: int = 3            # refuse a capture with fewer new frames placed ...
    min_registered_fraction: float = 0.6  # ... or fewer than this share of them
    abs_pose_min_inliers: int = 30     # COLMAP's default; a PnP below this is not trusted
    num_threads: int = -1
    seed: int = 0


@dataclass
class Registration:
    """New cameras in the project's capture frame (module docstring for units).

    Attributes:
        names: the registered new frames' file names, in capture order; frames: their paths.
        intrinsics: one Intrinsics per registered frame (the old camera's); c2w: (N, 4, 4).
        reprojection_error_px: (N,) mean reprojection error of each frame's 2D-3D matches;
            observations: (N,) how many matches each has.
        unregistered: names of the new frames that could not be placed; total: new frames given.
        old_c2w: (M, 4, 4) the project's old cameras (the very array given, never re-derived);
            old_cameras_moved: max |change| of the old cameras' quaternion and translation in
            COLMAP's model after registration (rounding only, at most 1e-12: checked).
        points: (P, 3) float32 3D points seen by the new frames (capture frame).
        sources: per registered frame, what it was made from (the video frame index or the
            photo's file name; filled by register_source, empty otherwise).
        observed: per registered frame, (uv (K, 2) its keypoints in pixels, corner origin; xyz
            (K, 3) float64 the 3D points they see): the sparse depth the new views agree on.
    """

    names: list[str]
    frames: list[Path]
    intrinsics: list[Intrinsics]
    c2w: np.ndarray
    reprojection_error_px: np.ndarray
    observations: np.ndarray
    unregistered: list[str]
    total: int
    old_c2w: np.ndarray
    old_cameras_moved: float
    points: np.ndarray
    observed: list = field(default_factory=list)
    sources: list = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def registered(self) -> int:
        return len(self.names)

    def summary(self) -> dict:
        """JSON-able figures for project.json, the CLI and the log."""
        err = self.reprojection_error_px
        return {"new_frames": self.total, "registered": self.registered,
                "unregistered": list(self.unregistered),
                "reprojection_error_px_median": round(float(np.median(err)), 4) if len(err) else None,
                "reprojection_error_px_max": round(float(err.max()), 4) if len(err) else None,
                "old_cameras_moved": self.old_cameras_moved,
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()}}


def new_intrinsics(old: Sequence[Intrinsics], width: int, height: int) -> Intrinsics:
    """The old camera for a new frame of size (width, height): an old Intrinsics of that size, else
    the first old one with the same aspect ratio (within 0.5 %) scaled to it; InputError when the
    size fits no old camera (another camera, or a portrait capture of a landscape room)."""
    for k in old:
        if (k.width, k.height) == (width, height):
            return k
    for k in old:
        if abs(k.width / k.height - width / height) < 0.005 * (k.width / k.height):
            return k.scaled(width / k.width, height / k.height)
    sizes = sorted({(k.width, k.height) for k in old})
    raise InputError(f"The new capture's frames are {width}x{height}, which fits none of the "
                     f"project's cameras ({', '.join(f'{w}x{h}' for w, h in sizes)}).",
                     "Film the update with the same camera and orientation (same aspect ratio) "
                     "as the first capture.")


def _poses(rec, ids: dict[int, int]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """image_id -> (quaternion xyzw, translation) of cam_from_world, as COLMAP stores them."""
    out = {}
    for image_id in ids:
        p = rec.image(image_id).cam_from_world()
        out[image_id] = (np.array(p.rotation.quat, np.float64), np.array(p.translation, np.float64))
    return out


def _check_frozen(before: dict, rec) -> float:
    """Max |change| of the old cameras' (quaternion, translation) in COLMAP's model; RuntimeError
    beyond rounding. pycolmap reads a model back with its quaternions re-normalised, which moves
    the last bit of a few of them (measured: 4.4e-16); that is no pose change, and the project's
    own poses are never touched."""
    worst = 0.0
    for image_id, (q, t) in before.items():
        if image_id not in rec.images or not rec.image(image_id).has_pose:
            continue  # COLMAP may drop an old frame it cannot use; its pose is still the project's
        p = rec.image(image_id).cam_from_world()
        q2, t2 = np.array(p.rotation.quat), np.array(p.translation)
        moved = max(float(np.abs(q2 - q).max()), float(np.abs(t2 - t).max()))
        worst = max(worst, moved)
        if moved > 1e-12 * (1.0 + float(np.abs(t).max())):
            raise RuntimeError(f"pycolmap moved the fixed old camera {rec.image(image_id).name} "
                               f"(by {moved:.3g}); the new poses would not be in the project's frame")
    return worst


def _frame_errors(rec, image_ids: Sequence[int]):
    """(mean reprojection error px (N,), observations (N,), points seen (P, 3), per image its
    (uv (K, 2) keypoints, xyz (K, 3) their points)) of the images."""
    errors, counts, seen, obs = [], [], set(), []
    for image_id in image_ids:
        image = rec.image(image_id)
        cam, pose = rec.cameras[image.camera_id], image.cam_from_world()
        res, uvs, xyzs = [], [], []
        for p2 in image.points2D:
            if p2.has_point3D():
                xyz = rec.points3D[p2.point3D_id].xyz
                uv = cam.img_from_cam(pose * xyz)
                if uv is not None:
                    res.append(float(np.linalg.norm(np.asarray(uv) - p2.xy)))
                    uvs.append(np.asarray(p2.xy, np.float64))
                    xyzs.append(np.asarray(xyz, np.float64))
                seen.add(p2.point3D_id)
        errors.append(float(np.mean(res)) if res else float("nan"))
        counts.append(len(res))
        obs.append((np.array(uvs).reshape(-1, 2), np.array(xyzs).reshape(-1, 3)))
    pts = np.array([rec.points3D[i].xyz for i in sorted(seen)], np.float32).reshape(-1, 3)
    return np.array(errors), np.array(counts, np.int64), pts, obs


def _refusal(db: Path, new_names: Sequence[str], n_registered: int, config: RegisterConfig) -> InputError:
    """Why the new capture does not fit the room, from the verified new x old pairs."""
    import pycolmap
    new = set(new_names)
    with pycolmap.Database.open(db) as database:
        by_id = {im.image_id: im.name for im in database.read_all_images()}
        pairs, geoms = database.read_two_view_geometries()
        kps = [database.num_keypoints_for_image(i) for i, n in by_id.items() if n in new]
    ends = [pycolmap.pair_id_to_image_pair(pid) for pid in pairs]
    cross = [len(g.inlier_matches) for (a, b), g in zip(ends, geoms)
             if (by_id[a] in new) != (by_id[b] in new)]
    linked = sum(n >= config.abs_pose_min_inliers for n in cross)
    return InputError(
        f"The new capture does not fit the project's room: {n_registered} of {len(new_names)} new "
        f"frames could be placed among the old cameras ({linked} new/old frame pairs share "
        f"{config.abs_pose_min_inliers} or more verified features; the new frames have a median "
        f"of {float(np.median(kps)) if kps else 0.0:.0f} features).",
        "Film the same room, in good light, starting from a view the first capture also saw and "
        "keeping most of each frame on things that did not change.")


def register_capture(old_frames: Sequence[Path], old_intrinsics: Sequence[Intrinsics],
                     old_c2w: np.ndarray, new_frames: Sequence[Path], work_dir: Path,
                     config: RegisterConfig | None = None,
                     progress: StageProgress | None = None) -> Registration:
    """Place ``new_frames`` among the fixed old cameras (old_frames[k], old_intrinsics[k],
    old_c2w[k]); writes only inside ``work_dir`` (which must not exist, or be empty).

    Args:
        old_frames: the project's frame files (M); new_frames: the new keyframes, capture order.
        old_c2w: (M, 4, 4) float64, the project's capture frame.
        progress: progress(stage, done, total), stage "features", "matching", "registering".
    Raises:
        InputError: frames of an unknown size, or too few new frames registered (module docstring).
    """
    import pycolmap
    config = config or RegisterConfig()
    old_frames, new_frames = [Path(p) for p in old_frames], [Path(p) for p in new_frames]
    old_c2w = np.asarray(old_c2w, np.float64).reshape(-1, 4, 4)
    if not (len(old_frames) == len(old_intrinsics) == len(old_c2w)) or len(old_frames) < 2:
        raise ValueError("need M >= 2 old frames, intrinsics and poses alike")
    if len(new_frames) < config.min_registered:
        raise InputError(f"The new capture has {len(new_frames)} frame(s); at least "
                         f"{config.min_registered} are needed to place it in the room.",
                         "Film a slow 5-20 second pass over the part of the room that changed.")
    from PIL import Image
    new_intr = []
    for p in new_frames:
        with Image.open(p) as im:
            new_intr.append(new_intrinsics(old_intrinsics, *im.size))
    pycolmap.logging.minloglevel = 2
    pycolmap.set_random_seed(config.seed)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    if any(work_dir.iterdir()):
        raise ValueError(f"work_dir {work_dir} is not empty")
    names = link_images(work_dir / "images", old_frames, new_frames)
    old_names, new_names = names[:len(old_frames)], names[len(old_frames):]
    db = work_dir / "database.db"
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    extract(db, work_dir / "images", names, list(old_intrinsics) + new_intr, config, progress)
    seconds["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    match(db, names, pairs_to_match(len(old_frames), len(new_frames), config), config, progress)
    seconds["matching"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec, ids = old_reconstruction(db, old_names, old_c2w)
    before = _poses(rec, ids)
    old_dir = work_dir / "old_model"
    old_dir.mkdir()
    rec = pycolmap.triangulate_points(rec, db, work_dir / "images", old_dir, clear_points=True,
                                      options=pipeline_options(config), refine_intrinsics=False)
    _check_frozen(before, rec)
    seconds["old_points"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    counter = {"n": 0}

    def next_image() -> None:
        counter["n"] += 1
        if progress:
            progress("registering", min(counter["n"], len(new_frames)), len(new_frames))

    out_dir = work_dir / "models"
    out_dir.mkdir()
    recs = pycolmap.incremental_mapping(db, work_dir / "images", out_dir, options=pipeline_options(config),
                                        input_path=old_dir, next_image_callback=next_image)
    seconds["registering"] = time.perf_counter() - t0
    # the model that holds the old cameras (with multiple_models off there is one at most)
    rec = next((r for r in recs.values() if any(i in r.images for i in ids)), None)
    new_ids, moved = {}, 0.0
    if rec is not None:
        moved = _check_frozen(before, rec)
        new_ids = {im.name: i for i, im in rec.images.items() if im.name in set(new_names) and im.has_pose}
    n_reg = len(new_ids)
    if n_reg < max(config.min_registered, config.min_registered_fraction * len(new_frames)):
        raise _refusal(db, new_names, n_reg, config)
    order = [n for n in new_names if n in new_ids]
    c2w = np.stack([np.linalg.inv(np.vstack([rec.image(new_ids[n]).cam_from_world().matrix(),
                                             [0.0, 0.0, 0.0, 1.0]])) for n in order])
    errors, counts, points, obs = _frame_errors(rec, [new_ids[n] for n in order])
    by_name = dict(zip(new_names, zip(new_frames, new_intr)))
    result = Registration(names=[n.split("/", 1)[1] for n in order], frames=[by_name[n][0] for n in order],
                          intrinsics=[by_name[n][1] for n in order], c2w=c2w,
                          reprojection_error_px=errors, observations=counts,
                          unregistered=[n.split("/", 1)[1] for n in new_names if n not in new_ids],
                          total=len(new_frames), old_c2w=old_c2w, old_cameras_moved=moved,
                          points=points, observed=obs, seconds=seconds)
    _log.info("register: %s", result.summary())
    return result


def register_into_project(project_root: Path | str, new_frames: Sequence[Path], work_dir: Path,
                          config: RegisterConfig | None = None,
                          progress: StageProgress | None = None) -> Registration:
    """:func:`register_capture` against a project's cameras (sfm/scene.json); reads the project,
    writes only inside ``work_dir``."""
    from cloudstudio.io.scenefile import load_scene
    scene = load_scene(Path(project_root))
    return register_capture(scene.image_paths, scene.intrinsics, scene.c2w, new_frames, work_dir,
                            config, progress)


def register_source(project_root: Path | str, source: Path | str, work_dir: Path,
                    capture_config=None, config: RegisterConfig | None = None,
                    progress: StageProgress | None = None) -> Registration:
    """Keyframes of a new video or photo folder (``io/capture``, at the project's working size)
    into work_dir/frames, then :func:`register_capture` against the project's cameras in
    work_dir/register. Reads the project, writes only inside ``work_dir``.

    Raises:
        InputError (media, or a capture that does not fit the room), ProjectError (no cameras).
    """
    from cloudstudio.io import capture
    from cloudstudio.io.scenefile import load_scene
    scene = load_scene(Path(project_root))
    if capture_config is None:  # new keyframes at the old frames' working size, so they share its camera
        side = max(max(k.width, k.height) for k in scene.intrinsics)
        capture_config = capture.CaptureConfig(max_side=side)
    info = capture.probe(source, capture_config)
    cap = capture.extract_keyframes(info, Path(work_dir) / "frames", capture_config,
                                    (lambda d, t, m: progress(f"capture:{m}", d, t)) if progress else None)
    reg = register_capture(scene.image_paths, scene.intrinsics, scene.c2w, cap.frames,
                           Path(work_dir) / "register", config, progress)
    source_of = {p.name: src for p, src in zip(cap.frames, cap.source_indices)}
    reg.sources = [source_of[n] for n in reg.names]
    return reg
