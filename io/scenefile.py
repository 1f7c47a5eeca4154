"""A project's cameras on disk: sfm/scene.json (+ sfm/points.ply), read back as SceneData.

scene.json holds, in capture coordinates (COLMAP's frame) and the cloudstudio.io.cameras
convention: frame names, per-frame intrinsics, c2w matrices, the up vector, and the similarity
`normalization` (4x4, capture -> model frame: up = +z, centred, cameras and points within about
[-1, 1]) so anything computed in the model frame can be taken back to capture coordinates with its
inverse. Points are a binary PLY with colours, so any point-cloud tool can open them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cloudstudio.io.atomic import atomic_write_json
from cloudstudio.io.errors import ProjectError
from cloudstudio.io.ply import read_points_ply, write_points_ply

SCENE_SCHEMA = 1


def save_scene(sfm_dir: Path, result, up: np.ndarray, normalization: np.ndarray, stats: dict) -> None:
    """Write scene.json and points.ply for an SfMResult (see cloudstudio.io.sfm)."""
    write_points_ply(sfm_dir / "points.ply", result.points, result.colors)
    doc = {"schema": SCENE_SCHEMA, "frames": result.names,
           "intrinsics": [k.to_dict() for k in result.intrinsics],
           "c2w": [np.asarray(m, float).tolist() for m in result.c2w],
           "up": np.asarray(up, float).tolist(),
           "normalization": np.asarray(normalization, float).tolist(),
           "stats": stats}
    atomic_write_json(sfm_dir / "scene.json", doc)


def load_scene(project_root: Path, holdout_every: int = 8):
    """SceneData of an ingested project (capture coordinates; see module docstring)."""
    from cloudstudio.io.cameras import Intrinsics
    from cloudstudio.io.dataset import SceneData
    path = Path(project_root) / "sfm" / "scene.json"
    if not path.is_file():
        raise ProjectError(f"The project '{project_root}' has no cameras yet ({path} is missing).",
                           "Run `cloudstudio ingest` on a video or photo folder first.")
    from cloudstudio.io.file_schemas import SCENE_FIX, damaged, parse_scene_file, read_json
    doc = parse_scene_file(read_json(path, "camera file", SCENE_FIX), path, SCENE_SCHEMA)
    frames_dir = Path(project_root) / "frames"
    c2w = np.asarray(doc.c2w, np.float64).reshape(-1, 4, 4)
    names = list(doc.frames)
    up, norm = np.asarray(doc.up, np.float64), np.asarray(doc.normalization, np.float64)
    try:
        intr = [Intrinsics.from_dict(d) for d in doc.intrinsics]
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise damaged(path, "camera file", f"'intrinsics': {exc}", SCENE_FIX) from None
    xyz, rgb = _read_points(path.with_name("points.ply"))
    scene = SceneData(image_paths=[frames_dir / n for n in names], intrinsics=intr, c2w=c2w,
                      points=xyz, point_colors=rgb, up=up, train_indices=[], test_indices=[],
                      metadata={"normalization": norm.tolist(), "stats": doc.stats})
    scene.split(holdout_every=holdout_every)
    return scene


def _read_points(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """sfm/points.ply (its header checked before anything is allocated), or ProjectError."""
    from cloudstudio.io.errors import InputError
    from cloudstudio.io.file_schemas import SCENE_FIX
    from cloudstudio.io.validate import check_ply_header
    if not path.is_file():
        raise ProjectError(f"The project's point file '{path}' is missing.", SCENE_FIX)
    try:
        check_ply_header(path)
        return read_points_ply(path)
    except InputError as exc:
        raise ProjectError(exc.what, SCENE_FIX) from None
    except Exception as exc:  # trimesh raises many types for a damaged file
        raise ProjectError(f"The project's point file '{path}' is damaged ({str(exc)[:200]}).",
                           SCENE_FIX) from None
