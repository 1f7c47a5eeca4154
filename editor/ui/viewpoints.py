"""Saved viewpoints of a project and the camera path of a fly-through through them.

File: ``PROJECT/viewpoints.json`` = ``{"format": "cloudstudio-viewpoints", "version": 1,
"viewpoints": [{"name": str, "c2w": 4x4 nested list, "fov_y_deg": float}, ...]}`` in the order
the user saved them (the fly-through order), written atomically (io.atomic). A file of its own
rather than a section of project.json: the editor writes it from the main thread while other
writers (training, labels) update project.json, and a separate file needs no merge. A missing
file means "no saved views"; a damaged one is an InputError naming the file and the fix.

Poses: c2w (4,4) float64, io.cameras convention (OpenCV axes, capture units).

Interpolation (``interpolate_poses``, computed by io.geometry): K key poses ->
(K-1) * frames_per_segment + 1 poses that pass exactly through every key. Rotations: slerp
between consecutive keys (scipy's Slerp over the key times, so each segment is the shortest
great-circle arc and every output rotation is orthonormal). Centres: uniform Catmull-Rom
(C1-smooth through the keys; phantom end keys extrapolated linearly) or linear. Evenly spaced
collinear keys (two keys in particular) give the straight line at constant speed either way, so
the midpoint of two poses is their mean centre with the half-angle rotation.

GUI-free: pure numpy/scipy and file I/O. Thread affinity: any thread (no shared state).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from cloudstudio.io.atomic import atomic_write_json
from cloudstudio.io.errors import InputError
from cloudstudio.io.geometry import CENTRE_MODES  # noqa: F401 (the centre modes of interpolate_poses)

FILE_NAME = "viewpoints.json"
FORMAT, VERSION = "cloudstudio-viewpoints", 1
ORTHO_TOL = 1e-4  # |R^T R - I| above this: not a rotation (float32 round trips stay far below)


@dataclass(frozen=True)
class Viewpoint:
    name: str
    c2w: tuple[float, ...]  # 16 floats, row-major
    fov_y_deg: float = 60.0

    def matrix(self) -> np.ndarray:
        return np.asarray(self.c2w, np.float64).reshape(4, 4)


def viewpoints_path(project: Path | str) -> Path:
    return Path(project) / FILE_NAME


def check_pose(c2w: np.ndarray, what: str = "pose") -> np.ndarray:
    """c2w as (4,4) float64; ValueError unless finite, last row 0 0 0 1, rotation orthonormal."""
    m = np.asarray(c2w, np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise ValueError(f"{what} must be a finite 4x4 matrix")
    if not np.allclose(m[3], (0, 0, 0, 1), atol=1e-9):
        raise ValueError(f"{what}: the last row must be 0 0 0 1")
    r = m[:3, :3]
    if np.abs(r.T @ r - np.eye(3)).max() > ORTHO_TOL or np.linalg.det(r) < 0:
        raise ValueError(f"{what}: the rotation is not orthonormal")
    return m


def _bad_file(path: Path, why: str) -> InputError:
    return InputError(f"The saved views file '{path}' is damaged ({why}).",
                      f"Delete or repair '{path.name}' in the project folder, then save the views "
                      "again with \"Save this view\".")


def load_viewpoints(project: Path | str) -> list[Viewpoint]:
    """The project's saved viewpoints ([] when there is no file); InputError for a bad file."""
    path = viewpoints_path(project)
    if not path.is_file():
        return []
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise _bad_file(path, f"not readable JSON: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise _bad_file(path, f"not a {FORMAT} file")
    if doc.get("version") != VERSION:
        raise InputError(f"The saved views file '{path}' has version {doc.get('version')!r}; "
                         f"this cloudstudio reads version {VERSION}.",
                         "Update cloudstudio, or delete the file and save the views again.")
    items = doc.get("viewpoints")
    if not isinstance(items, list):
        raise _bad_file(path, "no list of viewpoints")
    out = []
    for i, item in enumerate(items):
        try:
            name = str(item["name"])
            m = check_pose(np.array(item["c2w"], dtype=np.float64), f"viewpoint {i + 1}")
            fov = float(item.get("fov_y_deg", 60.0))
            if not (math.isfinite(fov) and 0.0 < fov < 180.0):
                raise ValueError(f"viewpoint {i + 1}: field of view {fov} is not in (0, 180)")
        except (KeyError, TypeError, ValueError) as exc:
            raise _bad_file(path, str(exc)) from exc
        out.append(Viewpoint(name, tuple(float(v) for v in m.ravel()), fov))
    return out


def save_viewpoints(project: Path | str, viewpoints: list[Viewpoint]) -> Path:
    """Write all viewpoints (atomic replace); returns the file's path."""
    path = viewpoints_path(project)
    atomic_write_json(path, {"format": FORMAT, "version": VERSION, "viewpoints": [
        {"name": v.name, "c2w": v.matrix().tolist(), "fov_y_deg": float(v.fov_y_deg)}
        for v in viewpoints]})
    return path


def add_viewpoint(project: Path | str, c2w: np.ndarray, fov_y_deg: float = 60.0,
                  name: str | None = None) -> list[Viewpoint]:
    """Append the pose as the next saved view ("View N" by default); returns the new list."""
    m = check_pose(c2w, "the current view")
    views = load_viewpoints(project)
    views.append(Viewpoint(name or f"View {len(views) + 1}", tuple(float(v) for v in m.ravel()),
                           float(fov_y_deg)))
    save_viewpoints(project, views)
    return views


def interpolate_poses(c2ws: np.ndarray, frames_per_segment: int,
                      centres: str = "catmull-rom") -> np.ndarray:
    """(K,4,4) key poses -> ((K-1)*frames_per_segment + 1, 4, 4); see the module docstring and
    io.geometry.interpolate_poses (which this checks the keys for, then calls)."""
    from cloudstudio.io.geometry import interpolate_poses as interpolate

    keys = np.stack([check_pose(c, f"key pose {i + 1}") for i, c in enumerate(c2ws)]) \
        if len(c2ws) else np.zeros((0, 4, 4))
    return interpolate(keys, frames_per_segment, centres)
