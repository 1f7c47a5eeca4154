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
                   overwrite: bool = False) -> Path:
    """Make a project at `out` from an existing posed dataset; returns the project folder.

    Nothing outside the dataset's folders is read (see load_any); every image is read once and
    fully decoded before its bytes are written into the project; `out` is replaced only when it
    is empty or a cloudstudio project that neither is, contains nor lies inside the dataset
    (project.check_output_folder). On any error nothing is left at `out`.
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
