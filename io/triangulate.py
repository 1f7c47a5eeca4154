"""Sparse 3D points from known, FIXED cameras (COLMAP's point_triangulator through pycolmap).

An imported dataset (transforms.json without ply_file_path, LLFF poses_bounds.npy, a COLMAP
model with an empty points3D) has exact poses but no points, so depth-supervised training has
no targets. :func:`triangulate` finds them without moving a camera:

1. ``pycolmap.extract_features``: SIFT on the CPU, on images downscaled inside COLMAP to
   ``max_image_side`` (keypoints come back in full-frame pixels). Each distinct
   :class:`~cloudstudio.io.cameras.Intrinsics` becomes one COLMAP camera whose model and params
   are ours (``cameras.intrinsics_to_colmap``: PINHOLE / OPENCV / FULL_OPENCV, same corner
   pixel origin), so no intrinsics are estimated. Frames are added in frame order, so the
   database's image order (by name) is the capture's.
2. ``pycolmap.match_exhaustive`` for up to ``exhaustive_max_images`` images, else
   ``pycolmap.match_sequential`` (``overlap`` neighbours plus COLMAP's quadratic overlap,
   i + 2^k): bounded time for video-like captures. Both verify pairs geometrically.
3. A ``pycolmap.Reconstruction`` of the known cameras: the database's camera and image ids, one
   trivial rig per camera and one registered trivial frame per image, whose pose is the exact
   world-to-camera of the given c2w (``cameras.c2w_to_colmap_matrix``).
4. ``pycolmap.triangulate_points`` (COLMAP's ``point_triangulator``: triangulates every
   registered image, merges and completes tracks, then bundle-adjusts the POINTS with
   ``fix_existing_frames`` and ``refine_intrinsics=False``, so poses and intrinsics stay
   constant). Two-view tracks are kept (``ignore_two_view_tracks=False``): with exact poses they
   are no less trustworthy, and a dataset of few views has mostly those. The result's poses are
   checked against the given ones afterwards; a moved camera is a RuntimeError (a library
   change, not the user's fault), since its points would not fit the project's cameras.

Shapes and units: ``c2w`` (N, 4, 4) float64 camera-to-world, OpenCV axes
(``cloudstudio.io.cameras``), world units of the capture (metres for the synthetic rooms);
points (M, 3) float32 in the same world frame; colours (M, 3) uint8; errors (M,) float32 mean
reprojection error in pixels; track lengths (M,) int32 (images that see the point).

Measured on ``write_scene(folder, "bench-room", n_views=12, width=160, height=120)`` (2-core
machine, ``tests/io/test_triangulate.py`` prints the figures): about 400 points, median distance
to the nearest ground-truth surface point 2.5 cm in a 5.9 m room, median relative z-depth error
0.5 %, the whole import 1.6 s. SIFT's first octave -1 (2x upsampling) gave 406 points there
against 47 with octave 0, hence the automatic choice below. Beyond ``max_images`` frames an
evenly spaced subset is triangulated (time stays bounded; the points serve every view) and the
other cameras are added to the model at their given poses, so it still holds every camera.

Writes ``work_dir/sparse/0`` (the COLMAP model: the given cameras and the points) and, while it
runs, ``work_dir/triangulation.db`` (removed at the end unless ``keep_database``). Too few points
raise :class:`TooFewPointsError` (an InputError saying how many and what to do). Thread
affinity: blocks the calling thread (CLI main thread or a job worker); pycolmap uses
``num_threads`` of its own.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics, c2w_to_colmap_matrix, intrinsics_to_colmap
from cloudstudio.io.errors import InputError

StageProgress = Callable[[str, int, int], None]  # (stage, done, total), as io.ingest's
_log = logging.getLogger(__name__)
_MIN_PAIR_INLIERS = 15  # COLMAP's default min_num_matches: a pair below it adds no track


class TooFewPointsError(InputError):
    """Triangulation from the known cameras found too few points for depth supervision."""


@dataclass
class TriangulationConfig:
    """How to triangulate; defaults keep a few hundred 1024-px images within minutes on 2 cores."""

    max_image_side: int = 1024        # SIFT sees images downscaled to this longest side (px)
    max_features: int = 4096          # per image
    # None: -1 (2x upsampling, COLMAP's default) when SIFT sees at most 800 px, else 0 (halves
    # the SIFT time on large frames, which have features enough; see the module docstring)
    sift_first_octave: int | None = None
    matching: str = "auto"            # auto | exhaustive | sequential
    exhaustive_max_images: int = 40   # auto: exhaustive up to this many images (780 pairs)
    overlap: int = 10                 # sequential: neighbours matched per image (+ quadratic)
    min_points: int = 100             # fewer raise TooFewPointsError
    # more frames than this: an evenly spaced subset of this many is triangulated (the points
    # serve every view; the model still holds every camera), so time stays bounded
    max_images: int = 400
    min_angle_deg: float = 1.5        # COLMAP's triangulation angle threshold (its default)
    ignore_two_view_tracks: bool = False
    num_threads: int = -1
    seed: int = 0


@dataclass
class Triangulation:
    """Points triangulated from the known cameras (see the module docstring for units)."""

    points: np.ndarray        # (M, 3) float32, world frame of the given c2w
    colors: np.ndarray        # (M, 3) uint8
    errors: np.ndarray        # (M,) float32 px
    track_lengths: np.ndarray  # (M,) int32
    matching: str             # "exhaustive" or "sequential"
    model_dir: Path           # the COLMAP model written (work_dir/sparse/0)
    seconds: dict[str, float] = field(default_factory=dict)

    def summary(self) -> dict:
        """JSON-able figures for project.json and the log."""
        n = len(self.points)
        return {"points": int(n), "matching": self.matching,
                "reprojection_error_px": round(float(self.errors.mean()), 4) if n else None,
                "mean_track_length": round(float(self.track_lengths.mean()), 3) if n else None,
                "seconds": {k: round(v, 2) for k, v in self.seconds.items()}}


def _first_octave(config: TriangulationConfig, frames: Sequence[Path]) -> int:
    if config.sift_first_octave is not None:
        return config.sift_first_octave
    from PIL import Image
    with Image.open(frames[0]) as im:
        side = min(max(im.size), config.max_image_side)
    return -1 if side <= 800 else 0


def _runs(intrinsics: Sequence[Intrinsics], batch: int) -> list[tuple[int, int]]:
    """[start, stop) runs of consecutive frames with equal intrinsics, at most `batch` long."""
    runs, start = [], 0
    for k in range(1, len(intrinsics) + 1):
        if k == len(intrinsics) or intrinsics[k] != intrinsics[start] or k - start == batch:
            runs.append((start, k))
            start = k
    return runs


def extract(db: Path, frames: Sequence[Path], intrinsics: Sequence[Intrinsics],
            config: TriangulationConfig, progress: StageProgress | None = None, batch: int = 8) -> None:
    """SIFT features of every frame into `db`, in frame order; one COLMAP camera per distinct
    Intrinsics, holding our model and params (not estimated)."""
    import pycolmap
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = config.max_image_side
    eo.num_threads = config.num_threads
    eo.sift.max_num_features = config.max_features
    eo.sift.first_octave = _first_octave(config, frames)
    extract_with_cameras(db, frames[0].parent, [p.name for p in frames], intrinsics, eo, progress, batch)


def extract_with_cameras(db: Path, image_root: Path, names: Sequence[str], intrinsics: Sequence[Intrinsics],
                         options, progress: StageProgress | None = None, batch: int = 8) -> None:
    """SIFT (pycolmap FeatureExtractionOptions ``options``) of the images ``names`` under
    ``image_root`` into `db`, in order, in runs of at most ``batch`` with equal intrinsics; one
    COLMAP camera per distinct Intrinsics, holding our model and params (never estimated), shared
    by every image with those intrinsics (looked up by the intrinsics, not the image). Also the
    update registration's extraction (io/register_colmap.py)."""
    import pycolmap
    camera_ids: dict[Intrinsics, int] = {}
    for start, stop in _runs(intrinsics, batch):
        intr = intrinsics[start]
        model, params = intrinsics_to_colmap(intr)
        ro = pycolmap.ImageReaderOptions()
        ro.camera_model = model
        ro.camera_params = ",".join(repr(float(p)) for p in params)  # repr: exact round trip
        ro.existing_camera_id = camera_ids.get(intr, -1)
        pycolmap.extract_features(db, image_root, image_names=list(names[start:stop]),
                                  camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                                  extraction_options=options, device=pycolmap.Device.cpu)
        if intr not in camera_ids:
            with pycolmap.Database.open(db) as database:
                camera_ids[intr] = database.read_image_with_name(names[start]).camera_id
        if progress:
            progress("features", stop, len(names))


def match(db: Path, n_images: int, config: TriangulationConfig,
          progress: StageProgress | None = None) -> str:
    """Match and geometrically verify image pairs; -> the mode used."""
    import pycolmap
    mode = config.matching
    if mode == "auto":
        mode = "exhaustive" if n_images <= config.exhaustive_max_images else "sequential"
    if mode not in ("exhaustive", "sequential"):
        raise ValueError(f"unknown matching mode {config.matching!r}")
    if progress:
        progress("matching", 0, 1)
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = config.num_threads
    if mode == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mo, device=pycolmap.Device.cpu)
    else:
        po = pycolmap.SequentialPairingOptions()
        po.overlap = config.overlap
        po.quadratic_overlap = True
        po.num_threads = config.num_threads
        pycolmap.match_sequential(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
    if progress:
        progress("matching", 1, 1)
    return mode


def known_reconstruction(db: Path, frames: Sequence[Path], intrinsics: Sequence[Intrinsics],
                         c2w: np.ndarray):
    """pycolmap.Reconstruction of the known cameras under the database's camera and image ids:
    every image registered at its given pose, no points. -> (reconstruction, {image_id: k})."""
    import pycolmap
    index = {p.name: k for k, p in enumerate(frames)}
    rec = pycolmap.Reconstruction()
    ids: dict[int, int] = {}
    with pycolmap.Database.open(db) as database:
        cameras = {c.camera_id: c for c in database.read_all_cameras()}
        images = database.read_all_images()
    used: set[int] = set()
    for im in images:
        k = index[im.name]
        camera = cameras[im.camera_id]
        model, params = intrinsics_to_colmap(intrinsics[k])
        if camera.model_name != model or not np.array_equal(camera.params, params):
            raise RuntimeError(f"COLMAP's camera {im.camera_id} ({camera.model_name} "
                               f"{list(camera.params)}) is not frame {k}'s {model} {params}")
        if im.camera_id not in used:
            rec.add_camera_with_trivial_rig(camera)
            used.add(im.camera_id)
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c2w_to_colmap_matrix(c2w[k])))
        ids[im.image_id] = k
    return rec, ids


def _subset(n: int, max_images: int) -> list[int]:
    """Evenly spaced frame indices, all of them when n <= max_images. Known answer: n=5, max 3
    -> [0, 2, 4]."""
    if n <= max_images:
        return list(range(n))
    return sorted({int(k) for k in np.linspace(0, n - 1, max(2, max_images)).round()})


def _add_unused_cameras(rec, frames: Sequence[Path], intrinsics: Sequence[Intrinsics],
                        c2w: np.ndarray, used: Sequence[int]) -> None:
    """Register the frames left out of the subset in `rec` at their given poses (no points), so
    the model written holds every camera."""
    import pycolmap
    cams = {(c.model_name, tuple(c.params), c.width, c.height): i for i, c in rec.cameras.items()}
    next_image = max(rec.images) + 1
    for k in sorted(set(range(len(frames))) - set(used)):
        model, params = intrinsics_to_colmap(intrinsics[k])
        key = (model, tuple(params), intrinsics[k].width, intrinsics[k].height)
        if key not in cams:
            cams[key] = max(rec.cameras) + 1
            rec.add_camera_with_trivial_rig(pycolmap.Camera(
                model=model, width=key[2], height=key[3], params=params, camera_id=cams[key]))
        image = pycolmap.Image(name=frames[k].name, camera_id=cams[key], image_id=next_image)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c2w_to_colmap_matrix(c2w[k])))
        next_image += 1


def _pipeline_options(config: TriangulationConfig):
    import pycolmap
    op = pycolmap.IncrementalPipelineOptions()
    op.num_threads = config.num_threads
    op.random_seed = op.mapper.random_seed = op.triangulation.random_seed = config.seed
    op.fix_existing_frames = True  # point_triangulator sets it too; said here so it is not lost
    op.ba_refine_focal_length = op.ba_refine_principal_point = op.ba_refine_extra_params = False
    op.triangulation.ignore_two_view_tracks = config.ignore_two_view_tracks
    op.triangulation.min_angle = config.min_angle_deg
    op.mapper.filter_min_tri_angle = config.min_angle_deg
    return op


def _check_fixed(rec, ids: dict[int, int], c2w: np.ndarray) -> None:
    """RuntimeError if pycolmap moved a given camera (beyond rounding)."""
    for image_id, k in ids.items():
        want = c2w_to_colmap_matrix(c2w[k])
        got = rec.image(image_id).cam_from_world().matrix()
        tol = 1e-9 * (1.0 + float(np.abs(want[:, 3]).max()))
        if not np.allclose(got, want, rtol=0.0, atol=tol):
            raise RuntimeError(f"pycolmap moved the fixed camera of frame {k} "
                               f"(by {float(np.abs(got - want).max()):.3g})")


def _too_few(db: Path, n_points: int, n_images: int, config: TriangulationConfig) -> TooFewPointsError:
    import pycolmap
    with pycolmap.Database.open(db) as database:
        kps = [database.num_keypoints_for_image(im.image_id) for im in database.read_all_images()]
        _pairs, geoms = database.read_two_view_geometries()
    good = sum(len(g.inlier_matches) >= _MIN_PAIR_INLIERS for g in geoms)
    return TooFewPointsError(
        f"Only {n_points} 3D points could be triangulated from the {n_images} known cameras "
        f"(at least {config.min_points} are needed for depth supervision): the images have a "
        f"median of {float(np.median(kps)) if kps else 0.0:.0f} features and {good} of "
        f"{len(geoms)} matched pairs share {_MIN_PAIR_INLIERS} or more.",
        "The images may show too little texture or overlap. Import without triangulation "
        "(triangulate=False) to train without depth targets, or give the dataset's own sparse "
        "points (ply_file_path in a transforms.json, points3D in a COLMAP model).")


def _points_of(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    pts = [rec.points3D[i] for i in sorted(rec.point3D_ids())]  # id order: deterministic
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    err = np.array([p.error for p in pts], np.float32)
    tracks = np.array([p.track.length() for p in pts], np.int32)
    return xyz, rgb, err, tracks


def _checked(frames, intrinsics, c2w) -> tuple[list[Path], np.ndarray]:
    frames = [Path(f) for f in frames]
    c2w = np.asarray(c2w, np.float64).reshape(-1, 4, 4)
    if not (len(frames) == len(intrinsics) == len(c2w)) or len(frames) < 2:
        raise ValueError(f"need N >= 2 frames, intrinsics and poses alike, got {len(frames)}, "
                         f"{len(intrinsics)}, {len(c2w)}")
    if len({f.parent for f in frames}) != 1 or len({f.name for f in frames}) != len(frames):
        raise ValueError("frames must be distinct files of one folder")
    return frames, c2w


def _triangulate_fixed(db: Path, frames: list[Path], intrinsics: Sequence[Intrinsics],
                       c2w: np.ndarray, used: list[int], model_dir: Path, config: TriangulationConfig):
    """pycolmap.triangulate_points on the known cameras of frames `used` (features and matches
    in `db`); checks that no camera moved, adds the unused ones and writes the model."""
    import pycolmap
    rec, ids = known_reconstruction(db, [frames[k] for k in used], [intrinsics[k] for k in used],
                                    c2w[used])
    out = pycolmap.triangulate_points(rec, db, frames[0].parent, model_dir, clear_points=True,
                                      options=_pipeline_options(config), refine_intrinsics=False)
    _check_fixed(out, ids, c2w[used])
    if len(used) < len(frames):
        _add_unused_cameras(out, frames, intrinsics, c2w, used)
        out.write(model_dir)
    return out


def triangulate(frames: Sequence[Path], intrinsics: Sequence[Intrinsics], c2w: np.ndarray,
                work_dir: Path, config: TriangulationConfig | None = None,
                progress: StageProgress | None = None, keep_database: bool = False) -> Triangulation:
    """Sparse points seen by the known cameras (frames[k], intrinsics[k], c2w[k]); poses fixed.

    Args:
        frames: N >= 2 image files, in capture order, all in one folder.
        intrinsics: N Intrinsics (equal ones become one COLMAP camera).
        c2w: (N, 4, 4) float64 camera-to-world, OpenCV axes, capture units.
        work_dir: gets sparse/0 (the COLMAP model) and, while running, triangulation.db.
        progress: progress(stage, done, total), stage "features", "matching", "triangulation".
    Raises:
        TooFewPointsError (an InputError): fewer than config.min_points points.
    """
    import pycolmap
    config = config or TriangulationConfig()
    frames, c2w = _checked(frames, intrinsics, c2w)
    pycolmap.logging.minloglevel = 2  # warnings and errors only; our own log says what happens
    pycolmap.set_random_seed(config.seed)
    work_dir = Path(work_dir)
    model_dir = work_dir / "sparse" / "0"
    model_dir.mkdir(parents=True, exist_ok=False)
    db = work_dir / "triangulation.db"
    db.unlink(missing_ok=True)
    seconds: dict[str, float] = {}
    used = _subset(len(frames), config.max_images)
    try:
        t0 = time.perf_counter()
        extract(db, [frames[k] for k in used], [intrinsics[k] for k in used], config, progress)
        seconds["features"] = time.perf_counter() - t0
        _log.info("triangulate: features of %d of %d frames in %.2f s", len(used), len(frames),
                  seconds["features"])
        t0 = time.perf_counter()
        mode = match(db, len(used), config, progress)
        seconds["matching"] = time.perf_counter() - t0
        _log.info("triangulate: %s matching in %.2f s", mode, seconds["matching"])
        t0 = time.perf_counter()
        if progress:
            progress("triangulation", 0, 1)
        out = _triangulate_fixed(db, frames, intrinsics, c2w, used, model_dir, config)
        seconds["triangulation"] = time.perf_counter() - t0
        if progress:
            progress("triangulation", 1, 1)
        xyz, rgb, err, tracks = _points_of(out)
        _log.info("triangulate: %d points (%.3f px) in %.2f s", len(xyz),
                  float(err.mean()) if len(err) else float("nan"), seconds["triangulation"])
        if len(xyz) < config.min_points:
            raise _too_few(db, len(xyz), len(used), config)
    except BaseException:
        shutil.rmtree(model_dir, ignore_errors=True)  # no half or failed model is left
        with contextlib.suppress(OSError):
            model_dir.parent.rmdir()
        raise
    finally:
        if not keep_database:
            db.unlink(missing_ok=True)
    return Triangulation(xyz, rgb, err, tracks, mode, model_dir, seconds)
