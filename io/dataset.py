"""Posed image sets (SceneData) and the formats they come from and go to.

A :class:`SceneData` holds N posed images in CAPTURE coordinates, in the convention of
:mod:`cloudstudio.io.cameras` (c2w (N, 4, 4) float64, OpenCV camera axes, pixel-corner origin).
``normalization()`` gives the similarity into a model frame (up = +z, centred, about [-1, 1]);
``transformed(T)`` applies one.

Formats (all converted to the internal convention on load):

- nerfstudio / instant-ngp ``transforms.json``: c2w with OpenGL camera axes; intrinsics at the top
  level or per frame (fl_x / fl_y or camera_angle_x / camera_angle_y, cx, cy, w, h, k1 k2 k3 p1
  p2); a folder or file ``transforms_{train,val,test}.json`` stands for the trio (val is used as
  the test split only when there is no test file: in the instant-ngp exports they are the same
  frames). Suffix-less file paths ("./train/0002") resolve by trying .png then .jpg. Every image
  is opened: when ``w`` / ``h`` disagree with its real size and the real size is the given one
  scaled uniformly (a downsampled copy, e.g. nerfstudio's images_2/; each side rounded to whole
  pixels), the intrinsics are rescaled to the real size (fx, cx by W / w; fy, cy by H / h;
  distortion is on normalised coordinates and stays); any other disagreement is an InputError
  naming the frame and both sizes (`_fit_to_image`).
- COLMAP models (``cameras/images/points3D`` .bin or .txt) through the bounds-checked readers of
  :mod:`cloudstudio.io.validate` (not pycolmap: a damaged file must not exhaust memory); poses
  are world-to-camera there.
- LLFF ``poses_bounds.npy``: per image a 3x5 matrix [R | t | (h, w, f)] of c2w with columns in the
  axes (down, right, backwards), then near and far depths; rows follow the sorted image names.

Listed images that are missing on disk are skipped with a :class:`MissingImageWarning` (and a log
line); unreadable or invalid files raise :class:`cloudstudio.io.errors.InputError`.

Datasets are untrusted input. Every file a dataset names must resolve (symlinks followed) inside
the dataset's folder (or the images folder given), every image must be a PNG / JPEG of a sane
size, every pose rigid: :mod:`cloudstudio.io.safe_paths` and :mod:`cloudstudio.io.validate`.
Each loader takes ``confined=False`` for files one wrote oneself that name images elsewhere.
"""

from __future__ import annotations

import json
import logging
import math
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from cloudstudio.io.atomic import atomic_write_json
from cloudstudio.io.cameras import Intrinsics, opencv_to_opengl, opengl_to_opencv
from cloudstudio.io.errors import InputError
from cloudstudio.io.ply import read_points_ply, write_points_ply
from cloudstudio.io.safe_paths import check_image, check_inside, confine
from cloudstudio.io.validate import (MAX_IMAGE_SIDE, ColmapCamera, check_ply_header, check_points, check_rigid,
                                     load_npy, parse_transforms,
                                     quaternion_rotation, read_colmap_model)

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


class MissingImageWarning(UserWarning):
    """Some images a dataset file lists are not on disk; they were left out."""


def estimate_up(c2w: np.ndarray) -> np.ndarray:
    """World 'up' (3,) unit: minus the mean camera +y axis (OpenCV +y is image-down).

    People hold cameras roughly level, so the down axes agree while the looking directions vary.
    Raises ValueError when the axes cancel out (cameras rolled all the way round).
    """
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    up = -c2w[:, :3, 1].mean(axis=0)
    norm = np.linalg.norm(up)
    if not norm > 1e-6:
        raise ValueError("camera down axes cancel out; the up direction is undefined")
    return up / norm


def _rotation_to_z(up: np.ndarray) -> np.ndarray:
    """Smallest rotation (3, 3) taking the unit vector ``up`` to +z (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(up, z), float(up @ z)
    if c < -1.0 + 1e-12:  # up = -z: any half turn about a horizontal axis
        return np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


@dataclass
class SceneData:
    """A set of posed images in capture coordinates.

    image_paths: N image files. intrinsics: N Intrinsics (equal ones may be the same object).
    c2w: (N, 4, 4) float64. points / point_colors: (M, 3) float32 / uint8 sparse points or None.
    up: (3,) unit world-up (estimated from the cameras when not given). train_indices /
    test_indices: image indices (all images train when neither is given). metadata: JSON-able dict
    (format, source file, format-specific extras).
    """

    image_paths: list[Path]
    intrinsics: list[Intrinsics]
    c2w: np.ndarray
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    up: np.ndarray | None = None
    train_indices: list[int] = field(default_factory=list)
    test_indices: list[int] = field(default_factory=list)
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.image_paths = [Path(p) for p in self.image_paths]
        self.c2w = np.asarray(self.c2w, dtype=np.float64).reshape(-1, 4, 4)
        n = len(self.image_paths)
        if len(self.intrinsics) != n or len(self.c2w) != n:
            raise ValueError(f"{n} images but {len(self.intrinsics)} intrinsics and "
                             f"{len(self.c2w)} poses")
        if self.points is not None:
            self.points = np.asarray(self.points, dtype=np.float32).reshape(-1, 3)
            if self.point_colors is not None:
                self.point_colors = np.asarray(self.point_colors, np.uint8).reshape(-1, 3)
        if self.up is None:
            try:
                self.up = estimate_up(self.c2w)
            except ValueError:
                log.warning("could not estimate the up direction from the cameras; using +z")
                self.up = np.array([0.0, 0.0, 1.0])
        self.up = np.asarray(self.up, dtype=np.float64) / np.linalg.norm(self.up)
        if not self.train_indices and not self.test_indices:
            self.train_indices = list(range(n))

    def __len__(self) -> int:
        return len(self.image_paths)

    @property
    def centres(self) -> np.ndarray:
        """(N, 3) camera centres in world coordinates."""
        return self.c2w[:, :3, 3].copy()

    def _content_points(self) -> np.ndarray:
        """Points that stand for the scene content: the sparse points or, without them, each
        camera's optical axis at its near and far depth (LLFF metadata), else nothing."""
        if self.points is not None and len(self.points):
            return self.points.astype(np.float64)
        near_far = self.metadata.get("near_far")
        if near_far is None:
            return np.zeros((0, 3))
        nf = np.asarray(near_far, dtype=np.float64)
        axes = self.c2w[:, :3, 2]
        return np.concatenate([self.centres + axes * nf[:, :1], self.centres + axes * nf[:, 1:]])

    @staticmethod
    def _box(centres: np.ndarray, pts: np.ndarray, percentile: float) -> np.ndarray:
        boxes = [centres.min(0), centres.max(0)]
        if len(pts):
            boxes += [np.percentile(pts, percentile, axis=0),
                      np.percentile(pts, 100.0 - percentile, axis=0)]
        stack = np.stack(boxes)
        return np.stack([stack.min(0), stack.max(0)])

    def bounds(self, percentile: float = 1.0) -> np.ndarray:
        """(2, 3) [min, max] axis-aligned box of the camera centres and the points between the
        ``percentile`` and ``100 - percentile`` per-axis percentiles (SfM outliers excluded)."""
        return self._box(self.centres, self._content_points(), percentile)

    def normalization(self, percentile: float = 1.0) -> np.ndarray:
        """(4, 4) similarity x -> s R (x - c): up becomes +z, the bounds box (taken in the
        up-aligned frame) is centred at 0 and its largest half-side becomes 1, so every camera
        centre and the robust points lie in [-1, 1]^3."""
        R = _rotation_to_z(self.up)
        box = self._box(self.centres @ R.T, self._content_points() @ R.T, percentile)
        half = float((box[1] - box[0]).max()) / 2.0
        s = 1.0 / half if half > 0 else 1.0
        T = np.eye(4)
        T[:3, :3] = s * R
        T[:3, 3] = -s * (box[0] + box[1]) / 2.0
        return T

    def transformed(self, T: np.ndarray) -> "SceneData":
        """A copy with the similarity T (4, 4) (s R | t) applied to poses, points and up; the
        poses stay rigid (the scale moves camera centres only)."""
        T = np.asarray(T, dtype=np.float64)
        s = float(np.cbrt(np.linalg.det(T[:3, :3])))
        R = T[:3, :3] / s
        c2w = self.c2w.copy()
        c2w[:, :3, :3] = R @ self.c2w[:, :3, :3]
        c2w[:, :3, 3] = self.centres @ T[:3, :3].T + T[:3, 3]
        pts = None if self.points is None else self.points @ T[:3, :3].T + T[:3, 3]
        prev = np.asarray(self.metadata.get("applied_similarity", np.eye(4)))
        meta = dict(self.metadata, applied_similarity=(T @ prev).tolist())
        if "near_far" in meta:
            meta["near_far"] = (np.asarray(meta["near_far"]) * s).tolist()
        return replace(self, c2w=c2w, points=pts, up=R @ self.up, metadata=meta,
                       train_indices=list(self.train_indices),
                       test_indices=list(self.test_indices))

    def split(self, holdout_every: int = 8) -> tuple[list[int], list[int]]:
        """Hold out every ``holdout_every``-th image (indices 0, k, 2k, ...: LLFF's rule) as test;
        sets ``train_indices`` / ``test_indices`` and returns them. 0 means no test images."""
        if holdout_every < 0 or holdout_every == 1:
            raise ValueError(f"holdout_every must be 0 or >= 2, got {holdout_every}")
        n = len(self)
        test = list(range(0, n, holdout_every)) if holdout_every else []
        held = set(test)
        self.test_indices = test
        self.train_indices = [i for i in range(n) if i not in held]
        return self.train_indices, self.test_indices


# ------------------------------------------------------------------------- shared helpers
def _resolve_image(path: Path) -> Path | None:
    path = Path(os.path.abspath(path))  # drops "..", keeps symlinks as they are
    if path.is_file():
        return path
    for suffix in IMAGE_SUFFIXES:  # appended, not replaced: "frame.0001" has no real suffix
        candidate = Path(str(path) + suffix)
        if candidate.is_file():
            return candidate
    return None


def _find_image(name: str, base: Path, roots: Sequence[Path] | None, source: Path,
                frame: int | str) -> Path | None:
    """The image file a dataset names, or None when it is missing.

    With `roots` (confined loading, the default) the name and the file found (its suffix tried
    as in _resolve_image) must resolve inside one of them, symlinks included; the returned path
    is then the real path, so later reads cannot be redirected. Without roots it is as named.
    """
    if roots is None:
        return _resolve_image(base / name)
    confine(name, base, roots, source, frame)
    found = _resolve_image(base / name)
    return None if found is None else check_inside(found, roots, source, frame, name=name)


def _warn_missing(missing: list[str], total: int, source: Path) -> None:
    if not missing:
        return
    msg = (f"{len(missing)} of {total} images listed in {source} are missing and were skipped: "
           + ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else ""))
    log.warning(msg)
    warnings.warn(msg, MissingImageWarning, stacklevel=3)
    if len(missing) == total:
        raise InputError(f"None of the {total} images listed in {source} exist.",
                         "Keep the images next to the dataset file, at the paths it lists.")


def _image_size(path: Path, source: Path | None = None, frame: int | str | None = None
                ) -> tuple[int, int]:
    """(width, height) from the header; InputError for anything but a sane PNG / JPEG."""
    return check_image(path, source, frame)


def _roots(confined: bool, *folders: Path | None) -> list[Path] | None:
    return [Path(f) for f in folders if f is not None] if confined else None


# ------------------------------------------------------------------------- transforms.json
_INTR_KEYS = ("w", "h", "fl_x", "fl_y", "cx", "cy", "camera_angle_x", "camera_angle_y",
              "k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "is_fisheye")
_FRAME_KEYS = ("file_path", "transform_matrix") + _INTR_KEYS
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


_MAX_JSON_BYTES = 256 * 1024 * 1024


def _read_json(path: Path) -> dict:
    try:
        if path.stat().st_size > _MAX_JSON_BYTES:
            raise InputError(f"{path} is larger than {_MAX_JSON_BYTES >> 20} MB; it is not a "
                             "transforms.json.", "Choose a nerfstudio or instant-ngp transforms.json.")
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path} does not exist.", "Choose an existing transforms.json.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} cannot be read ({exc}).", "Check the file.") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc.msg}, line {exc.lineno}).",
                         "Re-export it, or repair the file in a text editor.") from None
    except (ValueError, RecursionError) as exc:  # over-long integers, absurd nesting
        raise InputError(f"{path} is not a usable JSON document ({type(exc).__name__}: "
                         f"{str(exc)[:100]}).", "Re-export it, or repair the file.") from None
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list):
        raise InputError(f"{path} has no 'frames' list, so it is not a transforms.json.",
                         "Choose a nerfstudio or instant-ngp transforms.json.")
    return data


def _transforms_files(path: Path) -> list[tuple[str, Path]]:
    """-> [(split, file)]: 'all' for a single file, or the train/test files of a trio."""
    folder = path if path.is_dir() else path.parent
    single = path / "transforms.json" if path.is_dir() else path
    trio = not path.is_dir() and path.stem in ("transforms_train", "transforms_val",
                                               "transforms_test")
    if path.is_dir() and not single.is_file():
        trio = (folder / "transforms_train.json").is_file()
        if not trio:
            raise InputError(f"{path} holds no transforms.json or transforms_train.json.",
                             "Choose the folder of a nerfstudio / instant-ngp dataset.")
    if not trio:
        return [("all", single)]
    files = [("train", folder / "transforms_train.json")]
    test = folder / "transforms_test.json"
    files.append(("test", test if test.is_file() else folder / "transforms_val.json"))
    return [(split, f) for split, f in files if f.is_file() or split == "train"]


def _frame_intrinsics(spec: dict, image: Path, source: Path, frame: int) -> Intrinsics:
    """Intrinsics of one frame from its merged, schema-validated spec (None = not given)."""
    spec = {k: v for k, v in spec.items() if v is not None}
    where = f"{source}: frame {frame}"
    model = str(spec.get("camera_model", "OPENCV")).upper()
    if model not in _PINHOLE_MODELS or spec.get("is_fisheye") or spec.get("k4", 0.0):
        raise InputError(f"{where} uses the camera model {model!r} (fisheye or k4), which "
                         "cloudstudio cannot represent.", "Undistort the images to OPENCV first.")
    size = _image_size(image, source, frame)  # always read: the file must be a sane image
    w, h = spec.get("w", size[0]), spec.get("h", size[1])  # what the file says; fitted below
    if "fl_x" not in spec and "camera_angle_x" not in spec:
        raise InputError(f"{where} gives no focal length (fl_x or camera_angle_x).",
                         "Add fl_x / fl_y (pixels) to the file.")
    try:
        fx = spec["fl_x"] if "fl_x" in spec else 0.5 * w / math.tan(0.5 * spec["camera_angle_x"])
        fy = spec.get("fl_y", 0.5 * h / math.tan(0.5 * spec["camera_angle_y"])
                      if "camera_angle_y" in spec else fx)
    except (ZeroDivisionError, OverflowError):  # a denormal angle: tan() underflows to 0
        fx = fy = math.inf
    dist = {k: float(spec.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")}
    cx, cy = spec.get("cx", w / 2), spec.get("cy", h / 2)
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise InputError(f"{where}: the focal length or principal point is not finite "
                         f"(fx={fx:g}, fy={fy:g}, cx={cx:g}, cy={cy:g}).",
                         "Repair or re-export the file.")
    try:
        return _fit_to_image(Intrinsics(w, h, fx, fy, cx, cy, **dist), size, where, image)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputError(f"{where} has invalid camera intrinsics ({exc}).",
                         "Repair or re-export the file.") from None


def _fit_to_image(intr: Intrinsics, size: tuple[int, int], where: str, image: Path) -> Intrinsics:
    """`intr` (of the size the file states) for the image's real `size` (W, H): unchanged when
    they agree; rescaled when the image is the stated one scaled by one factor (each side
    rounded: |W / w - H / h| within one pixel's worth of the shorter side); else InputError."""
    (w, h), (W, H) = (intr.width, intr.height), size
    if (w, h) == (W, H):
        return intr
    sx, sy = W / w, H / h
    if abs(sx - sy) > 1.0 / min(w, h) + 1e-9:
        raise InputError(f"{where}: the file says the image is {w:g}x{h:g} (w, h), but "
                         f"{image.name} is {W}x{H}, which is not that size scaled.",
                         "Correct w and h in the file, or use the images it was written for.")
    log.info("%s: %s is %dx%d, the file says %gx%g: intrinsics rescaled by %.4g x %.4g",
             where, image.name, W, H, w, h, sx, sy)
    return Intrinsics(W, H, intr.fx * sx, intr.fy * sy, intr.cx * sx, intr.cy * sy, intr.k1,
                      intr.k2, intr.p1, intr.p2, intr.k3)


def _frame_c2w(matrix: list, source: Path, frame: int, name: str) -> np.ndarray:
    """OpenCV c2w of a schema-validated 3x4 / 4x4 OpenGL transform_matrix, checked rigid."""
    M = np.asarray(matrix, dtype=np.float64)
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    check_rigid(M, f"{source}: frame {frame} ({name!r}), field 'transform_matrix'")
    return opengl_to_opencv(M)


def _read_ply(path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    check_ply_header(path)
    try:
        xyz, rgb = read_points_ply(path)
    except Exception as exc:  # trimesh raises many types for damaged files
        raise InputError(f"The point file {path} cannot be read ({type(exc).__name__}: {exc}).",
                         "Re-export the point cloud, or remove ply_file_path from the dataset.") from None
    check_points(xyz, f"The point file {path}")
    return (xyz, rgb) if len(xyz) else (None, None)


def load_transforms_json(path: str | Path, images: str | Path | None = None,
                         confined: bool = True) -> SceneData:
    """Load a nerfstudio / instant-ngp dataset: a transforms.json, a transforms_<split>.json
    (loads its trio) or a folder holding either. Poses convert from OpenGL to OpenCV axes.

    The file is validated against :class:`cloudstudio.io.validate.TransformsFile` and every
    pose must be rigid. `confined` (the default): every file_path and ply_file_path must resolve
    inside the file's folder or `images` (symlinks followed), else InputError; pass False only
    for a file you wrote yourself that names images elsewhere.
    """
    path = Path(path)
    paths, intrs, poses, splits, names = [], [], [], [], []
    cache: dict[Intrinsics, Intrinsics] = {}  # equal intrinsics share one object
    files = _transforms_files(path)
    folder = files[0][1].parent
    roots = _roots(confined, folder, Path(images) if images is not None else None)
    first = _read_json(files[0][1])
    first_doc = parse_transforms(first, files[0][1])
    for split, file in files:
        data = first if file == files[0][1] else _read_json(file)
        doc = first_doc if data is first else parse_transforms(data, file)
        top = {k: getattr(doc, k) for k in _INTR_KEYS}
        missing = []
        for index, frame in enumerate(doc.frames):
            name = frame.file_path
            image = _find_image(name, file.parent, roots, file, index)
            if image is None:
                missing.append(name)
                continue
            spec = {**top, **{k: getattr(frame, k) for k in _INTR_KEYS
                              if getattr(frame, k) is not None}}
            intr = _frame_intrinsics(spec, image, file, index)
            paths.append(image)
            intrs.append(cache.setdefault(intr, intr))
            poses.append(_frame_c2w(frame.transform_matrix, file, index, name))
            splits.append(split)
            names.append(name)
        _warn_missing(missing, len(doc.frames), file)
    extra = {k: v for k, v in first.items() if k not in _FRAME_KEYS + ("frames", "up")
             and not k.endswith("_filenames") and k != "ply_file_path"}
    points = colors = None
    ply = first_doc.ply_file_path
    if ply:
        ply_path = (confine(ply, folder, roots, files[0][1], "ply_file_path", what="point file")
                    if roots is not None else folder / ply)
        if ply_path.is_file():
            points, colors = _read_ply(ply_path)
    up = np.asarray(first_doc.up, float) if first_doc.up is not None else None
    scene = SceneData(paths, intrs, np.stack(poses), points, colors, up,
                      metadata={"format": "transforms.json", "source": str(path), "extra": extra})
    if files[0][0] != "all":
        scene.train_indices = [i for i, s in enumerate(splits) if s == "train"]
        scene.test_indices = [i for i, s in enumerate(splits) if s == "test"]
    elif first_doc.train_filenames is not None or first_doc.test_filenames is not None:
        test = set(first_doc.test_filenames or [])
        scene.test_indices = [i for i, n in enumerate(names) if n in test]
        scene.train_indices = [i for i, n in enumerate(names) if n not in test]
    else:
        scene.split(8)
    return scene


def _intrinsics_json(intr: Intrinsics) -> dict[str, Any]:
    d = {"w": intr.width, "h": intr.height, "fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx,
         "cy": intr.cy, "k1": intr.k1, "k2": intr.k2, "k3": intr.k3, "p1": intr.p1, "p2": intr.p2}
    return {"camera_model": "OPENCV", **d}


def save_transforms_json(scene: SceneData, path: str | Path) -> Path:
    """Write ``scene`` as a nerfstudio transforms.json (OpenGL axes, image paths relative to the
    file, train/test_filenames, sparse points as sparse_pc.ply beside it); atomic. -> the file."""
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    folder = path.parent.resolve()
    rel = [Path(os.path.relpath(p.resolve(), folder)).as_posix() for p in scene.image_paths]
    shared = all(i == scene.intrinsics[0] for i in scene.intrinsics)
    out: dict[str, Any] = dict(scene.metadata.get("extra", {}))
    if shared:
        out.update(_intrinsics_json(scene.intrinsics[0]))
    gl = opencv_to_opengl(scene.c2w)
    out["frames"] = [{"file_path": r, "transform_matrix": m.tolist(),
                      **({} if shared else _intrinsics_json(i))}
                     for r, m, i in zip(rel, gl, scene.intrinsics)]
    out["train_filenames"] = [rel[i] for i in scene.train_indices]
    out["test_filenames"] = [rel[i] for i in scene.test_indices]
    out["up"] = [float(v) for v in scene.up]
    if scene.points is not None and len(scene.points):
        _write_ply(folder / "sparse_pc.ply", scene.points, scene.point_colors)
        out["ply_file_path"] = "sparse_pc.ply"
    atomic_write_json(path, out)
    return path


def _write_ply(path: Path, points: np.ndarray, colors: np.ndarray | None) -> None:
    write_points_ply(path, points, colors if colors is not None else np.full((len(points), 3), 128, np.uint8))


# ------------------------------------------------------------------------- COLMAP, LLFF
def _colmap_intrinsics(cam: ColmapCamera, source: Path) -> Intrinsics:
    """COLMAP camera -> Intrinsics; COLMAP's OpenCV-family models match OpenCV's formulas."""
    model, p = cam.model, list(cam.params)
    w, h = cam.width, cam.height
    try:
        if model == "SIMPLE_PINHOLE":
            return Intrinsics(w, h, p[0], p[0], p[1], p[2])
        if model == "PINHOLE":
            return Intrinsics(w, h, p[0], p[1], p[2], p[3])
        if model in ("SIMPLE_RADIAL", "RADIAL"):
            return Intrinsics(w, h, p[0], p[0], p[1], p[2], *p[3:5])
        if model == "OPENCV" or (model == "FULL_OPENCV" and not any(p[9:])):
            k1, k2, p1, p2 = p[4:8]
            return Intrinsics(w, h, p[0], p[1], p[2], p[3], k1, k2, p1, p2, p[8] if p[8:] else 0.0)
    except ValueError as exc:
        raise InputError(f"{source}: camera {cam.id} has invalid intrinsics ({exc}).",
                         "Re-export the model from COLMAP.") from None
    raise InputError(f"{source} uses the COLMAP camera model {model}, which cloudstudio cannot "
                     "represent.", "Re-run COLMAP with OPENCV, PINHOLE or SIMPLE_RADIAL cameras, "
                     "or undistort the images (colmap image_undistorter).")


def load_colmap_model(sparse_dir: str | Path, images_dir: str | Path, confined: bool = True,
                      roots: Sequence[Path] | None = None) -> SceneData:
    """Load a COLMAP model (e.g. ``sparse/0``, .bin or .txt) with the bounds-checked readers of
    :mod:`cloudstudio.io.validate`; images sorted by name, looked up under ``images_dir`` by
    their COLMAP names, which must resolve inside it (or inside `roots`, e.g. the dataset's
    folder, when given; symlinks followed) unless `confined` is False. Every pose must be rigid
    and every image a sane PNG / JPEG."""
    sparse_dir, images_dir = Path(sparse_dir), Path(images_dir)
    if not any((sparse_dir / f"images.{e}").is_file() for e in ("bin", "txt")):
        raise InputError(f"{sparse_dir} holds no COLMAP model (images.bin / images.txt).",
                         "Choose the folder with cameras, images and points3D files (sparse/0).")
    model = read_colmap_model(sparse_dir)
    images = sorted(model.images, key=lambda im: im.name)
    if not images:
        raise InputError(f"{sparse_dir} has no registered images.", "Re-run SfM on the capture.")
    roots = (list(roots) if roots is not None else [images_dir]) if confined else None
    if roots is not None:
        check_inside(images_dir, roots, sparse_dir, what="images folder", name=images_dir.name)
    cams: dict[int, Intrinsics] = {}
    paths, intrs, poses, names, missing = [], [], [], [], []
    for im in images:
        where = f"{sparse_dir}: image {im.id} ({im.name!r})"
        path = _find_image(im.name, images_dir, roots, sparse_dir, f"image {im.id}")
        if path is None:
            missing.append(im.name)
            continue
        _image_size(path, sparse_dir, f"image {im.id}")
        R = quaternion_rotation(np.asarray(im.qvec), where)
        t = np.asarray(im.tvec, np.float64)
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ t
        check_rigid(c2w, where)
        if im.camera_id not in cams:
            cams[im.camera_id] = _colmap_intrinsics(model.cameras[im.camera_id], sparse_dir)
        paths.append(path)
        intrs.append(cams[im.camera_id])
        poses.append(c2w)
        names.append(im.name)
    _warn_missing(missing, len(images), sparse_dir)
    metadata = {"format": "colmap", "source": str(sparse_dir), "image_names": names}
    err = model.mean_reprojection_error()
    if err is not None:  # the model's own pose quality (what nerf/scenefit.py decides from)
        metadata["stats"] = {"reprojection_error_px": round(err, 4)}
    scene = SceneData(paths, intrs, np.stack(poses), model.xyz, model.rgb, metadata=metadata)
    scene.split(8)
    return scene


def load_llff(poses_bounds_npy: str | Path, images_dir: str | Path, confined: bool = True,
              roots: Sequence[Path] | None = None) -> SceneData:
    """Load LLFF ``poses_bounds.npy`` (N, 17); rows pair with the sorted images in ``images_dir``
    (as LLFF pairs them); intrinsics are rescaled when the images are a resized copy.

    Every row must hold a rigid pose, a positive height, width and focal length and bounds
    0 < near <= far; every image must resolve inside ``images_dir`` (or `roots` when given;
    unless `confined` is False) and be a sane PNG / JPEG, all of one size."""
    path, images_dir = Path(poses_bounds_npy), Path(images_dir)
    arr = load_npy(path, "Choose the poses_bounds.npy written by LLFF's imgs2poses.")
    if arr.ndim != 2 or arr.shape[1] != 17 or not np.isfinite(arr).all():
        raise InputError(f"{path} has shape {arr.shape}, not (N, 17) finite values.",
                         "Choose the poses_bounds.npy written by LLFF's imgs2poses.")
    arr = arr.astype(np.float64)
    roots = (list(roots) if roots is not None else [images_dir]) if confined else None
    if roots is not None:
        check_inside(images_dir, roots, path, what="images folder", name=images_dir.name)
    files = sorted(p for p in images_dir.iterdir() if p.suffix in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if len(files) != len(arr):
        raise InputError(f"{path} has {len(arr)} poses but {images_dir} holds {len(files)} "
                         "images.", "Use the images folder the poses were computed from.")
    if roots is not None:
        files = [check_inside(p, roots, path, f"image {p.name}", name=p.name) for p in files]
    mats = arr[:, :15].reshape(-1, 3, 5)
    c2w = np.tile(np.eye(4), (len(arr), 1, 1))
    # LLFF columns are (down, right, backwards) = (y, x, -z) of OpenCV.
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2] = mats[:, :, 1], mats[:, :, 0], -mats[:, :, 2]
    c2w[:, :3, 3] = mats[:, :, 3]
    sizes = [_image_size(p, path, f"image {p.name}") for p in files]
    width, height = sizes[0]
    for k, size in enumerate(sizes):
        if size != sizes[0]:
            raise InputError(f"{path}: image {files[k].name} is {size[0]}x{size[1]} but "
                             f"{files[0].name} is {width}x{height}; LLFF images share one size.",
                             "Use the images folder the poses were computed from.")
    cache: dict[Intrinsics, Intrinsics] = {}
    intrs = []
    for k, (h, w, f) in enumerate(mats[:, :, 4]):
        where = f"{path}: row {k} ({files[k].name})"
        if not (1 <= h <= MAX_IMAGE_SIDE and 1 <= w <= MAX_IMAGE_SIDE and 0 < f <= 1e9):
            raise InputError(f"{where}: height, width and focal length must be > 0 (sizes 1 to "
                             f"{MAX_IMAGE_SIDE} px), got h={h:g}, w={w:g}, f={f:g}.",
                             "Choose the poses_bounds.npy written by LLFF's imgs2poses.")
        check_rigid(c2w[k], where)
        near, far = arr[k, 15:17]
        if not 0 < near <= far:
            raise InputError(f"{where}: the depth bounds near={near:g}, far={far:g} are not "
                             "0 < near <= far.", "Choose the poses_bounds.npy written by "
                             "LLFF's imgs2poses.")
        sx, sy = width / w, height / h
        try:
            intr = Intrinsics(width, height, f * sx, f * sy, width / 2, height / 2)
        except ValueError as exc:
            raise InputError(f"{where}: invalid intrinsics ({exc}).", "Choose the "
                             "poses_bounds.npy written by LLFF's imgs2poses.") from None
        intrs.append(cache.setdefault(intr, intr))
    scene = SceneData(files, intrs, c2w, metadata={"format": "llff", "source": str(path),
                                                   "near_far": arr[:, 15:17].tolist()})
    scene.split(8)
    return scene
