"""Bring and take camera data: transforms.json (nerfstudio / instant-ngp), COLMAP models, LLFF.

`import_dataset` makes a project from posed images that another tool produced (no SfM is run);
`export_cameras` writes a project's cameras as transforms.json or copies its COLMAP model.
Images are copied into the project's frames/ (renumbered, so names from different folders never
collide); the project is built in a temporary folder and renamed into place when complete.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from cloudstudio.io.atomic import atomic_dir
from cloudstudio.io.errors import InputError, ProjectError


def load_any(src: Path, images: Path | None = None):
    """SceneData from a transforms.json (file or folder), a COLMAP sparse folder, or an LLFF
    poses_bounds.npy. `images` overrides where COLMAP/LLFF images are looked for."""
    from cloudstudio.io import dataset
    src = Path(src).expanduser()
    if not src.exists():
        raise InputError(f"'{src}' does not exist.", "Check the path of the dataset to import.")
    if src.suffix == ".json" or (src.is_dir() and any(src.glob("transforms*.json"))):
        return dataset.load_transforms_json(src)
    if src.name.endswith(".npy"):
        return dataset.load_llff(src, images or src.parent / "images")
    if src.is_dir() and any((src / f"cameras.{ext}").exists() for ext in ("bin", "txt")):
        guess = src.parent.parent / "images" if src.parent.name == "sparse" else src.parent / "images"
        return dataset.load_colmap_model(src, images or guess)
    raise InputError(f"'{src}' is not a dataset cloudstudio can import.",
                     "Give a transforms.json, a COLMAP model folder (with cameras.bin) or an LLFF "
                     "poses_bounds.npy; for a video or photos use `cloudstudio ingest`.")


def import_dataset(src: Path | str, out: Path | str, images: Path | None = None,
                   overwrite: bool = False) -> Path:
    """Make a project at `out` from an existing posed dataset; returns the project folder."""
    from cloudstudio.io.project import Project, check_writable_parent
    from cloudstudio.io.scenefile import save_scene
    from cloudstudio.io.sfm import SfMResult
    out = Path(out).expanduser()
    scene = load_any(Path(src), images)
    if len(scene.image_paths) < 2:
        raise InputError(f"'{src}' lists fewer than 2 existing images.", "Check the image paths it names.")
    if out.exists() and not overwrite and (not out.is_dir() or any(out.iterdir())):
        raise ProjectError(f"'{out}' already exists and is not empty; it was left untouched.",
                           "Choose another output folder, or pass --overwrite to replace it.")
    check_writable_parent(out)
    with atomic_dir(out, replace=out.exists()) as tmp:
        project = Project.create(tmp, source={"path": str(Path(src).resolve()), "kind": "import"})
        names = []
        with project.stage("import") as rec:
            for i, p in enumerate(scene.image_paths):
                names.append(f"{i:05d}{p.suffix.lower()}")
                shutil.copyfile(p, project.frames_dir / names[-1])
            pts = scene.points if scene.points is not None else np.zeros((0, 3), np.float32)
            cols = scene.point_colors if scene.point_colors is not None else np.zeros((len(pts), 3), np.uint8)
            res = SfMResult(names=names, intrinsics=list(scene.intrinsics), c2w=scene.c2w, points=pts,
                            colors=cols, point_errors=np.zeros(len(pts), np.float32),
                            total=len(names), reprojection_error=float("nan"))
            save_scene(project.sfm_dir, res, scene.up, scene.normalization(),
                       {"registered": len(names), "total": len(names), "imported_from": str(src)})
            rec.update(frames=len(names), points=int(len(pts)),
                       source_names={n: p.name for n, p in zip(names, scene.image_paths)})
        project.close_log()
    return out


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
