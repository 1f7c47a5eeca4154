"""Labels of a synthetic scene folder made from its exact geometry (gt.json's meshes), for the edit
tests and the edit bench's quick checks: each object keeps its generator id as segment id, the
stuff mesh is split into floor, ceiling and one segment per wall (ids 101 ...). Floor under an
object's footprint is left out, as no camera sees it (so the hole's depth must come from the
floor plane there, as in a real capture)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

STUFF_IDS = {"floor": 101, "ceiling": 102, "wall_south": 103, "wall_north": 104, "wall_west": 105, "wall_east": 106}


def gt_labels(scene_dir: Path | str, voxel: float = 0.03, seed: int = 0):
    """PanopticScene of the scene folder's ground truth (module docstring)."""
    import trimesh
    from cloudstudio.segmentation.label_field import LabelField
    from cloudstudio.segmentation.scene import PanopticScene, Segment, colour_for

    root = Path(scene_dir)
    gt = json.loads((root / "gt.json").read_text())
    per_m2 = 1.0 / voxel**2
    points, ids, segs = [], [], []
    boxes = [np.asarray(o["aabb"]) for o in gt["objects"]]
    for o in gt["objects"]:
        mesh = trimesh.load(root / o["mesh"], process=False)
        p, _ = trimesh.sample.sample_surface(mesh, max(200, int(mesh.area * per_m2)), seed=seed + o["id"])
        points.append(p)
        ids.append(np.full(len(p), o["id"]))
        segs.append(Segment(o["id"], int(o["class"]), o["name"], colour_for(o["id"])))
    stuff = trimesh.load(root / gt["stuff_mesh"], process=False)
    p, _ = trimesh.sample.sample_surface(stuff, int(stuff.area * per_m2), seed=seed)
    lo, hi = p.min(0), p.max(0)
    eps = 1e-3
    name = np.full(len(p), "", object)
    name[p[:, 2] < lo[2] + eps] = "floor"
    name[p[:, 2] > hi[2] - eps] = "ceiling"
    walls = {"wall_south": p[:, 1] < lo[1] + eps, "wall_north": p[:, 1] > hi[1] - eps,
             "wall_west": p[:, 0] < lo[0] + eps, "wall_east": p[:, 0] > hi[0] - eps}
    for wall, sel in walls.items():
        name[sel & (name == "")] = wall
    hidden = np.zeros(len(p), bool)
    for b in boxes:
        hidden |= (name == "floor") & ((p[:, :2] > b[0, :2]) & (p[:, :2] < b[1, :2])).all(1) & (b[0, 2] < 0.01)
    for n, sid in STUFF_IDS.items():
        sel = (name == n) & ~hidden
        points.append(p[sel])
        ids.append(np.full(sel.sum(), sid))
        segs.append(Segment(sid, 1 if n == "floor" else 3 if n == "ceiling" else 2, n, colour_for(sid)))
    field = LabelField(np.concatenate(points), np.concatenate(ids), voxel)
    return PanopticScene(field, segs)


def trained_room(base: Path, scene: str = "room-living-1", views: int = 14, size: tuple[int, int] = (64, 48),
                 steps: int = 100, rays: int = 128) -> tuple[Path, Path]:
    """(scene folder, project) of a small synthetic room with a tiny field and exact labels. The
    field is depth-nerfacto with the generator's DENSE depth as its depth targets (every pixel,
    not the sparse points), so its geometry (the objects' density) is in place after a few
    dozen steps, which a test can afford; the labels are ``gt_labels``."""
    import numpy as np
    import torch
    from cloudstudio.io.geometry import z_to_distance
    from cloudstudio.io.importer import import_dataset
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.training import build_trainer

    from helpers.training import tiny_config

    files = write_scene(Path(base) / "scene", scene, n_views=views, width=size[0], height=size[1])
    proj = import_dataset(files.transforms, Path(base) / "proj", triangulate=False)
    cfg = tiny_config(max_steps=steps, method="depth-nerfacto")
    cfg.model.train_num_rays_per_batch = rays
    trainer = build_trainer(proj, cfg, plan=None)
    data = trainer.train_data
    dense = [z_to_distance(np.load(files.root / "depth" / f"{i:05d}.npy"), data.intrinsics[k]).reshape(-1)
             for k, i in enumerate(data.indices)]
    data.depth = torch.from_numpy(np.concatenate(dense) * data.scale).float()
    trainer.run()
    gt_labels(files.root).save(proj)
    return files.root, proj
