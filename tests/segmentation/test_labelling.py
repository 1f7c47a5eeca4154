"""segmentation.labelling (the stage `segment` and the editor's labelling process share) and the
labelling process's settings, sent as JSON."""

from __future__ import annotations

import json

import pytest
from cloudstudio.segmentation import labelling
from cloudstudio.segmentation.label_process import LabelSettings


def test_label_settings_travel_as_json_and_bad_ones_are_refused() -> None:
    s = LabelSettings(kind="object", scale=0.5, max_views=8, nice=0)
    assert LabelSettings.from_json(s.to_json()) == s
    assert LabelSettings.from_json("{}") == LabelSettings()
    assert json.loads(LabelSettings().to_json()) == {"kind": "auto", "scale": None, "max_views": None, "nice": 5}
    for bad in ('{"kind": "garden"}', '{"scale": 0}', '{"scale": "1"}', '{"max_views": 2.5}', '{"nice": true}',
                '{"views": 3}', "[]"):
        with pytest.raises(ValueError):
            LabelSettings.from_json(bad)


def test_an_explicit_kind_needs_no_decision(tmp_path) -> None:
    assert labelling.resolve_kind("room", tmp_path) == ("room", None)
    assert labelling.resolve_kind("object", tmp_path) == ("object", None)
    assert set(labelling.KINDS) == {"auto", "room", "object"}


def test_scale_for_brings_a_view_to_the_pixel_budget() -> None:
    # 640x480 -> 320x240 pixels: half the side; never above 1
    assert labelling.scale_for(640, 480, labelling.ROOM_PIXELS) == pytest.approx(0.5)
    assert labelling.scale_for(100, 80, labelling.ROOM_PIXELS) == 1.0


def test_segment_config_for_ground_truth_and_rendered_depth() -> None:
    from cloudstudio.segmentation.pipeline import SegmentConfig, rendered_depth_config
    gt = labelling.segment_config(gt_depth=True)
    assert gt.stuff == SegmentConfig().stuff and gt.split.enabled and gt.fusion.voxel is None
    rendered = labelling.segment_config(voxel=0.02, split=False)
    assert rendered.things == rendered_depth_config().things
    assert rendered.fusion.voxel == 0.02 and not rendered.split.enabled
    assert rendered.split.min_part_fraction == rendered_depth_config().split.min_part_fraction


def test_labelling_without_a_model_says_to_train_first(tmp_path) -> None:
    from cloudstudio.io.errors import InputError
    with pytest.raises(InputError, match="no trained radiance field"):
        labelling.make_source(tmp_path, "room")
