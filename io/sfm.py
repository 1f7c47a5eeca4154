"""Structure from motion: keyframes -> cameras (intrinsics, c2w) + sparse points, with pycolmap.

pycolmap does the work (SIFT on the CPU, matching with geometric verification, incremental
mapping with bundle adjustment). This module chooses how to call it for the capture at hand and
turns its silent failures into clear messages:

- features: SIFT on an image downscaled inside COLMAP to `max_image_side` (keypoints come back in
  full-frame pixels, so intrinsics stay at the frames' resolution); one shared self-calibrated
  camera per image-size group (a video has one group; a phone photo set may have portrait and
  landscape groups);
- pairs: video -> sequential neighbours (`overlap`), then loop closure guided by poses: after a
  first sequential-only model, frames far apart in time whose cameras are close and look the same
  way are matched too and the model is rebuilt. COLMAP's own loop detection needs a
  vocabulary-tree file that cannot be downloaded here; and matching every k-th frame against all
  others (tried first) folded the beer capture, whose can and floor tiles look alike from
  several sides, into a trajectory with three 10-unit jumps — appearance alone proposes false
  loops there, poses do not. Small photo sets -> exhaustive;
- mapping: incremental, largest model kept; the principal point is refined for photo sets
  (`cloudstudio bench sfm --scene fountain-P11 [--refine-pp no]`: median rotation error 0.12 deg
  refined, 0.46 deg fixed at the image centre) but not for video, whose
  forward motion makes it poorly constrained.

pycolmap returns an empty result instead of raising when nothing registers: `diagnose()` reads
the database (keypoints per image, verified pairs, the share of pure-rotation/planar pairs) and
raises ReconstructionError saying why and what to film instead.

Output convention: cloudstudio.io.cameras (OpenCV-axes c2w, pixel-corner origin = COLMAP's).
Thread affinity: run_sfm blocks its calling thread (a job worker); `cancel` is a
pycolmap.CancellationToken-like object with is_cancelled().
"""

from __future__ import annotations

import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from cloudstudio.io.errors import ReconstructionError

Progress = Callable[[int, int, str], None]
_log = logging.getLogger(__name__)


@dataclass
class SfMConfig:
    """How to run SfM. Defaults chosen by `cloudstudio bench sfm` on this project's machines."""

    max_image_side: int = 1280        # SIFT runs on frames downscaled to this longest side (px)
    max_features: int = 4096          # per image, at most ...
    pixels_per_feature: int = 150     # ... and one per this many pixels (640x480 -> 2048)
    # -1 upsamples 2x before SIFT (COLMAP's default), 0 does not: on the demo room 0 halved the
    # CPU time of SfM (139 -> 69 s) at 0.012 -> 0.018 deg median rotation error. None: video 0
    # (many frames), photos -1 (few frames, accuracy first).
    sift_first_octave: int | None = None
    matching: str = "auto"            # auto | sequential | exhaustive
    exhaustive_max_images: int = 120  # auto: exhaustive up to this many photos
    overlap: int = 10                 # sequential neighbours matched per frame
    loop_closure: bool = True         # video: pose-guided loop pairs + a second mapping pass
    loop_max_angle_deg: float = 30.0  # loop pair: viewing directions within this angle ...
    loop_max_distance: float = 0.3    # ... and centres closer than this x median scene depth
    loop_per_frame: int = 3           # at most this many loop partners per frame
    camera_model: str = "auto"        # auto | SIMPLE_RADIAL | RADIAL | OPENCV | PINHOLE ...
    refine_principal_point: bool | None = None  # None: photos yes, video no
    seed: int = 0
    num_threads: int = -1
    # camera-path extent / median scene depth below which the "3D" is really a panorama
    # (measured: pure rotation in 2 deg steps gave 0.06; Strecha fountain 1.5)
    min_parallax_ratio: float = 0.1


@dataclass
class SfMResult:
    """Cameras recovered by SfM, in COLMAP's (arbitrary similarity) capture frame.

    Attributes:
        names: registered frame file names, in frame order.
        intrinsics: one cloudstudio.io.cameras.Intrinsics per registered frame.
        c2w: (N, 4, 4) float64 camera-to-world, OpenCV axes.
        points: (M, 3) float32; colors: (M, 3) uint8; point_errors: (M,) reprojection px.
        total: frames given; reprojection_error: mean px; seconds: per stage.
    """

    names: list[str]
    intrinsics: list
    c2w: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    point_errors: np.ndarray
    total: int
    reprojection_error: float
    seconds: dict[str, float] = field(default_factory=dict)
    model_dir: Path | None = None
    n_models: int = 1
    loop_pairs: int = 0  # loop-closure pairs matched in the second pass

    @property
    def registered(self) -> int:
        return len(self.names)


def _quiet_colmap() -> None:
    import pycolmap
    pycolmap.logging.minloglevel = 2  # warnings and errors only; our own log says what happens


def _size_groups(frames: Sequence[Path]) -> list[list[Path]]:
    from PIL import Image
    groups: dict[tuple[int, int], list[Path]] = {}
    for path in frames:
        with Image.open(path) as im:
            groups.setdefault(im.size, []).append(path)
    return list(groups.values())


def _camera_model(config: SfMConfig, kind: str) -> str:
    if config.camera_model != "auto":
        return config.camera_model
    return "RADIAL" if kind == "images" else "SIMPLE_RADIAL"


def extract(db: Path, frames: Sequence[Path], config: SfMConfig, kind: str,
            progress: Progress | None = None, batch: int = 8) -> None:
    """SIFT features for every frame into the database, one shared camera per size group."""
    import pycolmap
    image_dir = frames[0].parent
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = config.max_image_side
    eo.num_threads = config.num_threads
    from PIL import Image
    with Image.open(frames[0]) as im:
        scale = min(1.0, config.max_image_side / max(im.size))
        area = im.size[0] * im.size[1] * scale * scale  # pixels SIFT actually sees
    octave = config.sift_first_octave
    eo.sift.first_octave = (0 if kind == "video" else -1) if octave is None else octave
    eo.sift.max_num_features = int(min(config.max_features, max(1024, area / config.pixels_per_feature)))
    done = 0
    for group in _size_groups(frames):
        camera_id = -1
        for start in range(0, len(group), batch):
            ro = pycolmap.ImageReaderOptions()
            ro.camera_model = _camera_model(config, kind)
            ro.existing_camera_id = camera_id
            names = [p.name for p in group[start:start + batch]]
            pycolmap.extract_features(db, image_dir, image_names=names,
                                      camera_mode=pycolmap.CameraMode.SINGLE, reader_options=ro,
                                      extraction_options=eo, device=pycolmap.Device.cpu)
            if camera_id < 0:
                with pycolmap.Database.open(db) as database:
                    camera_id = database.read_image_with_name(names[0]).camera_id
            done += len(names)
            if progress:
                progress(done, len(frames), "features")


def pair_list(n: int, overlap: int) -> list[tuple[int, int]]:
    """Frame-index pairs for a video: i with i+1..i+overlap. Sorted, i < j.

    Known answer: n=4, overlap=2 -> (0,1) (0,2) (1,2) (1,3) (2,3).
    """
    return [(i, j) for i in range(n) for j in range(i + 1, min(n, i + overlap + 1))]


def loop_pairs(c2w: np.ndarray, index: Sequence[int], points: np.ndarray, config: SfMConfig
               ) -> list[tuple[int, int]]:
    """Loop-closure candidates from a first model: frames more than `overlap` apart in time whose
    camera centres lie within loop_max_distance x median depth and whose viewing directions differ
    by less than loop_max_angle_deg; the `loop_per_frame` closest per frame.

    Args: c2w (N,4,4) of registered frames; index (N,) their frame indices; points (M,3).
    """
    n = len(c2w)
    if n < 2:
        return []
    centres, views = c2w[:, :3, 3], c2w[:, :3, 2]
    depth = _median_depth(c2w, points)
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    cos = np.clip(views @ views.T, -1.0, 1.0)
    gap = np.abs(np.subtract.outer(np.asarray(index), np.asarray(index)))
    ok = (gap > config.overlap) & (dist < config.loop_max_distance * depth) \
        & (cos > np.cos(np.radians(config.loop_max_angle_deg)))
    pairs: set[tuple[int, int]] = set()
    for i in range(n):
        for j in [j for j in np.argsort(dist[i]) if ok[i, j]][: config.loop_per_frame]:
            a, b = sorted((int(index[i]), int(index[j])))
            pairs.add((a, b))
    return sorted(pairs)


def match_pair_list(db: Path, names: Sequence[str], pairs: list[tuple[int, int]], num_threads: int,
                    on_chunk=None, chunk: int = 60) -> None:
    """Match the image pairs ``pairs`` (indices into ``names``, the database's image names) with
    pycolmap on the CPU, ``chunk`` pairs per call (a pairs.txt beside ``db``); ``on_chunk(done,
    total)`` after each (ingest's and the update registration's matching, io/register_colmap.py)."""
    import pycolmap
    mo = pycolmap.FeatureMatchingOptions()
    mo.num_threads = num_threads
    list_path = db.with_name("pairs.txt")
    for start in range(0, len(pairs), chunk):
        part = pairs[start:start + chunk]
        list_path.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in part))
        po = pycolmap.ImportedPairingOptions()
        po.match_list_path = str(list_path)
        pycolmap.match_image_pairs(db, matching_options=mo, pairing_options=po, device=pycolmap.Device.cpu)
        if on_chunk is not None:
            on_chunk(min(start + chunk, len(pairs)), len(pairs))


def _match_pairs(db: Path, frames: Sequence[Path], pairs: list[tuple[int, int]], config: SfMConfig,
                 progress: Progress | None, chunk: int = 60) -> None:
    match_pair_list(db, [p.name for p in frames], pairs, config.num_threads,
                    None if progress is None else (lambda done, total: progress(done, total, "matching")), chunk)


def match(db: Path, frames: Sequence[Path], config: SfMConfig, kind: str,
          progress: Progress | None = None) -> str:
    """Match and geometrically verify the first pairs; returns the mode used
    ("exhaustive" or "sequential")."""
    mode = config.matching
    if mode == "auto":
        mode = "exhaustive" if kind == "images" and len(frames) <= config.exhaustive_max_images else "sequential"
    n = len(frames)
    if mode == "exhaustive":
        pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    else:
        pairs = pair_list(n, config.overlap)
    _match_pairs(db, frames, pairs, config, progress)
    return mode


def _pipeline_options(config: SfMConfig, kind: str):
    import pycolmap
    op = pycolmap.IncrementalPipelineOptions()
    op.num_threads = config.num_threads
    op.random_seed = config.seed
    op.mapper.random_seed = config.seed
    op.triangulation.random_seed = config.seed
    refine_pp = config.refine_principal_point
    op.ba_refine_principal_point = (kind == "images") if refine_pp is None else refine_pp
    return op


def map_cameras(db: Path, frames: Sequence[Path], out_dir: Path, config: SfMConfig, kind: str,
                progress: Progress | None = None, cancel=None) -> tuple[object, int]:
    """Incremental mapping; returns (largest pycolmap.Reconstruction or None, number of models)."""
    import pycolmap
    pycolmap.set_random_seed(config.seed)
    op = _pipeline_options(config, kind)
    counter = {"n": 0}

    def next_image() -> None:
        counter["n"] += 1
        if progress:
            progress(min(counter["n"], len(frames)), len(frames), "registering")

    if out_dir.exists():
        shutil.rmtree(out_dir)
    out_dir.mkdir(parents=True)
    recs = pycolmap.incremental_mapping(db, frames[0].parent, out_dir, options=op,
                                        next_image_callback=next_image, cancellation_token=cancel)
    if not recs:
        return None, 0
    best_id = max(recs, key=lambda k: recs[k].num_reg_images())
    return recs[best_id], len(recs)


def intrinsics_from_colmap(camera) -> object:
    """cloudstudio Intrinsics from a pycolmap.Camera (same pixel convention, no offset)."""
    from cloudstudio.io.cameras import Intrinsics
    p = list(camera.params)
    model = camera.model.name
    w, h = int(camera.width), int(camera.height)
    if model == "SIMPLE_PINHOLE":
        return Intrinsics(w, h, p[0], p[0], p[1], p[2])
    if model == "PINHOLE":
        return Intrinsics(w, h, p[0], p[1], p[2], p[3])
    if model == "SIMPLE_RADIAL":
        return Intrinsics(w, h, p[0], p[0], p[1], p[2], k1=p[3])
    if model == "RADIAL":
        return Intrinsics(w, h, p[0], p[0], p[1], p[2], k1=p[3], k2=p[4])
    if model in ("OPENCV", "FULL_OPENCV"):
        return Intrinsics(w, h, p[0], p[1], p[2], p[3], k1=p[4], k2=p[5], p1=p[6], p2=p[7],
                          k3=p[8] if model == "FULL_OPENCV" else 0.0)
    raise ValueError(f"camera model {model} is not supported")


def result_from_reconstruction(rec, frames: Sequence[Path]) -> SfMResult:
    """Convert a pycolmap.Reconstruction to SfMResult (registered frames in frame order)."""
    order = {p.name: i for i, p in enumerate(frames)}
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: order.get(im.name, 1 << 30))
    c2w = np.zeros((len(images), 4, 4))
    for k, im in enumerate(images):
        w2c = np.eye(4)
        w2c[:3, :4] = im.cam_from_world().matrix()
        c2w[k] = np.linalg.inv(w2c)
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3)
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3)
    err = np.array([p.error for p in pts], np.float32)
    return SfMResult(names=[im.name for im in images],
                     intrinsics=[intrinsics_from_colmap(rec.cameras[im.camera_id]) for im in images],
                     c2w=c2w, points=xyz, colors=rgb, point_errors=err, total=len(frames),
                     reprojection_error=float(rec.compute_mean_reprojection_error()))


def _median_depth(c2w: np.ndarray, points: np.ndarray) -> float:
    """Median over views of the median depth (along +z) of the points in front of each camera."""
    pts = np.asarray(points, np.float64)[:: max(1, len(points) // 2000)]
    depths = []
    for m in c2w:
        z = (pts - m[:3, 3]) @ m[:3, 2]
        z = z[z > 0]
        if len(z):
            depths.append(np.median(z))
    return float(np.median(depths)) if depths else 0.0


def parallax_ratio(result: SfMResult) -> float:
    """Extent of the camera centres / median depth of the sparse points in the views.

    Known answer: cameras spread 1 m apart looking at points 2 m away -> 0.5.
    """
    if len(result.points) == 0:
        return 0.0
    centres = result.c2w[:, :3, 3]
    extent = float(np.linalg.norm(centres.max(0) - centres.min(0)))
    return extent / max(_median_depth(result.c2w, result.points), 1e-12)


def diagnose(db: Path, n_frames: int, n_registered: int) -> ReconstructionError:
    """Say why SfM could not register the capture, from what the database holds."""
    import pycolmap
    if n_frames < 3:
        return ReconstructionError(f"Only {n_frames} frame(s) to reconstruct from; 3D needs at least 3.",
                                   "Film a slow 10-30 second walk around the room, or add more photos.")
    with pycolmap.Database.open(db) as database:
        images = database.read_all_images()
        kps = [database.num_keypoints_for_image(im.image_id) for im in images]
        pairs, geoms = database.read_two_view_geometries()
    median_kp = float(np.median(kps)) if kps else 0.0
    cfg = pycolmap.TwoViewGeometryConfiguration
    good = [g for g in geoms if len(g.inlier_matches) >= 15]
    rotation_only = [g for g in good if g.config in (cfg.PLANAR, cfg.PANORAMIC, cfg.PLANAR_OR_PANORAMIC)]
    head = f"Camera positions could not be found: {n_registered} of {n_frames} frames registered."
    if median_kp < 150:
        return ReconstructionError(
            f"{head} The frames show almost no detail (median {median_kp:.0f} features per frame): "
            "blank walls, darkness or motion blur.",
            "Film in good light, move slowly, and keep textured things (furniture, pictures, "
            "patterned surfaces) in view.")
    if len(good) < max(2, n_frames // 4):
        return ReconstructionError(
            f"{head} Too few frames overlap ({len(good)} matching pairs).",
            "Move more slowly so each frame shares most of its view with the next one.")
    if rotation_only and len(rotation_only) >= 0.6 * len(good):
        return ReconstructionError(
            f"{head} The camera mostly turned on the spot ({len(rotation_only)} of {len(good)} "
            "pairs show no parallax), so depth cannot be measured.",
            "Walk sideways while filming (step around the room, not just turn), about 1 m between "
            "the first and last view of each wall.")
    return ReconstructionError(
        f"{head} The views do not connect into one consistent scene.",
        "Film one continuous slow walk with lots of overlap, and avoid mirrors and moving people.")


def _close_loops(db, frames, work_dir, config, kind, rec, n_models, seconds, stage_progress, cancel):
    """Second pass: match pose-guided loop pairs of the first model, re-triangulate every track
    with them (so tracks join across the loop) and bundle-adjust poses, intrinsics and points.
    Re-running the whole incremental mapping instead cost as much again as the first pass."""
    import pycolmap
    first = result_from_reconstruction(rec, frames)
    order = {p.name: i for i, p in enumerate(frames)}
    pairs = loop_pairs(first.c2w, [order[n] for n in first.names], first.points, config)
    seconds["_loop_pairs"] = len(pairs)  # a count, moved out of the timings by run_sfm
    if not pairs:
        return rec, n_models
    t0 = time.perf_counter()
    _match_pairs(db, frames, pairs, config, stage_progress("matching"))
    out = work_dir / "models2"
    out.mkdir(parents=True, exist_ok=True)
    rec2 = pycolmap.triangulate_points(rec, db, frames[0].parent, out, clear_points=True,
                                       options=_pipeline_options(config, kind))
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_principal_point = _pipeline_options(config, kind).ba_refine_principal_point
    ba.print_summary = False
    ba.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1  # a wrong loop match must not pull
    # the first model is already adjusted: stop on a relative cost change of 1e-6 (measured on the
    # demo room: 3 s instead of 24 s for the default tolerance of 0, same poses to 1e-9 deg)
    ba.ceres.solver_options.function_tolerance = 1e-6
    ba.ceres.solver_options.max_num_iterations = 50
    pycolmap.bundle_adjustment(rec2, ba)
    seconds["loop_closure"] = time.perf_counter() - t0
    if rec2.num_reg_images() >= rec.num_reg_images() and rec2.num_points3D() > 0:
        return rec2, n_models
    return rec, n_models


def run_sfm(frames: Sequence[Path], work_dir: Path, config: SfMConfig | None = None,
            kind: str = "video", progress: Callable[[str, int, int], None] | None = None,
            cancel=None) -> SfMResult:
    """Keyframes -> SfMResult. Writes work_dir/database.db and work_dir/sparse/0 (COLMAP model).

    Args:
        frames: frame files, in capture order, all in one folder.
        kind: "video" (sequential + loop pairs, fixed principal point) or "images".
        progress: called as progress(stage, done, total).
    Raises:
        ReconstructionError: fewer than 3 frames registered, with the reason and what to do.
    """
    config = config or SfMConfig()
    frames = [Path(f) for f in frames]
    if len(frames) < 3:
        raise diagnose(Path("/nonexistent"), len(frames), 0)
    _quiet_colmap()
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    if db.exists():
        db.unlink()
    seconds: dict[str, float] = {}

    def stage_progress(stage: str) -> Progress | None:
        return (lambda d, t, _m: progress(stage, d, t)) if progress else None

    t0 = time.perf_counter()
    extract(db, frames, config, kind, stage_progress("features"))
    seconds["features"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    mode = match(db, frames, config, kind, stage_progress("matching"))
    seconds["matching"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec, n_models = map_cameras(db, frames, work_dir / "models", config, kind, stage_progress("mapping"), cancel)
    seconds["mapping"] = time.perf_counter() - t0
    n_reg = rec.num_reg_images() if rec is not None else 0
    if rec is None or n_reg < 3:
        raise diagnose(db, len(frames), n_reg)
    if mode == "sequential" and config.loop_closure:
        rec, n_models = _close_loops(db, frames, work_dir, config, kind, rec, n_models, seconds,
                                     stage_progress, cancel)
    final = work_dir / "sparse" / "0"
    if final.exists():
        shutil.rmtree(final)
    final.mkdir(parents=True)
    rec.write(final)
    shutil.rmtree(work_dir / "models", ignore_errors=True)
    shutil.rmtree(work_dir / "models2", ignore_errors=True)
    result = result_from_reconstruction(rec, frames)
    ratio = parallax_ratio(result)
    if ratio < config.min_parallax_ratio:
        raise ReconstructionError(
            f"The camera mostly turned on the spot: it moved {ratio:.3f} times the distance to the "
            f"scene ({result.registered} of {len(frames)} frames), too little to measure depth.",
            "Walk sideways while filming (step around the room, not just turn), about 1 m between "
            "the first and last view of each wall.")
    result.loop_pairs = int(seconds.pop("_loop_pairs", 0))
    result.seconds, result.model_dir, result.n_models = seconds, final, n_models
    _log.info("sfm: %d/%d registered, %d points, %.3f px, %s", result.registered, result.total,
              len(result.points), result.reprojection_error, seconds)
    return result
