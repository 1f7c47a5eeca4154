"""Model only what the scene needs: decide bounds, finest resolution, appearance embedding and pose
refinement from the data (DESIGN section 4), and record why.

``fit_scene(cfg, data) -> SceneFit`` resolves every "auto" of ``cfg.fit`` (SceneFitConfig) from a
training RayDataset (model frame); ``resolved_config(cfg, fit)`` is a copy of the NerfactoConfig
with the decisions applied (what the model is built from); the user's config stays as given (it is
what config.json and a resume keep), the fit is saved in the checkpoint (``SceneFit.to_dict``)
and its summary, and a resumed run recomputes it and checks that it is unchanged.

Rules (heuristics, each switchable by setting the value instead of "auto"):
* bounds: "aabb" when at least 90 % of the camera centres lie inside the robust box of the sparse
  points (per-axis 1st..99th percentiles): the capture looks out from inside its content (a room),
  so nothing lies beyond the box and contraction would spend 7/8 of the grid on empty space.
  Otherwise (object captures, no points) nerfacto's contraction. The box is the points' and
  cameras' box padded by ``aabb_padding`` of its size on every side.
* max_res "footprint": a finest cell of one pixel footprint, i.e. median camera-to-point distance
  over the focal length (model units per pixel), over the extent the grid covers (the box's
  largest side, or 4 units for the contracted [-2, 2] cube).
* appearance "auto": on when the per-image exposure gain varies: for each image the median ratio
  of its pixel luminance to the SfM point colour's luminance at the points it sees (a coarse z-test
  drops occluded points); on when the std of log gains over images exceeds 0.03 (3 %).
* pose_refinement "auto": off for exact poses (a cloudstudio synthetic scene: gt.json beside
  transforms.json), for unknown pose accuracy, and for an SfM mean reprojection error below
  ``GOOD_REPROJECTION_PX`` (1 px) in the pixels trained on (the error times the image scale); on
  from 1 px. Why off by default: with cpu-fast's 1024 rays a step each camera gets a handful of
  rays, so Adam moves its correction by about the learning rate per step in a noisy direction and
  the cameras random-walk (room_video, 600 steps: median 0.57 degrees, 7 px at its focal length)
  far beyond what a sub-pixel SfM leaves to fix. Measured at 600 steps, held-out PSNR refinement
  on -> off (`cloudstudio bench nerf --scene S --max-steps 600 --set fit.pose_refinement=on|off`;
  bench/results/real-rooms/): real_estate_room 22.20 -> 25.95 dB (training views 1.26 -> 0.04 px
  off their photos), indoor_hall 18.47 -> 19.55 dB (up to 12 px -> 0.25 px); the other rooms and
  cup in the same folder.
All arrays are in the model frame (see nerf/data.py); thread affinity: any (pure functions).
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from cloudstudio.nerf.config import NerfactoConfig

INSIDE_FRACTION = 0.9
EXPOSURE_LOG_STD = 0.03
GOOD_REPROJECTION_PX = 1.0
CONTRACTED_EXTENT = 4.0  # the L-inf contraction maps space into [-2, 2]^3


@dataclass
class SceneFit:
    """What the model of this scene uses. aabb: [xmin, ymin, zmin, xmax, ymax, zmax] (model frame)
    when bounds == "aabb", else None; max_res: finest grid resolution of the main field."""

    bounds: str
    aabb: list[float] | None
    max_res: int
    appearance: bool
    pose_refinement: bool
    reasons: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> SceneFit:
        return cls(str(d["bounds"]), None if d["aabb"] is None else [float(v) for v in d["aabb"]],
                   int(d["max_res"]), bool(d["appearance"]), bool(d["pose_refinement"]), dict(d.get("reasons", {})))

    def same_model(self, other: SceneFit) -> bool:
        """Equal in everything that shapes the model (reasons may be worded differently)."""
        a, b = self.to_dict(), other.to_dict()
        a.pop("reasons"), b.pop("reasons")
        if (a["aabb"] is None) != (b["aabb"] is None):
            return False
        if a["aabb"] is not None and not np.allclose(a.pop("aabb"), b.pop("aabb"), atol=1e-6):
            return False
        return a == b


def nerfacto_fit(cfg: NerfactoConfig) -> SceneFit:
    """The fit of a config without "auto" and without data (nerfacto's own choices)."""
    return SceneFit("contract", None, cfg.field.grid.max_res, cfg.field.use_appearance_embedding,
                    cfg.camera_opt.mode != "off", {})


def resolved_config(cfg: NerfactoConfig, fit: SceneFit) -> NerfactoConfig:
    """A copy of ``cfg`` with the fit applied (the model's actual configuration)."""
    out = copy.deepcopy(cfg)
    if fit.bounds == "aabb":
        out.scene_contraction = "none"
        out.sampler.initial_sampler = "uniform"  # piecewise spends half its samples beyond distance 1
    out.field.grid.max_res = fit.max_res
    out.field.use_appearance_embedding = fit.appearance
    if not fit.pose_refinement:
        out.camera_opt.mode = "off"
    return out


def fit_scene(cfg: NerfactoConfig, data) -> SceneFit:
    """Resolve cfg.fit against the training data (a RayDataset)."""
    f = cfg.fit
    reasons: dict[str, str] = {}
    centres = data.c2w[:, :3, 3]
    pts = data.points_model
    bounds, aabb = _bounds(f.bounds, f.aabb_padding, centres, pts, reasons)
    max_res = cfg.field.grid.max_res
    if f.max_res == "footprint":
        max_res = _footprint_res(cfg, data, aabb, reasons)
    appearance = _switch(f.appearance, "appearance", lambda: _exposure_varies(data, reasons), reasons)
    appearance = appearance and cfg.field.use_appearance_embedding
    pose = _switch(f.pose_refinement, "pose_refinement", lambda: _poses_uncertain(data, reasons), reasons)
    pose = pose and cfg.camera_opt.mode != "off"
    return SceneFit(bounds, aabb, int(max_res), bool(appearance), bool(pose), reasons)


def _switch(value: str, name: str, decide, reasons: dict[str, str]) -> bool:
    if value == "auto":
        return bool(decide())
    reasons[name] = f"set to {value} in the config"
    return value == "on"


def _bounds(mode: str, padding: float, centres: np.ndarray, pts: np.ndarray | None,
            reasons: dict[str, str]) -> tuple[str, list[float] | None]:
    have_pts = pts is not None and len(pts) >= 8
    if mode == "contract" or (mode == "auto" and not have_pts):
        reasons["bounds"] = "contract: " + ("set in the config" if mode == "contract" else "no sparse points")
        return "contract", None
    boxes = [centres.min(0), centres.max(0)]
    inside = 0.0
    if have_pts:
        lo, hi = np.percentile(pts, 1.0, axis=0), np.percentile(pts, 99.0, axis=0)
        inside = float(np.mean(np.all((centres >= lo) & (centres <= hi), axis=1)))
        boxes += [lo, hi]
    if mode == "auto" and inside < INSIDE_FRACTION:
        reasons["bounds"] = f"contract: only {inside:.0%} of the cameras are inside the points' box (an outside-in capture)"
        return "contract", None
    stack = np.stack(boxes)
    lo, hi = stack.min(0), stack.max(0)
    pad = padding * (hi - lo) + 1e-3
    box = np.concatenate([lo - pad, hi + pad])
    why = f"{inside:.0%} of the cameras inside the points' box (inside-out capture)" if mode == "auto" else "set in the config"
    reasons["bounds"] = f"aabb: {why}"
    return "aabb", [float(v) for v in box]


def _visible_points(data, k: int, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pixel u, v, distance along the ray) of the points in front of camera k inside its image."""
    c2w = data.c2w[k]
    cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]  # world -> camera (rotation is orthonormal)
    z = cam[:, 2]
    front = z > 1e-6
    K = data.intrinsics[k].K
    u = K[0, 0] * cam[front, 0] / z[front] + K[0, 2]
    v = K[1, 1] * cam[front, 1] / z[front] + K[1, 2]
    intr = data.intrinsics[k]
    ok = (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    dist = np.linalg.norm(cam[front][ok], axis=1)
    return u[ok], v[ok], dist


def _footprint_res(cfg: NerfactoConfig, data, aabb: list[float] | None, reasons: dict[str, str]) -> int:
    g = cfg.field.grid
    pts = data.points_model
    if pts is None or len(pts) < 8:
        reasons["max_res"] = f"{g.max_res}: no sparse points for a footprint"
        return g.max_res
    sub = pts[:: max(1, len(pts) // 20000)]
    dists, foc = [], []
    for k in range(0, len(data), max(1, len(data) // 20)):
        _u, _v, d = _visible_points(data, k, sub)
        if len(d):
            dists.append(np.median(d))
            foc.append(data.intrinsics[k].K[0, 0])
    if not dists:
        reasons["max_res"] = f"{g.max_res}: no point is seen by a camera"
        return g.max_res
    footprint = float(np.median(dists)) / float(np.median(foc))
    extent = CONTRACTED_EXTENT if aabb is None else float(max(np.subtract(aabb[3:], aabb[:3])))
    res = int(np.clip(math.ceil(extent / footprint), 4 * g.base_res, g.max_res))
    reasons["max_res"] = (f"{res}: pixel footprint {footprint:.4g} model units at median distance "
                          f"{np.median(dists):.3g} over extent {extent:.3g} (cap {g.max_res})")
    return res


def exposure_gains(data, max_points: int = 20000) -> np.ndarray:
    """Per-image exposure gain (n_images,): median pixel / point luminance ratio (NaN when the
    image sees fewer than 20 points)."""
    pts, cols = data.points_model, data.point_colors
    step = max(1, len(pts) // max_points)
    pts, lum_p = pts[::step], cols[::step].astype(np.float64).mean(1) / 255.0
    gains = np.full(len(data), np.nan)
    for k in range(len(data)):
        c2w = data.c2w[k]
        cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]
        z = cam[:, 2]
        intr = data.intrinsics[k]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = intr.K[0, 0] * cam[:, 0] / z + intr.K[0, 2]
            v = intr.K[1, 1] * cam[:, 1] / z + intr.K[1, 2]
        ok = (z > 1e-6) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height) & (lum_p > 0.05)
        if ok.sum() < 20:
            continue
        ui, vi, zi = u[ok].astype(np.int64), v[ok].astype(np.int64), z[ok]
        # coarse z-test: keep points within 5 % of the nearest one in their 8x8-pixel bin
        bins = (vi // 8) * (intr.width // 8 + 1) + ui // 8
        nearest = np.full(bins.max() + 1, np.inf)
        np.minimum.at(nearest, bins, zi)
        vis = zi <= 1.05 * nearest[bins]
        img = data.image(k)
        lum_i = img[vi[vis], ui[vis]].astype(np.float64).mean(1)
        gains[k] = float(np.median(lum_i / lum_p[ok][vis]))
    return gains


def _exposure_varies(data, reasons: dict[str, str]) -> bool:
    if data.points_model is None or data.point_colors is None or len(data.points_model) < 8:
        reasons["appearance"] = "on: no coloured sparse points to measure exposure (nerfacto's default)"
        return True
    g = exposure_gains(data)
    g = g[np.isfinite(g) & (g > 0)]
    if len(g) < 2:
        reasons["appearance"] = "on: too few images see the points to measure exposure"
        return True
    spread = float(np.std(np.log(g)))
    on = spread > EXPOSURE_LOG_STD
    reasons["appearance"] = (f"{'on' if on else 'off'}: exposure gain std {spread:.3f} (log) over "
                             f"{len(g)} images (threshold {EXPOSURE_LOG_STD})")
    return on


def _poses_uncertain(data, reasons: dict[str, str]) -> bool:
    if data.exact_poses:
        reasons["pose_refinement"] = "off: exact poses (synthetic scene with ground truth)"
        return False
    err = data.reprojection_error_px
    if err is None or not math.isfinite(err):
        reasons["pose_refinement"] = ("off: pose accuracy unknown; at a CPU budget refinement's own noise "
                                      "outweighs what it fixes (set fit.pose_refinement=on to refine)")
        return False
    scale = float(getattr(data, "image_scale", 1.0))
    at_train = err * scale  # the error in the pixels the field is trained on
    on = at_train >= GOOD_REPROJECTION_PX
    reasons["pose_refinement"] = (f"{'on' if on else 'off'}: SfM mean reprojection error {err:.3f} px"
                                  + (f" ({at_train:.3f} px at image scale {scale:g})" if scale != 1.0 else "")
                                  + f" (threshold {GOOD_REPROJECTION_PX} px)")
    return on
