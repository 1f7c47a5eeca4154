"""`cloudstudio bench sfm`: registered fraction and pose error against time, per capture.

Each scene runs the real ingest (capture -> pycolmap -> scene) on its input and compares the
recovered cameras with a reference after a similarity alignment of camera centres (Umeyama):
- synthetic: the demo room's ground-truth poses (io.synthetic gt.json), video in;
- fountain-P11, Herz-Jesus-P8: Strecha ground-truth cameras, photos in;
- beer: its reference COLMAP model (71 frames = every 10th video frame, found by thumbnail
  matching); our keyframes fall between them, so reference poses are interpolated (centres
  linearly, rotations by slerp) at our frame indices: the figure includes that interpolation.
  The reference itself is broken in three places (consecutive frames 1/3 s apart jump 8-12
  units where every other step is <= 1.2, with 167-174 deg turns: SfM folded the symmetric can
  and floor tiles), so it is compared per continuous segment (split where a step exceeds 5x
  the median step, each segment aligned on its own); `rot_err_deg_whole` / `center_err_rel_whole`
  give the single-alignment figures too;
- room_video: no reference; reports what registers, or the message a user would see.
`seconds` is wall time video/photos -> cameras; `cpu_seconds` the CPU time it used and
`load_average_1min` what else the machine was doing (a shared machine: compare wall times only
between runs at a similar load). Rotation error: angle of R_gt^T (R_align R_est), median over frames, in degrees. Centre error:
|aligned centre - gt centre| / extent, extent = diagonal of the reference centres' bounding box.
JSON keys (read by scripted checks): scene, registered, total, rot_err_deg_median,
center_err_rel_median, seconds, stages.
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cloudstudio.bench.data import data_dir

STRECHA = ("fountain-P11", "Herz-Jesus-P8")
SCENES = ("synthetic",) + STRECHA + ("beer", "room_video")


def pose_errors(est_c2w: np.ndarray, ref_c2w: np.ndarray) -> tuple[float, float]:
    """(median rotation error deg, median centre error relative to extent) after Sim(3) alignment."""
    from cloudstudio.io.cameras import rotation_error_deg, similarity_align
    s, R, t = similarity_align(est_c2w[:, :3, 3], ref_c2w[:, :3, 3])
    centres = (s * (R @ est_c2w[:, :3, 3].T)).T + t
    extent = float(np.linalg.norm(ref_c2w[:, :3, 3].max(0) - ref_c2w[:, :3, 3].min(0)))
    rot = [float(rotation_error_deg(R @ e[:3, :3], r[:3, :3])) for e, r in zip(est_c2w, ref_c2w)]
    cen = np.linalg.norm(centres - ref_c2w[:, :3, 3], axis=1) / max(extent, 1e-12)
    return float(np.median(rot)), float(np.median(cen))


def read_strecha_camera(path: Path) -> np.ndarray:
    """c2w (OpenCV axes) from a Strecha .camera file: K, distortion, R (camera->world), centre."""
    rows = [list(map(float, line.split())) for line in path.read_text().splitlines() if line.strip()]
    c2w = np.eye(4)
    c2w[:3, :3] = np.array(rows[4:7])
    c2w[:3, 3] = rows[7]
    return c2w


def _cpu_seconds() -> float:
    import resource
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _load_average() -> float:
    import os
    return round(os.getloadavg()[0], 2)


def _ingest(source: Path, out: Path, **kw):
    from cloudstudio.io.ingest import ingest
    from cloudstudio.io.project import Project
    t0, c0 = time.perf_counter(), _cpu_seconds()
    summary = ingest(source, out, overwrite=True, **kw)
    seconds = time.perf_counter() - t0
    summary.cpu_seconds = round(_cpu_seconds() - c0, 2)
    project = Project.open(out)
    frames = project.doc["stages"]["capture"]["frames"]
    from cloudstudio.io.scenefile import load_scene
    scene = load_scene(out)
    return summary, seconds, frames, scene


def _reference_synthetic(work: Path, scene, frames) -> tuple[np.ndarray, np.ndarray]:
    gt = json.loads((work / "demo-room" / "gt.json").read_text())
    gt_c2w = np.asarray(gt["c2w"], float).reshape(-1, 4, 4)
    idx = [int(frames[p.name]) for p in scene.image_paths]
    return scene.c2w, gt_c2w[idx]


def _reference_strecha(root: Path, scene, frames) -> tuple[np.ndarray, np.ndarray]:
    ref = [read_strecha_camera(root / "gt_dense_cameras" / f"{frames[p.name]}.camera") for p in scene.image_paths]
    return scene.c2w, np.array(ref)


def _beer_frame_indices(video: Path, images: list[Path]) -> dict[str, int]:
    import cv2
    cap = cv2.VideoCapture(str(video))
    thumbs = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        thumbs.append(cv2.resize(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), (36, 64), interpolation=cv2.INTER_AREA))
    stack = np.asarray(thumbs, np.float32)
    out = {}
    for p in images:
        g = cv2.resize(cv2.imread(str(p), cv2.IMREAD_GRAYSCALE), (36, 64), interpolation=cv2.INTER_AREA)
        out[p.name] = int(((stack - g.astype(np.float32)) ** 2).mean((1, 2)).argmin())
    return out


def reference_segments(centres: np.ndarray, factor: float = 5.0) -> list[np.ndarray]:
    """Index arrays of the continuous runs of a trajectory: split where a step between
    consecutive centres exceeds `factor` x the median step. Known answer: steps 1,1,20,1 -> [0..2],[3..4]."""
    steps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    cuts = np.nonzero(steps > factor * np.median(steps))[0]
    return [seg for seg in np.split(np.arange(len(centres)), cuts + 1) if len(seg)]


def _reference_beer(root: Path, scene, frames) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    from cloudstudio.io.dataset import load_colmap_model
    from cloudstudio.io.geometry import poses_at
    ref = load_colmap_model(root / "sparse" / "0", root / "images")
    index = _beer_frame_indices(root / "Beer.mp4", ref.image_paths)
    order = np.argsort([index[p.name] for p in ref.image_paths])
    t_ref = np.array([index[ref.image_paths[i].name] for i in order], float)
    c_ref = ref.c2w[order]
    est, out, seg_of = [], [], []
    for seg_id, seg in enumerate(reference_segments(c_ref[:, :3, 3])):
        if len(seg) < 2:
            continue
        ts, cs = t_ref[seg], c_ref[seg]
        inside = [(k, float(frames[p.name])) for k, p in enumerate(scene.image_paths)
                  if ts[0] <= float(frames[p.name]) <= ts[-1]]
        if not inside:
            continue
        for (k, _), m in zip(inside, poses_at(ts, cs, [t for _, t in inside])):
            est.append(scene.c2w[k])
            out.append(m)
            seg_of.append(seg_id)
    seg_of = np.array(seg_of)
    return np.array(est), np.array(out), [np.nonzero(seg_of == s)[0] for s in np.unique(seg_of)]


def segment_errors(est: np.ndarray, ref: np.ndarray, segments: list[np.ndarray]) -> tuple[float, float]:
    """Median rotation / relative centre error over all frames, each segment aligned separately;
    centre errors are relative to the extent of the whole reference."""
    from cloudstudio.io.cameras import rotation_error_deg, similarity_align
    extent = float(np.linalg.norm(ref[:, :3, 3].max(0) - ref[:, :3, 3].min(0)))
    rot, cen = [], []
    for seg in segments:
        if len(seg) < 3:
            continue
        s, R, t = similarity_align(est[seg, :3, 3], ref[seg, :3, 3])
        centres = (s * (R @ est[seg, :3, 3].T)).T + t
        rot += [float(rotation_error_deg(R @ e[:3, :3], r[:3, :3])) for e, r in zip(est[seg], ref[seg])]
        cen += list(np.linalg.norm(centres - ref[seg, :3, 3], axis=1) / extent)
    return float(np.median(rot)), float(np.median(cen))


def run_scene(name: str, data: Path, work: Path, max_side: int | None = None,
              sfm_side: int | None = None, first_octave: int | None = None,
              refine_pp: bool | None = None) -> dict:
    """Run one scene; returns the JSON record. max_side / sfm_side override the working and
    SIFT resolutions (for speed-against-error tables)."""
    from cloudstudio.io.errors import UserError
    ingest_kw: dict = {}
    record: dict = {"scene": name, "registered": 0, "total": 0, "rot_err_deg_median": None,
                    "center_err_rel_median": None, "seconds": None, "stages": {}}
    if name == "synthetic":
        from cloudstudio.io.demo import demo_room
        t0 = time.perf_counter()
        room = demo_room(work)
        record["render_seconds"] = round(time.perf_counter() - t0, 2)
        source, ref = room / "video.mp4", lambda s, f: _reference_synthetic(work, s, f)
        from cloudstudio.io.demo import demo_capture_config
        ingest_kw = {"capture_config": demo_capture_config()}
    elif name in STRECHA:
        root = data / "strecha" / name
        source, ref = root / "images", lambda s, f: _reference_strecha(root, s, f)
    elif name == "beer":
        source, ref = data / "beer" / "Beer.mp4", lambda s, f: _reference_beer(data / "beer", s, f)
    elif name == "room_video":
        source, ref = data / "room_video" / "room.mp4", None
    else:
        raise SystemExit(f"unknown scene {name!r}; choose from {', '.join(SCENES)}")
    if max_side:
        from cloudstudio.io.capture import CaptureConfig
        base = ingest_kw.get("capture_config") or CaptureConfig()
        ingest_kw["capture_config"] = CaptureConfig.from_dict({**base.to_dict(), "max_side": max_side})
    if sfm_side or first_octave is not None or refine_pp is not None:
        from cloudstudio.io.sfm import SfMConfig
        sfm = SfMConfig(sift_first_octave=first_octave, refine_principal_point=refine_pp)
        if sfm_side:
            sfm.max_image_side = sfm_side
        ingest_kw["sfm_config"] = sfm
    record["settings"] = {"max_side": max_side, "sfm_side": sfm_side, "first_octave": first_octave,
                          "refine_principal_point": refine_pp}
    try:
        summary, seconds, frames, scene = _ingest(source, work / f"{name}-project", **ingest_kw)
    except UserError as exc:
        record["message"] = str(exc)
        return record
    record.update(registered=summary.frames_registered, total=summary.frames_kept,
                  seconds=round(seconds, 2), stages=summary.seconds,
                  cpu_seconds=summary.cpu_seconds, load_average_1min=_load_average(),
                  frames_decoded=summary.frames_decoded,
                  reprojection_error_px=round(summary.reprojection_error_px, 4))
    if ref is not None:
        est, gt, *segments = ref(scene, frames)
        record["rot_err_deg_median"], record["center_err_rel_median"] = pose_errors(est, gt)
        record["compared_frames"] = int(len(est))
        if segments:
            record["rot_err_deg_whole"] = record["rot_err_deg_median"]
            record["center_err_rel_whole"] = record["center_err_rel_median"]
            record["rot_err_deg_median"], record["center_err_rel_median"] = segment_errors(est, gt, segments[0])
            record["reference_segments"] = len(segments[0])
    return record


def print_table(rec: dict) -> None:
    def fmt(v, spec):
        return "-" if v is None else format(v, spec)
    print(f"{'scene':<16}{'registered':>12}{'rot err deg':>13}{'centre err %':>14}{'seconds':>9}")
    cen = None if rec["center_err_rel_median"] is None else 100 * rec["center_err_rel_median"]
    print(f"{rec['scene']:<16}{rec['registered']:>5} / {rec['total']:<4}{fmt(rec['rot_err_deg_median'], '13.4f')}"
          f"{fmt(cen, '14.4f')}{fmt(rec['seconds'], '9.1f')}")
    if rec.get("stages"):
        print("stages (s): " + ", ".join(f"{k} {v}" for k, v in rec["stages"].items()))
    if rec.get("message"):
        print(rec["message"])


def main(args) -> int:
    data = Path(args.data) if args.data else data_dir()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="cloudstudio-bench-sfm-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        rec = run_scene(args.scene, data, work, getattr(args, "max_side", None), getattr(args, "sfm_side", None),
                        getattr(args, "first_octave", None),
                        {"yes": True, "no": False}.get(getattr(args, "refine_pp", None)))
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)
    print_table(rec)
    path = Path(args.json) if args.json else Path(__file__).resolve().parent / "results" / f"sfm-{args.scene}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    from cloudstudio.bench.machine_record import with_machine
    path.write_text(json.dumps(with_machine(rec), indent=2) + "\n")
    print(f"wrote {path}", file=sys.stderr)
    return 0
