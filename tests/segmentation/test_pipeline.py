"""End to end on small synthetic rooms (ground-truth depth): scores, ids identical across views,
and the hard cases (empty room, very few views, no visible floor, one object filling the view)."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.io.synthetic import write_scene
from cloudstudio.segmentation.fusion import SyntheticDepthSource
from cloudstudio.segmentation.metrics import panoptic_quality
from cloudstudio.segmentation.pipeline import segment
from cloudstudio.segmentation.stuff import FLOOR, WALL


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    root = tmp_path_factory.mktemp("rooms")
    out = {}
    for name in ("room-table_top-0", "room-empty-0"):
        out[name] = write_scene(root / name, name, n_views=24, width=160, height=120, holdout_every=4).root
    return out


def _run(src):
    return segment(src, src.c2w[src.indices])[0]


class MaskedDepth(SyntheticDepthSource):
    """Ground-truth depth with the pixels whose true class is not in ``keep`` cut away."""

    def __init__(self, root, keep, **kw) -> None:
        super().__init__(root, **kw)
        self.keep = keep

    def views(self):
        for i, (rgb, depth, intr, c2w) in zip(self.indices, super().views()):
            sem, _ = self.ground_truth(i)
            yield rgb, np.where(np.isin(sem, self.keep), depth, 0).astype(np.float32), intr, c2w


def test_table_top_scores_and_ids_identical_across_views(rooms) -> None:
    root = rooms["room-table_top-0"]
    scene = _run(SyntheticDepthSource(root))
    test = SyntheticDepthSource(root, "test")
    preds, gts = [], []
    for i, (_, depth, intr, c2w) in zip(test.indices, test.views()):
        preds.append(scene.panoptic_mask(depth, intr, c2w))
        gts.append(test.ground_truth(i))
    r = panoptic_quality(*zip(*preds), *zip(*gts))
    # measured 0.97 / 0.99 at this size (bench: 0.975 at 320x240); margins for TSDF noise
    assert r.pq >= 0.85 and r.miou_stuff >= 0.95
    assert r.per_class[4]["tp"] == 1 and r.per_class[9]["tp"] == 4  # the table and its 4 objects
    # every ground-truth object is one predicted id, the same one in every view that sees it
    for k in range(1, 6):
        ids = set()
        for (_, inst), (_, g) in zip(preds, gts):
            if (g == k).sum() < 20:
                continue
            vals, n = np.unique(inst[g == k], return_counts=True)
            ids.add(int(vals[n.argmax()]))
            assert n.max() >= 0.8 * (g == k).sum()
        assert len(ids) == 1 and 0 not in ids


def test_empty_room_has_only_stuff(rooms) -> None:
    scene = _run(SyntheticDepthSource(rooms["room-empty-0"]))
    classes = sorted({s.cls for s in scene.segments.values()})
    assert scene.things() == [] and FLOOR in classes and WALL in classes


def test_very_few_views(rooms) -> None:
    scene = _run(SyntheticDepthSource(rooms["room-table_top-0"], indices=[1, 13]))
    assert any(s.cls == FLOOR for s in scene.segments.values())
    assert np.all(np.isfinite(scene.field.points))


def test_no_visible_floor(rooms) -> None:
    src = MaskedDepth(rooms["room-table_top-0"], keep=[2, 4, 9])  # walls, table, objects only
    scene = _run(src)
    assert not any(s.cls == FLOOR for s in scene.segments.values())
    assert any(s.cls == WALL for s in scene.segments.values()) and any(s.cls == 4 for s in scene.things())


def test_one_object_filling_the_view(rooms) -> None:
    src = MaskedDepth(rooms["room-table_top-0"], keep=[4], indices=[1, 2, 3])  # the table alone
    scene = _run(src)
    # a table top seen from 0.75 m above is no floor (it is not 1 m under the cameras)
    assert all(s.thing for s in scene.segments.values()) and len(scene.things()) >= 1


def test_bench_record_keeps_its_keys(tmp_path) -> None:
    from cloudstudio.bench.panoptic import run

    rec = run("room-chair_under_table-0", tmp_path, size=(80, 60), n_views=16, sweep=False)
    assert {"scene", "pq_scene", "sq", "rq", "miou", "miou_stuff", "seconds"} <= set(rec)
    assert rec["depth_source"] == "ground-truth" and rec["scene"] == "room-chair_under_table-0"
    assert 0.0 <= rec["pq_scene"] <= 1.0 and rec["seconds"] > 0
    assert rec["pq_scene"] <= rec["sq"] + 1e-12  # PQ_c = SQ_c * RQ_c <= SQ_c for every class


class NoisyDepth(SyntheticDepthSource):
    """Ground-truth depth as a briefly trained field reports it: 1 % multiplicative noise, 3 % of
    pixels thrown to random depths (floaters), 5 % missing (low accumulation); it says it is
    rendered depth, so segment() uses the rendered-depth settings as for a NerfDepthSource."""

    rendered_depth = True

    def views(self):
        rng = np.random.default_rng(0)
        for rgb, depth, intr, c2w in super().views():
            d = depth * (1 + 0.01 * rng.standard_normal(depth.shape))
            r = rng.random(depth.shape)
            d = np.where(r < 0.03, rng.uniform(0.2, 6.0, depth.shape), d)
            yield rgb, np.where(r > 0.95, 0, d).astype(np.float32), intr, c2w


@pytest.mark.slow
def test_noisy_depth_gives_a_sane_scene(rooms) -> None:
    src = NoisyDepth(rooms["room-table_top-0"])
    src.indices = src.indices[::2]
    scene = _run(src)
    classes = [s.cls for s in scene.segments.values()]
    # one floor and the walls are still found, the floaters do not become a crowd of objects
    assert classes.count(FLOOR) == 1 and WALL in classes
    assert len(scene.things()) <= 12 and np.all(np.isfinite(scene.field.points))


def test_segment_command_gt_depth_and_untrained_project(rooms, capsys) -> None:
    import argparse

    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.cli_commands import add_parsers
    from cloudstudio.segmentation.scene import PanopticScene

    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers())
    root = rooms["room-empty-0"]
    with pytest.raises(InputError, match="no trained radiance field"):
        args = parser.parse_args(["segment", str(root)])
        args.func(args)
    args = parser.parse_args(["segment", str(root), "--gt-depth", "--max-views", "6"])
    assert args.func(args) == 0
    scene = PanopticScene.load(root)
    captured = capsys.readouterr()
    assert any(s.name == "floor" for s in scene.segments.values()) and "labels written" in captured.out
    assert "Segmenting as a room: the cameras look at one point, but" in captured.err  # --kind auto


def test_segment_command_kind_object(rooms, capsys) -> None:
    """--kind object runs the object-centred method (sizes relative to the capture): on the
    table-top room's ground-truth depth it finds a main object and saves labels that reopen."""
    import argparse

    from cloudstudio.io.errors import InputError
    from cloudstudio.segmentation.cli_commands import add_parsers
    from cloudstudio.segmentation.scene import PanopticScene

    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers())
    root = rooms["room-table_top-0"]
    args = parser.parse_args(["segment", str(root), "--gt-depth", "--kind", "object", "--max-views", "8"])
    assert args.func(args) == 0
    names = {s.name for s in PanopticScene.load(root).segments.values()}
    assert "main_object" in names and "labels written" in capsys.readouterr().out
    args = parser.parse_args(["segment", str(root), "--kind", "object", "--proposer", "x:f"])
    with pytest.raises(InputError, match="--kind room only"):
        args.func(args)
