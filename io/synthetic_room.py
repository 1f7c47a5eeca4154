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

import colorsys
import math
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np

CLASSES: dict[int, str] = {0: "void", 1: "floor", 2: "wall", 3: "ceiling", 4: "table", 5: "chair",
                           6: "sofa", 7: "shelf", 8: "lamp", 9: "object"}
CLASS_IDS: dict[str, int] = {name: i for i, name in CLASSES.items()}
LAYOUTS = ("living", "bedroom", "touching", "table_top", "chair_under_table", "shelf_wall", "empty")
KIND_CLASS = {"table": 4, "chair": 5, "sofa": 6, "shelf": 7, "lamp": 8, "box": 9, "cup": 9}
PX_PER_M = 320.0  # ~3 mm texels: about one screen pixel at 2.5 m for 640 px and 70 deg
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

def _palette(rng: np.random.Generator, hue: float, sat: float, val: float) -> np.ndarray:
    """(6, 3) float RGB in [0, 255]: base, variant, accent, complement, dark, light."""
    hsv = [(hue, sat, val), (hue + 0.04, sat * 0.8, val * 0.8), (hue + rng.uniform(0.15, 0.35), 0.7, 0.85),
           (hue + 0.5, 0.6, 0.7), (hue, 0.5, 0.18), (hue, 0.08, 0.97)]
    return np.array([colorsys.hsv_to_rgb(h % 1.0, min(s, 1), min(v, 1)) for h, s, v in hsv]) * 255


def procedural_texture(h: int, w: int, rng: np.random.Generator, style: dict[str, float],
                       ppm: float = PX_PER_M) -> np.ndarray:
    """(h, w, 3) uint8 SIFT-rich texture at ``ppm`` texels per metre (feature sizes are in metres);
    ``style``: hue, sat, val, density (blobs per m^2 relative to 1.0)."""
    import cv2

    pal = _palette(rng, style["hue"], style["sat"], style["val"])

    def noise(cell_m: float) -> np.ndarray:
        c = max(cell_m * ppm, 2.0)
        g = rng.random((int(h / c) + 2, int(w / c) + 2), dtype=np.float32)
        return cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC)

    mix = noise(0.6)[..., None]
    bright = 0.85 + 0.5 * (noise(0.2) - 0.5) + 0.35 * (noise(0.05) - 0.5) + 0.2 * (noise(0.015) - 0.5)
    pal32 = pal.astype(np.float32)
    img = (pal32[0] + (pal32[1] - pal32[0]) * mix) * bright[..., None]
    img = np.clip(img, 0, 255, out=img).astype(np.uint8)
    area = h * w / ppm**2
    d = style.get("density", 1.0)
    _draw_blobs(img, rng, pal, int(area * 160 * d) + 3, ppm)
    _draw_strokes(img, rng, pal, int(area * 30 * d) + 1, ppm)
    _draw_checkers(img, rng, pal, int(area * 3 * d) + 1, ppm)
    return img


def _colours(rng: np.random.Generator, pal: np.ndarray, n: int) -> list[tuple[int, int, int]]:
    c = pal[rng.integers(len(pal), size=n)] * rng.uniform(0.75, 1.15, (n, 1)) + rng.normal(0, 12, (n, 3))
    return [tuple(v) for v in np.clip(c, 0, 255).astype(int).tolist()]


def _draw_blobs(img, rng, pal, n, ppm) -> None:
    import cv2

    h, w = img.shape[:2]
    xy = rng.random((n, 2)) * [w, h]
    axes = np.exp(rng.uniform(np.log(0.005), np.log(0.05), (n, 2))) * ppm
    ang = rng.uniform(0, 180, n)
    cols = _colours(rng, pal, n)
    xy, axes = xy.astype(int).tolist(), np.maximum(axes, 1).astype(int).tolist()
    for i in range(n):
        cv2.ellipse(img, xy[i], axes[i], float(ang[i]), 0, 360, cols[i], -1, cv2.LINE_AA)


def _draw_strokes(img, rng, pal, n, ppm) -> None:
    import cv2

    h, w = img.shape[:2]
    for _ in range(n):
        steps = rng.normal(0, 0.04 * ppm, (int(rng.integers(3, 7)), 2))
        pts = (rng.random(2) * [w, h] + np.cumsum(steps, 0)).astype(np.int32)
        thick = max(1, int(rng.uniform(0.003, 0.012) * ppm))
        cv2.polylines(img, [pts], False, _colours(rng, pal, 1)[0], thick, cv2.LINE_AA)


def _draw_checkers(img, rng, pal, n, ppm) -> None:
    import cv2

    h, w = img.shape[:2]
    for _ in range(n):
        k, cell = int(rng.integers(3, 6)), max(2, int(rng.uniform(0.015, 0.04) * ppm))
        x0, y0 = int(rng.integers(0, max(1, w - k * cell))), int(rng.integers(0, max(1, h - k * cell)))
        a, b = _colours(rng, pal[4:5], 1)[0], _colours(rng, pal[5:], 1)[0]
        for i in range(k):
            for j in range(k):
                p = (x0 + i * cell, y0 + j * cell)
                cv2.rectangle(img, p, (p[0] + cell - 1, p[1] + cell - 1), a if (i + j) % 2 else b, -1)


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

def _table(rng, name, x, y, w=(1.1, 1.4), d=(0.7, 0.9), h=(0.72, 0.78)) -> FurnitureItem:
    return FurnitureItem("table", name, x, y, 0.0, 0.0,
                         {"w": rng.uniform(*w), "d": rng.uniform(*d), "h": rng.uniform(*h)})


def _chair(name, x, y, yaw) -> FurnitureItem:
    dims = {"w": 0.46, "d": 0.46, "seat_h": 0.46, "back_h": 0.42}
    return FurnitureItem("chair", name, x, y, yaw, 0.0, dims)


def _on_table(rng, table: FurnitureItem, kinds: str) -> list[FurnitureItem]:
    """Small objects standing on ``table`` (bottom at the table top), spread along its length."""
    p, out = table.params, []
    for i, k in enumerate(kinds):
        x = table.x + (i + 0.5 - len(kinds) / 2) * p["w"] * 0.8 / len(kinds)
        y = table.y + rng.uniform(-0.2, 0.2) * p["d"]
        prm = ({"w": rng.uniform(0.12, 0.25), "d": rng.uniform(0.1, 0.18), "h": rng.uniform(0.08, 0.2)}
               if k == "b" else {"r": rng.uniform(0.04, 0.06), "h": rng.uniform(0.09, 0.13)})
        out.append(FurnitureItem("box" if k == "b" else "cup", f"{'box' if k == 'b' else 'cup'}_{i}",
                                 x, y, float(rng.uniform(-30, 30)), p["h"], prm))
    return out


def _sofa(rng, name, x, y, yaw) -> FurnitureItem:
    return FurnitureItem("sofa", name, x, y, yaw, 0.0, {"w": rng.uniform(1.8, 2.1), "d": 0.9, "h": 0.82})


def _shelf(seed, name, x, y, yaw) -> FurnitureItem:
    return FurnitureItem("shelf", name, x, y, yaw, 0.0, {"w": 1.0, "d": 0.35, "h": 1.9, "books_seed": seed})


def _lamp(name, x, y) -> FurnitureItem:
    return FurnitureItem("lamp", name, x, y, 0.0, 0.0, {"h": 1.6})


def make_room_spec(seed: int, layout: str = "living") -> RoomSpec:
    """Furniture arrangement for ``layout`` (see LAYOUTS), jittered by ``seed``.

    living: table + 2 chairs + box & cup on the table, sofa on the north wall, shelf on the west
    wall, lamp in a corner. bedroom: desk on a wall with chair and 3 objects, shelf, sofa, lamp.
    touching: a side table in contact with the sofa's arm (AABBs touch). table_top: 4 objects
    standing on a table. chair_under_table: a chair pushed 0.2 m under a table. shelf_wall: a
    shelf whose back touches the north wall. empty: no furniture.
    """
    if layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {LAYOUTS}")
    rng = np.random.default_rng([seed, 7])
    big = layout in ("living", "bedroom")
    W, D = ((rng.uniform(5.6, 6.4), rng.uniform(4.6, 5.2)) if big
            else (rng.uniform(4.6, 5.0), rng.uniform(4.2, 4.6)))
    H = rng.uniform(2.5, 2.8)
    items: list[FurnitureItem] = []
    if layout == "living":
        t = _table(rng, "table", rng.uniform(-0.15, 0.15), rng.uniform(-0.15, 0.15))
        off = t.params["w"] / 2 + 0.3
        items = [t, _chair("chair_east", t.x + off, t.y, 90.0), _chair("chair_west", t.x - off, t.y, -90.0)]
        items += _on_table(rng, t, "bc")
        items += [_sofa(rng, "sofa", rng.uniform(-0.8, 0.4), D / 2 - 0.45, 180.0),
                  _shelf(seed, "shelf", -W / 2 + 0.175, rng.uniform(-0.8, 0.8), -90.0),
                  _lamp("lamp", W / 2 - 0.35, D / 2 - 0.35)]
    elif layout == "bedroom":
        t = _table(rng, "desk", rng.uniform(-0.6, 0.2), 0.0, d=(0.6, 0.6))
        t.y = -D / 2 + t.params["d"] / 2
        items = [t, _chair("chair", t.x, t.y + t.params["d"] / 2 + 0.2, 180.0)] + _on_table(rng, t, "bcb")
        items += [_shelf(seed, "shelf", W / 2 - 0.175, rng.uniform(-0.6, 0.6), 90.0),
                  _sofa(rng, "sofa", rng.uniform(-0.6, 0.6), D / 2 - 0.45, 180.0),
                  _lamp("lamp", -W / 2 + 0.35, D / 2 - 0.35)]
    elif layout == "touching":
        s = _sofa(rng, "sofa", rng.uniform(-0.5, 0.0), rng.uniform(-0.2, 0.2), 0.0)
        side = FurnitureItem("table", "side_table", s.x + s.params["w"] / 2 + 0.25, s.y, 0.0, 0.0,
                             {"w": 0.5, "d": 0.5, "h": 0.55})
        items = [s, side] + _on_table(rng, side, "c") + [_lamp("lamp", W / 2 - 0.35, D / 2 - 0.35)]
    elif layout == "table_top":
        t = _table(rng, "table", rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), w=(1.3, 1.5))
        items = [t] + _on_table(rng, t, "bcbc")
    elif layout == "chair_under_table":
        t = _table(rng, "table", rng.uniform(-0.2, 0.2), rng.uniform(-0.2, 0.2), w=(1.2, 1.4))
        under = t.y - t.params["d"] / 2 - 0.23 + 0.2  # chair depth 0.46: front 0.2 m under the top
        items = [t, _chair("chair_under", t.x, under, 0.0),
                 _chair("chair_out", t.x + 0.2, t.y + t.params["d"] / 2 + 0.5, 180.0)]
    elif layout == "shelf_wall":
        items = [_shelf(seed, "shelf", rng.uniform(-1.0, 1.0), D / 2 - 0.175, 180.0),
                 _table(rng, "table", rng.uniform(-0.3, 0.3), rng.uniform(-0.5, -0.2)),
                 _lamp("lamp", -W / 2 + 0.35, -D / 2 + 0.35)]
    return RoomSpec(float(W), float(D), float(H), int(seed), layout, items)


def make_room(seed: int, layout: str = "living", texels_per_m: float = PX_PER_M) -> Room:
    """Build the room of ``make_room_spec(seed, layout)`` (geometry + textures)."""
    return build_room(replace(make_room_spec(seed, layout), texels_per_m=texels_per_m))
