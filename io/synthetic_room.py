"""Parametric ground-truth rooms: geometry, furniture and procedural textures.

World frame: metres, +z up, the floor is z = 0, the room spans x in [-W/2, W/2],
y in [-D/2, D/2], z in [0, H]. Every piece of furniture is one *instance* (id 1..K) built from
primitive boxes and (truncated) cylinders in its own local frame (origin on the floor at the
centre of its footprint, local +y = its front); ``RoomObject.pose`` (4, 4) maps local to world.
Stuff (floor, 4 walls, ceiling) has instance id 0 and its own semantic class.

Textures: each object has one texture atlas in which every face (box side, cylinder side, cap)
owns a private rectangle at a fixed density (``RoomSpec.texels_per_m``), so no pattern repeats
anywhere in the room (repeats would give SfM false matches) and feature density is the same on
every surface. Content is multi-octave value noise plus random blobs, strokes and checker patches
drawn with OpenCV -- written here because no library makes SIFT-rich, seedable, tile-free
textures. Lighting is baked per vertex (``shade``) from two fixed directions, so rendering is
unlit (pyrender FLAT) and view-independent: exactly what SfM and a radiance field assume.

Everything is deterministic in ``RoomSpec.seed``: the same spec gives the same bytes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

from cloudstudio.io.synthetic_textures import PX_PER_M, procedural_texture

CLASSES: dict[int, str] = {0: "void", 1: "floor", 2: "wall", 3: "ceiling", 4: "table", 5: "chair",
                           6: "sofa", 7: "shelf", 8: "lamp", 9: "object"}
CLASS_IDS: dict[str, int] = {name: i for i, name in CLASSES.items()}
LAYOUTS = ("living", "bedroom", "touching", "table_top", "chair_under_table", "shelf_wall", "empty")
KIND_CLASS = {"table": 4, "chair": 5, "sofa": 6, "shelf": 7, "lamp": 8, "box": 9, "cup": 9}
_LIGHTS = ((np.array([0.35, 0.45, 0.82]), 0.32), (np.array([-0.6, -0.7, 0.38]), 0.16))
_AMBIENT = 0.55


@dataclass(frozen=True)
class Part:
    """A primitive in the object's local frame. box: ``centre`` and full ``size`` (sx, sy, sz);
    cyl: ``centre`` is the bottom centre and ``size`` = (r_bottom, r_top, height)."""

    kind: str
    centre: tuple[float, float, float]
    size: tuple[float, float, float]

    def aabb(self) -> np.ndarray:
        c = np.asarray(self.centre, float)
        if self.kind == "box":
            half = np.asarray(self.size, float) / 2
            return np.stack([c - half, c + half])
        r = max(self.size[0], self.size[1])
        return np.stack([c - [r, r, 0], c + [r, r, self.size[2]]])


@dataclass
class FurnitureItem:
    """One piece of furniture: ``kind`` in KIND_CLASS, placed at (x, y, z) with yaw about +z."""

    kind: str
    name: str
    x: float
    y: float
    yaw_deg: float = 0.0
    z: float = 0.0
    params: dict[str, float] = field(default_factory=dict)

    @property
    def cls(self) -> int:
        return KIND_CLASS[self.kind]

    def pose(self) -> np.ndarray:
        a = math.radians(self.yaw_deg)
        T = np.eye(4)
        T[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
        T[:3, 3] = [self.x, self.y, self.z]
        return T


@dataclass
class RoomSpec:
    """Room size in metres (width along x, depth along y, height along z), seed and furniture."""

    width: float
    depth: float
    height: float
    seed: int
    layout: str = "living"
    items: list[FurnitureItem] = field(default_factory=list)
    texels_per_m: float = PX_PER_M  # texture density; lower it only for fast tests

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RoomSpec":
        items = [FurnitureItem(**it) for it in d.get("items", [])]
        return cls(**{**{k: v for k, v in d.items() if k != "items"}, "items": items})


@dataclass
class ObjectMesh:
    """Render mesh in the object's local frame. positions/normals (V, 3) float32 metres,
    uv (V, 2) float32 texture coordinates, faces (F, 3) int32 (counter-clockwise seen from
    outside), texture (h, w, 3) uint8 RGB, colors (V, 3) float32 albedo multiplier or None."""

    positions: np.ndarray
    normals: np.ndarray
    uv: np.ndarray
    faces: np.ndarray
    texture: np.ndarray
    colors: np.ndarray | None = None


@dataclass
class RoomObject:
    """A renderable thing (id >= 1) or stuff surface (id 0) with semantic class ``cls``."""

    id: int
    cls: int
    name: str
    pose: np.ndarray
    mesh: ObjectMesh
    parts: tuple[Part, ...] = ()

    def world_trimesh(self):
        """-> trimesh.Trimesh in world coordinates, duplicate vertices welded (watertight parts)."""
        import trimesh

        m = trimesh.Trimesh(self.mesh.positions.astype(np.float64), self.mesh.faces, process=False)
        m.merge_vertices(merge_tex=True, merge_norm=True)
        m.apply_transform(self.pose)
        return m

    def aabb(self) -> np.ndarray:
        """(2, 3) world axis-aligned bounding box [min, max]."""
        p = self.mesh.positions.astype(np.float64) @ self.pose[:3, :3].T + self.pose[:3, 3]
        return np.stack([p.min(0), p.max(0)])

    def vertex_shade(self) -> np.ndarray:
        """(V, 4) float32 baked lighting x albedo multiplier (depends on the current pose)."""
        n = self.mesh.normals.astype(np.float64) @ self.pose[:3, :3].T
        s = np.full(len(n), _AMBIENT)
        for d, w in _LIGHTS:
            s += w * np.clip(n @ (d / np.linalg.norm(d)), 0.0, None)
        rgb = np.repeat(np.minimum(s, 1.0)[:, None], 3, 1)
        if self.mesh.colors is not None:
            rgb = rgb * self.mesh.colors
        return np.concatenate([rgb, np.ones((len(n), 1))], 1).astype(np.float32)


@dataclass
class Room:
    """A built room: ``stuff`` (floor, walls, ceiling; id 0) and ``objects`` (ids 1..K)."""

    spec: RoomSpec
    stuff: list[RoomObject]
    objects: list[RoomObject]

    def object(self, object_id: int) -> RoomObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"room has no object with id {object_id}; ids are {self.object_ids()}")

    def object_ids(self) -> list[int]:
        return [o.id for o in self.objects]

    def everything(self) -> list[RoomObject]:
        return self.stuff + self.objects

    def with_objects(self, objects: list[RoomObject]) -> "Room":
        return replace(self, objects=list(objects))


# ---------------------------------------------------------------- charts (textured faces)
# A chart is one flat-textured piece: (positions (n,3), normals (n,3), uv in metres (n,2),
# faces (m,3), extent (eu, ev) metres).

def _quad(origin, U, V):
    o, U, V = (np.asarray(a, float) for a in (origin, U, V))
    n = np.cross(U, V)
    n /= np.linalg.norm(n)
    pos = np.stack([o, o + U, o + U + V, o + V])
    lu, lv = np.linalg.norm(U), np.linalg.norm(V)
    uv = np.array([[0, 0], [lu, 0], [lu, lv], [0, lv]], float)
    return pos, np.tile(n, (4, 1)), uv, np.array([[0, 1, 2], [0, 2, 3]]), (lu, lv)


def _box_charts(centre, size, inward: bool = False):
    c, h = np.asarray(centre, float), np.asarray(size, float) / 2
    charts = []
    for ax in range(3):
        u_ax, v_ax = [(1, 2), (2, 0), (0, 1)][ax]  # e_u x e_v = e_ax (outward for sign +)
        for sign in (1.0, -1.0):
            U, V = np.zeros(3), np.zeros(3)
            U[u_ax], V[v_ax] = 2 * h[u_ax], 2 * h[v_ax]
            if (sign < 0) != inward:  # flip winding so the normal points the wanted way
                U, V = V, U
            o = c.copy()
            o[ax] += sign * h[ax]
            o -= U / 2 + V / 2
            charts.append(_quad(o, U, V))
    return charts


def _cyl_charts(base, r0: float, r1: float, height: float, segments: int = 32):
    b = np.asarray(base, float)
    th = np.linspace(0.0, 2 * math.pi, segments + 1)
    cs, sn = np.cos(th), np.sin(th)
    slant = math.hypot(height, r0 - r1)
    bottom = np.stack([b[0] + r0 * cs, b[1] + r0 * sn, np.full_like(th, b[2])], 1)
    top = np.stack([b[0] + r1 * cs, b[1] + r1 * sn, np.full_like(th, b[2] + height)], 1)
    nz = (r0 - r1) / slant
    nr = height / slant
    nrm = np.stack([nr * cs, nr * sn, np.full_like(th, nz)], 1)
    arc = th * (r0 + r1) / 2
    pos = np.concatenate([bottom, top])
    uv = np.concatenate([np.stack([arc, np.zeros_like(th)], 1), np.stack([arc, np.full_like(th, slant)], 1)])
    i = np.arange(segments)
    k = segments + 1
    faces = np.concatenate([np.stack([i, i + 1, k + i + 1], 1), np.stack([i, k + i + 1, k + i], 1)])
    charts = [(pos, np.concatenate([nrm, nrm]), uv, faces, (arc[-1], slant))]
    for ring, r, up in ((bottom, r0, -1.0), (top, r1, 1.0)):
        if r <= 0:
            continue
        centre = np.array([b[0], b[1], ring[0, 2]])
        p = np.concatenate([centre[None], ring[:-1]])
        fan = np.stack([np.zeros(segments, int), 1 + i, 1 + (i + 1) % segments], 1)
        if up < 0:
            fan = fan[:, ::-1]
        uvc = p[:, :2] - centre[:2] + r
        charts.append((p, np.tile([0, 0, up], (len(p), 1)), uvc, fan, (2 * r, 2 * r)))
    return charts


def _pack(extents_px: list[tuple[int, int]], pad: int = 4) -> tuple[list[tuple[int, int]], int, int]:
    """Shelf-pack rectangles (w, h) -> top-left corners, atlas width (multiple of 4), height."""
    area = sum((w + pad) * (h + pad) for w, h in extents_px)
    W = max(max(w for w, _ in extents_px) + 2 * pad, int(math.sqrt(area) * 1.15))
    W = -(-W // 4) * 4  # RGB rows must stay 4-byte aligned for GL's default unpack alignment
    corners = [(0, 0)] * len(extents_px)
    x = y = row = pad
    row = 0
    for i in sorted(range(len(extents_px)), key=lambda j: -extents_px[j][1]):
        w, h = extents_px[i]
        if x + w + pad > W:
            x, y, row = pad, y + row + pad, 0
        corners[i] = (x, y)
        x, row = x + w + pad, max(row, h)
    return corners, W, y + row + pad


def _mesh_from_charts(charts, rng: np.random.Generator, style: dict[str, float] | None,
                      ppm: float) -> ObjectMesh:
    ext = [(max(2, math.ceil(c[4][0] * ppm)), max(2, math.ceil(c[4][1] * ppm))) for c in charts]
    corners, W, H = _pack(ext)
    pos, nrm, uv, faces, base = [], [], [], [], 0
    for (p, n, uvm, f, _), (ox, oy) in zip(charts, corners):
        px = ox + uvm[:, 0] * ppm
        py = oy + uvm[:, 1] * ppm
        uv.append(np.stack([px / W, 1.0 - py / H], 1))  # pyrender flips rows: v = 1 - row / H
        pos.append(p), nrm.append(n), faces.append(f + base)
        base += len(p)
    tex = procedural_texture(H, W, rng, style, ppm) if style else np.full((4, 4, 3), 128, np.uint8)
    cat = np.concatenate
    return ObjectMesh(cat(pos).astype(np.float32), cat(nrm).astype(np.float32),
                      cat(uv).astype(np.float32), cat(faces).astype(np.int32), tex)


# ---------------------------------------------------------------- textures

def mesh_from_trimesh(mesh, seed: int, object_id: int, ppm: float = PX_PER_M) -> ObjectMesh:
    """Render mesh of a user trimesh (its own frame): unwelded, per-face planar UVs in metres into
    one procedural texture, or its vertex colours when it has them."""
    tri = np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)]  # (F, 3, 3)
    fn = np.asarray(mesh.face_normals, np.float64)
    axis = np.abs(fn).argmax(1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # the two coordinates in the face's plane
    lo = tri.reshape(-1, 3).min(0)
    uvm = np.take_along_axis(tri - lo, keep[:, None, :].repeat(3, 1), 2).reshape(-1, 2)
    size_m = max(float(uvm.max()), 0.05)
    npx = -(-int(size_m * ppm) // 4) * 4
    rng = np.random.default_rng([seed, 5000 + object_id])
    tex = procedural_texture(npx, npx, rng, {"hue": rng.random(), "sat": 0.7, "val": 0.75}, ppm)
    colors = None
    if getattr(mesh.visual, "kind", None) == "vertex":
        vc = np.asarray(mesh.visual.vertex_colors, np.float32)[:, :3] / 255.0
        colors = vc[np.asarray(mesh.faces)].reshape(-1, 3)
        tex = np.full((4, 4, 3), 255, np.uint8)
    uv = np.stack([uvm[:, 0] / size_m, 1.0 - uvm[:, 1] / size_m], 1)
    F = len(tri)
    return ObjectMesh(tri.reshape(-1, 3).astype(np.float32), np.repeat(fn, 3, 0).astype(np.float32),
                      uv.astype(np.float32), np.arange(3 * F, dtype=np.int32).reshape(F, 3), tex, colors)


# ---------------------------------------------------------------- furniture (local frames)

def furniture_parts(item: FurnitureItem) -> list[Part]:
    """Primitive parts of ``item`` in its local frame (origin on the floor, +y its front)."""
    p, k = item.params, item.kind
    if k == "table":
        w, d, h, t, leg = p["w"], p["d"], p["h"], 0.04, 0.06
        lx, ly = w / 2 - leg / 2 - 0.05, d / 2 - leg / 2 - 0.05
        return [Part("box", (0, 0, h - t / 2), (w, d, t))] + _legs(lx, ly, leg, h - t)
    if k == "chair":
        w, d, sh, t, leg = p["w"], p["d"], p["seat_h"], 0.04, 0.04
        back = Part("box", (0, -d / 2 + t / 2, sh + p["back_h"] / 2), (w, t, p["back_h"]))
        seat = Part("box", (0, 0, sh - t / 2), (w, d, t))
        return [seat, back] + _legs(w / 2 - leg / 2, d / 2 - leg / 2, leg, sh - t)
    if k == "sofa":
        w, d, h, sh, aw, bt, ah = p["w"], p["d"], p["h"], 0.42, 0.18, 0.22, 0.62
        arms = [Part("box", (sx * (w / 2 - aw / 2), bt / 2, (sh + ah) / 2), (aw, d - bt, ah - sh))
                for sx in (-1, 1)]
        return [Part("box", (0, 0, sh / 2), (w, d, sh)),
                Part("box", (0, -d / 2 + bt / 2, (sh + h) / 2), (w, bt, h - sh))] + arms
    if k == "shelf":
        return _shelf_parts(p)
    if k == "lamp":
        h = p["h"]
        return [Part("cyl", (0, 0, 0), (0.16, 0.16, 0.03)),
                Part("cyl", (0, 0, 0.03), (0.015, 0.015, h - 0.28)),
                Part("cyl", (0, 0, h - 0.25), (0.22, 0.13, 0.25))]
    if k == "box":
        return [Part("box", (0, 0, p["h"] / 2), (p["w"], p["d"], p["h"]))]
    if k == "cup":
        return [Part("cyl", (0, 0, 0), (p["r"] * 0.85, p["r"], p["h"]))]
    raise ValueError(f"unknown furniture kind {k!r}; known: {sorted(KIND_CLASS)}")


def _legs(lx: float, ly: float, leg: float, h: float) -> list[Part]:
    """Four square legs of side ``leg`` and height ``h`` at (+-lx, +-ly)."""
    return [Part("box", (sx * lx, sy * ly, h / 2), (leg, leg, h)) for sx in (-1, 1) for sy in (-1, 1)]


def _shelf_parts(p: dict[str, float]) -> list[Part]:
    """Book shelf: back at local y = -d/2 (put it against a wall), sides, boards and books."""
    w, d, h, t = p["w"], p["d"], p["h"], 0.03
    rng = np.random.default_rng(int(p.get("books_seed", 0)))
    parts = [Part("box", (0, -d / 2 + 0.005, h / 2), (w, 0.01, h))]
    parts += [Part("box", (sx * (w / 2 - t / 2), 0.005, h / 2), (t, d - 0.01, h)) for sx in (-1, 1)]
    levels = np.linspace(0.08, h - t / 2, 5)
    parts += [Part("box", (0, 0.005, z), (w - 2 * t, d - 0.01, t)) for z in levels]
    for z0, z1 in zip(levels[:-1] + t / 2, levels[1:] - t / 2):
        x = -w / 2 + t + 0.01
        while True:
            bw = float(rng.uniform(0.025, 0.07))
            if x + bw > w / 2 - t - 0.01:
                break
            bh = float(rng.uniform(0.5, 0.9)) * (z1 - z0)
            bd = float(rng.uniform(0.6, 0.85)) * (d - 0.01)
            parts.append(Part("box", (x + bw / 2, -d / 2 + 0.01 + bd / 2, z0 + bh / 2), (bw, bd, bh)))
            x += bw + float(rng.uniform(0.0, 0.04))
    return parts


_STYLE = {1: (0.07, 0.55, 0.62), 2: None, 3: (0.12, 0.06, 0.9)}  # floor, wall (random), ceiling


def _style(rng: np.random.Generator, cls: int, hue: float | None = None) -> dict[str, float]:
    fixed = _STYLE.get(cls)
    if fixed is not None:
        return {"hue": fixed[0] + rng.uniform(-0.03, 0.03), "sat": fixed[1], "val": fixed[2]}
    if cls == 2:
        return {"hue": rng.random(), "sat": rng.uniform(0.2, 0.35), "val": rng.uniform(0.78, 0.9)}
    hue = rng.random() if hue is None else hue
    return {"hue": hue, "sat": rng.uniform(0.45, 0.8), "val": rng.uniform(0.5, 0.8)}


def build_room(spec: RoomSpec, textured: bool = True) -> Room:
    """Geometry and textures of ``spec`` (deterministic: texture streams are seeded per surface).
    ``textured=False`` skips texture synthesis (grey atlases): for geometry-only use."""
    W, D, H = spec.width, spec.depth, spec.height
    x0, y0 = -W / 2, -D / 2
    surfaces = [("floor", 1, _quad((x0, y0, 0), (W, 0, 0), (0, D, 0))),
                ("ceiling", 3, _quad((x0, y0, H), (0, D, 0), (W, 0, 0))),
                ("wall_south", 2, _quad((x0, y0, 0), (0, 0, H), (W, 0, 0))),
                ("wall_north", 2, _quad((-x0, -y0, 0), (0, 0, H), (-W, 0, 0))),
                ("wall_west", 2, _quad((x0, -y0, 0), (0, 0, H), (0, -D, 0))),
                ("wall_east", 2, _quad((-x0, y0, 0), (0, 0, H), (0, D, 0)))]
    stuff = []
    for i, (name, cls, chart) in enumerate(surfaces):
        rng = np.random.default_rng([spec.seed, 100 + i])
        style = _style(rng, cls) if textured else None
        mesh = _mesh_from_charts([chart], rng, style, spec.texels_per_m)
        stuff.append(RoomObject(0, cls, name, np.eye(4), mesh))
    objects = []
    hue0 = np.random.default_rng([spec.seed, 999]).random()
    for k, item in enumerate(spec.items, start=1):
        rng = np.random.default_rng([spec.seed, 1000 + k])
        parts = furniture_parts(item)
        charts = []
        for part in parts:
            if part.kind == "box":
                charts += _box_charts(part.centre, part.size)
            else:
                charts += _cyl_charts(part.centre, *part.size)
        # golden-ratio hue steps keep neighbouring ids' palettes far apart
        style = _style(rng, item.cls, (hue0 + 0.618034 * k) % 1.0) if textured else None
        mesh = _mesh_from_charts(charts, rng, style, spec.texels_per_m)
        objects.append(RoomObject(k, item.cls, item.name, item.pose(), mesh, tuple(parts)))
    return Room(spec, stuff, objects)


# ---------------------------------------------------------------- layouts
