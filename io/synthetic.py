"""Ground-truth synthetic scenes: camera paths, pyrender rendering, edits, scene folders.

Rooms come from :mod:`cloudstudio.io.synthetic_room` (geometry, furniture, textures; world metres,
+z up, floor z = 0). Poses here use the internal convention of :mod:`cloudstudio.io.cameras`:
c2w (4, 4) float64, OpenCV camera axes (+x right, +y down, +z forward), pixel (0, 0) = top-left
corner of the top-left pixel.

Rendering (pyrender 0.1.45 offscreen, EGL), two passes per view, both deterministic:
- colour: unlit (``RenderFlags.FLAT``) texture x baked per-vertex lighting, 4x MSAA on edges;
- labels + depth: ``RenderFlags.SEG``, which pyrender draws with multisampling disabled, so each
  pixel holds the exact value of the surface under its centre: colour encodes
  (instance & 255, instance >> 8, semantic class) and depth is the z-depth (metres along camera +z)
  at the pixel centre, 0 where nothing was hit.

Thread affinity: any thread; each render call creates, uses and releases its own EGL context on
the calling thread, so a generator from :func:`iter_render` must be consumed on one thread.

Scene folder written by :func:`write_scene` (frame i everywhere is video frame i)::

    images/00000.png       RGB uint8
    depth/00000.npy        (H, W) float32 metres, z-depth, 0 = no hit
    instance/00000.png     uint16, 0 = stuff/void, k >= 1 = object id
    semantic/00000.png     uint8 class ids (synthetic_room.CLASSES)
    video.mp4              all frames in order, OpenCV 'mp4v' (H.264 cannot be encoded here)
    transforms.json        nerfstudio: OpenGL-axes c2w, fl_x fl_y cx cy w h, frames[].file_path
                           "images/00000.png"; split in "train_filenames" / "val_filenames" /
                           "test_filenames" (val = test), the keys nerfstudio's dataparser reads
    gt.json                see :func:`_gt_json` (intrinsics, "c2w" (N, 4, 4) internal convention,
                           classes, objects with world-space mesh files, the room spec)
    meshes/object_01.ply   one per object, WORLD coordinates; meshes/stuff.ply floor+walls+ceiling
    points3D.ply           ~60k coloured ground-truth surface points back-projected from the
                           training views' depth (transforms.json "ply_file_path")
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.geometry import backproject
from cloudstudio.io.synthetic_layouts import make_room, make_room_spec
from cloudstudio.io.synthetic_room import (CLASSES, LAYOUTS, Room, RoomObject, RoomSpec, build_room,
                                           mesh_from_trimesh)

__all__ = ["CLASSES", "LAYOUTS", "Room", "RoomSpec", "make_room", "make_room_spec", "build_room",
           "default_intrinsics", "look_at", "camera_path", "RenderedViews", "iter_render", "render_views",
           "Remove", "Move", "Add", "apply_edit", "render_edited", "SceneConfig", "SceneFiles",
           "named_scene", "room_from_gt", "write_scene"]

ZNEAR, ZFAR = 0.05, 50.0  # 24-bit depth: z-resolution ~ z^2 * 1.2e-6 m, 3e-5 m at 5 m


# ---------------------------------------------------------------- cameras

def default_intrinsics(width: int, height: int, hfov_deg: float = 70.0) -> Intrinsics:
    """Square-pixel pinhole with the principal point at the image centre (a phone's main camera)."""
    f = width / 2 / math.tan(math.radians(hfov_deg) / 2)
    return Intrinsics(width, height, f, f, width / 2, height / 2)


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) c2w at ``eye`` looking at ``target`` with world +z up (OpenCV axes, no roll)."""
    f = target - eye
    f = f / np.linalg.norm(f)
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, np.cross(f, right), f], 1)
    T[:3, 3] = eye
    return T


def _clear(room: Room, pos: np.ndarray, clearance: float = 0.35, wall: float = 0.5) -> bool:
    """True when every position (N, 3) is ``clearance`` from each object box, ``wall`` from walls."""
    s = room.spec
    if np.any(np.abs(pos[:, 0]) > s.width / 2 - wall) or np.any(np.abs(pos[:, 1]) > s.depth / 2 - wall):
        return False
    if np.any(pos[:, 2] > s.height - wall):
        return False
    for o in room.objects:
        lo, hi = o.aabb()
        d = np.linalg.norm(np.maximum(0.0, np.maximum(lo - pos, pos - hi)), axis=1)
        if d.min() < clearance:
            return False
    return True


def camera_path(room: Room, n: int, kind: str = "walk", seed: int = 0, eye_height: float = 1.5,
                jitter_m: float = 0.012, jitter_deg: float = 0.6) -> np.ndarray:
    """(n, 4, 4) hand-held-like c2w along one closed loop inside ``room``.

    walk: the largest ellipse (a fraction of the room's half sizes) that keeps 0.35 m from every
    object and 0.5 m from the walls, looking inward at a point ahead on a small inner ellipse at
    0.75 m height (a person filming while walking round the room). orbit: a circle around the room
    centre looking at (0, 0, 0.6). Both add a smooth bob/sway closed over the loop and per-frame
    jitter (``jitter_m`` per axis, ``jitter_deg`` per rotation axis), seeded by ``seed``.
    """
    if kind not in ("walk", "orbit"):
        raise ValueError(f"camera path kind must be 'walk' or 'orbit', not {kind!r}")
    rng = np.random.default_rng([seed, 11])
    t = rng.uniform(0, 2 * math.pi) + 2 * math.pi * np.arange(n) / n
    # integer cycles per loop so the wobble closes with the loop
    wob = sum(a * np.sin(k * t[:, None] + rng.uniform(0, 2 * math.pi, 3))
              for k, a in ((3, 0.03), (7, 0.012)))
    W, D = room.spec.width / 2, room.spec.depth / 2
    for s in np.arange(0.85, 0.2, -0.025):
        a, b = (s * W, s * D) if kind == "walk" else (s * min(W, D),) * 2
        pos = np.stack([a * np.cos(t), b * np.sin(t), np.full(n, eye_height)], 1) + wob
        if (kind == "walk" or s <= 0.7) and _clear(room, pos):
            break
    else:
        raise RuntimeError(f"no collision-free {kind} path in room layout {room.spec.layout!r}")
    if kind == "walk":
        tgt = np.stack([0.3 * a * np.cos(t + 0.7), 0.3 * b * np.sin(t + 0.7), np.full(n, 0.75)], 1)
    else:
        tgt = np.array([0.0, 0.0, 0.6]) + 0.5 * wob
    from scipy.spatial.transform import Rotation

    out = np.empty((n, 4, 4))
    shake = Rotation.from_rotvec(rng.normal(0, math.radians(jitter_deg), (n, 3))).as_matrix()
    pos = pos + rng.normal(0, jitter_m, (n, 3))
    for i in range(n):
        out[i] = look_at(pos[i], tgt[i])
        out[i, :3, :3] = out[i, :3, :3] @ shake[i]
    return out


# ---------------------------------------------------------------- rendering

@dataclass
class RenderedViews:
    """rgb (N, H, W, 3) uint8; depth (N, H, W) float32 metres z-depth (0 = no hit);
    instance (N, H, W) uint16 (0 = stuff/void); semantic (N, H, W) uint8 class ids."""

    rgb: np.ndarray
    depth: np.ndarray
    instance: np.ndarray
    semantic: np.ndarray


def _primitive(pyrender, obj: RoomObject):
    m = obj.mesh
    tex = pyrender.Texture(source=m.texture, source_channels="RGB", sampler=pyrender.Sampler())
    mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], baseColorTexture=tex,
                                             metallicFactor=0.0, roughnessFactor=1.0, doubleSided=False)
    return pyrender.Primitive(positions=m.positions, normals=m.normals, texcoord_0=m.uv,
                              color_0=obj.vertex_shade(), indices=m.faces, material=mat)


def _scene(room: Room):
    """-> (pyrender.Scene, camera node, seg colour map) for ``room``."""
    from cloudstudio.io.cameras import import_pyrender

    pyrender = import_pyrender()
    scene = pyrender.Scene(bg_color=[0.0, 0.0, 0.0, 1.0], ambient_light=[1.0, 1.0, 1.0])
    seg = {}
    for obj in room.everything():
        node = scene.add(pyrender.Mesh([_primitive(pyrender, obj)]), pose=obj.pose, name=obj.name)
        seg[node] = np.array([obj.id & 255, obj.id >> 8, obj.cls], np.uint8)
    return scene, seg


def iter_render(room: Room, c2w: np.ndarray, intr: Intrinsics
                ) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Yield (rgb (H,W,3) uint8, depth (H,W) float32, instance uint16, semantic uint8) per pose."""
    from cloudstudio.io.cameras import c2w_to_pyrender_pose, import_pyrender, pyrender_camera

    pyrender = import_pyrender()
    c2w = np.asarray(c2w, float).reshape(-1, 4, 4)
    scene, seg = _scene(room)
    cam = scene.add(pyrender_camera(intr, ZNEAR, ZFAR), pose=np.eye(4))
    r = pyrender.OffscreenRenderer(intr.width, intr.height)
    try:
        for T in c2w:
            scene.set_pose(cam, c2w_to_pyrender_pose(T))
            rgb, _ = r.render(scene, flags=pyrender.RenderFlags.FLAT)
            lab, depth = r.render(scene, flags=pyrender.RenderFlags.SEG, seg_node_map=seg)
            inst = lab[..., 0].astype(np.uint16) | (lab[..., 1].astype(np.uint16) << 8)
            yield rgb.copy(), depth.astype(np.float32), inst, lab[..., 2].copy()
    finally:
        r.delete()


def render_views(room: Room, c2w: np.ndarray, intr: Intrinsics) -> RenderedViews:
    """Render every pose of ``c2w`` (N, 4, 4) (or one (4, 4)) with pinhole ``intr``."""
    frames = list(iter_render(room, c2w, intr))
    return RenderedViews(*(np.stack([f[k] for f in frames]) for k in range(4)))


# ---------------------------------------------------------------- edits

@dataclass(frozen=True)
class Remove:
    """Delete object ``object_id``."""

    object_id: int


@dataclass(frozen=True)
class Move:
    """Apply the world-space rigid transform ``T`` (4, 4) to object ``object_id``:
    new pose = T @ old pose (so T = translation by (dx, dy, 0) slides it along the floor)."""

    object_id: int
    T: np.ndarray


@dataclass(frozen=True)
class Add:
    """Insert ``mesh`` (trimesh.Trimesh, its own frame, metres) at world pose ``T`` (4, 4) as a new
    object of ``semantic_class``; it gets id max(existing) + 1. Vertex colours are used when the
    mesh has them, otherwise it gets a procedural texture projected along each face's axis."""

    mesh: object
    T: np.ndarray
    semantic_class: int
    name: str = "added"


def apply_edit(room: Room, edit: "Remove | Move | Add | Sequence") -> Room:
    """-> a new Room with ``edit`` (or a sequence of edits, in order) applied; ``room`` is unchanged."""
    if isinstance(edit, (list, tuple)):
        for e in edit:
            room = apply_edit(room, e)
        return room
    if isinstance(edit, Remove):
        room.object(edit.object_id)  # KeyError naming the valid ids
        return room.with_objects([o for o in room.objects if o.id != edit.object_id])
    if isinstance(edit, Move):
        T = np.asarray(edit.T, float)
        room.object(edit.object_id)
        return room.with_objects([replace(o, pose=T @ o.pose) if o.id == edit.object_id else o
                                  for o in room.objects])
    if isinstance(edit, Add):
        new_id = max(room.object_ids(), default=0) + 1
        mesh = mesh_from_trimesh(edit.mesh, room.spec.seed, new_id, room.spec.texels_per_m)
        obj = RoomObject(new_id, int(edit.semantic_class), edit.name, np.asarray(edit.T, float), mesh)
        return room.with_objects(room.objects + [obj])
    raise TypeError(f"unknown edit {edit!r}; use Remove, Move or Add")


def render_edited(room: Room, c2w: np.ndarray, intr: Intrinsics, edit) -> RenderedViews:
    """render_views of the room after ``edit`` (Remove / Move / Add, or a list of them)."""
    return render_views(apply_edit(room, edit), c2w, intr)


# ---------------------------------------------------------------- scene folders

@dataclass(frozen=True)
class SceneConfig:
    """What :func:`write_scene` renders: a room (layout + seed, or an explicit spec) and a capture."""

    name: str
    layout: str = "living"
    seed: int = 0
    n_views: int = 60
    width: int = 320
    height: int = 240
    path: str = "walk"
    holdout_every: int = 8  # frame i is a test view when i % holdout_every == 0; 0 = none
    hfov_deg: float = 70.0
    fps: float = 10.0
    spec: RoomSpec | None = None

    def room_spec(self) -> RoomSpec:
        return self.spec if self.spec is not None else make_room_spec(self.seed, self.layout)


@dataclass(frozen=True)
class SceneFiles:
    """Paths of a written scene folder (see the module docstring for the layout)."""

    root: Path
    transforms: Path
    gt: Path
    video: Path
    images: list[Path]
    train_indices: list[int] = field(default_factory=list)
    test_indices: list[int] = field(default_factory=list)
    seconds: float = 0.0


def named_scene(name: str) -> SceneConfig:
    """Capture settings of a named scene: "demo" (living room seed 0, 90 views, 640x480, walk,
    every 10th held out), "bench-room" (living seed 1, 100 views, 320x240, walk, every 5th held
    out) or "room-<layout>-<seed>" (60 views, 320x240, walk for living/bedroom/empty, orbit for
    the object-centred layouts, every 8th held out)."""
    from cloudstudio.io.errors import InputError

    if name == "demo":
        return SceneConfig("demo", "living", 0, 90, 640, 480, "walk", 10)
    if name == "bench-room":
        return SceneConfig("bench-room", "living", 1, 100, 320, 240, "walk", 5)
    m = re.fullmatch(r"room-([a-z_]+)-(\d+)", name)
    if m and m.group(1) in LAYOUTS:
        lay = m.group(1)
        kind = "walk" if lay in ("living", "bedroom", "empty") else "orbit"
        return SceneConfig(name, lay, int(m.group(2)), path=kind)
    raise InputError(f"Unknown synthetic scene '{name}'.",
                     f"Use demo, bench-room or room-<layout>-<seed> with layout one of {', '.join(LAYOUTS)}.")


def room_from_gt(gt_json: Path | str) -> Room:
    """Rebuild the exact Room a scene folder was rendered from (e.g. to render its edits)."""
    gt = json.loads(Path(gt_json).read_text())
    return build_room(RoomSpec.from_dict(gt["room"]))


def _gt_json(cfg: SceneConfig, room: Room, intr: Intrinsics, c2w: np.ndarray, test: list[int]) -> dict:
    """gt.json: {format, version, scene, room (RoomSpec dict), convention, intrinsics
    (Intrinsics.to_dict), depth_units, fps, classes {"id": name}, c2w (N, 4, 4) internal
    convention, frames [{index, image, depth, instance, semantic, split}], train_indices,
    test_indices, objects [{id, class, class_name, name, mesh (world coords), transform (local to
    world (4, 4)), aabb [[min xyz], [max xyz]] world}], stuff [{name, class}], stuff_mesh}."""
    n = len(c2w)
    frames = [{"index": i, "image": f"images/{i:05d}.png", "depth": f"depth/{i:05d}.npy",
               "instance": f"instance/{i:05d}.png", "semantic": f"semantic/{i:05d}.png",
               "split": "test" if i in test else "train"} for i in range(n)]
    objects = [{"id": o.id, "class": o.cls, "class_name": CLASSES[o.cls], "name": o.name,
                "mesh": f"meshes/object_{o.id:02d}.ply", "transform": o.pose.tolist(),
                "aabb": o.aabb().tolist()} for o in room.objects]
    return {"format": "cloudstudio-synthetic", "version": 1, "scene": cfg.name, "room": room.spec.to_dict(),
            "convention": "c2w camera-to-world, OpenCV camera axes (+x right, +y down, +z forward), "
                          "world metres with +z up, pixel (0,0) = top-left corner of the top-left pixel",
            "intrinsics": intr.to_dict(), "depth_units": "metres, z-depth along camera +z, 0 = no hit",
            "fps": cfg.fps, "classes": {str(k): v for k, v in CLASSES.items()}, "c2w": c2w.tolist(),
            "frames": frames, "train_indices": [i for i in range(n) if i not in test], "test_indices": test,
            "objects": objects, "stuff": [{"name": s.name, "class": s.cls} for s in room.stuff],
            "stuff_mesh": "meshes/stuff.ply"}


def _transforms_json(intr: Intrinsics, c2w: np.ndarray, test: list[int]) -> dict:
    from cloudstudio.io.cameras import opencv_to_opengl

    files = [f"images/{i:05d}.png" for i in range(len(c2w))]
    gl = opencv_to_opengl(c2w)
    tests = [files[i] for i in test]
    return {"camera_model": "OPENCV", "fl_x": intr.fx, "fl_y": intr.fy, "cx": intr.cx, "cy": intr.cy,
            "w": intr.width, "h": intr.height, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0,
            "frames": [{"file_path": f, "transform_matrix": T.tolist()} for f, T in zip(files, gl)],
            "train_filenames": [f for i, f in enumerate(files) if i not in test],
            "val_filenames": tests, "test_filenames": tests, "up": [0.0, 0.0, 1.0],
            "ply_file_path": "points3D.ply"}


def _resolve(scene: "str | SceneConfig | RoomSpec", overrides: dict) -> SceneConfig:
    if isinstance(scene, str):
        cfg = named_scene(scene)
    elif isinstance(scene, RoomSpec):  # the capture of the matching "room-<layout>-<seed>"
        cfg = replace(named_scene(f"room-{scene.layout}-{scene.seed}"), spec=scene)
    else:
        cfg = scene
    return replace(cfg, **{k: v for k, v in overrides.items() if v is not None})


def _write_frames(tmp: Path, room: Room, c2w: np.ndarray, intr: Intrinsics, cfg: SceneConfig,
                  test: list[int], progress: Callable[[int, int], None] | None) -> None:
    """Render and write images/ depth/ instance/ semantic/ video.mp4 and points3D.ply into ``tmp``."""
    import cv2
    import trimesh

    for sub in ("images", "depth", "instance", "semantic"):
        (tmp / sub).mkdir()
    video = cv2.VideoWriter(str(tmp / "video.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), cfg.fps,
                            (intr.width, intr.height))
    if not video.isOpened():
        raise RuntimeError("OpenCV cannot open an mp4v VideoWriter (FFmpeg backend missing?)")
    n_train = max(1, len(c2w) - len(test))
    stride = max(1, round(math.sqrt(intr.width * intr.height * n_train / 60000)))  # ~60k points
    grid = (slice(stride // 2, None, stride),) * 2  # the pixels backproject(..., stride) samples
    points, colors = [], []
    try:
        for i, (rgb, depth, inst, sem) in enumerate(iter_render(room, c2w, intr)):
            if i not in test:  # ground-truth surface samples for initialisation / bounds
                points.append(backproject(depth, intr, c2w[i], stride))
                colors.append(rgb[grid][depth[grid] > 0])
            bgr = np.ascontiguousarray(rgb[..., ::-1])
            cv2.imwrite(str(tmp / "images" / f"{i:05d}.png"), bgr)
            np.save(tmp / "depth" / f"{i:05d}.npy", depth)
            cv2.imwrite(str(tmp / "instance" / f"{i:05d}.png"), inst)
            cv2.imwrite(str(tmp / "semantic" / f"{i:05d}.png"), sem)
            video.write(bgr)
            if progress is not None:
                progress(i + 1, len(c2w))
    finally:
        video.release()
    if points:
        trimesh.PointCloud(np.concatenate(points), np.concatenate(colors)).export(tmp / "points3D.ply")


def write_scene(out_dir: Path | str, scene: "str | SceneConfig | RoomSpec" = "demo", *,
                n_views: int | None = None, width: int | None = None, height: int | None = None,
                holdout_every: int | None = None, path: str | None = None,
                progress: Callable[[int, int], None] | None = None, overwrite: bool = False) -> SceneFiles:
    """Render ``scene`` (a named_scene name, a SceneConfig or a RoomSpec) into ``out_dir``.

    Keyword arguments override the scene's capture settings. The folder is built under a
    temporary sibling and renamed into place when complete. An existing empty ``out_dir`` is
    replaced; a non-empty one only with ``overwrite``. ``progress(done, total)`` is called after
    each rendered frame, on the calling thread.
    """
    import time

    import trimesh

    from cloudstudio.io.atomic import atomic_dir, atomic_write_json
    from cloudstudio.io.errors import InputError

    t0 = time.perf_counter()
    cfg = _resolve(scene, {"n_views": n_views, "width": width, "height": height,
                           "holdout_every": holdout_every, "path": path})
    out = Path(out_dir).expanduser()
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not overwrite)):
        raise InputError(f"'{out}' already exists and is not an empty folder.",
                         "Choose another output folder, or allow overwriting it.")
    out.parent.mkdir(parents=True, exist_ok=True)
    room = build_room(cfg.room_spec())
    intr = default_intrinsics(cfg.width, cfg.height, cfg.hfov_deg)
    c2w = camera_path(room, cfg.n_views, cfg.path, cfg.seed)
    k = cfg.holdout_every
    test = [i for i in range(cfg.n_views) if k > 0 and i % k == 0]
    with atomic_dir(out, replace=out.exists()) as tmp:
        _write_frames(tmp, room, c2w, intr, cfg, test, progress)
        (tmp / "meshes").mkdir()
        for o in room.objects:
            o.world_trimesh().export(tmp / "meshes" / f"object_{o.id:02d}.ply")
        stuff = trimesh.util.concatenate([s.world_trimesh() for s in room.stuff])
        stuff.export(tmp / "meshes" / "stuff.ply")
        atomic_write_json(tmp / "transforms.json", _transforms_json(intr, c2w, test))
        atomic_write_json(tmp / "gt.json", _gt_json(cfg, room, intr, c2w, test))
    return SceneFiles(out, out / "transforms.json", out / "gt.json", out / "video.mp4",
                      [out / "images" / f"{i:05d}.png" for i in range(cfg.n_views)],
                      [i for i in range(cfg.n_views) if i not in test], test, time.perf_counter() - t0)
