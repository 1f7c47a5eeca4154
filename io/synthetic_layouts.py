"""Room layouts for the synthetic generator: which furniture stands where, by seed.

`make_room_spec(seed, layout)` places furniture for one of LAYOUTS (living, bedroom, touching,
table_top, chair_under_table, shelf_wall, empty); `make_room` builds it (io.synthetic_room).
Positions are metres in the room frame (+z up, floor z = 0, centred on the origin).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from cloudstudio.io.synthetic_room import LAYOUTS, FurnitureItem, Room, RoomSpec, build_room
from cloudstudio.io.synthetic_textures import PX_PER_M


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
