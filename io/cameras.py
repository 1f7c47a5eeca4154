"""Cameras: the one convention used inside cloudstudio, and conversions to every outside one.

Internal convention (everything in the code base speaks only this):

- extrinsics are camera-to-world ``c2w``: float64 numpy ``(4, 4)`` or batched ``(N, 4, 4)``;
  column 3 of ``c2w`` is the camera centre in world coordinates;
- camera axes are OpenCV's: +x right, +y down, +z forward (the looking direction);
- pixel coordinates put (0, 0) at the top-left CORNER of the top-left pixel, so the centre of
  pixel (column i, row j) is (i + 0.5, j + 0.5) -- the COLMAP / nerfstudio / OpenGL-window
  convention; ``cx, cy`` are given in it (an exactly centred principal point is (W/2, H/2));
- distortion is OpenCV's (k1, k2, p1, p2, k3), applied to normalised coordinates x = X/Z, y = Y/Z,
  so it does not depend on the pixel origin;
- world units are those of the capture (metres for synthetic scenes).

Outside conventions and how they relate:

- COLMAP: ``qvec`` (w, x, y, z) and ``tvec`` of world-to-camera, OpenCV axes, pixel corners.
- nerfstudio / instant-ngp ``transforms.json`` and pyrender: c2w with OpenGL camera axes
  (+x right, +y up, +z backwards): the camera's y and z columns are negated.
- Open3D: ``extrinsic`` is world-to-camera with OpenCV axes; ``PinholeCameraIntrinsic`` puts
  pixel CENTRES on integers (u = fx X/Z + cx samples pixel u), so its cx, cy are ours minus 0.5.
  OpenCV's image functions (remap, initUndistortRectifyMap) use the same integer-centre origin.
- pyrender's ``IntrinsicsCamera`` builds its projection so that the window coordinate (origin at
  a pixel corner, as in OpenGL) is fx x + cx: ours, with no offset (checked by rendering in tests).

Umeyama alignment and the rotation angle are written here because they are a few lines of
linear algebra; quaternions go through scipy, undistortion through OpenCV.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

_CV_TO_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z; its own inverse


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (corner origin) with OpenCV distortion (k1, k2, p1, p2, k3)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    def __post_init__(self) -> None:
        # Normalise types once so JSON floats like "w": 800.0 cannot leak through as floats.
        for name in ("width", "height"):
            object.__setattr__(self, name, int(round(float(getattr(self, name)))))
        for name in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3"):
            object.__setattr__(self, name, float(getattr(self, name)))
        if self.width <= 0 or self.height <= 0 or not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"invalid intrinsics {self}: sizes and focal lengths must be > 0")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 calibration matrix in the corner-origin convention."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """(5,) float64 distortion in OpenCV's order (k1, k2, p1, p2, k3)."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def scaled(self, sx: float, sy: float | None = None) -> "Intrinsics":
        """Intrinsics of the image resized by (sx, sy); exact because the origin is a corner."""
        sy = sx if sy is None else sy
        return replace(self, width=round(self.width * sx), height=round(self.height * sy),
                       fx=self.fx * sx, fy=self.fy * sy, cx=self.cx * sx, cy=self.cy * sy)

    def without_distortion(self) -> "Intrinsics":
        return replace(self, k1=0.0, k2=0.0, p1=0.0, p2=0.0, k3=0.0)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Intrinsics":
        missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy") if k not in d]
        if missing:
            raise ValueError(f"intrinsics dict lacks {missing}")
        names = cls.__dataclass_fields__.keys()
        return cls(**{k: v for k, v in d.items() if k in names})


def _check_pose(c2w: np.ndarray) -> np.ndarray:
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape[-2:] != (4, 4):
        raise ValueError(f"expected a (4,4) or (N,4,4) pose, got shape {c2w.shape}")
    return c2w


def _rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid (..., 4, 4) transforms, exact to rounding (no general matrix inverse)."""
    R, t = T[..., :3, :3], T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """c2w with OpenCV camera axes -> OpenGL camera axes (negate camera y and z); batched ok."""
    return _check_pose(c2w) @ _CV_TO_GL


def opengl_to_opencv(c2w: np.ndarray) -> np.ndarray:
    """c2w with OpenGL camera axes -> OpenCV camera axes; batched ok."""
    return _check_pose(c2w) @ _CV_TO_GL


def qvec_to_rotmat(q: np.ndarray) -> np.ndarray:
    """Unit quaternion(s) (w, x, y, z), shape (4,) or (N, 4) -> rotation(s) (3, 3) / (N, 3, 3)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]]).as_matrix()
    return R.reshape(q.shape[:-1] + (3, 3))


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    """Rotation(s) (3, 3) / (N, 3, 3) -> quaternion(s) (w, x, y, z) with w >= 0 (COLMAP's sign).

    scipy picks the largest quaternion component first (Shepperd/Markley), so it stays accurate
    near 180 degrees where the trace formula loses all precision.
    """
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()[:, [3, 0, 1, 2]]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def c2w_to_colmap(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """c2w (4,4) or (N,4,4) -> COLMAP (qvec_wxyz, tvec) of the world-to-camera transform."""
    w2c = _rigid_inverse(_check_pose(c2w))
    return rotmat_to_qvec(w2c[..., :3, :3]), w2c[..., :3, 3].copy()


def colmap_to_c2w(qvec_wxyz: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP world-to-camera (qvec (.., 4) wxyz, tvec (.., 3)) -> c2w (.., 4, 4)."""
    R = qvec_to_rotmat(qvec_wxyz)
    w2c = np.zeros(R.shape[:-2] + (4, 4))
    w2c[..., :3, :3] = R
    w2c[..., :3, 3] = np.asarray(tvec, dtype=np.float64)
    w2c[..., 3, 3] = 1.0
    return _rigid_inverse(w2c)


def c2w_to_colmap_matrix(c2w: np.ndarray) -> np.ndarray:
    """c2w (4,4) or (N,4,4) -> COLMAP's world-to-camera as (.., 3, 4) [R | t] (what
    ``pycolmap.Rigid3d(matrix)`` takes); the exact rigid inverse, no quaternion round trip."""
    return _rigid_inverse(_check_pose(c2w))[..., :3, :4].copy()


def intrinsics_to_colmap(intr: Intrinsics) -> tuple[str, list[float]]:
    """Intrinsics -> (COLMAP camera model name, its params). Same pixel convention (corner
    origin), so nothing shifts: PINHOLE (fx fy cx cy) without distortion, OPENCV (+ k1 k2 p1 p2)
    when k3 is 0, else FULL_OPENCV (+ k1 k2 p1 p2 k3 k4 k5 k6 with k4..k6 = 0), whose formulas are
    OpenCV's. The inverse of ``cloudstudio.io.sfm.intrinsics_from_colmap`` on these models."""
    base = [intr.fx, intr.fy, intr.cx, intr.cy]
    if not intr.has_distortion:
        return "PINHOLE", base
    if intr.k3 == 0.0:
        return "OPENCV", base + [intr.k1, intr.k2, intr.p1, intr.p2]
    return "FULL_OPENCV", base + [intr.k1, intr.k2, intr.p1, intr.p2, intr.k3, 0.0, 0.0, 0.0]


def c2w_to_open3d_extrinsic(c2w: np.ndarray) -> np.ndarray:
    """c2w -> Open3D ``extrinsic`` (world-to-camera, OpenCV axes); batched ok."""
    return _rigid_inverse(_check_pose(c2w))


def open3d_extrinsic_to_c2w(E: np.ndarray) -> np.ndarray:
    """Open3D ``extrinsic`` (world-to-camera) -> c2w; batched ok."""
    return _rigid_inverse(_check_pose(E))


def intrinsics_to_open3d(intr: Intrinsics):
    """-> open3d.camera.PinholeCameraIntrinsic; cx, cy shift by -0.5 (Open3D centres pixels on
    integers). Open3D has no distortion model, so distorted intrinsics raise ValueError: undistort
    the image first (``undistort_image``) or pass ``intr.without_distortion()`` deliberately."""
    o3d = import_open3d()
    if intr.has_distortion:
        raise ValueError("Open3D cannot represent lens distortion; undistort the image first")
    return o3d.camera.PinholeCameraIntrinsic(intr.width, intr.height, intr.fx, intr.fy,
                                             intr.cx - 0.5, intr.cy - 0.5)


def intrinsics_from_open3d(o3d_intr) -> Intrinsics:
    """open3d.camera.PinholeCameraIntrinsic -> Intrinsics (cx, cy shift by +0.5)."""
    K = np.asarray(o3d_intr.intrinsic_matrix, dtype=np.float64)
    return Intrinsics(o3d_intr.width, o3d_intr.height, K[0, 0], K[1, 1], K[0, 2] + 0.5,
                      K[1, 2] + 0.5)


def c2w_to_pyrender_pose(c2w: np.ndarray) -> np.ndarray:
    """c2w (OpenCV axes) -> the pose pyrender's ``scene.add(camera, pose=)`` wants (OpenGL axes)."""
    return opencv_to_opengl(c2w)


def pyrender_pose_to_c2w(pose: np.ndarray) -> np.ndarray:
    """pyrender camera pose (OpenGL axes c2w) -> c2w (OpenCV axes)."""
    return opengl_to_opencv(pose)


def import_open3d():
    """Import open3d without its ImportWarning about CUDA builds on machines with no GPU
    (the tests turn warnings into errors, and the warning says nothing about our use)."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Open3D was built with CUDA", ImportWarning)
        import open3d

    return open3d


def import_pyrender():
    """Import pyrender for headless EGL rendering (sets the platform and numpy-2 shims first)."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("EGL_PLATFORM", "surfaceless")
    if not hasattr(np, "infty"):
        np.infty = np.inf  # pyrender 0.1.45 still uses the alias numpy 2 removed
    import pyrender

    return pyrender


def pyrender_camera(intr: Intrinsics, znear: float = 0.05, zfar: float = 100.0):
    """-> pyrender.IntrinsicsCamera whose renders put a point at the pixel ``project()`` gives.

    pyrender's window coordinates already use the corner origin, so fx, fy, cx, cy pass through
    unchanged; render with an OffscreenRenderer of (intr.width, intr.height). pyrender cannot
    distort, so distorted intrinsics raise ValueError.
    """
    if intr.has_distortion:
        raise ValueError("pyrender cannot render lens distortion; use intr.without_distortion()")
    pyrender = import_pyrender()
    return pyrender.IntrinsicsCamera(intr.fx, intr.fy, intr.cx, intr.cy, znear=znear, zfar=zfar)


def _distort(xy: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """OpenCV's forward distortion of normalised coordinates (N, 2) (same formula as
    cv2.projectPoints, vectorised here so points behind the camera need no special case)."""
    x, y = xy[:, 0], xy[:, 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (intr.k1 + r2 * (intr.k2 + r2 * intr.k3))
    xd = x * radial + 2.0 * intr.p1 * x * y + intr.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + intr.p1 * (r2 + 2.0 * y * y) + 2.0 * intr.p2 * x * y
    return np.stack([xd, yd], axis=1)


def project(points: np.ndarray, c2w: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> (uv (N, 2) pixels, corner origin; depth (N,) camera z).

    Distortion is applied when ``intr`` has any. Points with depth <= 0 get uv = NaN.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    w2c = _rigid_inverse(_check_pose(c2w))
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    depth = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = cam[:, :2] / depth[:, None]
    xy[depth <= 0] = np.nan
    if intr.has_distortion:
        xy = _distort(xy, intr)
    uv = xy * [intr.fx, intr.fy] + [intr.cx, intr.cy]
    return uv, depth


def _undistort_normalised(uv: np.ndarray, intr: Intrinsics) -> np.ndarray:
    """Pixels (N, 2) -> undistorted normalised coordinates (N, 2) via cv2.undistortPoints,
    iterated to convergence (its default 5 iterations leave visible error at the corners)."""
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2).astype(np.float64), intr.K, intr.dist,
                              criteria=criteria)
    return out.reshape(-1, 2)


def pixel_rays(intr: Intrinsics, c2w: np.ndarray, undistort: bool = True
               ) -> tuple[np.ndarray, np.ndarray]:
    """Rays through every pixel centre: (origins (H, W, 3), unit dirs (H, W, 3)), float64, world.

    With ``undistort`` (and distortion present) the rays are those of the real, distorted image;
    without it they are the ideal pinhole rays of ``intr.without_distortion()``.
    """
    c2w = _check_pose(c2w)
    jj, ii = np.meshgrid(np.arange(intr.height), np.arange(intr.width), indexing="ij")
    uv = np.stack([ii.ravel() + 0.5, jj.ravel() + 0.5], axis=1)
    if undistort and intr.has_distortion:
        xy = _undistort_normalised(uv, intr)
    else:
        xy = (uv - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
    d = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ c2w[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    dirs = d.reshape(intr.height, intr.width, 3)
    origins = np.broadcast_to(c2w[:3, 3], dirs.shape).copy()
    return origins, dirs


def undistort_image(img: np.ndarray, intr: Intrinsics) -> tuple[np.ndarray, Intrinsics]:
    """Remove lens distortion: -> (image of the same size and K, ``intr.without_distortion()``).

    Bilinear resampling with OpenCV; pixels that map outside the source are 0.
    """
    import cv2

    img = np.asarray(img)
    if img.shape[:2] != (intr.height, intr.width):
        raise ValueError(f"image shape {img.shape[:2]} does not match intrinsics "
                         f"{(intr.height, intr.width)}")
    if not intr.has_distortion:
        return img.copy(), intr
    K_cv = intr.K
    K_cv[:2, 2] -= 0.5  # OpenCV's remap centres pixels on integers
    map_x, map_y = cv2.initUndistortRectifyMap(K_cv, intr.dist, None, K_cv,
                                               (intr.width, intr.height), cv2.CV_32FC1)
    out = cv2.remap(img, map_x, map_y, interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out, intr.without_distortion()


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray | float:
    """Angle in degrees of R_a^T R_b; (3,3) pairs or batches (N,3,3).

    atan2(|sin|, cos) from the skew and trace parts is accurate at 0 and 180 degrees, where
    arccos((trace - 1) / 2) is not.
    """
    M = np.swapaxes(np.asarray(R_a, dtype=np.float64), -1, -2) @ np.asarray(R_b, np.float64)
    skew = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                     M[..., 1, 0] - M[..., 0, 1]], axis=-1)
    sin = 0.5 * np.linalg.norm(skew, axis=-1)
    cos = 0.5 * (np.trace(M, axis1=-2, axis2=-1) - 1.0)
    ang = np.degrees(np.arctan2(sin, cos))
    return float(ang) if np.ndim(ang) == 0 else ang


def similarity_align(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama (1991) least-squares similarity: (s, R (3,3), t (3,)) with dst ~= s R src + t.

    src, dst: (N, 3) corresponding points, N >= 3, not all collinear.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3 or len(src) < 3:
        raise ValueError(f"need matching (N>=3, 3) arrays, got {src.shape} and {dst.shape}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / len(src)
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    if var_s <= 0 or D[1] <= 1e-12 * max(D[0], 1e-300):
        raise ValueError("similarity_align needs at least 3 non-collinear points")
    S = np.diag([1.0, 1.0, np.sign(np.linalg.det(U) * np.linalg.det(Vt)) or 1.0])
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - s * R @ mu_s
    return s, R, t
