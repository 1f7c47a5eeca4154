"""Panoptic metrics: PQ^scene, SQ, RQ and mIoU (Panoptic Lifting, Siddiqui et al. 2023).

PQ^scene: the panoptic masks of all test views of a scene are concatenated into one image, so a
segment is the set of its pixels over every view (an id that changes between views is punished).
A segment is (class, instance); stuff classes (``stuff_classes``) are one segment per class
whatever their instance ids. A predicted and a ground-truth segment match when they have the same
class and IoU > 0.5 (so matches are unique). Per class c: PQ_c = ΣIoU / (TP + ½FP + ½FN),
SQ_c = ΣIoU / TP, RQ_c = TP / (TP + ½FP + ½FN); PQ, SQ, RQ are the means over the classes present
in ground truth or prediction (the COCO panopticapi convention). Void ground-truth pixels
(semantic 0) are ignored: they count in no IoU, and a predicted segment lying more than half on
void is not a false positive. mIoU: mean over ground-truth classes of the per-pixel semantic IoU;
mIoU stuff: the same over the stuff classes present. Hand-written: it is a few lines of
counting, and no library here has the scene-level variant.

Inputs: lists of (H,W) arrays: semantic uint8 class ids, instance ints (0 for stuff).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STUFF = (1, 2, 3)


@dataclass
class PanopticResult:
    pq: float
    sq: float
    rq: float
    miou: float
    miou_stuff: float
    per_class: dict[int, dict[str, float]] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"pq_scene": self.pq, "sq": self.sq, "rq": self.rq, "miou": self.miou,
                "miou_stuff": self.miou_stuff,
                "per_class": {str(k): v for k, v in sorted(self.per_class.items())}}


def _segment_ids(sem: np.ndarray, inst: np.ndarray, stuff: tuple[int, ...]) -> np.ndarray:
    """int64 id = class * 2^32 + instance (instance forced to 0 for stuff classes)."""
    inst = np.where(np.isin(sem, stuff), 0, inst).astype(np.int64)
    return sem.astype(np.int64) * (1 << 32) + inst


def panoptic_quality(pred_sem, pred_inst, gt_sem, gt_inst, stuff: tuple[int, ...] = STUFF,
                     void: int = 0) -> PanopticResult:
    """PQ^scene etc. of prediction vs ground truth, each a list of (H,W) arrays (see the docstring)."""
    cat = lambda xs: np.concatenate([np.asarray(x).reshape(-1) for x in xs]) if len(xs) else np.zeros(0, int)
    ps, pi, gs, gi = cat(pred_sem), cat(pred_inst), cat(gt_sem), cat(gt_inst)
    if not (len(ps) == len(pi) == len(gs) == len(gi)):
        raise ValueError("prediction and ground truth masks differ in size")
    valid = gs != void
    p_id, g_id = _segment_ids(ps, pi, stuff), _segment_ids(gs, gi, stuff)
    p_void = ps == void
    g_ids, g_area = np.unique(g_id[valid], return_counts=True)
    keep_p = ~p_void
    p_ids, p_area = np.unique(p_id[keep_p], return_counts=True)  # area incl. pixels on void GT
    pairs, inter = np.unique(np.stack([p_id[valid & keep_p], g_id[valid & keep_p]]), axis=1, return_counts=True)
    p_on_void = dict(zip(*np.unique(p_id[~valid & keep_p], return_counts=True)))
    pa, ga = dict(zip(p_ids, p_area)), dict(zip(g_ids, g_area))
    cls_of = lambda sid: int(sid >> 32)
    stats: dict[int, list[float]] = {}  # class -> [sum IoU, TP, FP, FN]
    matched_p, matched_g = set(), set()
    for (p, g), n in zip(pairs.T, inter):
        if cls_of(p) != cls_of(g):
            continue
        union = pa[p] - p_on_void.get(p, 0) + ga[g] - n
        iou = n / union
        if iou > 0.5:
            s = stats.setdefault(cls_of(g), [0.0, 0, 0, 0])
            s[0] += iou
            s[1] += 1
            matched_p.add(p)
            matched_g.add(g)
    for g in g_ids:
        if g not in matched_g:
            stats.setdefault(cls_of(g), [0.0, 0, 0, 0])[3] += 1
    for p in p_ids:
        if p not in matched_p and p_on_void.get(p, 0) <= 0.5 * pa[p]:
            stats.setdefault(cls_of(p), [0.0, 0, 0, 0])[2] += 1
    per_class = {}
    for c, (siou, tp, fp, fn) in stats.items():
        den = tp + 0.5 * fp + 0.5 * fn
        per_class[c] = {"pq": siou / den if den else 0.0, "sq": siou / tp if tp else 0.0,
                        "rq": tp / den if den else 0.0, "tp": tp, "fp": fp, "fn": fn}
    mean = lambda k: float(np.mean([v[k] for v in per_class.values()])) if per_class else 0.0
    ious = semantic_iou(ps, gs, void)
    for c, v in ious.items():
        per_class.setdefault(c, {})["iou"] = v
    miou = float(np.mean(list(ious.values()))) if ious else 0.0
    st = [v for c, v in ious.items() if c in stuff]
    return PanopticResult(mean("pq"), mean("sq"), mean("rq"), miou, float(np.mean(st)) if st else float("nan"),
                          per_class)


def semantic_iou(pred: np.ndarray, gt: np.ndarray, void: int = 0) -> dict[int, float]:
    """{class: IoU} over the classes present in ``gt`` (flat arrays), void ground truth ignored."""
    valid = gt != void
    out = {}
    for c in np.unique(gt[valid]):
        g, p = gt[valid] == c, pred[valid] == c
        out[int(c)] = float((g & p).sum() / (g | p).sum())
    return out


def match_report(pred_sem, pred_inst, gt_sem, gt_inst, stuff: tuple[int, ...] = STUFF, void: int = 0,
                 top: int = 2) -> list[dict]:
    """Why PQ drops, segment by segment (lists of (H,W) arrays, as ``panoptic_quality``).

    One dict per ground-truth segment: {"gt": (class, instance), "area": pixels, "best":
    [(pred (class, instance), share of the GT's pixels, IoU)] largest overlaps first, up to
    ``top``}: a GT whose best IoU is <= 0.5 is missed (FN); two GTs whose best is the same
    prediction were merged; a GT covered by several predictions was split. Then one dict per
    predicted thing that matches nothing: {"pred": (class, instance), "area", "gt": the GT it
    overlaps most or None} (a false positive unless it lies mostly on void)."""
    cat = lambda xs: np.concatenate([np.asarray(x).reshape(-1) for x in xs])
    ps, pi, gs, gi = cat(pred_sem), cat(pred_inst), cat(gt_sem), cat(gt_inst)
    valid = gs != void
    p_id, g_id = _segment_ids(ps, pi, stuff), _segment_ids(gs, gi, stuff)
    key = lambda sid: (int(sid >> 32), int(sid & 0xFFFFFFFF))
    out, matched = [], set()
    for g in np.unique(g_id[valid]):
        gm = g_id == g
        cand, cnt = np.unique(p_id[gm & (ps != void)], return_counts=True)
        best = []
        for k in np.argsort(-cnt)[:top]:
            pm = (p_id == cand[k]) & valid
            iou = cnt[k] / float((gm | pm).sum())
            best.append((key(cand[k]), float(cnt[k] / gm.sum()), float(iou)))
            if iou > 0.5 and key(cand[k])[0] == key(g)[0]:
                matched.add(int(cand[k]))
        out.append({"gt": key(g), "area": int(gm.sum()), "best": best})
    for p in np.unique(p_id[(ps != void) & ~np.isin(ps, stuff)]):
        if int(p) in matched:
            continue
        pm = p_id == p
        cand, cnt = np.unique(g_id[pm & valid], return_counts=True)
        out.append({"pred": key(p), "area": int(pm.sum()), "gt": key(cand[np.argmax(cnt)]) if len(cnt) else None})
    return out
