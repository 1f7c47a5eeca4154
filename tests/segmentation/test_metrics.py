"""Known-answer tests of PQ^scene, SQ, RQ and mIoU (arithmetic in the comments)."""

from __future__ import annotations

import numpy as np
import pytest

from cloudstudio.segmentation.metrics import panoptic_quality

F, O = 1, 9  # floor (stuff), object (thing)


def test_two_classes_all_matched() -> None:
    gt_sem = np.array([[F, F, O, O], [F, F, O, O]])
    gt_inst = np.array([[0, 0, 1, 1], [0, 0, 2, 2]])
    pr_sem = np.array([[F, F, O, O], [F, O, O, O]])
    pr_inst = np.array([[0, 0, 7, 7], [0, 7, 8, 8]])
    r = panoptic_quality([pr_sem], [pr_inst], [gt_sem], [gt_inst])
    # floor: 3 of 4 px, IoU 3/4. obj1 vs 7: inter 2, union 2 + 3 - 2 = 3 -> 2/3. obj2 vs 8: 1.
    # PQ_floor = 0.75, PQ_object = (2/3 + 1) / 2 = 5/6; PQ = (0.75 + 5/6) / 2; RQ = 1.
    assert r.pq == pytest.approx((0.75 + 5 / 6) / 2)
    assert r.sq == pytest.approx(r.pq) and r.rq == 1.0
    # semantic: floor IoU 3/4; object pred 5 px, gt 4 px, inter 4 -> 4/5. mIoU = 0.775
    assert r.miou == pytest.approx(0.775) and r.miou_stuff == pytest.approx(0.75)


def test_false_positive_negative_and_void() -> None:
    gt_sem = np.array([[F, F, O, 0], [F, F, O, 0]])
    gt_inst = np.array([[0, 0, 1, 0], [0, 0, 1, 0]])
    pr_sem = np.array([[F, F, 5, O], [F, F, 5, O]])   # object called "chair" (5); 2 px on void
    pr_inst = np.array([[0, 0, 3, 4], [0, 0, 3, 4]])
    r = panoptic_quality([pr_sem], [pr_inst], [gt_sem], [gt_inst])
    # floor: IoU 1 -> PQ 1. object: gt 1 unmatched -> FN; pred 4 lies wholly on void -> not FP:
    # PQ_object = 0 / (0 + 0.5) = 0. chair: pred 3 has no gt chair -> FP: PQ_chair = 0.
    # PQ = (1 + 0 + 0) / 3.
    assert r.pq == pytest.approx(1 / 3)
    assert r.per_class[9]["fn"] == 1 and r.per_class[9]["fp"] == 0 and r.per_class[5]["fp"] == 1
    # void pixels count in no IoU: object semantic IoU = 0 / 2 (pred object px are on void only)
    assert r.per_class[9]["iou"] == 0.0 and r.per_class[1]["iou"] == 1.0


def test_scene_level_concatenation_punishes_changing_ids() -> None:
    gt_sem = [np.array([[O, O, F, F]]), np.array([[O, O, F, F]])]
    gt_inst = [np.array([[1, 1, 0, 0]]), np.array([[1, 1, 0, 0]])]
    same = [np.array([[5, 5, 0, 0]]), np.array([[5, 5, 0, 0]])]
    changed = [np.array([[5, 5, 0, 0]]), np.array([[6, 6, 0, 0]])]
    # ids kept across views: the object matches with IoU 1 -> PQ = (1 + 1) / 2 = 1
    assert panoptic_quality(gt_sem, same, gt_sem, gt_inst).pq == pytest.approx(1.0)
    # id changes: each pred covers 2 of the 4 gt px, IoU 2/4 = 0.5 is not > 0.5 -> 1 FN, 2 FP:
    # PQ_object = 0; PQ = (1 + 0) / 2
    r = panoptic_quality(gt_sem, changed, gt_sem, gt_inst)
    assert r.pq == pytest.approx(0.5) and r.per_class[9]["fp"] == 2


def test_stuff_instances_are_one_segment_per_class() -> None:
    W = 2
    gt_sem = np.array([[W, W, W, W]])
    gt_inst = np.zeros((1, 4), int)
    pr_inst = np.array([[1, 1, 2, 2]])  # two wall segment ids in the prediction: still one "wall"
    r = panoptic_quality([gt_sem], [pr_inst], [gt_sem], [gt_inst])
    assert r.pq == 1.0 and r.per_class[2]["tp"] == 1


def test_size_mismatch_raises() -> None:
    with pytest.raises(ValueError):
        panoptic_quality([np.zeros((2, 2))], [np.zeros((2, 2))], [np.zeros((2, 3))], [np.zeros((2, 3))])


def test_match_report_names_merged_missed_and_false_positive_segments() -> None:
    from cloudstudio.segmentation.metrics import match_report

    # GT: floor (1) everywhere, objects 9/1 and 9/2 side by side; prediction merges the two
    # objects into 9/5 and adds a false positive 9/6 on the floor
    gs = np.ones((4, 8), np.uint8)
    gi = np.zeros((4, 8), np.uint16)
    gs[:2, :2], gi[:2, :2] = 9, 1
    gs[:2, 2:4], gi[:2, 2:4] = 9, 2
    ps, pi = np.ones_like(gs), np.zeros_like(gi)
    ps[:2, :4], pi[:2, :4] = 9, 5
    ps[3, 6:], pi[3, 6:] = 9, 6
    rep = match_report([ps], [pi], [gs], [gi])
    by_gt = {r["gt"]: r for r in rep if "best" in r}
    assert by_gt[(9, 1)]["best"][0][0] == (9, 5) and by_gt[(9, 2)]["best"][0][0] == (9, 5)  # merged
    assert by_gt[(9, 1)]["best"][0][2] == 0.5  # IoU 4/8: not a match
    assert by_gt[(1, 0)]["best"][0][0] == (1, 0)
    fps = {r["pred"]: r for r in rep if "pred" in r}
    assert set(fps) == {(9, 5), (9, 6)} and fps[(9, 6)]["gt"] == (1, 0) and fps[(9, 6)]["area"] == 2
