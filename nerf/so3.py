"""SO(3) exp/log and the camera pose refinement (nerfstudio's CameraOptimizer, SO3xR3 / SE3).

Rotation vectors w (..., 3), |w| = angle in radians, axis w/|w|; rotation matrices (..., 3, 3)
acting on column vectors. Stable everywhere:
  * exp: Rodrigues with sin(t)/t and (1 - cos t)/t^2 replaced by Taylor series for t < 1e-3 and
    the angle taken from a "safe" |w| so the gradient at w = 0 is finite (it is the identity's);
  * log: angle = atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2) (well conditioned at 0 and pi, unlike
    acos); near 0 w = vee * t / sin t by Taylor series; near pi the axis comes from the symmetric
    part R + R^T = 2 cos t I + 2 (1 - cos t) n n^T, its sign from vee(R - R^T).
Hand-written (scipy has these, but not in torch with gradients); tests compare with scipy.

Pose refinement: each training camera has a tangent vector (6,) = (translation (3), rotation
vector (3)), zero-initialised, as nerfstudio's ``pose_adjustment``. SO3xR3 gives the correction
[exp(w) | t]; SE3 uses the full SE(3) exponential. A ray of camera i becomes
origin + t_i, R_i @ direction (nerfstudio's ``apply_to_raybundle``).
"""

from __future__ import annotations

import math

import torch
from torch import nn

_SMALL = 1e-3


def hat(w: torch.Tensor) -> torch.Tensor:
    """Skew matrix (..., 3, 3) with hat(w) @ v = w x v."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(m: torch.Tensor) -> torch.Tensor:
    """Inverse of hat for the antisymmetric part: (..., 3, 3) -> (..., 3)."""
    return torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1) / 2


def _angle(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(theta^2, safe theta, small mask), each (..., 1, 1) for broadcasting with matrices."""
    t2 = torch.sum(w * w, dim=-1)[..., None, None]
    small = t2 < _SMALL**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(t2), t2))
    return t2, theta, small


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3)."""
    t2, theta, small = _angle(w)
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(theta)) / (theta * theta))
    k = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    return eye + a * k + b * (k @ k)


def so3_log(r: torch.Tensor) -> torch.Tensor:
    """Rotation vectors (..., 3) with angle in [0, pi] of rotation matrices (..., 3, 3)."""
    v = vee(r)  # sin(t) * n
    s = torch.linalg.vector_norm(v, dim=-1)
    c = (r[..., 0, 0] + r[..., 1, 1] + r[..., 2, 2] - 1) / 2
    theta = torch.atan2(s, c)
    t2 = theta * theta
    # near 0: w = v * t / sin t;  middle: same with the exact ratio
    ratio = torch.where(theta < _SMALL, 1 + t2 / 6 + 7 * t2 * t2 / 360, theta / torch.clamp(s, min=1e-30))
    w = v * ratio[..., None]
    near_pi = theta > math.pi - _SMALL
    if bool(near_pi.any()):
        w = torch.where(near_pi[..., None], _log_near_pi(r, v, theta, c), w)
    return w


def _log_near_pi(r: torch.Tensor, v: torch.Tensor, theta: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
    sym = (r + r.transpose(-1, -2)) / 2 - c[..., None, None] * torch.eye(3, dtype=r.dtype, device=r.device)
    nn_t = sym / torch.clamp(1 - c, min=1e-30)[..., None, None]  # n n^T
    diag = torch.diagonal(nn_t, dim1=-2, dim2=-1)
    k = torch.argmax(diag, dim=-1)  # the best-conditioned column
    col = torch.take_along_dim(nn_t, k[..., None, None].expand(*k.shape, 3, 1), dim=-1)[..., 0]
    n = col / torch.sqrt(torch.clamp(torch.take_along_dim(diag, k[..., None], -1), min=1e-30))
    sign = torch.where(torch.sum(n * v, -1, keepdim=True) < 0, -1.0, 1.0).to(r.dtype)
    return n * sign * theta[..., None]


def se3_exp(tangent: torch.Tensor) -> torch.Tensor:
    """(..., 6) = (rho, w) -> (..., 3, 4) [R | V rho], the SE(3) exponential."""
    rho, w = tangent[..., :3], tangent[..., 3:]
    t2, theta, small = _angle(w)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(theta)) / (theta * theta))
    cc = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (theta - torch.sin(theta)) / theta**3)
    k = hat(w)
    eye = torch.eye(3, dtype=w.dtype, device=w.device).expand_as(k)
    v = eye + b * k + cc * (k @ k)
    return torch.cat([so3_exp(w), (v @ rho[..., None])], dim=-1)


def so3xr3_exp(tangent: torch.Tensor) -> torch.Tensor:
    """(..., 6) = (t, w) -> (..., 3, 4) [exp(w) | t] (nerfstudio's exp_map_SO3xR3)."""
    return torch.cat([so3_exp(tangent[..., 3:]), tangent[..., :3, None]], dim=-1)


class PoseRefinement(nn.Module):
    """Per-camera pose corrections, zero-initialised; mode "SO3xR3", "SE3" or "off"."""

    def __init__(self, num_cameras: int, mode: str = "SO3xR3", trans_l2_penalty: float = 1e-2,
                 rot_l2_penalty: float = 1e-3) -> None:
        super().__init__()
        if mode not in ("off", "SO3xR3", "SE3"):
            raise ValueError(f"pose refinement mode must be off, SO3xR3 or SE3, got {mode!r}")
        self.mode = mode
        self.trans_l2_penalty, self.rot_l2_penalty = trans_l2_penalty, rot_l2_penalty
        self.pose_adjustment = nn.Parameter(torch.zeros(num_cameras, 6), requires_grad=mode != "off")

    def corrections(self, camera_indices: torch.Tensor) -> torch.Tensor:
        """(n,) camera indices -> (n, 3, 4) correction transforms."""
        tangent = self.pose_adjustment[camera_indices]
        if self.mode == "off":
            tangent = tangent.detach() * 0
        return se3_exp(tangent) if self.mode == "SE3" else so3xr3_exp(tangent)

    def apply_to_rays(self, origins: torch.Tensor, directions: torch.Tensor,
                      camera_indices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Corrected (origins, directions), both (n, 3)."""
        if self.mode == "off":
            return origins, directions
        corr = self.corrections(camera_indices)
        return origins + corr[:, :, 3], (corr[:, :, :3] @ directions[..., None])[..., 0]

    def regularizer(self) -> torch.Tensor:
        """nerfstudio's camera_opt_regularizer: mean |t| * trans + mean |w| * rot penalty."""
        p = self.pose_adjustment
        return (torch.linalg.vector_norm(p[:, :3], dim=-1).mean() * self.trans_l2_penalty
                + torch.linalg.vector_norm(p[:, 3:], dim=-1).mean() * self.rot_l2_penalty)
