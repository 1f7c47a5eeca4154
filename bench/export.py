"""`cloudstudio bench export`: the baked mesh and point cloud of a trained synthetic room against
its ground-truth meshes, with the time each export took.

Ground truth (io.synthetic.write_scene): meshes/object_XX.ply and meshes/stuff.ply in WORLD
metres, which is the capture frame of the scene's transforms.json (checked: the scene's own
ground-truth depth back-projected with those cameras lies within 0.3 mm of the meshes).

Metrics (metres; reconstruction R, ground truth G):
- accuracy distances: exact point-to-triangle distance from R's samples to G's mesh (Open3D
  RaycastingScene); completeness distances: from G's surface samples to R (to R's triangles
  for a mesh, to its nearest point for a point cloud);
- chamfer = (mean accuracy distance + mean completeness distance) / 2, the symmetric mean;
- accuracy@t / completeness@t = fraction of R's / G's samples within t (default 2 cm).
G's samples are area-uniform on the meshes; by default only those some training camera saw
(the sample lies within 2 cm of that view's ground-truth depth): no capture can reconstruct the
underside of a table or the floor under the sofa, and counting them would only measure the
camera path. Both figures (visible and all) are written.

JSON: {"scene", "project", "threshold_m", "gt": {...}, "mesh": {...}, "pointcloud": {...}} with
per-export {"chamfer_m", "accuracy", "completeness", "completeness_all", "chamfer_all_m",
"seconds", "count", "watertight"?, "settings"}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

THRESHOLD = 0.02
N_SAMPLES = 300_000


def add_bench_parser(bsub) -> None:
    """Add `export` to cli.py's bench suites."""
    from cloudstudio.nerf.export import ExportSettings  # light: numpy only

    d = ExportSettings()
    b = bsub.add_parser("export", help="baked mesh / point cloud against the ground-truth meshes",
                        description="Bake the trained synthetic room into a mesh and a point cloud and "
                        "measure Chamfer distance, accuracy and completeness against its ground truth.")
    b.add_argument("--scene", default="bench-room", help="synthetic scene name (default bench-room)")
    b.add_argument("--project", required=True,
                   help="the trained scene folder (gt.json, meshes/, model/), e.g. the --work folder "
                   "of `cloudstudio bench nerf`")
    b.add_argument("--json", required=True, help="write the figures here")
    b.add_argument("--out", default=None, help="also write the exports into this folder")
    b.add_argument("--views", type=int, default=d.views, help=f"training views to bake from (default {d.views})")
    b.add_argument("--scale", type=float, default=d.scale,
                   help="render resolution factor (default: what the voxel needs, nerf.export.export_scale)")
    b.add_argument("--voxel", type=float, default=None, help="voxel size in metres (default: from extent)")
    b.add_argument("--footprint-voxels", type=float, default=d.footprint_voxels,
                   help=f"without --scale: voxels a pixel covers at the median distance (default {d.footprint_voxels})")
    b.add_argument("--threshold", type=float, default=THRESHOLD, help="distance threshold, m (default 0.02)")
    b.add_argument("--what", choices=("both", "mesh", "pointcloud"), default="both")
    b.add_argument("--proxy-views", type=int, default=20,
                   help="also time the editor's live proxy over this many views (0: skip; default 20)")
    b.add_argument("--proxy-scale", type=float, default=0.125, help="the proxy's render scale (default 0.125)")
    b.add_argument("--object", type=int, default=None, metavar="ID",
                   help="instead: export this labelled object (PROJECT/labels) against its own GT mesh")
    b.add_argument("--oracle", action="store_true",
                   help="also bake the ground-truth depth of the same views (the pipeline's own error)")
    b.set_defaults(func=main)


# ------------------------------------------------------------------------------ ground truth
def load_gt_mesh(scene_dir: Path):
    """All ground-truth meshes of a synthetic scene folder as one trimesh (world metres)."""
    import trimesh
    from cloudstudio.io.errors import InputError

    gt_path = scene_dir / "gt.json"
    if not gt_path.is_file():
        raise InputError(f"'{gt_path}' does not exist, so '{scene_dir}' has no ground truth.",
                         "Pass a synthetic scene folder written by `cloudstudio synth` and trained.")
    gt = json.loads(gt_path.read_text())
    files = [o["mesh"] for o in gt["objects"]] + [gt["stuff_mesh"]]
    return trimesh.util.concatenate([trimesh.load(scene_dir / f, process=False, force="mesh") for f in files])


def visible_samples(samples: np.ndarray, scene_dir: Path, indices, tol: float) -> np.ndarray:
    """(N,) bool: the sample is within ``tol`` of the ground-truth depth of some view in ``indices``."""
    from cloudstudio.io.cameras import Intrinsics

    gt = json.loads((scene_dir / "gt.json").read_text())
    intr = Intrinsics.from_dict(gt["intrinsics"])
    c2w = np.asarray(gt["c2w"], float).reshape(-1, 4, 4)
    seen = np.zeros(len(samples), bool)
    for i in indices:
        depth = np.load(scene_dir / "depth" / f"{i:05d}.npy")
        w2c = np.linalg.inv(c2w[i])
        cam = samples @ w2c[:3, :3].T + w2c[:3, 3]
        z = cam[:, 2]
        front = z > 1e-6
        u = np.floor(cam[:, 0] / np.where(front, z, 1) * intr.fx + intr.cx).astype(np.int64)
        v = np.floor(cam[:, 1] / np.where(front, z, 1) * intr.fy + intr.cy).astype(np.int64)
        inside = front & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
        k = np.flatnonzero(inside)
        seen[k[np.abs(depth[v[k], u[k]] - z[k]) < tol]] = True
    return seen


def _raycasting_scene(vertices: np.ndarray, faces: np.ndarray):
    from cloudstudio.io.cameras import import_open3d

    o3d = import_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(faces, np.uint32)))
    return scene, o3d


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact unsigned distance (N,) from points to a triangle mesh."""
    scene, o3d = _raycasting_scene(vertices, faces)
    return scene.compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy().astype(np.float64)


def compare(rec_samples: np.ndarray, to_rec, gt_mesh, gt_samples: np.ndarray, visible: np.ndarray,
            threshold: float) -> dict:
    """Metrics of the module docstring; ``to_rec(points) -> distances to the reconstruction``."""
    acc = distance_to_mesh(rec_samples, gt_mesh.vertices, gt_mesh.faces)
    comp = to_rec(gt_samples)
    return {"chamfer_m": float((acc.mean() + comp[visible].mean()) / 2),
            "accuracy": float((acc < threshold).mean()),
            "completeness": float((comp[visible] < threshold).mean()),
            "chamfer_all_m": float((acc.mean() + comp.mean()) / 2),
            "completeness_all": float((comp < threshold).mean()),
            "accuracy_mean_m": float(acc.mean()), "completeness_mean_m": float(comp[visible].mean())}


def evaluate_cloud(points: np.ndarray, gt_mesh, gt_samples, visible, threshold: float = THRESHOLD) -> dict:
    from scipy.spatial import cKDTree

    if len(points) == 0:
        return {"chamfer_m": float("inf"), "accuracy": 0.0, "completeness": 0.0}
    tree = cKDTree(points)
    return compare(np.asarray(points, float), lambda q: tree.query(q)[0], gt_mesh, gt_samples, visible, threshold)


def evaluate_mesh(vertices: np.ndarray, faces: np.ndarray, gt_mesh, gt_samples, visible,
                  threshold: float = THRESHOLD, n: int = N_SAMPLES) -> dict:
    import trimesh

    if len(faces) == 0:
        return {"chamfer_m": float("inf"), "accuracy": 0.0, "completeness": 0.0}
    rec = trimesh.Trimesh(vertices, faces, process=False)
    samples, _ = trimesh.sample.sample_surface(rec, n, seed=1)
    return compare(samples, lambda q: distance_to_mesh(q, vertices, faces), gt_mesh, gt_samples, visible,
                   threshold)


# ------------------------------------------------------------------------------ the suite
def gt_depth_views(scene_dir: Path, cameras: list, indices: list[int]):
    """RGBDViews of the ground-truth depth (z -> ray distance) at full resolution: the oracle
    that separates the bake pipeline's error from the radiance field's."""
    import cv2
    from cloudstudio.io.geometry import z_to_distance
    from cloudstudio.nerf.bake import RGBDView

    out = []
    for (intr, c2w), i in zip(cameras, indices):
        z = np.load(scene_dir / "depth" / f"{i:05d}.npy").astype(np.float64)
        rgb = np.ascontiguousarray(cv2.imread(str(scene_dir / "images" / f"{i:05d}.png"))[..., ::-1])
        out.append(RGBDView(rgb, z_to_distance(z, intr), (z > 0).astype(np.float32), intr, c2w))
    return out


def _bake_all(project: Path, args: argparse.Namespace, gt: dict):
    """-> {source: (views, render seconds)}: the field's renders and, with --oracle, GT depth."""
    from cloudstudio.nerf.export import ExportSettings, load_trained, project_cameras, render_export_views

    idx = list(gt["train_indices"])
    if args.views and 0 < args.views < len(idx):
        idx = [idx[k] for k in np.linspace(0, len(idx) - 1, args.views).round().astype(int)]
    t0 = time.perf_counter()
    tm = load_trained(project)
    cams = project_cameras(project, args.views or None)
    views, scale, voxel = render_export_views(tm, cams, ExportSettings(views=args.views, scale=args.scale,
                                                                       voxel=args.voxel,
                                                                       footprint_voxels=args.footprint_voxels))
    args.voxel, args.render_scale = voxel, scale
    sources = {"field": (views, time.perf_counter() - t0)}
    if args.oracle:
        sources["gt-depth"] = (gt_depth_views(project, cams, idx), 0.0)
    return sources


def main(args: argparse.Namespace) -> int:
    import trimesh
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.nerf.bake import cloud_from_views, mesh_from_views

    project = Path(args.project)
    if args.object is not None:
        return _bench_object(project, args)
    gt_mesh = load_gt_mesh(project)
    gt = json.loads((project / "gt.json").read_text())
    gt_samples, _ = trimesh.sample.sample_surface(gt_mesh, N_SAMPLES, seed=0)
    visible = visible_samples(gt_samples, project, gt["train_indices"], args.threshold)
    result = {"scene": args.scene, "project": str(project), "threshold_m": args.threshold,
              "gt": {"samples": len(gt_samples), "visible_fraction": float(visible.mean()),
                     "area_m2": float(gt_mesh.area)},
              "settings": {"views": args.views, "scale": args.scale, "voxel": args.voxel},
              "loadavg_before": Path("/proc/loadavg").read_text().split()[:3]}
    for source, (views, render_s) in _bake_all(project, args, gt).items():
        result.setdefault("render_seconds", {})[source] = round(render_s, 2)
        for what in (("mesh", "pointcloud") if args.what == "both" else (args.what,)):
            t0 = time.perf_counter()
            if what == "mesh":
                baked = mesh_from_views(views, 0.9, args.voxel)
                bake_s = time.perf_counter() - t0
                r = evaluate_mesh(baked.vertices, baked.faces, gt_mesh, gt_samples, visible, args.threshold)
                r.update(count=len(baked.faces), watertight=bool(baked.watertight))
            else:
                baked = cloud_from_views(views, 0.9, args.voxel)
                bake_s = time.perf_counter() - t0
                r = evaluate_cloud(baked.points, gt_mesh, gt_samples, visible, args.threshold)
                r.update(count=len(baked.points))
            r.update(seconds=round(render_s + bake_s, 2), bake_seconds=round(bake_s, 2), voxel_m=float(baked.voxel))
            result[what if source == "field" else f"{what}-{source}"] = r
            if args.out and source == "field":
                _write(baked, what, Path(args.out))
    if args.proxy_views:
        result["proxy"] = _proxy(project, args, gt_mesh, gt_samples, visible)
    result["loadavg_after"] = Path("/proc/loadavg").read_text().split()[:3]
    result["settings"]["render_scale"] = getattr(args, "render_scale", args.scale)
    result["settings"]["footprint_voxels"] = args.footprint_voxels
    _print_table(result)
    from cloudstudio.bench.machine_record import with_machine
    atomic_write_json(args.json, with_machine(result))
    return 0


def _proxy(project: Path, args: argparse.Namespace, gt_mesh, gt_samples, visible) -> dict:
    """The editor's live proxy: bake_point_cloud at a low scale over a few views, timed whole."""
    from cloudstudio.nerf.bake import bake_point_cloud
    from cloudstudio.nerf.export import load_trained, project_cameras

    tm = load_trained(project)
    cams = project_cameras(project, args.proxy_views)
    t0 = time.perf_counter()
    cloud = bake_point_cloud(tm, cams, scale=args.proxy_scale)
    seconds = time.perf_counter() - t0
    r = evaluate_cloud(cloud.points, gt_mesh, gt_samples, visible, args.threshold)
    r.update(count=len(cloud), seconds=round(seconds, 2), views=len(cams), scale=args.proxy_scale,
             voxel_m=float(cloud.voxel))
    return r


def _bench_object(project: Path, args: argparse.Namespace) -> int:
    """One labelled object's exports against the ground-truth object mesh they lie closest to."""
    import trimesh
    from cloudstudio.io.atomic import atomic_write_json
    from cloudstudio.nerf.export import ExportSettings
    from cloudstudio.segmentation.object_export import bake_object

    gt = json.loads((project / "gt.json").read_text())
    settings = ExportSettings(views=args.views, scale=args.scale, voxel=args.voxel)
    result = {"scene": args.scene, "project": str(project), "object": args.object, "threshold_m": args.threshold,
              "settings": {"views": args.views, "scale": args.scale, "voxel": args.voxel},
              "loadavg_before": Path("/proc/loadavg").read_text().split()[:3]}
    for what in (("mesh", "pointcloud") if args.what == "both" else (args.what,)):
        t0 = time.perf_counter()
        baked = bake_object(project, args.object, what, settings)
        seconds = time.perf_counter() - t0
        pts = baked.vertices if what == "mesh" else baked.points
        meshes = [(o, trimesh.load(project / o["mesh"], process=False, force="mesh")) for o in gt["objects"]]
        near = [np.mean(distance_to_mesh(pts[:: max(1, len(pts) // 5000)], m.vertices, m.faces) < args.threshold)
                for _, m in meshes]
        obj, mesh = meshes[int(np.argmax(near))]
        samples, _ = trimesh.sample.sample_surface(mesh, 50_000, seed=0)
        visible = visible_samples(samples, project, gt["train_indices"], args.threshold)
        if what == "mesh":
            r = evaluate_mesh(baked.vertices, baked.faces, mesh, samples, visible, args.threshold, n=50_000)
            r.update(count=len(baked.faces), watertight=bool(baked.watertight))
        else:
            r = evaluate_cloud(baked.points, mesh, samples, visible, args.threshold)
            r.update(count=len(baked.points))
        r.update(seconds=round(seconds, 2), voxel_m=float(baked.voxel), gt_object=obj["name"],
                 gt_visible_fraction=float(visible.mean()))
        result[what] = r
    _print_table({**result, "gt": {"visible_fraction": float(visible.mean())}})
    from cloudstudio.bench.machine_record import with_machine
    atomic_write_json(args.json, with_machine(result))
    return 0


def _write(baked, what: str, out: Path) -> None:
    from cloudstudio.io.export import write_mesh, write_point_cloud

    out.mkdir(parents=True, exist_ok=True)
    if what == "mesh":
        write_mesh(out / "scene-mesh.ply", baked.vertices, baked.faces, baked.vertex_colors)
    else:
        write_point_cloud(out / "scene-pointcloud.ply", baked.points, baked.colors, baked.normals)


def _print_table(r: dict) -> None:
    t = r["threshold_m"] * 100
    print(f"\nexport vs ground truth ({r['scene']}; GT samples seen by a training view: "
          f"{r['gt']['visible_fraction']:.1%})")
    print(f"{'export':<19} {'chamfer cm':>10} {f'acc@{t:g}cm':>10} {f'comp@{t:g}cm':>11} "
          f"{'comp(all)':>10} {'count':>9} {'seconds':>8}")
    for what in ("mesh", "pointcloud", "mesh-gt-depth", "pointcloud-gt-depth", "proxy"):
        if what in r:
            m = r[what]
            print(f"{what:<19} {m['chamfer_m'] * 100:>10.2f} {m['accuracy']:>10.3f} {m['completeness']:>11.3f} "
                  f"{m.get('completeness_all', 0):>10.3f} {m['count']:>9d} {m['seconds']:>8.1f}")
