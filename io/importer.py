"""Bring and take camera data: transforms.json (nerfstudio / instant-ngp), COLMAP models, LLFF.

`import_dataset` makes a project from posed images that another tool produced (no SfM is run);
`export_cameras` writes a project's cameras as transforms.json or copies its COLMAP model.
Images are copied into the project's frames/ (renumbered, so names from different folders never
collide); the project is built in a temporary folder and renamed into place when complete.

A dataset without sparse points gets them triangulated from its known, fixed cameras
(:mod:`cloudstudio.io.triangulate`), so depth-supervised training has targets; they are stored
as a dataset's own points are (sfm/points.ply, read back by scenefile.load_scene), with the
COLMAP model of the given cameras in sfm/sparse/0. The cameras are stored exactly as loaded.
"""

from __future__ import annotations

import copy
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

from cloudstudio.io.atomic import atomic_dir
from cloudstudio.io.errors import InputError, ProjectError

StageProgress = Callable[[str, int, int], None]  # (stage, done, total), as io.ingest's


def _dataset_folders(src: Path, images: Path | None) -> tuple[str, Path, list[Path]]:
    """(kind, images folder, the folders the dataset may read from) of the dataset at `src`:
    its own folder (a COLMAP model's: the one above sparse/) or the `--images` folder given."""
    if src.suffix == ".json" or (src.is_dir() and any(src.glob("transforms*.json"))):
        folder = src if src.is_dir() else src.parent
        return "transforms", folder, [folder] + ([images] if images is not None else [])
    if src.name.endswith(".npy"):
        return "llff", images or src.parent / "images", [images or src.parent]
    if src.is_dir() and any((src / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
        root = src.parent.parent if src.parent.name == "sparse" else src.parent
        return "colmap", images or root / "images", [images or root]
    raise InputError(f"'{src}' is not a dataset cloudstudio can import.",
                     "Give a transforms.json, a COLMAP model folder (with cameras.bin) or an LLFF "
                     "poses_bounds.npy; for a video or photos use `cloudstudio ingest`.")


def load_any(src: Path, images: Path | None = None):
    """SceneData from a transforms.json (file or folder), a COLMAP sparse folder, or an LLFF
    poses_bounds.npy. `images` overrides where COLMAP/LLFF images are looked for (and is an
    extra folder a transforms.json may name images in). Loading is confined: every file the
    dataset names must resolve inside the dataset's folder, or inside `images` when given
    (symlinks followed; cloudstudio.io.safe_paths)."""
    from cloudstudio.io import dataset
    src = Path(src).expanduser()
    images = Path(images).expanduser() if images is not None else None
    if not src.exists():
        raise InputError(f"'{src}' does not exist.", "Check the path of the dataset to import.")
    kind, image_dir, roots = _dataset_folders(src, images)
    if kind == "transforms":
        return dataset.load_transforms_json(src, images)
    if kind == "llff":
        return dataset.load_llff(src, image_dir, roots=roots)
    return dataset.load_colmap_model(src, image_dir, roots=roots)


def import_dataset(src: Path | str, out: Path | str, images: Path | None = None,
                   overwrite: bool = False, triangulate: bool | None = None,
                   triangulation_config=None, progress: StageProgress | None = None) -> Path:
    """Make a project at `out` from an existing posed dataset; returns the project folder.

    Nothing outside the dataset's folders is read (see load_any); every image is read once and
    fully decoded before its bytes are written into the project; `out` is replaced only when it
    is empty or a cloudstudio project that neither is, contains nor lies inside the dataset
    (project.check_output_folder). On any error nothing is left at `out`.

    Args:
        triangulate: what to do when the dataset has no sparse points. None (the default):
            triangulate them from the known cameras; if too few result, the project is made
            without points and the log and project.json's import stage say why. True: the same,
            but too few points raise triangulate.TooFewPointsError (an InputError). False: never
            triangulate. A dataset with points keeps its own, whatever this says.
        triangulation_config: a triangulate.TriangulationConfig (None: its defaults).
        progress: progress(stage, done, total) with stage "import" (images copied), then
            "features", "matching", "triangulation" when points are triangulated.
    """
    from cloudstudio.io.project import Project, check_output_folder, check_writable_parent
    from cloudstudio.io.safe_paths import read_image
    from cloudstudio.io.scenefile import save_scene
    from cloudstudio.io.sfm import SfMResult
    out = Path(out).expanduser()
    src = Path(src).expanduser()
    images = Path(images).expanduser() if images is not None else None
    scene = load_any(src, images)
    if len(scene.image_paths) < 2:
        raise InputError(f"'{src}' lists fewer than 2 existing images.", "Check the image paths it names.")
    _kind, image_dir, roots = _dataset_folders(src, images)
    sources = [src, image_dir, *roots, *{p.parent for p in scene.image_paths}]
    replace = check_output_folder(out, sources, overwrite)
    check_writable_parent(out)
    with atomic_dir(out, replace=replace) as tmp:
        project = Project.create(tmp, source={"path": str(src.resolve()), "kind": "import"})
        names = []
        with project.stage("import") as rec:
            for i, p in enumerate(scene.image_paths):
                data, _size = read_image(p, src, i)  # the bytes checked are the bytes written
                names.append(f"{i:05d}{p.suffix.lower()}")
                (project.frames_dir / names[-1]).write_bytes(data)
                if progress:
                    progress("import", i + 1, len(scene.image_paths))
            pts, cols, errs, origin = _sparse_points(project, scene, names, triangulate,
                                                     triangulation_config, progress, rec)
            framed = copy.copy(scene)  # the normalisation's box sees the points (and nothing is
            framed.points, framed.point_colors = pts, cols  # recomputed: the cameras stay as loaded)
            res = SfMResult(names=names, intrinsics=list(scene.intrinsics), c2w=scene.c2w, points=pts,
                            colors=cols, point_errors=errs,
                            total=len(names), reprojection_error=float("nan"))
            stats = {"registered": len(names), "total": len(names), "imported_from": str(src),
                     "points_from": origin}
            if "triangulation" in rec:
                stats["triangulation"] = rec["triangulation"]
            err = _pose_error_px(scene, errs, origin)
            if err is not None:  # how well the cameras fit the points: nerf/scenefit.py decides
                stats["reprojection_error_px"] = err  # pose refinement from it
            save_scene(project.sfm_dir, res, scene.up, framed.normalization(), stats)
            rec.update(frames=len(names), points=int(len(pts)), points_from=origin,
                       source_names={n: p.name for n, p in zip(names, scene.image_paths)})
        project.close_log()
    return out


def _pose_error_px(scene, errs: np.ndarray, origin: str) -> float | None:
    """Mean reprojection error (px) of the project's points in its cameras: the dataset's own
    figure (a COLMAP model's points3D errors) or that of the points triangulated from the fixed
    cameras; None when unknown (points without errors, no points)."""
    if origin == "dataset":
        err = (scene.metadata.get("stats") or {}).get("reprojection_error_px")
        return None if err is None else float(err)
    if origin == "triangulated" and len(errs) and np.all(np.isfinite(errs)):
        return round(float(np.mean(errs)), 4)
    return None


def _sparse_points(project, scene, names: list[str], mode: bool | None, config, progress,
                   record: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """(points (M, 3) float32, colours (M, 3) uint8, errors (M,) float32 px, where they came
    from: "dataset", "triangulated" or "none") for the project; triangulates into sfm/ when the
    dataset has none and `mode` allows (see import_dataset). Figures go to `record`."""
    if scene.points is not None and len(scene.points):
        pts = scene.points
        cols = scene.point_colors if scene.point_colors is not None else np.zeros((len(pts), 3), np.uint8)
        return pts, cols, np.zeros(len(pts), np.float32), "dataset"
    empty = (np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8), np.zeros(0, np.float32), "none")
    if mode is False:
        return empty
    from cloudstudio.io.triangulate import TooFewPointsError, triangulate
    log = project.logger()
    log.info("import: the dataset has no sparse points; triangulating them from its %d known cameras",
             len(names))
    try:
        tri = triangulate([project.frames_dir / n for n in names], list(scene.intrinsics), scene.c2w,
                          project.sfm_dir, config, progress)
    except TooFewPointsError as exc:
        if mode:
            raise
        log.warning("import: continuing without sparse points (no depth supervision): %s", exc)
        record["triangulation"] = {"points": 0, "skipped": exc.what}
        return empty
    record["triangulation"] = tri.summary()
    log.info("import: triangulated %s", record["triangulation"])
    return tri.points, tri.colors, tri.errors, "triangulated"


def export_cameras(project_root: Path | str, dest: Path | str, fmt: str = "transforms") -> Path:
    """Write the project's cameras: fmt "transforms" -> a transforms.json at `dest` (images
    referenced relative to it); "colmap" -> a copy of the COLMAP model at `dest`."""
    from cloudstudio.io.dataset import save_transforms_json
    from cloudstudio.io.scenefile import load_scene
    root, dest = Path(project_root), Path(dest)
    if fmt == "transforms":
        return save_transforms_json(load_scene(root), dest)
    if fmt == "colmap":
        model = root / "sfm" / "sparse" / "0"
        if not (model / "cameras.bin").is_file():
            raise ProjectError(f"The project '{root}' has no COLMAP model (it was imported, not ingested).",
                               "Export it as transforms.json instead.")
        if dest.exists():
            raise ProjectError(f"'{dest}' already exists.", "Choose a new folder for the COLMAP model.")
        shutil.copytree(model, dest)
        return dest
    raise ValueError(f"unknown camera format {fmt!r}")
