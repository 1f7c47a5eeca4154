"""The proposal interface: a user's own 2D model replaces OpenCV's graph segmentation in the
2D-boundary split (its regions decide), bad output and bad names are clear errors."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
from cloudstudio.io.errors import InputError
from cloudstudio.segmentation.proposals import GraphProposer, check_regions, load_proposer
from cloudstudio.segmentation.split2d import Split2DConfig, split_by_2d_boundaries
from helpers.plane_views import VOXEL, plane_points, plane_views, spots

RED, BLUE = np.array([170, 40, 40], np.uint8), np.array([40, 60, 170], np.uint8)


def _two_colour_scene():
    colour = lambda x, y: np.where(spots(x, y), 20, np.where((x < 0)[..., None], RED, BLUE)).astype(np.uint8)
    pts, x = plane_points()
    colours = np.where((x < 0)[:, None], RED / 255.0, BLUE / 255.0)
    return pts, x, colours, plane_views(colour)


def test_the_proposers_regions_decide_the_split() -> None:
    pts, x, colours, views = _two_colour_scene()
    whole = lambda rgb: np.zeros(rgb.shape[:2], np.int64)  # "one object": no boundary anywhere
    assert len(split_by_2d_boundaries([np.arange(len(pts))], pts, colours, views, VOXEL, proposer=whole)) == 1
    by_red = lambda rgb: (rgb[..., 0] > 100).astype(np.int32)  # the red half is another object
    parts = split_by_2d_boundaries([np.arange(len(pts))], pts, colours, views, VOXEL, proposer=by_red)
    assert len(parts) == 2
    for p in parts:
        assert np.mean(np.sign(x[p]) == np.sign(np.median(x[p]))) > 0.97
    # the default proposer is the graph segmentation: the same split as no proposer at all
    graph = split_by_2d_boundaries([np.arange(len(pts))], pts, colours, views, VOXEL,
                                   proposer=GraphProposer(Split2DConfig()))
    plain = split_by_2d_boundaries([np.arange(len(pts))], pts, colours, views, VOXEL)
    assert sorted(map(len, graph)) == sorted(map(len, plain))


def test_bad_regions_name_the_proposer() -> None:
    rgb = np.zeros((4, 6, 3), np.uint8)
    assert check_regions(np.ones((4, 6), np.uint8), rgb, "m").dtype == np.int32
    with pytest.raises(InputError, match=r"my_model returned an array of shape \(6, 4\)"):
        check_regions(np.zeros((6, 4), int), rgb, "my_model")
    with pytest.raises(InputError, match="float"):
        check_regions(np.zeros((4, 6)), rgb, "my_model")
    pts, _, colours, views = _two_colour_scene()
    with pytest.raises(InputError, match="shape"):
        split_by_2d_boundaries([np.arange(len(pts))], pts, colours, views, VOXEL, proposer=lambda rgb: rgb)


def test_load_proposer_from_a_file_or_module(tmp_path) -> None:
    f = tmp_path / "my_regions.py"
    f.write_text("import numpy as np\ndef regions(rgb):\n    return np.zeros(rgb.shape[:2], int)\nvalue = 3\n")
    fn = load_proposer(f"{f}:regions")
    assert fn(np.zeros((2, 3, 3), np.uint8)).shape == (2, 3)
    assert load_proposer("cloudstudio.segmentation.split2d:region_labels").__name__ == "region_labels"
    for spec, msg in ((str(f), "does not name a function"), (f"{tmp_path}/none.py:regions", "does not exist"),
                      ("no_such_module_xyz:f", "cannot be imported"), (f"{f}:value", "has no function"),
                      (f"{f}:missing", "has no function")):
        with pytest.raises(InputError, match=msg):
            load_proposer(spec)
    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('no weights here')\n")
    with pytest.raises(InputError, match="no weights here"):
        load_proposer(f"{broken}:regions")


def test_segment_command_rejects_a_bad_proposer_before_any_work(tmp_path) -> None:
    from cloudstudio.segmentation.cli_commands import add_parsers

    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers())
    args = parser.parse_args(["segment", str(tmp_path), "--proposer", "no_such_module_xyz:f"])
    with pytest.raises(InputError, match="cannot be imported"):
        args.func(args)
    args = parser.parse_args(["segment", str(tmp_path), "--proposer", "x:f", "--no-split"])
    with pytest.raises(InputError, match="contradict"):
        args.func(args)
