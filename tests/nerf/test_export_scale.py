"""nerf.export.export_scale: the render resolution an export's voxel needs, from a coarse probe."""

from __future__ import annotations

import numpy as np
import pytest
from cloudstudio.io.cameras import Intrinsics
from cloudstudio.nerf import bake, export
from cloudstudio.nerf.bake import RGBDView


@pytest.fixture
def probe(monkeypatch):
    """render_rgbd replaced by views at a constant distance (2 m, opaque); records each call's scale."""
    calls = []

    def fake(tm, cams, scale, cancel=None, progress=None):
        calls.append((len(cams), scale))
        out = []
        for intr, c2w in cams:
            small = intr.scaled(scale)
            d = np.full((small.height, small.width), 2.0, np.float32)
            out.append(RGBDView(np.zeros((*d.shape, 3), np.uint8), d, np.ones_like(d), small, c2w))
        return out
    monkeypatch.setattr(bake, "render_rgbd", fake)
    return calls


def _cams(n=12, f=100.0):
    return [(Intrinsics(200, 160, f, f, 100.0, 80.0), np.eye(4)) for _ in range(n)]


@pytest.mark.parametrize("voxel,expected", [
    (0.1, 0.2),     # a pixel at 2 m covers 2 / (100 s) m: equal to 0.1 m at s = 0.2
    (0.05, 0.4),
    (0.01, 0.5),    # would need 2.0: capped at the old fixed default
    (1.0, 0.125),   # would need 0.02: floored
])
def test_scale_makes_the_pixel_footprint_the_voxel(probe, voxel, expected) -> None:
    scale, v = export.export_scale(object(), _cams(), voxel, footprint_voxels=1.0)
    assert scale == pytest.approx(expected) and v == voxel
    # two voxels a pixel: half the scale (within the clip range)
    half = export.export_scale(object(), _cams(), voxel, footprint_voxels=2.0)[0]
    assert half == pytest.approx(np.clip(expected / 2 if expected < 0.5 else 2.0 / (100 * voxel) / 2,
                                         export.MIN_SCALE, export.MAX_SCALE))
    assert probe == [(export.PROBE_VIEWS, export.PROBE_SCALE)] * 2


def test_without_a_voxel_the_probe_gives_it_too(probe) -> None:
    scale, voxel = export.export_scale(object(), _cams(3), None)
    assert probe == [(3, export.PROBE_SCALE)] and voxel > 0
    assert scale == pytest.approx(np.clip(2.0 / (100 * voxel * export.FOOTPRINT_VOXELS),
                                          export.MIN_SCALE, export.MAX_SCALE))


def test_settings_scale_skips_the_probe(probe) -> None:
    views, scale, voxel = export.render_export_views(object(), _cams(4), export.ExportSettings(scale=0.3))
    assert probe == [(4, 0.3)] and scale == 0.3 and voxel is None and len(views) == 4
    settings = export.ExportSettings(voxel=0.05, footprint_voxels=1.0)
    views, scale, voxel = export.render_export_views(object(), _cams(4), settings)
    assert probe[1:] == [(4, export.PROBE_SCALE), (4, 0.4)] and scale == pytest.approx(0.4) and voxel == 0.05
