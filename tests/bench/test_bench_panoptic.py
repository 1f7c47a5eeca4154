"""bench panoptic, --source nerf: the test views are scored at their own resolution by default
(ground truth untouched), or at a chosen fraction with the masks resized."""

from __future__ import annotations

import os

import numpy as np
from cloudstudio.bench import panoptic as bench_pan


class _Rendered:
    def __init__(self, h: int, w: int) -> None:
        self.rgb = np.full((h, w, 3), 0.5, np.float32)
        self.depth = np.full((h, w), 2.0, np.float32)
        self.accumulation = np.ones((h, w), np.float32)


def test_test_views_are_scored_at_capture_size_by_default(monkeypatch, tmp_path) -> None:
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    import cloudstudio.nerf.render_api as api
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.data import load_project_scene
    from cloudstudio.segmentation.fusion import SyntheticDepthSource

    sizes: list[tuple[int, int]] = []

    def render_view(tm, intr, c2w, cancel=None):
        sizes.append((intr.width, intr.height))
        return _Rendered(intr.height, intr.width)

    monkeypatch.setattr(api, "render_view", render_view)
    root = write_scene(tmp_path / "room", "room-table_top-0", n_views=10, width=64, height=48).root

    class ModelSrc:
        model, scene = object(), load_project_scene(root)

    test = SyntheticDepthSource(root, "test")
    rendered, gts, gt_depth = bench_pan._nerf_test_views(root, ModelSrc())
    assert len(rendered) == len(gts) == len(gt_depth) == len(test.indices) > 0
    assert set(sizes) == {(64, 48)}
    for (sem, inst), (d, _, _), k in zip(gts, gt_depth, test.indices):
        gsem, ginst = test.ground_truth(k)
        np.testing.assert_array_equal(sem, gsem)
        np.testing.assert_array_equal(inst, ginst)
        assert d.shape == (48, 64)
    sizes.clear()
    rendered, gts, _ = bench_pan._nerf_test_views(root, ModelSrc(), score_scale=0.5)
    assert set(sizes) == {(32, 24)} and all(g[0].shape == (24, 32) for g in gts)
    # a distance of 2 along each ray is a z-depth of at most 2 (less off the optical axis)
    assert all(z.shape == (24, 32) and (z > 0).all() and (z <= 2.0 + 1e-5).all() for z, _, _ in rendered)
