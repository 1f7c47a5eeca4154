"""Declared schemas and bounds-checked readers for the dataset formats `import` accepts.

Every dataset file is validated at the boundary, before anything is derived from it, and every
problem becomes one :class:`cloudstudio.io.errors.InputError` naming the file, the frame (index
and file_path) and the field, and saying what is expected:

- transforms.json: a pydantic schema (:class:`TransformsFile`; strict numbers: no strings, no
  booleans, no NaN / infinity; a 3x4 or 4x4 transform_matrix; a non-empty frames list;
  camera_angle_x in (0, pi); positive focal lengths and sizes; an up vector that is not zero);
- poses of every format: :func:`check_rigid` (rotation orthonormal within ROTATION_TOLERANCE,
  not a reflection, translation within MAX_TRANSLATION, last row 0 0 0 1);
- COLMAP models: :func:`read_colmap_model` reads cameras / images / points3D (.bin or .txt)
  itself. Every count read from a binary file is checked against the bytes that remain before
  anything is allocated or looped over, so a garbage or truncated file fails at once with
  InputError instead of exhausting memory; allocations are bounded by the file's size.
- PLY point files: :func:`check_ply_header` (the vertex count against the file size).

Thread affinity: pure functions, any thread.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Iterator

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from cloudstudio.io.errors import InputError

ROTATION_TOLERANCE = 1e-3   # max |R^T R - I| of a camera rotation
MAX_TRANSLATION = 1e6       # max |t| (any unit) of a camera centre
MAX_IMAGE_SIDE = 100_000    # px, for sizes given in a dataset file
_FIX = "Repair the file or re-export the dataset from the tool that made it."

# ------------------------------------------------------------------------- transforms.json
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Positive = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0)]
Side = Annotated[float, Field(strict=True, allow_inf_nan=False, ge=1, le=MAX_IMAGE_SIDE)]
Angle = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, lt=math.pi)]
Name = Annotated[str, Field(strict=True, min_length=1, max_length=4096)]


class _Intrinsics(BaseModel):
    """Intrinsics keys, allowed at the top level and per frame (the frame's win)."""

    model_config = ConfigDict(extra="allow")
    w: Side | None = None
    h: Side | None = None
    fl_x: Positive | None = None
    fl_y: Positive | None = None
    cx: Finite | None = None
    cy: Finite | None = None
    camera_angle_x: Angle | None = None
    camera_angle_y: Angle | None = None
    k1: Finite | None = None
    k2: Finite | None = None
    k3: Finite | None = None
    k4: Finite | None = None
    p1: Finite | None = None
    p2: Finite | None = None
    camera_model: Annotated[str, Field(strict=True, max_length=64)] | None = None
    is_fisheye: Annotated[bool, Field(strict=True)] | None = None


class TransformsFrame(_Intrinsics):
    """One frame: an image path relative to the file and its camera-to-world matrix."""

    file_path: Name
    transform_matrix: list[list[Finite]]

    @field_validator("transform_matrix")
    @classmethod
    def _shape(cls, m: list[list[float]]) -> list[list[float]]:
        if len(m) not in (3, 4) or any(len(row) != 4 for row in m):
            raise ValueError("should be a 4x4 (or 3x4) matrix of numbers, got rows of lengths "
                             f"{[len(row) for row in m][:6]}")
        return m


class TransformsFile(_Intrinsics):
    """A nerfstudio / instant-ngp transforms.json (extra keys are kept, not checked)."""

    frames: Annotated[list[TransformsFrame], Field(min_length=1)]
    up: Annotated[list[Finite], Field(min_length=3, max_length=3)] | None = None
    ply_file_path: Name | None = None
    train_filenames: list[Annotated[str, Field(strict=True)]] | None = None
    val_filenames: list[Annotated[str, Field(strict=True)]] | None = None
    test_filenames: list[Annotated[str, Field(strict=True)]] | None = None

    @field_validator("up")
    @classmethod
    def _up(cls, up: list[float] | None) -> list[float] | None:
        if up is not None and not math.hypot(*up) > 1e-6:
            raise ValueError("should be a non-zero direction [x, y, z], got the zero vector")
        return up


def _loc_text(loc: tuple) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out


def _frame_label(data: Any, index: int) -> str:
    frames = data.get("frames") if isinstance(data, dict) else None
    frame = frames[index] if isinstance(frames, list) and 0 <= index < len(frames) else None
    name = frame.get("file_path") if isinstance(frame, dict) else None
    return f"frame {index}" + (f" ({name!r})" if isinstance(name, str) else "")


def parse_transforms(data: Any, path: Path) -> TransformsFile:
    """Validate a loaded transforms.json document; InputError names frame, field and value."""
    try:
        return TransformsFile.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        err = errors[0]
        loc = tuple(err["loc"])
        if len(loc) >= 2 and loc[0] == "frames" and isinstance(loc[1], int):
            where, field = _frame_label(data, loc[1]), _loc_text(loc[2:]) or "(the frame)"
        else:
            where, field = "top level", _loc_text(loc) or "(the document)"
        got = repr(err.get("input"))
        got = got if len(got) <= 60 else got[:57] + "..."
        more = f" ({len(errors) - 1} more problem(s) in the file)" if len(errors) > 1 else ""
        raise InputError(f"{path}: {where}, field '{field}': {err['msg']} (got {got}).{more}",
                         _FIX) from None


# ------------------------------------------------------------------------- poses
def check_rigid(c2w: np.ndarray, where: str) -> np.ndarray:
    """Require a rigid camera-to-world (4, 4): finite, rotation orthonormal within
    ROTATION_TOLERANCE and not a reflection, |t| <= MAX_TRANSLATION, last row 0 0 0 1.
    `where` names the file and frame in the message. Returns c2w."""
    M = np.asarray(c2w, np.float64)
    if M.shape != (4, 4) or not np.isfinite(M).all():
        raise InputError(f"{where}: the camera pose is not a finite 4x4 matrix.", _FIX)
    R, t = M[:3, :3], M[:3, 3]
    with np.errstate(all="ignore"):  # huge entries: the error is simply huge
        err = float(np.abs(R.T @ R - np.eye(3)).max()) if np.abs(R).max() <= 2 else math.inf
    if not err <= ROTATION_TOLERANCE:
        raise InputError(f"{where}: the camera rotation is not orthonormal (max |R^T R - I| = "
                         f"{err:.3g}, more than {ROTATION_TOLERANCE}); a zero, scaled or sheared "
                         "rotation is not a camera pose.", _FIX)
    if np.linalg.det(R) < 0:
        raise InputError(f"{where}: the camera rotation is a reflection (determinant -1).", _FIX)
    if not np.abs(t).max() <= MAX_TRANSLATION:
        raise InputError(f"{where}: the camera position {t.tolist()} is farther than "
                         f"{MAX_TRANSLATION:g} from the origin.", _FIX)
    if not np.allclose(M[3], [0.0, 0.0, 0.0, 1.0], atol=1e-6):
        raise InputError(f"{where}: the last row of the pose is {M[3].tolist()}, not 0 0 0 1.", _FIX)
    return M


def quaternion_rotation(q: np.ndarray, where: str) -> np.ndarray:
    """(3, 3) rotation of a COLMAP quaternion (w, x, y, z) that must be unit within tolerance."""
    q = np.asarray(q, np.float64)
    with np.errstate(all="ignore"):
        norm = float(np.linalg.norm(q)) if np.isfinite(q).all() else float("nan")
    if not abs(norm - 1.0) <= ROTATION_TOLERANCE:
        raise InputError(f"{where}: the rotation quaternion {q.tolist()} is not a unit quaternion "
                         f"(norm {norm:.6g}).", _FIX)
    w, x, y, z = q / norm
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def check_points(xyz: np.ndarray, where: str) -> None:
    """Sparse points must be finite and within MAX_TRANSLATION of the origin, like cameras."""
    if len(xyz) and not (np.isfinite(xyz).all() and np.abs(xyz).max() <= MAX_TRANSLATION):
        raise InputError(f"{where} holds point coordinates that are not finite or farther than "
                         f"{MAX_TRANSLATION:g} from the origin.", _FIX)


# ------------------------------------------------------------------------- COLMAP
# COLMAP's camera models: id -> (name, number of parameters) (src/colmap/sensor/models.h).
CAMERA_MODELS: dict[int, tuple[str, int]] = {
    0: ("SIMPLE_PINHOLE", 3), 1: ("PINHOLE", 4), 2: ("SIMPLE_RADIAL", 4), 3: ("RADIAL", 5),
    4: ("OPENCV", 8), 5: ("OPENCV_FISHEYE", 8), 6: ("FULL_OPENCV", 12), 7: ("FOV", 5),
    8: ("SIMPLE_RADIAL_FISHEYE", 4), 9: ("RADIAL_FISHEYE", 5), 10: ("THIN_PRISM_FISHEYE", 12),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", 16), 12: ("SIMPLE_DIVISION", 4), 13: ("DIVISION", 5),
    14: ("SIMPLE_FISHEYE", 3), 15: ("FISHEYE", 4), 16: ("EUCM", 6), 17: ("EQUIRECTANGULAR", 2)}
_MODEL_BY_NAME = {name: (mid, n) for mid, (name, n) in CAMERA_MODELS.items()}


@dataclass(frozen=True)
class ColmapCamera:
    id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class ColmapImage:
    id: int
    qvec: tuple[float, float, float, float]  # world-to-camera rotation (w, x, y, z)
    tvec: tuple[float, float, float]         # world-to-camera translation
    camera_id: int
    name: str


@dataclass
class ColmapModel:
    """What cloudstudio uses of a COLMAP model (observations are skipped, not kept)."""

    cameras: dict[int, ColmapCamera]
    images: list[ColmapImage]
    xyz: np.ndarray | None   # (M, 3) float32
    rgb: np.ndarray | None   # (M, 3) uint8
    errors: np.ndarray | None = None  # (M,) float64: each point's mean reprojection error, px

    def mean_reprojection_error(self) -> float | None:
        """Mean of the points' reprojection errors (px; COLMAP's own figure), None without
        points or when the file gives none (negative or non-finite: COLMAP writes -1 then)."""
        if self.errors is None or not len(self.errors):
            return None
        ok = self.errors[np.isfinite(self.errors) & (self.errors >= 0)]
        return float(ok.mean()) if len(ok) == len(self.errors) else None


class _Bin:
    """Little-endian cursor over a read-only buffer; every read is bounds-checked."""

    def __init__(self, buf, path: Path) -> None:
        self.buf, self.path, self.pos = buf, path, 0

    @property
    def left(self) -> int:
        return len(self.buf) - self.pos

    def fail(self, what: str) -> InputError:
        return InputError(f"{self.path} could not be read as a COLMAP model file, it is damaged "
                          f"or truncated: {what} (at byte {self.pos} of {len(self.buf)}).",
                          "Re-export the model from COLMAP.")

    def take(self, st: struct.Struct, what: str) -> tuple:
        if st.size > self.left:
            raise self.fail(f"the file ends inside {what}")
        out = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return out

    def count(self, what: str, min_record: int, cap: int | None = None) -> int:
        """A uint64 count of records that take at least `min_record` bytes each."""
        (n,) = self.take(_U64, f"the number of {what}")
        if n * min_record > self.left or (cap is not None and n > cap):
            raise self.fail(f"it claims {n} {what}, but only {self.left} bytes remain")
        return n

    def skip(self, nbytes: int, what: str) -> None:
        if nbytes > self.left:
            raise self.fail(f"the file ends inside {what}")
        self.pos += nbytes

    def cstring(self, what: str, limit: int = 4096) -> str:
        end = self.buf.find(b"\x00", self.pos, min(len(self.buf), self.pos + limit + 1))
        if end < 0:
            raise self.fail(f"{what} has no end (no NUL within {limit} bytes)")
        raw = bytes(self.buf[self.pos:end])
        self.pos = end + 1
        try:
            return raw.decode("utf-8")
        except UnicodeDecodeError:
            raise self.fail(f"{what} is not UTF-8 text") from None

    def done(self) -> None:
        if self.left:
            raise self.fail(f"{self.left} bytes of unexpected data follow the last record")


_U64 = struct.Struct("<Q")
_CAM_HEAD = struct.Struct("<IiQQ")          # camera_id, model_id, width, height
_IMG_HEAD = struct.Struct("<I7dI")          # image_id, qvec (4), tvec (3), camera_id
_PT_HEAD = struct.Struct("<Q3d3Bd")         # point3D_id, xyz, rgb, error
_POINT2D = 24                               # x, y (double), point3D_id (uint64)
_TRACK_EL = 8                               # image_id, point2D_idx (uint32 each)


@contextlib.contextmanager
def _open_bin(path: Path) -> Iterator[_Bin]:
    """A bounds-checked cursor over a read-only map of the whole file."""
    with open(path, "rb") as f:
        if f.seek(0, 2) == 0:
            yield _Bin(b"", path)
            return
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
            yield _Bin(buf, path)


def _camera(cid: int, model: str, width: int, height: int, params, where: str) -> ColmapCamera:
    if cid == 0xFFFFFFFF:
        raise InputError(f"{where}: camera id {cid} is COLMAP's invalid id.", _FIX)
    if not (1 <= width <= MAX_IMAGE_SIDE and 1 <= height <= MAX_IMAGE_SIDE):
        raise InputError(f"{where}: camera {cid} has the size {width}x{height}; expected 1 to "
                         f"{MAX_IMAGE_SIDE} pixels a side.", _FIX)
    params = tuple(float(p) for p in params)
    if not all(math.isfinite(p) for p in params):
        raise InputError(f"{where}: camera {cid} has non-finite parameters {list(params)}.", _FIX)
    return ColmapCamera(int(cid), model, int(width), int(height), params)


def _read_cameras_bin(path: Path) -> dict[int, ColmapCamera]:
    with _open_bin(path) as r:
        cams: dict[int, ColmapCamera] = {}
        for _ in range(r.count("cameras", _CAM_HEAD.size)):
            cid, mid, w, h = r.take(_CAM_HEAD, "a camera record")
            if mid not in CAMERA_MODELS:
                raise r.fail(f"camera {cid} has the unknown camera model id {mid}")
            model, n = CAMERA_MODELS[mid]
            params = r.take(struct.Struct(f"<{n}d"), f"the parameters of camera {cid}")
            if cid in cams:
                raise r.fail(f"camera id {cid} appears twice")
            cams[cid] = _camera(cid, model, w, h, params, str(path))
        r.done()
        return cams


def _read_images_bin(path: Path) -> list[ColmapImage]:
    with _open_bin(path) as r:
        images: list[ColmapImage] = []
        for _ in range(r.count("images", _IMG_HEAD.size + 1 + 8)):
            iid, *pose, cid = r.take(_IMG_HEAD, "an image record")
            name = r.cstring(f"the name of image {iid}")
            n = r.count(f"2D points of image {iid} ({name!r})", _POINT2D)
            r.skip(n * _POINT2D, f"the 2D points of image {iid}")
            images.append(ColmapImage(int(iid), tuple(pose[:4]), tuple(pose[4:]), int(cid), name))
        r.done()
        return images


def _read_points_bin(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    with _open_bin(path) as r:
        n = r.count("3D points", _PT_HEAD.size + 8)
        xyz = np.empty((n, 3), np.float64)  # n is bounded by the file size (>= 51 bytes a point)
        rgb = np.empty((n, 3), np.uint8)
        err = np.empty(n, np.float64)  # the file's doubles: a float32 overflows on garbage
        for k in range(n):
            _pid, x, y, z, cr, cg, cb, e = r.take(_PT_HEAD, "a 3D point record")
            xyz[k] = (x, y, z)
            rgb[k] = (cr, cg, cb)
            err[k] = e
            t = r.count(f"track elements of 3D point {_pid}", _TRACK_EL)
            r.skip(t * _TRACK_EL, f"the track of 3D point {_pid}")
        r.done()
        return xyz, rgb, err


def _text_lines(path: Path):
    """(line number, stripped line) of a COLMAP text file, comments and blank lines kept out
    by the callers (images.txt needs its blank 2D-point lines)."""
    try:
        with open(path, "r", encoding="utf-8") as f:
            for no, line in enumerate(f, 1):
                yield no, line.strip()
    except UnicodeDecodeError:
        raise InputError(f"{path} is not a text file (not UTF-8).",
                         "Give the COLMAP model as .bin or .txt files written by COLMAP.") from None


def _text_error(path: Path, no: int, what: str) -> InputError:
    return InputError(f"{path}, line {no}: {what}.", _FIX)


def _numbers(tokens: list[str], path: Path, no: int, kind=float) -> list:
    try:
        return [kind(t) for t in tokens]
    except ValueError:
        raise _text_error(path, no, f"expected numbers, got {' '.join(tokens)[:80]!r}") from None


def _read_cameras_txt(path: Path) -> dict[int, ColmapCamera]:
    cams: dict[int, ColmapCamera] = {}
    for no, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 4:
            raise _text_error(path, no, "a camera line needs CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]")
        if tok[1] not in _MODEL_BY_NAME:
            raise _text_error(path, no, f"unknown camera model {tok[1][:40]!r}")
        _mid, n = _MODEL_BY_NAME[tok[1]]
        cid, w, h = _numbers([tok[0], tok[2], tok[3]], path, no, int)
        params = _numbers(tok[4:], path, no)
        if len(params) != n:
            raise _text_error(path, no, f"the {tok[1]} model has {n} parameters, got {len(params)}")
        if cid in cams or not 0 <= cid < 0xFFFFFFFF:
            raise _text_error(path, no, f"camera id {cid} is a duplicate or out of range")
        cams[cid] = _camera(cid, tok[1], w, h, params, f"{path}, line {no}")
    return cams


def _read_images_txt(path: Path) -> list[ColmapImage]:
    images: list[ColmapImage] = []
    lines = _text_lines(path)
    for no, line in lines:
        if not line or line.startswith("#"):
            continue
        tok = line.split(maxsplit=9)
        if len(tok) < 10:
            raise _text_error(path, no, "an image line needs IMAGE_ID QW QX QY QZ TX TY TZ "
                                        "CAMERA_ID NAME")
        iid, cid = _numbers([tok[0], tok[8]], path, no, int)
        pose = _numbers(tok[1:8], path, no)
        images.append(ColmapImage(iid, tuple(pose[:4]), tuple(pose[4:]), cid, tok[9]))
        next(lines, None)  # the 2D points line (may be blank)
    return images


def _read_points_txt(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xyz, rgb, err = [], [], []
    for no, line in _text_lines(path):
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        if len(tok) < 8:
            raise _text_error(path, no, "a point line needs POINT3D_ID X Y Z R G B ERROR TRACK[]")
        xyz.append(_numbers(tok[1:4], path, no))
        colour = _numbers(tok[4:7], path, no, int)
        if not all(0 <= c <= 255 for c in colour):
            raise _text_error(path, no, f"the colour {colour} is not 0..255")
        rgb.append(colour)
        err.append(_numbers(tok[7:8], path, no)[0])
    return (np.array(xyz, np.float64).reshape(-1, 3), np.array(rgb, np.uint8).reshape(-1, 3),
            np.array(err, np.float64))


def read_colmap_model(sparse_dir: Path) -> ColmapModel:
    """Read a COLMAP model folder (cameras, images, optional points3D; .bin preferred over .txt
    like COLMAP itself) with every count, id, size and number checked; InputError otherwise."""
    sparse_dir = Path(sparse_dir)
    ext = "bin" if any((sparse_dir / f"{n}.bin").is_file() for n in ("cameras", "images")) else "txt"
    readers = {"bin": (_read_cameras_bin, _read_images_bin, _read_points_bin),
               "txt": (_read_cameras_txt, _read_images_txt, _read_points_txt)}[ext]
    for name in ("cameras", "images"):
        if not (sparse_dir / f"{name}.{ext}").is_file():
            raise InputError(f"{sparse_dir} holds no {name}.{ext}, so it is not a complete COLMAP "
                             "model.", "Choose the folder with cameras, images and points3D files "
                             "(e.g. sparse/0).")
    try:
        cameras = readers[0](sparse_dir / f"cameras.{ext}")
        images = readers[1](sparse_dir / f"images.{ext}")
        points = sparse_dir / f"points3D.{ext}"
        xyz, rgb, err = readers[2](points) if points.is_file() else (None, None, None)
    except OSError as exc:
        raise InputError(f"{sparse_dir}: the COLMAP model cannot be read ({exc}).",
                         "Check the files' permissions.") from None
    seen_ids: set[int] = set()
    seen_names: set[str] = set()
    for im in images:
        where = f"{sparse_dir}/images.{ext}: image {im.id} ({im.name!r})"
        if im.id in seen_ids or im.name in seen_names:
            raise InputError(f"{where} appears twice.", _FIX)
        seen_ids.add(im.id)
        seen_names.add(im.name)
        if im.camera_id not in cameras:
            raise InputError(f"{where} uses camera {im.camera_id}, which cameras.{ext} does not "
                             "define.", _FIX)
        if not all(math.isfinite(v) for v in im.qvec + im.tvec):
            raise InputError(f"{where} has a non-finite pose.", _FIX)
    if xyz is not None:
        check_points(xyz, f"{sparse_dir}/points3D.{ext}")
        xyz = xyz.astype(np.float32)
        if not len(xyz):
            xyz = rgb = err = None
    return ColmapModel(cameras, images, xyz, rgb, err)


# ------------------------------------------------------------------------- .npy
MAX_NPY_BYTES = 256 * 1024 * 1024


def load_npy(path: Path, fix: str, max_bytes: int = MAX_NPY_BYTES) -> np.ndarray:
    """A numeric .npy array, its header checked before numpy allocates anything: the shape must
    fit in the file and in `max_bytes`; object arrays are refused (never unpickled)."""
    what = f"{path} cannot be read as a numpy array"
    try:
        with open(path, "rb") as f:
            size = f.seek(0, 2)
            f.seek(0)
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, _fortran, dtype = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, _fortran, dtype = np.lib.format.read_array_header_2_0(f)
            else:
                raise InputError(f"{what} (.npy format version {version} is not supported).", fix)
            if dtype.hasobject or dtype.kind not in "fiu":
                raise InputError(f"{what}: it holds {dtype} values, not numbers.", fix)
            need = math.prod(shape) * dtype.itemsize
            if need > size - f.tell() or need > max_bytes:
                raise InputError(f"{what}: its header claims shape {shape} ({need} bytes), but the "
                                 f"file holds {size - f.tell()} bytes of data.", fix)
            f.seek(0)
            return np.load(f, allow_pickle=False)
    except InputError:
        raise
    except Exception as exc:  # numpy's header parser raises assorted types for damaged files
        raise InputError(f"{what} ({type(exc).__name__}: {str(exc)[:120]}).", fix) from None


# ------------------------------------------------------------------------- PLY
def check_ply_header(path: Path) -> None:
    """Refuse a PLY whose header is missing or whose vertex count cannot fit in the file."""
    try:
        with open(path, "rb") as f:
            head = f.read(8192)
            size = f.seek(0, 2)
    except OSError as exc:
        raise InputError(f"The point file {path} cannot be read ({exc.strerror or exc}).",
                         "Check the file, or remove ply_file_path from the dataset.") from None
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise InputError(f"The point file {path} is not a PLY file (no PLY header).",
                         "Point ply_file_path at a PLY point cloud, or remove it.")
    vertices, binary = 0, b"binary" in head[:end]
    for line in head[:end].splitlines():
        parts = line.split()
        if len(parts) == 3 and parts[:2] == [b"element", b"vertex"]:
            try:
                vertices = int(parts[2])
            except ValueError:
                vertices = -1
    per_vertex = 12 if binary else 6  # at least three float32 / "0 0 0\n"
    if vertices < 0 or vertices * per_vertex > size:
        raise InputError(f"The point file {path} claims {vertices} vertices but holds {size} "
                         "bytes; it is damaged.", "Re-export the point cloud, or remove "
                         "ply_file_path from the dataset.")
