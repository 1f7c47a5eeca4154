"""A synthetic room filmed twice for the update tests (issue 20): an "old" capture imported as a
project, and a second, different and shorter walk through the same room (optionally changed by
an io.synthetic edit, optionally with an exposure / white-balance change) written as a photo
folder, with the ground truth of both."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass
class NewCapture:
    folder: Path          # the new photos (00000.png ...)
    c2w: np.ndarray       # (N, 4, 4) ground-truth poses, capture frame = the room's frame
    intr: object          # their Intrinsics
    rgb: np.ndarray       # (N, H, W, 3) uint8 as written
    depth: np.ndarray     # (N, H, W) z-depth of the (changed) room
    changed: np.ndarray   # (N, H, W) bool: pixels whose surface the edit changed (False: no edit)


def old_project(base: Path, scene: str = "room-living-1", views: int = 16, size=(160, 120)):
    """(SceneFiles, project folder) of the old capture, imported without triangulation."""
    from cloudstudio.io.importer import import_dataset
    from cloudstudio.io.synthetic import write_scene
    files = write_scene(Path(base) / "scene", scene, n_views=views, width=size[0], height=size[1],
                        holdout_every=0)
    return files, import_dataset(files.transforms, Path(base) / "proj", triangulate=False)


def new_capture(folder: Path, gt_json: Path, n: int = 8, seed: int = 5, edit=None,
                gain=(1.0, 1.0, 1.0), size=(160, 120)) -> NewCapture:
    """Render n views on another walk (camera_path seed ``seed``) of the room of ``gt_json``
    after ``edit``, multiply the colours by ``gain`` (per channel: an exposure / white-balance
    change) and write them to ``folder``. ``changed``: the edit moved the surface under the pixel
    (depth differs by > 2 cm) or the object seen there differs."""
    import cv2
    from cloudstudio.io.synthetic import (apply_edit, camera_path, default_intrinsics, render_views,
                                          room_from_gt)
    room = room_from_gt(gt_json)
    c2w = camera_path(room, n, "walk", seed=seed)
    intr = default_intrinsics(*size)
    before = render_views(room, c2w, intr)
    after = render_views(apply_edit(room, edit), c2w, intr) if edit is not None else before
    rgb = np.clip(after.rgb.astype(np.float64) * np.asarray(gain), 0, 255).round().astype(np.uint8)
    folder = Path(folder)
    folder.mkdir(parents=True)
    for i, im in enumerate(rgb):
        cv2.imwrite(str(folder / f"{i:05d}.png"), np.ascontiguousarray(im[..., ::-1]))
    changed = (np.abs(after.depth - before.depth) > 0.02) | (after.instance != before.instance)
    return NewCapture(folder, c2w, intr, rgb, after.depth, changed)
