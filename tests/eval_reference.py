"""A straightforward implementation of the evaluation definition, used as the oracle.

Shapely resampling (2D; for 3D data ``m3tr.geometry.resample_polyline``, since Shapely
measures length in the plane only), one ``scipy.spatial.distance.cdist`` per pair, Python
loops everywhere. Slow on purpose: it is read, not optimised.
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.spatial.distance import cdist

from m3tr.constants import CLASSES
from m3tr.geometry import resample_polyline


def resample_reference(points, closed: bool, num: int) -> np.ndarray:
    """One element resampled by arc length to ``num`` points."""
    pts = np.asarray(points, dtype=np.float64)
    if pts.shape[1] != 2:
        return resample_polyline(pts, num, closed)
    if closed:
        if len(pts) > 1 and np.allclose(pts[0], pts[-1]):
            pts = pts[:-1]
        pts = np.concatenate([pts, pts[:1]])
    if len(pts) < 2:
        return np.repeat(pts, num, axis=0)
    line = shapely.LineString(pts)
    length = line.length
    if length <= 0:
        return np.repeat(pts[:1], num, axis=0)
    if closed:
        distances = np.arange(num) * (length / num)
    else:
        distances = np.linspace(0.0, length, num)
    return shapely.get_coordinates(shapely.line_interpolate_point(line, distances))


def chamfer_reference(a: np.ndarray, b: np.ndarray) -> float:
    d = cdist(a, b, "euclidean")
    return (d.min(axis=1).mean() + d.min(axis=0).mean()) / 2


def _ap(tp: list[bool], n_gt: int) -> float:
    tps, fps, precision, recall = 0, 0, [], []
    for is_tp in tp:
        tps += is_tp
        fps += not is_tp
        precision.append(tps / max(tps + fps, 1e-12))
        recall.append(tps / n_gt)
    mrec = [0.0] + recall + [1.0]
    mpre = [0.0] + precision + [0.0]
    for i in range(len(mpre) - 2, -1, -1):
        mpre[i] = max(mpre[i], mpre[i + 1])
    ap = 0.0
    for i in range(1, len(mrec)):
        if mrec[i] != mrec[i - 1]:
            ap += (mrec[i] - mrec[i - 1]) * mpre[i]
    return ap


def evaluate_reference(
    gt: list[dict],
    pred: list[dict],
    thresholds=(0.5, 1.0, 1.5),
    num: int = 100,
    dims: int = 3,
    max_per_sample: int | None = None,
    gt_in_prior: list[bool] | None = None,
    completion: bool = False,
) -> dict:
    """AP per class and threshold from row dicts (``Table.to_pylist()``).

    ``completion``: drop ground truth in the prior and predictions from prior queries.
    Returns ``{"AP_by_threshold", "AP", "mAP", "tp"}`` keyed like the fast path.
    """
    gts = []
    for i, row in enumerate(gt):
        if len(row["points"]) < 2:
            continue
        if completion and gt_in_prior[i]:
            continue
        pts = np.asarray(row["points"], dtype=np.float64)[:, :dims]
        gts.append((row["sample_id"], row["cls"], resample_reference(pts, bool(row["closed"]), num)))
    preds = []
    for i, row in enumerate(pred):
        if len(row["points"]) < 2:
            continue
        pts = np.asarray(row["points"], dtype=np.float64)[:, :dims]
        # a prediction is a closed ring where its row says so, else when it is a crossing
        closed = bool(row["closed"]) if row.get("closed") is not None else row["cls"] == "ped_crossing"
        preds.append((i, row["sample_id"], row["cls"], float(row["score"]), row["from_prior_query"], pts, closed))
    if max_per_sample is not None:
        by_sample: dict[str, list] = {}
        for p in preds:
            by_sample.setdefault(p[1], []).append(p)
        kept = []
        for plist in by_sample.values():
            kept.extend(sorted(plist, key=lambda p: (-p[3], p[0]))[:max_per_sample])
        preds = sorted(kept, key=lambda p: p[0])
    if completion:
        preds = [p for p in preds if not p[4]]
    out = {"AP_by_threshold": {}, "AP": {}, "tp": {}}
    for cls in CLASSES:
        cls_gt = [(k, g) for k, g in enumerate(gts) if g[1] == cls]
        by_sample: dict[str, list] = {}
        for k, g in cls_gt:
            by_sample.setdefault(g[0], []).append((k, g))
        cls_pred = sorted([p for p in preds if p[2] == cls], key=lambda p: (-p[3], p[0]))
        best = []
        for p in cls_pred:
            pts = resample_reference(p[5], p[6], num)
            best_k, best_d = None, np.inf
            for k, g in by_sample.get(p[1], []):
                d = chamfer_reference(pts, g[2])
                if d < best_d:
                    best_k, best_d = k, d
            best.append((best_k, best_d))
        out["AP_by_threshold"][cls] = {}
        out["tp"][cls] = {}
        for t in thresholds:
            taken = set()
            tp = []
            for k, d in best:
                if k is not None and d <= t and k not in taken:
                    taken.add(k)
                    tp.append(True)
                else:
                    tp.append(False)
            key = repr(float(t))
            out["tp"][cls][key] = sum(tp)
            out["AP_by_threshold"][cls][key] = _ap(tp, len(cls_gt)) if cls_gt else None
        vals = list(out["AP_by_threshold"][cls].values())
        out["AP"][cls] = None if not cls_gt else sum(vals) / len(vals)
    present = [v for v in out["AP"].values() if v is not None]
    out["mAP"] = sum(present) / len(present) if present else None
    return out
