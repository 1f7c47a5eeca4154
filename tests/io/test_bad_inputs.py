"""Bad-input corpus for `import` (and the overwrite rule of `ingest`), generated in tmp_path.

Every case builds a small valid dataset (three 32x32 PNGs with rigid poses) in the format under
test, breaks one thing, and asserts that `import_dataset` raises InputError, leaves nothing at the
output (no project, no temporary folder) and, for the security cases, that no byte of a file
outside the dataset reached the output. Property tests (Hypothesis) mutate a valid
transforms.json, COLMAP model and poses_bounds.npy and assert each either loads or raises
InputError, never another exception, and never names an image outside the dataset.
"""

from __future__ import annotations

import json
import os
import struct
import time
import tracemalloc
import warnings
import zlib
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from helpers import rooms
from cloudstudio.io import dataset as D
from cloudstudio.io.cameras import opencv_to_opengl, rotmat_to_qvec
from cloudstudio.io.errors import InputError, ProjectError
from cloudstudio.io.importer import import_dataset, load_any
from cloudstudio.io.project import OverwriteRefused, Project, check_output_folder

N = 3
SECRET = b"TOP-SECRET-0123456789"


# ---------------------------------------------------------------------------- builders
def png(path: Path, size=(32, 32), colour=(200, 60, 30)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", size, colour).save(path)
    return path


def ring_c2w(n: int = N) -> np.ndarray:
    """OpenCV c2w of n cameras on a ring of radius 2 looking at the origin."""
    return rooms.ring_c2w(n)


def transforms_doc(names=None) -> dict:
    names = names or [f"images/{k}.png" for k in range(N)]
    gl = opencv_to_opengl(ring_c2w(len(names)))
    return {"fl_x": 30.0, "fl_y": 30.0, "cx": 16.0, "cy": 16.0, "w": 32, "h": 32,
            "frames": [{"file_path": nm, "transform_matrix": m.tolist()} for nm, m in zip(names, gl)]}


def make_transforms(root: Path, doc: dict | None = None) -> Path:
    for k in range(N):
        png(root / "images" / f"{k}.png")
    path = root / "transforms.json"
    path.write_text(json.dumps(transforms_doc() if doc is None else doc))
    return path


def cameras_bin(cams) -> bytes:
    out = struct.pack("<Q", len(cams))
    for cid, mid, w, h, params in cams:
        out += struct.pack("<IiQQ", cid, mid, w, h) + struct.pack(f"<{len(params)}d", *params)
    return out


def images_bin(images) -> bytes:
    out = struct.pack("<Q", len(images))
    for iid, q, t, cid, name, npts in images:
        out += struct.pack("<I7dI", iid, *q, *t, cid) + name + b"\x00" + struct.pack("<Q", npts)
        # 2D point j observes 3D point j + 1 (the first four), like colmap_parts' tracks
        out += b"".join(struct.pack("<ddQ", 1.0 + j, 2.0, j + 1 if j < 4 else 2**64 - 1)
                        for j in range(npts))
    return out


def points_bin(points) -> bytes:
    out = struct.pack("<Q", len(points))
    for pid, xyz, rgb, track in points:
        out += struct.pack("<Q3d3Bd", pid, *xyz, *rgb, 0.5) + struct.pack("<Q", len(track))
        out += b"".join(struct.pack("<II", a, b) for a, b in track)
    return out


def colmap_parts():
    """Valid (cameras, images, points) records for make_colmap."""
    cams = [(1, 1, 32, 32, [30.0, 30.0, 16.0, 16.0])]  # PINHOLE
    images = []
    for k, c2w in enumerate(ring_c2w()):
        R, c = c2w[:3, :3].T, c2w[:3, 3]
        images.append((k + 1, tuple(rotmat_to_qvec(R)), tuple(-R @ c), 1, f"{k}.png".encode(), 4))
    points = [(j + 1, (0.1 * j, 0.0, 0.0), (10, 20, 30), [(i + 1, j) for i in range(N)])
              for j in range(4)]
    return cams, images, points


def make_colmap(root: Path, cams=None, images=None, points=None) -> Path:
    c, i, p = colmap_parts()
    sparse = root / "sparse" / "0"
    sparse.mkdir(parents=True)
    (sparse / "cameras.bin").write_bytes(cameras_bin(c if cams is None else cams))
    (sparse / "images.bin").write_bytes(images_bin(i if images is None else images))
    (sparse / "points3D.bin").write_bytes(points_bin(p if points is None else points))
    for k in range(N):
        png(root / "images" / f"{k}.png")
    return sparse


def llff_array(n: int = N) -> np.ndarray:
    c2w = ring_c2w(n)
    rows = []
    for T in c2w:
        # LLFF columns (down, right, back) = (y, x, -z) of OpenCV
        m = np.c_[T[:3, 1], T[:3, 0], -T[:3, 2], T[:3, 3], [32.0, 32.0, 30.0]]
        rows.append(np.r_[m.ravel(), 0.5, 5.0])
    return np.array(rows)


def make_llff(root: Path, arr: np.ndarray | None = None) -> Path:
    for k in range(N):
        png(root / "images" / f"{k}.png")
    path = root / "poses_bounds.npy"
    np.save(path, llff_array() if arr is None else arr)
    return path


def fake_png_header(w: int, h: int) -> bytes:
    """A PNG whose IHDR claims w x h (the pixel data is one empty IDAT)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"")) + \
        chunk(b"IEND", b"")


# ---------------------------------------------------------------------------- the harness
@pytest.fixture
def env(tmp_path: Path):
    """tmp_path/ds (the dataset), tmp_path/outside (files the dataset must not reach),
    tmp_path/work (where the project goes)."""
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "secret.txt").write_bytes(SECRET)
    # a perfectly valid image, but outside the dataset: refused all the same
    Image.new("RGB", (32, 32), (1, 2, 3)).save(outside / "secret.png")
    with open(outside / "secret.png", "ab") as f:
        f.write(SECRET)  # trailing bytes after IEND: still decodes; marks the file
    (outside / "pts.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n"
                                      b"property float y\nproperty float z\nend_header\n0 0 0\n"
                                      + SECRET)
    (tmp_path / "ds").mkdir()
    (tmp_path / "work").mkdir()
    return tmp_path


def assert_refused(tmp: Path, src: Path, images: Path | None = None, match: str | None = None,
                   exc: type = InputError) -> InputError:
    out = tmp / "work" / "proj"
    before = sorted(os.listdir(out.parent))
    with pytest.raises(exc, match=match) as info:
        import_dataset(src, out, images=images)
    assert not out.exists(), "a project was left behind"
    assert sorted(os.listdir(out.parent)) == before, "temporary folders were left behind"
    for dirpath, _dirs, files in os.walk(tmp / "work"):
        for f in files:
            assert SECRET not in Path(dirpath, f).read_bytes(), "an outside file was copied"
    assert info.value.what and info.value.fix
    return info.value


Case = Callable[[Path], tuple]


def tj(mutate: Callable[[dict], None] | None = None, setup: Callable[[Path], None] | None = None) -> Case:
    """A transforms.json case: mutate the document and/or the dataset folder."""
    def build(tmp: Path):
        doc = transforms_doc()
        if mutate:
            mutate(doc)
        path = make_transforms(tmp / "ds", doc)
        if setup:
            setup(tmp)
        return (path,)
    return build


def frame0(**kw) -> Callable[[dict], None]:
    return lambda d: d["frames"][0].update(kw)


def top(**kw) -> Callable[[dict], None]:
    return lambda d: d.update(kw)


def matrix0(fn) -> Callable[[dict], None]:
    def mutate(d):
        new = fn(np.array(d["frames"][0]["transform_matrix"]))
        d["frames"][0]["transform_matrix"] = new.tolist() if isinstance(new, np.ndarray) else new
    return mutate


def replace_file(rel: str, data: bytes | Callable[[Path], bytes]) -> Callable[[Path], None]:
    def setup(tmp: Path):
        p = tmp / "ds" / rel
        p.unlink(missing_ok=True)
        p.write_bytes(data(tmp) if callable(data) else data)
    return setup


def symlink(rel: str, target: Callable[[Path], Path]) -> Callable[[Path], None]:
    def setup(tmp: Path):
        p = tmp / "ds" / rel
        if p.is_dir() and not p.is_symlink():
            import shutil
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
        p.symlink_to(target(tmp))
    return setup


def truncated_png(tmp: Path) -> bytes:
    buf = tmp / "noise.png"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), np.uint8)).save(buf)
    return buf.read_bytes()[:-400]


def truncated_jpeg(tmp: Path) -> bytes:
    buf = tmp / "noise.jpg"
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (64, 64, 3), np.uint8)).save(buf, quality=90)
    data = buf.read_bytes()
    return data[: len(data) // 2]


def other_format(fmt: str) -> Callable[[Path], bytes]:
    def data(tmp: Path) -> bytes:
        p = tmp / f"img.{fmt.lower()}"
        Image.new("RGB", (32, 32)).save(p, format=fmt)
        return p.read_bytes()
    return data


def png_bytes(size) -> Callable[[Path], bytes]:
    def data(tmp: Path) -> bytes:
        return png(tmp / f"sized-{size[0]}x{size[1]}.png", size).read_bytes()
    return data


OUT = lambda name: (lambda tmp: tmp / "outside" / name)  # noqa: E731

TRANSFORMS_CASES: dict[str, tuple[Case, str]] = {
    # --- security: paths that leave the dataset
    "tj-abs-etc-passwd-with-wh": (tj(frame0(file_path="/etc/passwd")), "absolute"),
    "tj-abs-proc-environ": (tj(frame0(file_path="/proc/self/environ")), "absolute"),
    "tj-dotdot-outside-png": (tj(frame0(file_path="../outside/secret.png")), "climbs out"),
    "tj-dotdot-deep": (tj(frame0(file_path="images/../../outside/secret.png")), "climbs out"),
    "tj-dotdot-suffixless": (tj(frame0(file_path="../outside/secret")), "climbs out"),
    "tj-home-tilde": (tj(frame0(file_path="~/.bashrc")), "outside"),
    "tj-symlink-image-to-outside-png": (tj(setup=symlink("images/0.png", OUT("secret.png"))),
                                        "symlink"),
    "tj-symlink-image-to-etc-passwd": (tj(setup=symlink("images/0.png", lambda t: Path("/etc/passwd"))),
                                       "symlink"),
    "tj-symlink-image-to-outside-text": (tj(setup=symlink("images/0.png", OUT("secret.txt"))),
                                         "symlink"),
    "tj-symlink-images-folder": (tj(setup=symlink("images", lambda t: t / "outside")), "symlink"),
    "tj-symlink-suffixless": (tj(frame0(file_path="images/link"),
                                 setup=symlink("images/link.png", OUT("secret.png"))), "symlink"),
    "tj-ply-abs": (tj(lambda d: d.update(ply_file_path="/etc/passwd")), "absolute"),
    "tj-ply-dotdot": (tj(top(ply_file_path="../outside/pts.ply")), "climbs out"),
    "tj-ply-symlink": (tj(top(ply_file_path="pts.ply"), setup=symlink("pts.ply", OUT("pts.ply"))),
                       "symlink"),
    "tj-nul-in-path": (tj(frame0(file_path="images/0.png\x00x")), "NUL"),
    # --- images that are not sane images (w/h given in the JSON, so the header must be read)
    "tj-zero-byte-image": (tj(setup=replace_file("images/0.png", b"")), "empty"),
    "tj-text-image": (tj(setup=replace_file("images/0.png", b"hello, not an image\n" * 10)),
                      "not an image"),
    "tj-passwd-copy-as-image": (tj(setup=replace_file("images/0.png", lambda t: b"root:x:0:0:root:/root:/bin/sh\n")),
                                "not an image"),
    "tj-1x1-image": (tj(setup=replace_file("images/0.png", png_bytes((1, 1)))), "smaller than"),
    "tj-thin-image": (tj(setup=replace_file("images/0.png", png_bytes((200, 4)))), "smaller than"),
    "tj-7x7-image": (tj(setup=replace_file("images/0.png", png_bytes((7, 7)))), "smaller than"),
    "tj-bomb-400mp": (tj(setup=replace_file("images/0.png", fake_png_header(20000, 20000))),
                      "decompression bomb"),
    "tj-120mp-header": (tj(setup=replace_file("images/0.png", fake_png_header(12000, 10000))),
                        "megapixels"),
    "tj-truncated-png": (tj(setup=replace_file("images/0.png", truncated_png)), "cannot be decoded"),
    "tj-truncated-jpeg": (tj(frame0(file_path="images/0.jpg"),
                             setup=replace_file("images/0.jpg", truncated_jpeg)), "cannot be decoded"),
    "tj-gif-image": (tj(setup=replace_file("images/0.png", other_format("GIF"))), "GIF"),
    "tj-bmp-image": (tj(setup=replace_file("images/0.png", other_format("BMP"))), "BMP"),
    # --- w / h that disagree with the real image: rescaled only when it is a uniform scaling
    "tj-wh-other-aspect": (tj(top(w=64, h=32)), "not that size scaled"),
    "tj-wh-frame-other-aspect": (tj(frame0(w=32, h=96)), "not that size scaled"),
    "tj-image-other-aspect": (tj(setup=replace_file("images/1.png", png_bytes((48, 32)))),
                              "not that size scaled"),
    # --- transforms.json fields
    "tj-matrix-string": (tj(frame0(transform_matrix="[[1,0,0,0]]")), "transform_matrix"),
    "tj-matrix-ragged": (tj(frame0(transform_matrix=[[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0]])),
                         "transform_matrix"),
    "tj-matrix-2x2": (tj(frame0(transform_matrix=[[1, 0], [0, 1]])), "transform_matrix"),
    "tj-matrix-string-element": (tj(matrix0(lambda m: [[str(v) for v in r] for r in m.tolist()])),
                                 "transform_matrix"),
    "tj-matrix-nan": (tj(matrix0(lambda m: [[float("nan")] * 4] + m.tolist()[1:])), "finite"),
    "tj-matrix-inf": (tj(matrix0(lambda m: [[float("inf")] * 4] + m.tolist()[1:])), "finite"),
    "tj-matrix-null": (tj(frame0(transform_matrix=None)), "transform_matrix"),
    "tj-frames-empty": (tj(top(frames=[])), "frames"),
    "tj-frames-not-list": (tj(top(frames="abc")), "frames"),
    "tj-frame-is-string": (tj(lambda d: d["frames"].__setitem__(0, "images/0.png")), "frame 0"),
    "tj-top-is-list": (lambda tmp: (make_transforms(tmp / "ds", [1, 2, 3]),), "frames"),
    "tj-k4-string": (tj(top(k4="x")), "k4"),
    "tj-k4-numeric-string": (tj(top(k4="0.1")), "k4"),
    "tj-k4-nonzero": (tj(top(k4=0.1)), "k4"),
    "tj-up-zero": (tj(top(up=[0, 0, 0])), "up"),
    "tj-up-short": (tj(top(up=[0, 1])), "up"),
    "tj-up-string": (tj(top(up="z")), "up"),
    "tj-angle-zero": (tj(lambda d: (d.pop("fl_x"), d.pop("fl_y"), d.update(camera_angle_x=0))),
                      "camera_angle_x"),
    "tj-angle-negative": (tj(lambda d: (d.pop("fl_x"), d.update(camera_angle_x=-1.0))),
                          "camera_angle_x"),
    "tj-angle-over-pi": (tj(lambda d: (d.pop("fl_x"), d.update(camera_angle_x=4.0))),
                         "camera_angle_x"),
    "tj-angle-denormal": (tj(lambda d: (d.pop("fl_x"), d.pop("fl_y"), d.update(camera_angle_x=5e-324))),
                          "not finite"),
    "tj-k1-inf": (tj(top(k1=float("inf"))), "k1"),
    "tj-k1-nan": (tj(frame0(k1=float("nan"))), "k1"),
    "tj-fl-zero": (tj(top(fl_x=0)), "fl_x"),
    "tj-fl-negative": (tj(frame0(fl_x=-5.0)), "fl_x"),
    "tj-fl-bool": (tj(top(fl_x=True)), "fl_x"),
    "tj-w-zero": (tj(top(w=0)), "'w'"),
    "tj-h-negative": (tj(frame0(h=-1)), "'h'"),
    "tj-w-string": (tj(top(w="32")), "'w'"),
    "tj-cx-inf": (tj(top(cx=float("inf"))), "cx"),
    "tj-file-path-number": (tj(frame0(file_path=5)), "file_path"),
    "tj-file-path-empty": (tj(frame0(file_path="")), "file_path"),
    "tj-file-path-missing": (tj(lambda d: d["frames"][1].pop("file_path")), "frame 1"),
    "tj-camera-model-fisheye": (tj(top(camera_model="OPENCV_FISHEYE")), "OPENCV_FISHEYE"),
    "tj-is-fisheye": (tj(top(is_fisheye=True)), "fisheye"),
    "tj-no-focal": (tj(lambda d: (d.pop("fl_x"), d.pop("fl_y"))), "focal"),
    "tj-rotation-zero": (tj(matrix0(lambda m: np.diag([0.0, 0, 0, 1]))), "not orthonormal"),
    "tj-rotation-scaled": (tj(matrix0(lambda m: np.diag([2.0, 2, 2, 1]))), "not orthonormal"),
    "tj-rotation-sheared": (tj(matrix0(lambda m: np.array([[1, 0.1, 0, 0], [0, 1, 0, 0],
                                                           [0, 0, 1, 0], [0, 0, 0, 1.0]]))),
                            "not orthonormal"),
    "tj-rotation-reflection": (tj(matrix0(lambda m: np.diag([1.0, 1, -1, 1]))), "reflection"),
    "tj-translation-1e300": (tj(matrix0(lambda m: np.r_[np.c_[m[:3, :3], [1e300, 0, 0]], [m[3]]])),
                             "farther than"),
    "tj-translation-2e6": (tj(matrix0(lambda m: np.r_[np.c_[m[:3, :3], [0, 2e6, 0]], [m[3]]])),
                           "farther than"),
    "tj-last-row": (tj(matrix0(lambda m: np.r_[m[:3], [[0, 0, 1, 1]]])), "last row"),
    "tj-json-invalid": (lambda tmp: (make_transforms(tmp / "ds"),
                                     (tmp / "ds/transforms.json").write_text('{"frames": ['))[:1],
                        "not valid JSON"),
    "tj-json-deep-nesting": (lambda tmp: (make_transforms(tmp / "ds"),
                                          (tmp / "ds/transforms.json").write_text(
                                              '{"frames": ' + "[" * 100000 + "]" * 100000 + "}"))[:1],
                             "JSON"),
    "tj-json-huge-int": (lambda tmp: (make_transforms(tmp / "ds"),
                                      (tmp / "ds/transforms.json").write_text(
                                          '{"fl_x": ' + "9" * 6000 + ', "frames": []}'))[:1],
                         "JSON"),
    "tj-json-not-utf8": (lambda tmp: (make_transforms(tmp / "ds"),
                                      (tmp / "ds/transforms.json").write_bytes(b"\xff\xfe{"))[:1],
                         "cannot be read"),
    "tj-ply-not-ply": (tj(top(ply_file_path="pts.ply"), setup=replace_file("pts.ply", b"hello")),
                       "not a PLY"),
    "tj-ply-huge-count": (tj(top(ply_file_path="pts.ply"),
                             setup=replace_file("pts.ply", b"ply\nformat binary_little_endian 1.0\n"
                                                b"element vertex 999999999999\nproperty float x\n"
                                                b"property float y\nproperty float z\nend_header\n")),
                          "claims"),
}


def colmap(cams=None, images=None, points=None, setup=None, files: dict | None = None) -> Case:
    """A COLMAP case: replace records, files (name -> bytes or callable) or the folder."""
    def build(tmp: Path):
        sparse = make_colmap(tmp / "ds", cams, images, points)
        for name, data in (files or {}).items():
            (sparse / name).write_bytes(data(sparse) if callable(data) else data)
        if setup:
            setup(tmp)
        return (sparse,)
    return build


def img(k=0, **kw):
    """colmap_parts() images with image k changed (fields: q, t, cam, name, npts)."""
    images = [list(r) for r in colmap_parts()[1]]
    for field, value in kw.items():
        images[k][{"q": 1, "t": 2, "cam": 3, "name": 4, "npts": 5}[field]] = value
    return [tuple(r) for r in images]


def cut(name: str, keep: int | Callable[[int], int]) -> dict:
    def data(sparse: Path) -> bytes:
        raw = (sparse / name).read_bytes()
        return raw[: keep(len(raw)) if callable(keep) else keep]
    return {name: data}


GARBAGE = np.random.default_rng(7).integers(0, 256, 5000, np.uint8).tobytes()

COLMAP_CASES: dict[str, tuple[Case, str]] = {
    "colmap-name-dotdot": (colmap(images=img(name=b"../../outside/secret.png")), "climbs out"),
    "colmap-name-absolute": (colmap(setup=None, images=None,
                                    files={"images.bin": lambda s: images_bin(
                                        img(name=str(s.parents[2] / "outside/secret.png").encode()))}),
                             "absolute"),
    "colmap-name-etc-passwd": (colmap(images=img(name=b"/etc/passwd")), "absolute"),
    "colmap-symlink-image": (colmap(setup=symlink("images/0.png", OUT("secret.png"))), "symlink"),
    "colmap-symlink-images-folder": (colmap(setup=symlink("images", lambda t: t / "outside")),
                                     "symlink"),
    "colmap-zero-byte-image": (colmap(setup=replace_file("images/1.png", b"")), "empty"),
    "colmap-text-image": (colmap(setup=replace_file("images/1.png", b"not an image")), "not an image"),
    "colmap-truncated-image": (colmap(setup=replace_file("images/2.png", truncated_png)),
                               "cannot be decoded"),
    "colmap-cameras-truncated": (colmap(files=cut("cameras.bin", lambda n: n - 5)), "truncated"),
    "colmap-cameras-header-only": (colmap(files=cut("cameras.bin", 8)), "claims 1 cameras"),
    "colmap-cameras-empty": (colmap(files={"cameras.bin": b""}), "number of cameras"),
    "colmap-cameras-huge-count": (colmap(files={"cameras.bin": struct.pack("<Q", 2**62) + b"\0" * 40}),
                                  "claims"),
    "colmap-cameras-unknown-model": (colmap(cams=[(1, 99, 32, 32, [])]), "unknown camera model"),
    "colmap-cameras-width-zero": (colmap(cams=[(1, 1, 0, 32, [30.0, 30.0, 16.0, 16.0])]), "size"),
    "colmap-cameras-nan": (colmap(cams=[(1, 1, 32, 32, [float("nan"), 30.0, 16.0, 16.0])]),
                           "non-finite"),
    "colmap-cameras-focal-zero": (colmap(cams=[(1, 1, 32, 32, [0.0, 30.0, 16.0, 16.0])]),
                                  "invalid intrinsics"),
    "colmap-cameras-fisheye": (colmap(cams=[(1, 5, 32, 32, [30.0, 30, 16, 16, 0, 0, 0, 0])]),
                               "OPENCV_FISHEYE"),
    "colmap-cameras-trailing": (colmap(files={"cameras.bin": cameras_bin(colmap_parts()[0]) + b"x"}),
                                "unexpected data"),
    "colmap-cameras-duplicate": (colmap(cams=colmap_parts()[0] * 2), "twice"),
    "colmap-images-garbage": (colmap(files={"images.bin": GARBAGE}), "claims"),
    "colmap-images-truncated": (colmap(files=cut("images.bin", lambda n: n - 30)), "truncated"),
    "colmap-images-huge-points2d": (colmap(images=img(npts=0), files={"images.bin": lambda s: (
        lambda raw: raw[:-8] + struct.pack("<Q", 2**60))(images_bin(img(k=2, npts=0)))}), "claims"),
    "colmap-images-no-nul": (colmap(files={"images.bin": struct.pack("<Q", 1) +
                                           struct.pack("<I7dI", 1, 1, 0, 0, 0, 0, 0, 0, 1) + b"a" * 80}),
                             "no end"),
    "colmap-images-unknown-camera": (colmap(images=img(cam=7)), "camera 7"),
    "colmap-images-zero-quaternion": (colmap(images=img(q=(0.0, 0.0, 0.0, 0.0))), "unit quaternion"),
    "colmap-images-scaled-quaternion": (colmap(images=img(q=(2.0, 0.0, 0.0, 0.0))), "unit quaternion"),
    "colmap-images-nan-pose": (colmap(images=img(t=(float("nan"), 0.0, 0.0))), "non-finite"),
    "colmap-images-huge-translation": (colmap(images=img(t=(1e300, 0.0, 0.0))), "farther than"),
    "colmap-images-duplicate-name": (colmap(images=img(k=1, name=b"0.png")), "twice"),
    "colmap-images-none": (colmap(images=[]), "no registered images"),
    "colmap-images-bad-utf8": (colmap(images=img(name=b"\xff\xfe.png")), "UTF-8"),
    "colmap-points-garbage-5kb": (colmap(files={"points3D.bin": GARBAGE}), "claims"),
    "colmap-points-huge-track": (colmap(files={"points3D.bin": struct.pack("<Q", 1) +
                                               struct.pack("<Q3d3Bd", 1, 0, 0, 0, 1, 2, 3, 0.1) +
                                               struct.pack("<Q", 2**61)}), "claims"),
    "colmap-points-truncated": (colmap(files=cut("points3D.bin", lambda n: n - 3)), "truncated"),
    "colmap-points-nan": (colmap(points=[(1, (float("nan"), 0, 0), (1, 2, 3), [])]), "not finite"),
    "colmap-points-far": (colmap(points=[(1, (0, 0, 1e300), (1, 2, 3), [])]), "farther than"),
    "colmap-cameras-txt-bad-model": (colmap(setup=lambda t: _txt(t, cameras="1 WARP 32 32 1 2 3\n")),
                                     "unknown camera model"),
    "colmap-cameras-txt-bad-number": (colmap(setup=lambda t: _txt(t, cameras="1 PINHOLE 32 x 1 2 3 4\n")),
                                      "expected numbers"),
    "colmap-cameras-txt-param-count": (colmap(setup=lambda t: _txt(t, cameras="1 PINHOLE 32 32 1 2\n")),
                                       "4 parameters"),
    "colmap-images-txt-short": (colmap(setup=lambda t: _txt(t, images="1 1 0 0 0\n\n")), "IMAGE_ID"),
    "colmap-images-txt-dotdot": (colmap(setup=lambda t: _txt(t, images="1 1 0 0 0 0 0 2 1 "
                                                                       "../../outside/secret.png\n\n"
                                                                       "2 1 0 0 0 0 0 2 1 1.png\n\n")),
                                 "climbs out"),
    "colmap-points-txt-bad-colour": (colmap(setup=lambda t: _txt(t, points="1 0 0 0 300 0 0 0.5\n")),
                                     "0..255"),
}


def _txt(tmp: Path, cameras: str | None = None, images: str | None = None,
         points: str | None = None) -> None:
    """Turn the case's model into a text model, with one file replaced."""
    sparse = tmp / "ds" / "sparse" / "0"
    for f in sparse.iterdir():
        f.unlink()
    (sparse / "cameras.txt").write_text(cameras or "# c\n1 PINHOLE 32 32 30 30 16 16\n")
    default_images = "".join(
        f"{k + 1} {' '.join(map(str, q))} {' '.join(map(str, t))} 1 {k}.png\n\n"
        for k, (_i, q, t, _c, _n, _p) in enumerate(colmap_parts()[1]))
    (sparse / "images.txt").write_text(images or default_images)
    (sparse / "points3D.txt").write_text(points or "1 0 0 0 10 20 30 0.5 1 0 2 0\n")


def llff(arr_fn: Callable[[np.ndarray], np.ndarray] | None = None, setup=None, raw: bytes | None = None) -> Case:
    def build(tmp: Path):
        arr = llff_array()
        path = make_llff(tmp / "ds", arr_fn(arr) if arr_fn else arr)
        if raw is not None:
            path.write_bytes(raw)
        if setup:
            setup(tmp)
        return (path,)
    return build


def _npy_claiming(path: Path, shape: tuple) -> None:
    """A .npy whose header claims `shape` float64 values but holds a few bytes."""
    header = {"descr": "<f8", "fortran_order": False, "shape": shape}
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, header)
        f.write(b"\0" * 64)


def set_(idx, value):
    def fn(arr):
        arr = arr.copy()
        arr[idx] = value
        return arr
    return fn


def rot0(R) -> Callable[[np.ndarray], np.ndarray]:
    def fn(arr):
        arr = arr.copy()
        m = arr[0, :15].reshape(3, 5)
        m[:, :3] = R
        arr[0, :15] = m.ravel()
        return arr
    return fn


LLFF_CASES: dict[str, tuple[Case, str]] = {
    "llff-focal-zero": (llff(set_((0, 14), 0.0)), "focal"),
    "llff-focal-negative": (llff(set_((1, 14), -30.0)), "focal"),
    "llff-height-zero": (llff(set_((0, 4), 0.0)), "height"),
    "llff-rotation-zero": (llff(rot0(np.zeros((3, 3)))), "not orthonormal"),
    "llff-rotation-scaled": (llff(rot0(2 * np.eye(3))), "not orthonormal"),
    "llff-translation-1e300": (llff(set_((0, 3), 1e300)), "farther than"),
    "llff-nan": (llff(set_((0, 0), np.nan)), "finite"),
    "llff-near-negative": (llff(set_((0, 15), -1.0)), "near"),
    "llff-far-before-near": (llff(set_((0, 16), 0.1)), "near"),
    "llff-empty-file": (llff(raw=b""), "cannot be read"),
    "llff-text-file": (llff(raw=b"hello world, not numpy"), "cannot be read"),
    "llff-unicode-array": (llff(lambda a: np.array([["x"] * 17] * N)), "not numbers"),
    "llff-object-array-pickle": (llff(setup=lambda t: np.save(t / "ds/poses_bounds.npy", np.array(
        [{"a": 1}] * N, dtype=object), allow_pickle=True)), "not numbers"),
    "llff-huge-shape-header": (llff(setup=lambda t: _npy_claiming(t / "ds/poses_bounds.npy", (10**9, 17))),
                               "claims shape"),
    "llff-symlink-image": (llff(setup=symlink("images/1.png", OUT("secret.png"))), "symlink"),
    "llff-symlink-images-folder": (llff(setup=lambda t: (symlink("images", lambda t: t / "outside")(t),
                                                          [png(t / "outside" / f"x{k}.png") for k in range(1)])),
                                   "poses but|symlink"),
    "llff-zero-byte-image": (llff(setup=replace_file("images/0.png", b"")), "empty"),
    "llff-text-image": (llff(setup=replace_file("images/2.png", b"text")), "not an image"),
    "llff-mixed-sizes": (llff(setup=replace_file("images/1.png", png_bytes((48, 32)))), "share one size"),
    "llff-tiny-images": (llff(setup=lambda t: [png(t / "ds/images" / f"{k}.png", (4, 4)) for k in range(N)]),
                         "smaller than"),
}

ALL_CASES = {**TRANSFORMS_CASES, **COLMAP_CASES, **LLFF_CASES}


@pytest.mark.parametrize("name", sorted(ALL_CASES))
def test_bad_dataset_is_refused_and_leaves_nothing(env: Path, name: str) -> None:
    build, match = ALL_CASES[name]
    args = build(env)
    err = assert_refused(env, *args, match=match)
    assert str(env / "ds") in err.what, "the message names the dataset file"


def test_corpus_size() -> None:
    assert len(ALL_CASES) >= 120


def test_valid_datasets_import(env: Path) -> None:
    """The builders make valid datasets: each format imports (the corpus breaks one thing)."""
    for k, make in enumerate([make_transforms, make_colmap, make_llff]):
        src = make(env / f"valid{k}")
        out = import_dataset(src, env / "work" / f"p{k}")
        assert len(list((out / "frames").iterdir())) == N
        assert Project.open(out).doc["stages"]["import"]["ok"]


def test_transforms_wh_of_a_resized_copy_rescale_the_intrinsics(tmp_path: Path) -> None:
    # the file describes 64x64 images (f 60, centre 32); the images on disk are 32x32: half
    doc = transforms_doc()
    doc.update(w=64, h=64, fl_x=60.0, fl_y=60.0, cx=32.0, cy=32.0, k1=0.1)
    intr = load_any(make_transforms(tmp_path / "half", doc)).intrinsics[0]
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy, intr.k1) == \
        (32, 32, 30.0, 30.0, 16.0, 16.0, 0.1)
    # 95x63 halved with each side rounded is 48x32: W/w = 0.5053, H/h = 0.5079, within a pixel
    doc = transforms_doc()
    doc.update(w=95, h=63, fl_x=90.0, fl_y=90.0, cx=47.5, cy=31.5)
    root = tmp_path / "rounded"
    make_transforms(root, doc)
    for k in range(N):
        png(root / "images" / f"{k}.png", size=(48, 32))
    intr = load_any(root / "transforms.json").intrinsics[0]
    assert (intr.width, intr.height) == (48, 32)
    assert intr.fx == pytest.approx(90 * 48 / 95) and intr.cx == pytest.approx(47.5 * 48 / 95)
    assert intr.fy == pytest.approx(90 * 32 / 63) and intr.cy == pytest.approx(31.5 * 32 / 63)


def test_colmap_text_model_and_pycolmap_agree(env: Path) -> None:
    """The test model is a real COLMAP model: pycolmap reads the same poses as our reader."""
    import pycolmap

    sparse = make_colmap(env / "ds")
    scene = D.load_colmap_model(sparse, env / "ds" / "images")
    rec = pycolmap.Reconstruction(str(sparse))
    by_name = {im.name: im for im in rec.images.values()}
    for k, name in enumerate(scene.metadata["image_names"]):
        np.testing.assert_allclose(scene.centres[k], by_name[name].projection_center(), atol=1e-9)
    assert len(scene.points) == rec.num_points3D()
    _txt(env)
    text = D.load_colmap_model(sparse, env / "ds" / "images")
    np.testing.assert_allclose(text.c2w, scene.c2w, atol=1e-9)


def test_garbage_points3d_fails_fast_without_memory(env: Path) -> None:
    sparse = make_colmap(env / "ds")
    (sparse / "points3D.bin").write_bytes(GARBAGE)
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(InputError, match="claims"):
            load_any(sparse)
    finally:
        _cur, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 2.0
    assert peak < 20 * 1024 * 1024


def test_images_flag_is_an_allowed_root_for_transforms(env: Path) -> None:
    """Images outside the dataset folder load when the user names their folder with --images."""
    doc = transforms_doc(names=["../outside/a.png", "../outside/b.png", "../outside/c.png"])
    for n in "abc":
        png(env / "outside" / f"{n}.png")
    path = env / "ds" / "transforms.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(InputError, match="climbs out"):
        load_any(path)
    scene = load_any(path, images=env / "outside")
    assert [p.name for p in scene.image_paths] == ["a.png", "b.png", "c.png"]


def test_symlinks_inside_the_dataset_are_fine(env: Path) -> None:
    path = make_transforms(env / "ds")
    (env / "ds" / "images" / "0.png").unlink()
    (env / "ds" / "images" / "0.png").symlink_to(env / "ds" / "images" / "1.png")
    scene = load_any(path)
    assert scene.image_paths[0] == (env / "ds" / "images" / "1.png").resolve()


# ---------------------------------------------------------------------------- overwrite
def _project(path: Path) -> Path:
    Project.create(path).close_log()
    return path


def _with_file(folder: Path, name: str, data: bytes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(data)
    return folder


def _file(path: Path) -> Path:
    path.write_bytes(SECRET)
    return path


def _link(link: Path, target: Path) -> Path:
    link.symlink_to(target)
    return link


OVERWRITE_CASES = {
    # name: (make out from (tmp, dataset folder) -> out, expected message)
    "out-is-user-folder": (lambda t, ds: _with_file(t / "victim", "notes.txt", SECRET),
                           "not a cloudstudio project"),
    "out-is-dataset": (lambda t, ds: ds, "is the input"),
    "out-contains-dataset": (lambda t, ds: t, "contains the input"),
    "out-project-contains-dataset": (lambda t, ds: _project_with(t / "p", ds), "contains the input"),
    "out-project-inside-dataset": (lambda t, ds: _project(ds / "proj"), "inside the input"),
    "out-is-file": (lambda t, ds: _file(t / "f.txt"), "not a folder"),
    "out-damaged-project-json": (lambda t, ds: _with_file(t / "dp", "project.json", b"{"),
                                 "not a cloudstudio project"),
    "out-symlink-to-dataset": (lambda t, ds: _link(t / "link", ds), "is the input"),
}


def _project_with(out: Path, ds: Path) -> Path:
    """A project that also holds the dataset (moved into it), which --overwrite must not delete."""
    _project(out)
    target = out / "exports" / "ds"
    ds.rename(target)
    ds.symlink_to(target)  # the dataset keeps its old path for the case builder
    return out


def _snapshot(path: Path) -> dict[str, bytes]:
    if path.is_file():
        return {"": path.read_bytes()}
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()
            and not p.is_symlink()}


@pytest.mark.parametrize("name", sorted(OVERWRITE_CASES))
def test_import_overwrite_refused(tmp_path: Path, name: str) -> None:
    make, match = OVERWRITE_CASES[name]
    src = make_transforms(tmp_path / "ds")
    out = make(tmp_path, tmp_path / "ds")
    before = _snapshot(out)
    ds_before = _snapshot(tmp_path / "ds")
    with pytest.raises(InputError, match=match) as info:
        import_dataset(src, out, overwrite=True)
    assert isinstance(info.value, ProjectError) and info.value.fix
    assert _snapshot(out) == before
    assert _snapshot(tmp_path / "ds") == ds_before
    assert not [p for p in os.listdir(Path(os.path.abspath(out)).parent) if ".partial-" in p]


@pytest.mark.parametrize("name", sorted(OVERWRITE_CASES))
def test_ingest_overwrite_refused(tmp_path: Path, name: str) -> None:
    from cloudstudio.io.ingest import ingest
    make, match = OVERWRITE_CASES[name]
    ds = tmp_path / "ds"
    for k in range(4):
        png(ds / f"{k}.png", (64, 48), (k * 40, 90, 200))
    out = make(tmp_path, ds)
    before, ds_before = _snapshot(out), _snapshot(ds)
    with pytest.raises(InputError, match=match):
        ingest(ds, out, overwrite=True)
    assert _snapshot(out) == before and _snapshot(ds) == ds_before


def test_overwrite_without_flag_and_allowed_replacements(tmp_path: Path) -> None:
    src = make_transforms(tmp_path / "ds")
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "a.txt").write_text("mine")
    with pytest.raises(InputError, match="pass --overwrite"):
        import_dataset(src, victim)
    assert (victim / "a.txt").read_text() == "mine"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert import_dataset(src, empty) == empty and (empty / "project.json").is_file()
    old = _project(tmp_path / "old")
    (old / "exports" / "x.ply").write_text("old export")
    import_dataset(src, old, overwrite=True)
    assert not (old / "exports" / "x.ply").exists() and Project.open(old).doc["source"]["kind"] == "import"
    with pytest.raises(OverwriteRefused):
        check_output_folder(victim, [src], overwrite=True)
    assert check_output_folder(tmp_path / "new", [src], overwrite=True) is False


# ---------------------------------------------------------------------------- properties
JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
    | st.text(max_size=12),
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=4),
    max_leaves=12)
KEYS = ["fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2", "camera_angle_x",
        "camera_model", "is_fisheye", "up", "frames", "ply_file_path", "train_filenames",
        "test_filenames", "file_path", "transform_matrix"]
SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _copy_images(src: Path, dest: Path) -> None:
    dest.mkdir(parents=True)
    for p in src.iterdir():
        (dest / p.name).write_bytes(p.read_bytes())


def _loads_or_input_error(load: Callable[[], D.SceneData], root: Path) -> None:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", D.MissingImageWarning)  # a mangled name: skipped
            scene = load()
    except InputError:
        return
    real = Path(os.path.realpath(root))
    assert all(real in Path(os.path.realpath(p)).parents for p in scene.image_paths)


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("valid")
    make_transforms(root / "tj")
    make_colmap(root / "colmap")
    make_llff(root / "llff")
    return root


@SETTINGS
@given(where=st.sampled_from(["top", "frame", "matrix"]), key=st.sampled_from(KEYS),
       value=JSON_VALUES, index=st.integers(0, N - 1), row=st.integers(0, 3), col=st.integers(0, 3))
def test_property_mutated_transforms_json(valid, tmp_path_factory, where, key, value, index, row, col):
    doc = transforms_doc()
    if where == "top":
        doc[key] = value
    elif where == "frame":
        doc["frames"][index][key] = value
    else:
        doc["frames"][index]["transform_matrix"][row][col] = value
    folder = tmp_path_factory.mktemp("tjm")
    _copy_images(valid / "tj" / "images", folder / "images")
    text = json.dumps(doc, allow_nan=True)
    (folder / "transforms.json").write_text(text)
    _loads_or_input_error(lambda: load_any(folder / "transforms.json"), folder)


@SETTINGS
@given(data=st.data())
def test_property_mutated_transforms_json_bytes(valid, tmp_path_factory, data):
    raw = bytearray(json.dumps(transforms_doc()).encode())
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(raw) - 1))
        raw[pos] = data.draw(st.integers(0, 255))
    folder = tmp_path_factory.mktemp("tjb")
    _copy_images(valid / "tj" / "images", folder / "images")
    (folder / "transforms.json").write_bytes(bytes(raw))
    _loads_or_input_error(lambda: load_any(folder / "transforms.json"), folder)


def _mutate(raw: bytes, data) -> bytes:
    raw = bytearray(raw)
    kind = data.draw(st.sampled_from(["flip", "truncate", "insert", "u64"]))
    if kind == "truncate":
        return bytes(raw[: data.draw(st.integers(0, len(raw)))])
    pos = data.draw(st.integers(0, max(0, len(raw) - 1)))
    if kind == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            p = data.draw(st.integers(0, len(raw) - 1))
            raw[p] = data.draw(st.integers(0, 255))
    elif kind == "insert":
        raw[pos:pos] = data.draw(st.binary(min_size=1, max_size=16))
    else:  # a huge or odd count written anywhere
        value = data.draw(st.sampled_from([0, 1, 2**31, 2**32 - 1, 2**63, 2**64 - 1]))
        raw[pos:pos + 8] = struct.pack("<Q", value)
    return bytes(raw)


@SETTINGS
@given(data=st.data(), name=st.sampled_from(["cameras.bin", "images.bin", "points3D.bin"]))
def test_property_mutated_colmap_model(valid, tmp_path_factory, data, name):
    src = valid / "colmap" / "sparse" / "0"
    folder = tmp_path_factory.mktemp("cm")
    sparse = folder / "sparse" / "0"
    sparse.mkdir(parents=True)
    _copy_images(valid / "colmap" / "images", folder / "images")
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        raw = (src / f).read_bytes()
        (sparse / f).write_bytes(_mutate(raw, data) if f == name else raw)
    _loads_or_input_error(lambda: load_any(sparse), folder)


@SETTINGS
@given(data=st.data())
def test_property_mutated_llff(valid, tmp_path_factory, data):
    folder = tmp_path_factory.mktemp("ll")
    _copy_images(valid / "llff" / "images", folder / "images")
    raw = (valid / "llff" / "poses_bounds.npy").read_bytes()
    if data.draw(st.booleans()):
        raw = _mutate(raw, data)
        (folder / "poses_bounds.npy").write_bytes(raw)
    else:
        arr = llff_array()
        arr[data.draw(st.integers(0, N - 1)), data.draw(st.integers(0, 16))] = data.draw(
            st.floats(allow_nan=True, allow_infinity=True))
        np.save(folder / "poses_bounds.npy", arr)
    _loads_or_input_error(lambda: load_any(folder / "poses_bounds.npy"), folder)
