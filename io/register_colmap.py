"""The pycolmap steps of :mod:`cloudstudio.io.register` (its docstring says why each is there):
one database of old and new frames under one image root, the pairs to match, the old cameras
as a fixed reconstruction, and the pipeline options that keep them fixed.

Shapes and units as in io/register.py. Thread affinity: the caller's thread.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics, c2w_to_colmap_matrix

if TYPE_CHECKING:
    from cloudstudio.io.register import RegisterConfig

StageProgress = Callable[[str, int, int], None]
OLD, NEW = "old", "new"


def link_images(root: Path, old_frames: Sequence[Path], new_frames: Sequence[Path]) -> list[str]:
    """Symlinks root/old/<name>, root/new/<name>; -> COLMAP image names, old then new."""
    names = []
    for sub, frames in ((OLD, old_frames), (NEW, new_frames)):
        (root / sub).mkdir(parents=True)
        for p in frames:
            os.symlink(Path(p).resolve(), root / sub / Path(p).name)
            names.append(f"{sub}/{Path(p).name}")
    return names


def _first_octave(config: RegisterConfig, intr: Intrinsics) -> int:
    if config.sift_first_octave is not None:
        return config.sift_first_octave
    return -1 if min(max(intr.width, intr.height), config.max_image_side) <= 800 else 0


def extract(db: Path, image_root: Path, names: Sequence[str], intrinsics: Sequence[Intrinsics],
             config: RegisterConfig, progress: StageProgress | None, batch: int = 8) -> None:
    """SIFT of every image into db; one COLMAP camera per distinct Intrinsics, ours, shared by old
    and new frames alike (camera ids are looked up by the intrinsics, not by the frame)."""
    import pycolmap
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = config.max_image_side
    eo.num_threads = config.num_threads
    eo.sift.max_num_features = config.max_features
    eo.sift.first_octave = _first_octave(config, intrinsics[0])
    from cloudstudio.io.triangulate import extract_with_cameras
    extract_with_cameras(db, image_root, names, intrinsics, eo, progress, batch)


def pairs_to_match(n_old: int, n_new: int, config: RegisterConfig) -> list[tuple[int, int]]:
    """Index pairs (old frames 0..n_old-1, new frames n_old..): old x old neighbours, new x new
    neighbours, new x (evenly spaced) old. Known answer: n_old=3, n_new=2, overlaps 1 ->
    (0,1) (1,2) (3,4) then every new with every old: (0,3) (1,3) (2,3) (0,4) (1,4) (2,4)."""
    pairs = [(i, j) for i in range(n_old) for j in range(i + 1, min(n_old, i + config.old_overlap + 1))]
    pairs += [(n_old + i, n_old + j) for i in range(n_new)
              for j in range(i + 1, min(n_new, i + config.new_overlap + 1))]
    per_new = max(1, min(n_old, config.max_new_old_pairs // max(1, n_new)))
    olds = sorted({int(k) for k in np.linspace(0, n_old - 1, per_new).round()})
    pairs += [(o, n_old + j) for j in range(n_new) for o in olds]
    return pairs


def match(db: Path, names: Sequence[str], pairs: list[tuple[int, int]], config: RegisterConfig,
           progress: StageProgress | None, chunk: int = 200) -> None:
    """Match ``pairs`` (indices into ``names``) with ingest's matcher (io.sfm.match_pair_list)."""
    from cloudstudio.io.sfm import match_pair_list
    match_pair_list(db, names, pairs, config.num_threads,
                    None if progress is None else (lambda done, total: progress("matching", done, total)), chunk)


def old_reconstruction(db: Path, old_names: Sequence[str], old_c2w: np.ndarray):
    """The old cameras at their exact poses under the database's ids, no points.
    -> (reconstruction, {image_id: old index})."""
    import pycolmap
    index = {n: k for k, n in enumerate(old_names)}
    rec = pycolmap.Reconstruction()
    ids: dict[int, int] = {}
    with pycolmap.Database.open(db) as database:
        cameras = {c.camera_id: c for c in database.read_all_cameras()}
        images = database.read_all_images()
    for im in images:
        if im.name not in index:
            continue
        if im.camera_id not in rec.cameras:
            rec.add_camera_with_trivial_rig(cameras[im.camera_id])
        k = index[im.name]
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(c2w_to_colmap_matrix(old_c2w[k])))
        ids[im.image_id] = k
    return rec, ids


def pipeline_options(config: RegisterConfig):
    import pycolmap
    op = pycolmap.IncrementalPipelineOptions()
    op.num_threads = config.num_threads
    op.random_seed = op.mapper.random_seed = op.triangulation.random_seed = config.seed
    op.fix_existing_frames = True      # the old cameras are constant in every bundle adjustment
    op.ba_refine_focal_length = op.ba_refine_principal_point = op.ba_refine_extra_params = False
    op.ba_refine_sensor_from_rig = False
    op.mapper.abs_pose_refine_focal_length = op.mapper.abs_pose_refine_extra_params = False
    op.mapper.abs_pose_min_num_inliers = config.abs_pose_min_inliers
    op.multiple_models = False         # a second model of the new frames alone is not wanted
    op.triangulation.ignore_two_view_tracks = False
    return op
