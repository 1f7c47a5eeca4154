"""Export writers: point clouds (PLY) and triangle meshes (OBJ, PLY, GLB), with no torch.

Coordinates are written as given (the callers pass CAPTURE coordinates, so an export lines up
with the project's cameras; for the synthetic rooms that is metres with +z up, which glTF viewers,
being +y up, show lying on its side). Colours: point colours (N, 3) uint8; mesh vertex colours
(V, 3) float in [0, 1] (stored as 8-bit RGBA by every format).

Point-cloud PLY is written by hand (binary little-endian: float32 x y z [nx ny nz] + uint8 red
green blue): one header and one numpy record array, and normals survive, which trimesh's
point-cloud export drops. Meshes go through trimesh (OBJ with per-vertex colours "v x y z r g b",
binary PLY, GLB with a COLOR_0 attribute).

Every file is checked before it is kept: the bytes are parsed back (with the reader a user's tool
would use: our PLY parser / trimesh) and must hold the same number of points / vertices and faces,
then written atomically (cloudstudio.io.atomic), so a crash never leaves a half-written export.
Thread affinity: any thread.
"""

from __future__ import annotations

import io as _io
from pathlib import Path

import numpy as np
from cloudstudio.io.atomic import atomic_write_bytes
from cloudstudio.io.errors import InputError

FORMATS = {"pointcloud": ("ply",), "mesh": ("ply", "obj", "glb")}
_PLY_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1",
              "uint8": "u1", "char": "i1", "int8": "i1", "ushort": "<u2", "uint16": "<u2", "short": "<i2",
              "int16": "<i2", "uint": "<u4", "uint32": "<u4", "int": "<i4", "int32": "<i4"}


def check_export(what: str, fmt: str) -> None:
    """Raise InputError unless ``what`` ("pointcloud" | "mesh") can be written as ``fmt``."""
    if what not in FORMATS:
        raise InputError(f"Unknown export '{what}'.", "Use --what pointcloud or --what mesh.")
    if fmt not in FORMATS[what]:
        if what == "pointcloud" and fmt in FORMATS["mesh"]:
            raise InputError(f"A point cloud cannot be written as {fmt.upper()}: it has no faces.",
                             "Use --format ply for a point cloud, or --what mesh for OBJ/GLB.")
        raise InputError(f"Unknown export format '{fmt}' for a {what}.",
                         f"Use --format {' or '.join(FORMATS[what])}.")


def format_of(path: Path | str, default: str | None = None) -> str:
    """The format named by a file's suffix (".glb" -> "glb"), else ``default``."""
    suffix = Path(path).suffix.lower().lstrip(".")
    return suffix or (default or "")


# ------------------------------------------------------------------------------ point clouds
def point_cloud_ply_bytes(points: np.ndarray, colors: np.ndarray | None = None,
                          normals: np.ndarray | None = None) -> bytes:
    """Binary little-endian PLY of points (N, 3) [+ normals (N, 3)] [+ colours (N, 3) uint8]."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if normals is not None:
        normals = np.asarray(normals, np.float32).reshape(-1, 3)
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if colors is not None:
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    for name, arr in (("colors", colors), ("normals", normals)):
        if arr is not None and len(arr) != len(points):
            raise ValueError(f"{name} has {len(arr)} rows for {len(points)} points")
    rec = np.empty(len(points), dtype=fields)
    rec["x"], rec["y"], rec["z"] = points.T
    if normals is not None:
        rec["nx"], rec["ny"], rec["nz"] = normals.T
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = colors.T
    kinds = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment cloudstudio export",
              f"element vertex {len(rec)}"] + [f"property {kinds[t]} {n}" for n, t in fields] + ["end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + rec.tobytes()


def parse_point_cloud_ply(data: bytes) -> dict[str, np.ndarray]:
    """The vertex element of a binary little-endian PLY: {"points" (N, 3) float32, and when
    present "normals" (N, 3) float32, "colors" (N, 3) uint8}. ValueError on anything else."""
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError("not a PLY file")
    lines = data[:end].decode("ascii", "replace").splitlines()
    if "format binary_little_endian 1.0" not in lines:
        raise ValueError("only binary little-endian PLY is parsed here")
    count, fields, in_vertex = 0, [], False
    for line in lines:
        parts = line.split()
        if parts[:1] == ["element"]:
            in_vertex = parts[1] == "vertex"
            count = int(parts[2]) if in_vertex else count
        elif parts[:1] == ["property"] and in_vertex:
            if parts[1] == "list" or parts[1] not in _PLY_TYPES:
                raise ValueError(f"unsupported vertex property {line!r}")
            fields.append((parts[2], _PLY_TYPES[parts[1]]))
    rec = np.frombuffer(data, dtype=fields, count=count, offset=end + len(b"end_header\n"))
    names = rec.dtype.names
    out = {"points": np.stack([rec["x"], rec["y"], rec["z"]], 1).astype(np.float32)}
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([rec["nx"], rec["ny"], rec["nz"]], 1).astype(np.float32)
    if {"red", "green", "blue"} <= set(names):
        out["colors"] = np.stack([rec["red"], rec["green"], rec["blue"]], 1).astype(np.uint8)
    return out


def write_point_cloud(path: Path | str, points: np.ndarray, colors: np.ndarray | None = None,
                      normals: np.ndarray | None = None) -> Path:
    """Write a point cloud as binary PLY (checked, atomic); -> path."""
    path = Path(path)
    check_export("pointcloud", format_of(path, "ply"))
    data = point_cloud_ply_bytes(points, colors, normals)
    back = parse_point_cloud_ply(data)
    if not np.array_equal(back["points"], np.asarray(points, np.float32).reshape(-1, 3)):
        raise RuntimeError(f"the PLY written for {path} does not read back the same points")
    _write_checked(path, data)
    return path


def read_point_cloud(path: Path | str) -> dict[str, np.ndarray]:
    """{"points", ["normals"], ["colors"]} of a PLY point cloud (ours, or any trimesh reads)."""
    data = Path(path).read_bytes()
    try:
        return parse_point_cloud_ply(data)
    except ValueError:
        import trimesh

        cloud = trimesh.load(_io.BytesIO(data), file_type="ply", process=False)
        if not hasattr(cloud, "vertices"):  # trimesh gives an empty Scene for a 0-vertex file
            return {"points": np.zeros((0, 3), np.float32)}
        out = {"points": np.asarray(cloud.vertices, np.float32)}
        cols = getattr(getattr(cloud, "visual", None), "vertex_colors", None)
        if cols is not None and len(cols) == len(out["points"]):
            out["colors"] = np.asarray(cols, np.uint8)[:, :3]
        return out


# ------------------------------------------------------------------------------ meshes
def up_to_y(up: np.ndarray) -> np.ndarray:
    """(4, 4) rotation taking the scene's ``up`` (3,) to +Y, glTF's up axis (a rotation about the
    axis up x Y; the identity when up is already +Y, a half turn about X when it is -Y)."""
    u = np.asarray(up, np.float64)
    u = u / np.linalg.norm(u)
    y = np.array([0.0, 1.0, 0.0])
    axis, c = np.cross(u, y), float(u @ y)
    T = np.eye(4)
    if np.linalg.norm(axis) < 1e-12:
        T[:3, :3] = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        return T
    k = axis / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    s = np.linalg.norm(axis)
    T[:3, :3] = np.eye(3) + s * K + (1 - c) * K @ K  # Rodrigues
    return T


def mesh_bytes(vertices: np.ndarray, faces: np.ndarray, vertex_colors: np.ndarray | None, fmt: str,
               up: np.ndarray | None = None) -> bytes:
    """The file contents of a mesh in ``fmt`` ("obj" | "ply" | "glb").

    Vertices are always written in capture coordinates. glTF viewers take +Y as up, so a GLB with
    ``up`` given carries the rotation ``up_to_y(up)`` as its node transform: Blender and the like
    show the room upright while the vertex data stay in capture coordinates."""
    import trimesh

    check_export("mesh", fmt)
    cols = None
    if vertex_colors is not None:
        cols = np.clip(np.asarray(vertex_colors, np.float64) * 255 + 0.5, 0, 255).astype(np.uint8)
    mesh = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64),
                           vertex_colors=cols, process=False)
    extra = {"include_color": cols is not None, "include_normals": False} if fmt == "obj" else {}
    if fmt == "glb" and up is not None:
        scene = trimesh.Scene()
        scene.add_geometry(mesh, node_name="scene", transform=up_to_y(up))
        data = scene.export(file_type="glb")
    else:
        data = mesh.export(file_type=fmt, **extra)
    return data.encode("utf-8") if isinstance(data, str) else bytes(data)


def load_mesh_bytes(data: bytes, fmt: str):
    """A trimesh.Trimesh from file contents (GLB scenes are concatenated), vertices unmerged."""
    import trimesh

    return trimesh.load(_io.BytesIO(data), file_type=fmt, process=False, force="mesh")


def write_mesh(path: Path | str, vertices: np.ndarray, faces: np.ndarray,
               vertex_colors: np.ndarray | None = None, fmt: str | None = None,
               up: np.ndarray | None = None) -> Path:
    """Write a triangle mesh as OBJ / PLY / GLB (from ``fmt`` or the suffix; checked, atomic);
    ``up``: see mesh_bytes (GLB only)."""
    path = Path(path)
    fmt = fmt or format_of(path)
    data = mesh_bytes(vertices, faces, vertex_colors, fmt, up)
    back = load_mesh_bytes(data, fmt)
    if len(back.vertices) != len(vertices) or len(back.faces) != len(faces):
        raise RuntimeError(f"the {fmt.upper()} written for {path} reads back {len(back.vertices)} vertices and "
                           f"{len(back.faces)} faces, not {len(vertices)} and {len(faces)}")
    _write_checked(path, data)
    return path


def read_mesh(path: Path | str):
    """trimesh.Trimesh of an exported mesh file (format from the suffix)."""
    path = Path(path)
    return load_mesh_bytes(path.read_bytes(), format_of(path))


def _write_checked(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, data)
    if path.stat().st_size != len(data):
        raise OSError(f"{path} holds {path.stat().st_size} bytes after writing {len(data)}")
