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
  frames). Suffix-less file paths ("./train/0002") resolve by trying .png then .jpg.
- COLMAP models (``cameras/images/points3D`` .bin or .txt) through pycolmap; world-to-camera poses.
- LLFF ``poses_bounds.npy``: per image a 3x5 matrix [R | t | (h, w, f)] of c2w with columns in the
  axes (down, right, backwards), then near and far depths; rows follow the sorted image names.

Listed images that are missing on disk are skipped with a :class:`MissingImageWarning` (and a log
line); unreadable or invalid files raise :class:`cloudstudio.io.errors.InputError`.
"""

from __future__ import annotations

import json
import logging
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from cloudstudio.io.atomic import atomic_write_json
from cloudstudio.io.cameras import Intrinsics, opencv_to_opengl, opengl_to_opencv
from cloudstudio.io.errors import InputError
from cloudstudio.io.ply import read_points_ply, write_points_ply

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


def _image_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as im:  # reads the header only
        return im.size


# ------------------------------------------------------------------------- transforms.json
_INTR_KEYS = ("w", "h", "fl_x", "fl_y", "cx", "cy", "camera_angle_x", "camera_angle_y",
              "k1", "k2", "k3", "k4", "p1", "p2", "camera_model", "is_fisheye")
_FRAME_KEYS = ("file_path", "transform_matrix") + _INTR_KEYS
_PINHOLE_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")


def _read_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path} does not exist.", "Choose an existing transforms.json.") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"{path} cannot be read ({exc}).", "Check the file.") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path} is not valid JSON ({exc.msg}, line {exc.lineno}).",
                         "Re-export it, or repair the file in a text editor.") from None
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


def _frame_intrinsics(spec: dict, image: Path, source: Path) -> Intrinsics:
    model = str(spec.get("camera_model", "OPENCV")).upper()
    if model not in _PINHOLE_MODELS or spec.get("is_fisheye") or float(spec.get("k4", 0.0)):
        raise InputError(f"{source} uses the camera model {model!r} (fisheye or k4), which "
                         "cloudstudio cannot represent.", "Undistort the images to OPENCV first.")
    w, h = spec.get("w"), spec.get("h")
    if w is None or h is None:
        w, h = _image_size(image)
    if "fl_x" not in spec and "camera_angle_x" not in spec:
        raise InputError(f"{source} gives no focal length (fl_x or camera_angle_x).",
                         "Add fl_x / fl_y (pixels) to the file.")
    try:
        w, h = float(w), float(h)
        fx = spec["fl_x"] if "fl_x" in spec else 0.5 * w / np.tan(0.5 * spec["camera_angle_x"])
        fy = spec.get("fl_y", 0.5 * h / np.tan(0.5 * spec["camera_angle_y"])
                      if "camera_angle_y" in spec else fx)
        dist = {k: float(spec.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")}
        return Intrinsics(w, h, fx, fy, spec.get("cx", w / 2), spec.get("cy", h / 2), **dist)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{source} has invalid camera intrinsics ({exc}).",
                         "Repair or re-export the file.") from None


def _frame_c2w(frame: dict, source: Path) -> np.ndarray:
    M = np.asarray(frame.get("transform_matrix", []), dtype=np.float64)
    if M.shape == (3, 4):
        M = np.vstack([M, [0.0, 0.0, 0.0, 1.0]])
    if M.shape != (4, 4) or not np.isfinite(M).all():
        raise InputError(f"{source}: frame {frame.get('file_path')!r} has no valid 4x4 "
                         "transform_matrix.", "Repair or re-export the file.")
    return opengl_to_opencv(M)


def _read_ply(path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    xyz, rgb = read_points_ply(path)
    return (xyz, rgb) if len(xyz) else (None, None)


def load_transforms_json(path: str | Path) -> SceneData:
    """Load a nerfstudio / instant-ngp dataset: a transforms.json, a transforms_<split>.json
    (loads its trio) or a folder holding either. Poses convert from OpenGL to OpenCV axes."""
    path = Path(path)
    paths, intrs, poses, splits, names = [], [], [], [], []
    cache: dict[Intrinsics, Intrinsics] = {}  # equal intrinsics share one object
    files = _transforms_files(path)
    first = _read_json(files[0][1])
    for split, file in files:
        data = first if file == files[0][1] else _read_json(file)
        top = {k: data[k] for k in _INTR_KEYS if k in data}
        missing = []
        for frame in data["frames"]:
            name = str(frame.get("file_path", ""))
            image = _resolve_image(file.parent / name) if name else None
            if image is None:
                missing.append(name)
                continue
            intr = _frame_intrinsics({**top, **{k: frame[k] for k in _INTR_KEYS if k in frame}},
                                     image, file)
            paths.append(image)
            intrs.append(cache.setdefault(intr, intr))
            poses.append(_frame_c2w(frame, file))
            splits.append(split)
            names.append(name)
        _warn_missing(missing, len(data["frames"]), file)
    extra = {k: v for k, v in first.items() if k not in _FRAME_KEYS + ("frames", "up")
             and not k.endswith("_filenames") and k != "ply_file_path"}
    points = colors = None
    ply = first.get("ply_file_path")
    if ply and (files[0][1].parent / ply).is_file():
        points, colors = _read_ply(files[0][1].parent / ply)
    up = np.asarray(first["up"], float) if len(first.get("up", [])) == 3 else None
    scene = SceneData(paths, intrs, np.stack(poses), points, colors, up,
                      metadata={"format": "transforms.json", "source": str(path), "extra": extra})
    if files[0][0] != "all":
        scene.train_indices = [i for i, s in enumerate(splits) if s == "train"]
        scene.test_indices = [i for i, s in enumerate(splits) if s == "test"]
    elif "train_filenames" in first or "test_filenames" in first:
        test = set(first.get("test_filenames", []))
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
def _colmap_intrinsics(cam, source: Path) -> Intrinsics:
    """COLMAP camera -> Intrinsics; COLMAP's OpenCV-family models match OpenCV's formulas."""
    model, p = cam.model.name, [float(v) for v in cam.params]
    w, h = cam.width, cam.height
    if model == "SIMPLE_PINHOLE":
        return Intrinsics(w, h, p[0], p[0], p[1], p[2])
    if model == "PINHOLE":
        return Intrinsics(w, h, p[0], p[1], p[2], p[3])
    if model in ("SIMPLE_RADIAL", "RADIAL"):
        return Intrinsics(w, h, p[0], p[0], p[1], p[2], *p[3:5])
    if model == "OPENCV" or (model == "FULL_OPENCV" and not any(p[9:])):
        k1, k2, p1, p2 = p[4:8]
        return Intrinsics(w, h, p[0], p[1], p[2], p[3], k1, k2, p1, p2, p[8] if p[8:] else 0.0)
    raise InputError(f"{source} uses the COLMAP camera model {model}, which cloudstudio cannot "
                     "represent.", "Re-run COLMAP with OPENCV, PINHOLE or SIMPLE_RADIAL cameras, "
                     "or undistort the images (colmap image_undistorter).")


def load_colmap_model(sparse_dir: str | Path, images_dir: str | Path) -> SceneData:
    """Load a COLMAP model (e.g. ``sparse/0``) with pycolmap; registered images sorted by name,
    image files looked up under ``images_dir`` by their COLMAP names."""
    import pycolmap

    sparse_dir, images_dir = Path(sparse_dir), Path(images_dir)
    if not any((sparse_dir / f"images.{e}").is_file() for e in ("bin", "txt")):
        raise InputError(f"{sparse_dir} holds no COLMAP model (images.bin / images.txt).",
                         "Choose the folder with cameras, images and points3D files (sparse/0).")
    try:
        rec = pycolmap.Reconstruction(str(sparse_dir))
    except Exception as exc:  # pycolmap raises several types for damaged files
        raise InputError(f"{sparse_dir} could not be read as a COLMAP model ({exc}).",
                         "Re-export the model from COLMAP.") from None
    cams = {cid: _colmap_intrinsics(cam, sparse_dir) for cid, cam in rec.cameras.items()}
    images = sorted((im for im in rec.images.values() if im.has_pose), key=lambda im: im.name)
    if not images:
        raise InputError(f"{sparse_dir} has no registered images.", "Re-run SfM on the capture.")
    paths, intrs, poses, names, missing = [], [], [], [], []
    for im in images:
        path = _resolve_image(images_dir / im.name)
        if path is None:
            missing.append(im.name)
            continue
        w2c = np.vstack([im.cam_from_world().matrix(), [0.0, 0.0, 0.0, 1.0]])
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = w2c[:3, :3].T, -w2c[:3, :3].T @ w2c[:3, 3]
        paths.append(path)
        intrs.append(cams[im.camera_id])
        poses.append(c2w)
        names.append(im.name)
    _warn_missing(missing, len(images), sparse_dir)
    pts = list(rec.points3D.values())
    xyz = np.array([p.xyz for p in pts], np.float32).reshape(-1, 3) if pts else None
    rgb = np.array([p.color for p in pts], np.uint8).reshape(-1, 3) if pts else None
    scene = SceneData(paths, intrs, np.stack(poses), xyz, rgb,
                      metadata={"format": "colmap", "source": str(sparse_dir),
                                "image_names": names})
    scene.split(8)
    return scene


def load_llff(poses_bounds_npy: str | Path, images_dir: str | Path) -> SceneData:
    """Load LLFF ``poses_bounds.npy`` (N, 17); rows pair with the sorted images in ``images_dir``
    (as LLFF pairs them); intrinsics are rescaled when the images are a resized copy."""
    path, images_dir = Path(poses_bounds_npy), Path(images_dir)
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path} cannot be read as a numpy array ({exc}).",
                         "Choose the poses_bounds.npy written by LLFF's imgs2poses.") from None
    if arr.ndim != 2 or arr.shape[1] != 17 or not np.isfinite(arr).all():
        raise InputError(f"{path} has shape {arr.shape}, not (N, 17) finite values.",
                         "Choose the poses_bounds.npy written by LLFF's imgs2poses.")
    files = sorted(p for p in images_dir.iterdir() if p.suffix in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if len(files) != len(arr):
        raise InputError(f"{path} has {len(arr)} poses but {images_dir} holds {len(files)} "
                         "images.", "Use the images folder the poses were computed from.")
    mats = arr[:, :15].reshape(-1, 3, 5)
    c2w = np.tile(np.eye(4), (len(arr), 1, 1))
    # LLFF columns are (down, right, backwards) = (y, x, -z) of OpenCV.
    c2w[:, :3, 0], c2w[:, :3, 1], c2w[:, :3, 2] = mats[:, :, 1], mats[:, :, 0], -mats[:, :, 2]
    c2w[:, :3, 3] = mats[:, :, 3]
    width, height = _image_size(files[0])
    cache: dict[Intrinsics, Intrinsics] = {}
    intrs = []
    for h, w, f in mats[:, :, 4]:
        sx, sy = width / w, height / h
        intr = Intrinsics(width, height, f * sx, f * sy, width / 2, height / 2)
        intrs.append(cache.setdefault(intr, intr))
    scene = SceneData(files, intrs, c2w, metadata={"format": "llff", "source": str(path),
                                                   "near_far": arr[:, 15:17].tolist()})
    scene.split(8)
    return scene
