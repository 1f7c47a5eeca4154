"""PanopticScene: the scene's segments (stuff and things) over one 3D label field.

The data model the editor and the CLI use; it knows nothing of any GUI. Segment ids are
integers >= 1, stable across views (they live in 3D) and across save/load. Stuff segments
(floor, each wall, ceiling) have their own ids too; in panoptic masks stuff pixels carry
instance 0 (the ground-truth convention of io.synthetic).

On disk (PROJECT/labels/, no pickle): ``segments.json`` {"format", "version", "voxel", "up" [x,y,z],
"segments": [{id, class, class_name, name, colour [r,g,b] 0-255, visible, thing}]} and
``field.npz`` {points (M,3) float32 world, segment (M,) int32}. Writes are atomic.
Thread affinity: not thread-safe; call from one thread (the editor's worker or main thread).

Editor hooks (what the editor's panels call; none needs a GUI):
- ``PanopticScene.load(PROJECT)`` / ``save(PROJECT)``: labels survive reopening, including every
  rename, merge, split and hide (ids never change meaning once given);
- ``objects()``: the object list, one dict per segment (id, name, class, class_name, colour
  0-255, visible, thing, points) in id order;
- ``pick(depth, intr, c2w, u, v)``: the segment under pixel (u, v) of any view (click to select:
  depth pick -> 3D point -> nearest label); ``mask(id, ...)``, ``panoptic_mask(...)`` and
  ``colour_map(...)`` (H,W,3 uint8, hidden segments and void black) give any view's masks.
  ``depth`` is z-depth; pass ``ray_distance=True`` with nerf.render_api.render_view's depth
  (distance along the ray) and it is converted (io.geometry.distance_to_z);
- ``rename``, ``hide``, ``merge``, ``split``, ``bbox``, ``points``: the edits and the geometry an
  export or a gizmo needs.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.segmentation.label_field import LabelField

CLASS_NAMES = {0: "void", 1: "floor", 2: "wall", 3: "ceiling", 4: "table", 5: "chair", 6: "sofa",
               7: "shelf", 8: "lamp", 9: "object"}
STUFF_CLASSES = (1, 2, 3)


@dataclass
class Segment:
    id: int
    cls: int
    name: str
    colour: tuple[int, int, int]
    visible: bool = True

    @property
    def thing(self) -> bool:
        return self.cls not in STUFF_CLASSES


def _z_depth(depth: np.ndarray, intr: Intrinsics, ray_distance: bool) -> np.ndarray:
    if not ray_distance:
        return depth
    from cloudstudio.io.geometry import distance_to_z

    return distance_to_z(depth, intr)


def colour_for(seg_id: int) -> tuple[int, int, int]:
    """A distinct, deterministic colour per id (golden-ratio hue steps)."""
    import colorsys

    r, g, b = colorsys.hsv_to_rgb((seg_id * 0.61803398875) % 1.0, 0.65, 0.95)
    return int(r * 255), int(g * 255), int(b * 255)


class PanopticScene:
    """Segments + label field. ``field.segment`` holds segment ids; see the module docstring."""

    def __init__(self, field: LabelField, segments: list[Segment], up: np.ndarray | None = None) -> None:
        self.field = field
        self.up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)  # world up (3,)
        self.segments: dict[int, Segment] = {s.id: s for s in segments}
        self._sync()

    # ---------------------------------------------------------------- queries
    def __len__(self) -> int:
        return len(self.segments)

    def segment(self, seg_id: int) -> Segment:
        from cloudstudio.io.errors import InputError

        if seg_id not in self.segments:
            raise InputError(f"There is no segment {seg_id}.", f"Use one of {sorted(self.segments)}.")
        return self.segments[seg_id]

    def things(self) -> list[Segment]:
        return [s for s in self.segments.values() if s.thing]

    def points(self, seg_id: int) -> np.ndarray:
        """(K,3) world surface samples of a segment."""
        self.segment(seg_id)
        return self.field.points[self.field.segment == seg_id]

    def bbox(self, seg_id: int) -> np.ndarray:
        """(2,3) axis-aligned world bounds [min, max] of a segment."""
        p = self.points(seg_id)
        return np.stack([p.min(0), p.max(0)]) if len(p) else np.zeros((2, 3))

    def objects(self) -> list[dict]:
        """The object list (see the module docstring), in id order."""
        counts = np.bincount(self.field.segment[self.field.segment > 0], minlength=max(self.segments, default=0) + 1)
        return [{"id": s.id, "name": s.name, "class": s.cls, "class_name": CLASS_NAMES.get(s.cls, "?"),
                 "colour": tuple(s.colour), "visible": s.visible, "thing": s.thing, "points": int(counts[s.id])}
                for s in sorted(self.segments.values(), key=lambda s: s.id)]

    def colour_map(self, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, ray_distance: bool = False
                   ) -> np.ndarray:
        """(H,W,3) uint8 segment colours of a view; void and hidden segments are black."""
        seg = self.field.segment_map(_z_depth(depth, intr, ray_distance), intr, c2w)
        pal = np.zeros((max(self.segments, default=0) + 1, 3), np.uint8)
        for s in self.segments.values():
            if s.visible:
                pal[s.id] = s.colour
        return pal[np.clip(seg, 0, len(pal) - 1)]

    def pick(self, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray, u: float, v: float,
             ray_distance: bool = False) -> int:
        """Segment id under pixel (u, v) (pixel coordinates, corner convention) or 0 if none:
        the pixel centre back-projected (io.geometry.pixel_points), then the nearest label."""
        from cloudstudio.io.geometry import pixel_points

        depth = np.asarray(depth)
        if depth.shape != (intr.height, intr.width):
            raise ValueError(f"depth is {depth.shape}, intrinsics say {(intr.height, intr.width)}")
        col, row = int(np.floor(u)), int(np.floor(v))
        if not (0 <= row < depth.shape[0] and 0 <= col < depth.shape[1]) or not depth[row, col] > 0:
            return 0
        world = pixel_points(np.array([col]), np.array([row]), depth[[row], [col]], intr, c2w, ray_distance)
        return int(self.field.lookup(world)[0])

    def mask(self, seg_id: int, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray,
             ray_distance: bool = False) -> np.ndarray:
        """(H,W) bool mask of a segment in a view with expected depth ``depth``."""
        self.segment(seg_id)
        return self.field.segment_map(_z_depth(depth, intr, ray_distance), intr, c2w) == seg_id

    def panoptic_mask(self, depth: np.ndarray, intr: Intrinsics, c2w: np.ndarray,
                      ray_distance: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(semantic (H,W) uint8, instance (H,W) uint16) of a view (stuff -> instance 0)."""
        return self.field.panoptic_mask(_z_depth(depth, intr, ray_distance), intr, c2w)

    # ---------------------------------------------------------------- edits
    def rename(self, seg_id: int, name: str, cls: int | None = None) -> None:
        s = self.segment(seg_id)
        s.name = str(name)
        if cls is not None:
            if int(cls) not in CLASS_NAMES or int(cls) == 0:
                raise ValueError(f"unknown class {cls}; use one of {sorted(CLASS_NAMES)[1:]}")
            s.cls = int(cls)
        self._sync()

    def hide(self, seg_id: int, hidden: bool = True) -> None:
        self.segment(seg_id).visible = not hidden

    def merge(self, ids: list[int]) -> int:
        """Merge ``ids`` into the first one; -> the surviving id."""
        keep = int(ids[0])
        for k in ids:
            self.segment(k)
        for k in ids[1:]:
            if int(k) != keep:
                self.field.segment[self.field.segment == k] = keep
                del self.segments[int(k)]
        self._sync()
        return keep

    def split(self, seg_id: int, plane: tuple[np.ndarray, float] | None = None) -> list[int]:
        """Split a segment by a plane (n (3,), d: the side n.x + d > 0 gets a new id) or, without
        a plane, into its 26-connected components at the field's voxel size. -> the ids after."""
        from cloudstudio.segmentation.things import cell_components

        s = self.segment(seg_id)
        idx = np.flatnonzero(self.field.segment == seg_id)
        if plane is not None:
            n, d = np.asarray(plane[0], float), float(plane[1])
            parts = [idx[self.field.points[idx] @ n + d <= 0], idx[self.field.points[idx] @ n + d > 0]]
        else:
            comp = cell_components(np.floor(self.field.points[idx] / self.field.voxel).astype(np.int64))
            parts = [idx[comp == k] for k in range(comp.max() + 1)] if len(idx) else []
            parts = sorted(parts, key=len, reverse=True)  # the largest part keeps the id
        parts = [p for p in parts if len(p)]
        out = [seg_id]
        for p in parts[1:]:
            new = self._new_id()
            self.field.segment[p] = new
            self.segments[new] = Segment(new, s.cls, f"{s.name} ({len(out) + 1})", colour_for(new), s.visible)
            out.append(new)
        self._sync()
        return out

    def _new_id(self) -> int:
        return max(self.segments, default=0) + 1

    def _sync(self) -> None:
        """Rebuild the field's per-id class and thing tables (after any edit)."""
        n = max(self.segments, default=0) + 1
        self.field.classes = np.zeros(n, np.uint8)
        self.field.is_thing = np.zeros(n, bool)
        for s in self.segments.values():
            self.field.classes[s.id] = s.cls
            self.field.is_thing[s.id] = s.thing
        self.field.invalidate()

    # ---------------------------------------------------------------- disk
    def save(self, project: Path | str) -> Path:
        """Write PROJECT/labels/segments.json and field.npz atomically; -> the labels folder."""
        import io

        from cloudstudio.io.atomic import atomic_write_bytes, atomic_write_json

        out = Path(project) / "labels"
        out.mkdir(parents=True, exist_ok=True)
        buf = io.BytesIO()
        np.savez_compressed(buf, points=self.field.points.astype(np.float32),
                            segment=self.field.segment.astype(np.int32))
        atomic_write_bytes(out / "field.npz", buf.getvalue())
        segs = [{**asdict(s), "colour": list(s.colour), "class": s.cls, "class_name": CLASS_NAMES.get(s.cls, "?"),
                 "thing": s.thing} for s in sorted(self.segments.values(), key=lambda s: s.id)]
        for d in segs:
            d.pop("cls")
        atomic_write_json(out / "segments.json", {"format": "cloudstudio-labels", "version": 1,
                                                  "voxel": self.field.voxel, "up": self.up.tolist(),
                                                  "segments": segs})
        return out

    @classmethod
    def load(cls, project: Path | str) -> "PanopticScene":
        """PROJECT/labels, checked against their declared schema (io.file_schemas: LabelsFile,
        check_label_arrays); a missing, damaged or newer file is a ProjectError naming it."""
        import zipfile

        from cloudstudio.io.errors import ProjectError
        from cloudstudio.io.file_schemas import (LABELS_FIX, check_label_arrays, damaged,
                                                 parse_labels, read_json)

        d = Path(project) / "labels"
        if not (d / "segments.json").is_file():
            raise ProjectError(f"'{project}' has no labels ({d / 'segments.json'} is missing).",
                               "Run `cloudstudio segment PROJECT` first.")
        meta = parse_labels(read_json(d / "segments.json", "labels file", LABELS_FIX), d / "segments.json")
        try:  # no pickle: an object array is refused by np.load itself
            with open(d / "field.npz", "rb") as f:  # ours to close, whatever np.load makes of it
                z = np.load(f, allow_pickle=False)
                if not isinstance(z, np.lib.npyio.NpzFile):
                    raise ValueError("not an .npz archive")
                with z:
                    points, segment = np.asarray(z["points"]), np.asarray(z["segment"])
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, RuntimeError) as exc:
            raise damaged(d / "field.npz", "label field", str(exc)[:200] or type(exc).__name__,
                          LABELS_FIX) from None
        check_label_arrays(points, segment, d / "field.npz")
        segs = [Segment(s.id, s.cls, s.name, tuple(s.colour), s.visible) for s in meta.segments]
        return cls(LabelField(points.astype(np.float64), segment, meta.voxel), segs, meta.up)
