"""Rendered depth as a DepthSource: ray distance -> z-depth, accumulation mask, caching, and a
briefly trained field segmented end to end (the hard case: noisy depth must not crash)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from cloudstudio.io.cameras import Intrinsics
from cloudstudio.io.dataset import SceneData
from cloudstudio.segmentation.nerf_source import NerfDepthSource


class _Rendered:
    def __init__(self, rgb, depth, accumulation) -> None:
        self.rgb, self.depth, self.accumulation = rgb, depth, accumulation


def _plane_renderer(calls: list):
    """A stand-in for render_view: the wall z = 2 in front of an identity camera, as the field
    reports it (distance along each unit ray), with no opacity in the top-left 2x2 pixels."""

    def render_view(tm, intr, c2w, cancel=None):
        calls.append(intr.width)
        u = (np.arange(intr.width) + 0.5 - intr.cx) / intr.fx
        v = (np.arange(intr.height) + 0.5 - intr.cy) / intr.fy
        dist = 2.0 * np.sqrt(1 + u[None, :] ** 2 + v[:, None] ** 2)
        acc = np.ones((intr.height, intr.width), np.float32)
        acc[:2, :2] = 0.1
        return _Rendered(np.full((intr.height, intr.width, 3), 0.5, np.float32), dist.astype(np.float32), acc)

    return render_view


def test_plane_becomes_flat_z_depth_masked_and_cached(monkeypatch, tmp_path) -> None:
    import cloudstudio.nerf.render_api as api

    calls: list = []
    monkeypatch.setattr(api, "render_view", _plane_renderer(calls))
    intr = Intrinsics(16, 12, 10.0, 10.0, 8.0, 6.0)
    scene = SceneData([tmp_path / f"{i}.png" for i in range(3)], [intr] * 3, np.stack([np.eye(4)] * 3),
                      train_indices=[0, 2], test_indices=[1])
    src = NerfDepthSource((object(), scene), scale=0.5)
    assert src.indices == [0, 2]
    views = list(src.views())
    rgb, z, vi, c2w = views[0]
    assert (vi.width, vi.height) == (8, 6) and rgb.dtype == np.uint8 and rgb[0, 0, 0] == 128
    # low accumulation -> no hit; elsewhere the wall is flat at z = 2 (float32 rounding)
    assert np.all(z[:2, :2] == 0)
    np.testing.assert_allclose(z[2:, :], 2.0, rtol=1e-6)
    list(src.views())
    assert calls == [8, 8]  # the second walk reads the cache
    with pytest.raises(ValueError):
        NerfDepthSource((object(), scene), views=[5])


def test_project_without_model_says_train_first(tmp_path) -> None:
    from cloudstudio.io.errors import InputError

    with pytest.raises(InputError, match="no trained model"):
        NerfDepthSource(tmp_path)


@pytest.mark.slow
def test_briefly_trained_field_segments_without_crashing(tmp_path) -> None:
    """8 training steps: depth is mostly noise, yet segmenting gives finite labels that save."""
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from cloudstudio.io.synthetic import write_scene
    from cloudstudio.nerf.training import build_trainer
    from cloudstudio.segmentation.pipeline import segment
    from cloudstudio.segmentation.scene import PanopticScene
    from helpers.training import tiny_config

    root = write_scene(tmp_path / "room", "room-table_top-0", n_views=10, width=64, height=48).root
    build_trainer(root, tiny_config(max_steps=8)).run()
    src = NerfDepthSource(root, max_views=6)
    scene, times = segment(src, src.c2w[src.indices])
    assert np.all(np.isfinite(scene.field.points)) and set(times) >= {"fusion", "stuff", "things"}
    scene.save(root)
    again = PanopticScene.load(root)
    assert sorted(again.segments) == sorted(scene.segments)
