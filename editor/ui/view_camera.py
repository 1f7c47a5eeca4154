"""Viewport camera <-> capture camera: Open3D's matrices in, the project's convention out.

Open3D's ``Camera.get_view_matrix()`` is world-to-camera with OpenGL camera axes (+x right, +y up,
looking down -z); ``get_projection_matrix()`` is an OpenGL perspective matrix whose [0,0] and
[1,1] entries are 2 fx / W and 2 fy / H. The project convention (io.cameras) is camera-to-world
with OpenCV axes (+x right, +y down, +z forward), pixel (0, 0) at the top-left corner. So:

    c2w_capture = opengl_to_opencv(inv(view))            (camera y and z flipped)
    fx = P[0,0] * W / 2,  fy = P[1,1] * H / 2,  cx = W / 2,  cy = H / 2

(Open3D's projection is symmetric, so the principal point is the viewport centre in the
pixel-corner convention.) The editor's world IS the capture frame: the proxy, the capture
cameras and the field all live in capture coordinates, so no other transform is involved.

Pure numpy, no GUI import: tested without a display. Thread affinity: pure functions.
"""

from __future__ import annotations

import numpy as np
from cloudstudio.io.cameras import Intrinsics, opencv_to_opengl, opengl_to_opencv


def c2w_from_view_matrix(view: np.ndarray) -> np.ndarray:
    """Open3D view matrix (4,4) world->camera, OpenGL axes -> c2w (4,4) float64, OpenCV axes.

    Inverted as the rigid transform it is (R^T, -R^T t) with an exact last row 0 0 0 1: a general
    inverse of Open3D's float32 matrix left ~3e-8 in that row, which pose checks reject."""
    view = np.asarray(view, np.float64).reshape(4, 4)
    inv = np.eye(4)
    inv[:3, :3] = view[:3, :3].T
    inv[:3, 3] = -view[:3, :3].T @ view[:3, 3]
    return opengl_to_opencv(inv)


def view_matrix_from_c2w(c2w: np.ndarray) -> np.ndarray:
    """Inverse of :func:`c2w_from_view_matrix` (what Open3D would report for that camera)."""
    return np.linalg.inv(opencv_to_opengl(np.asarray(c2w, np.float64)))


def look_at_from_c2w(c2w: np.ndarray, distance: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(center, eye, up) for ``SceneWidget.look_at`` / ``Camera.look_at`` that reproduce c2w.

    eye is the camera centre, center lies `distance` ahead on the optical axis (+z), and up is
    the camera's -y axis (OpenCV y points down)."""
    c2w = np.asarray(c2w, np.float64)
    eye = c2w[:3, 3]
    return eye + distance * c2w[:3, 2], eye.copy(), -c2w[:3, 1]


def intrinsics_from_projection(projection: np.ndarray, width: int, height: int) -> Intrinsics:
    """Pinhole intrinsics of a (width x height) viewport drawn with an OpenGL projection matrix."""
    P = np.asarray(projection, np.float64).reshape(4, 4)
    return Intrinsics(int(width), int(height), P[0, 0] * width / 2.0, P[1, 1] * height / 2.0,
                      width / 2.0, height / 2.0)


def intrinsics_from_fov(width: int, height: int, fov_y_deg: float) -> Intrinsics:
    """Square-pixel intrinsics with vertical field of view fov_y_deg (the EditorState camera)."""
    f = height / 2.0 / np.tan(np.radians(fov_y_deg) / 2.0)
    return Intrinsics(int(width), int(height), f, f, width / 2.0, height / 2.0)


def fov_y_deg(intr: Intrinsics) -> float:
    return float(np.degrees(2.0 * np.arctan(intr.height / 2.0 / intr.fy)))


def scaled_for_divisor(intr: Intrinsics, divisor: int, max_side: int | None = None) -> Intrinsics:
    """The render camera of one progressive rung: (viewport capped at max_side pixels on its
    longest side) / divisor. The cap exists because a CPU renders nerfacto at a few thousand rays
    per second (bench/editor.py): a 1280-px "full" rung would take minutes."""
    w, h = intr.width, intr.height
    cap = 1.0 if not max_side else min(1.0, max_side / max(w, h))
    s = cap / divisor
    tw, th = max(1, round(w * s)), max(1, round(h * s))
    return intr.scaled(tw / w, th / h)


def orbit(c2w: np.ndarray, center: np.ndarray, angle_rad: float, up: np.ndarray) -> np.ndarray:
    """c2w rotated by angle_rad about the axis `up` through `center` (the scripted orbit)."""
    from scipy.spatial.transform import Rotation
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    R = Rotation.from_rotvec(up * angle_rad).as_matrix()
    out = np.eye(4)
    out[:3, :3] = R @ np.asarray(c2w)[:3, :3]
    out[:3, 3] = R @ (np.asarray(c2w)[:3, 3] - center) + center
    return out
