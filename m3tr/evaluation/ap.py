"""Greedy matching and all-point-interpolated average precision (MapTR's definition).

For one class and threshold ``t``, predictions are visited in descending score order
(ties: table order). A prediction is a true positive if the closest ground-truth element
of its class in its sample (smallest Chamfer distance, first in table order on a tie) is
within ``t`` (``<= t``) and not yet taken; otherwise it is a false positive. There is no
fallback to the second-closest element. Because of that, whether a prediction is a true
positive depends only on the earlier predictions with the same closest element, so the
greedy pass reduces to "first prediction in score order per closest element, among those
within ``t``", computed here without a loop over predictions.

AP is the area under the precision-recall curve after making precision monotonically
non-increasing (all-point interpolation, MapTR's ``average_precision(..., 'area')``),
recall normalised by the number of ground-truth elements.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

NDArrayFloat = NDArray[np.floating]
NDArrayInt = NDArray[np.integer]

#: Chamfer distances closer than this (metres) are a tie when choosing the closest element.
TIE_M = 1e-9
#: Recall levels at which precision-recall curves are stored for plotting.
PR_RECALL_LEVELS = np.linspace(0.0, 1.0, 101)


def closest_gt(
    n_pred: int, pi: NDArrayInt, gj: NDArrayInt, cd: NDArrayFloat
) -> tuple[NDArrayInt, NDArrayFloat]:
    """The closest ground-truth element of every prediction among its candidate pairs.

    Args:
        n_pred: number of predictions.
        pi, gj, cd: (K,) candidate pairs (prediction, ground truth, Chamfer distance).

    Returns:
        ``(best_gt (n_pred,), best_cd (n_pred,))``: -1 and +inf where a prediction has no
        candidate. Ties on distance (within :data:`TIE_M`) go to the smaller
        ground-truth index.
    """
    best_gt = np.full(n_pred, -1, dtype=np.int64)
    best_cd = np.full(n_pred, np.inf)
    if len(pi) == 0:
        return best_gt, best_cd
    np.minimum.at(best_cd, pi, cd)
    # Distances within TIE_M of the minimum are ties (identical elements can differ in
    # the last bits of a batched product); the first ground-truth element wins.
    near = np.flatnonzero(cd <= best_cd[pi] + TIE_M)
    order = near[np.lexsort((gj[near], pi[near]))]
    first = np.ones(len(order), dtype=bool)
    first[1:] = pi[order][1:] != pi[order][:-1]
    sel = order[first]
    best_gt[pi[sel]] = gj[sel]
    best_cd[pi[sel]] = cd[sel]
    return best_gt, best_cd


def greedy_tp(best_gt: NDArrayInt, best_cd: NDArrayFloat, threshold: float) -> NDArray[np.bool_]:
    """True positives of predictions already sorted by descending score.

    Args:
        best_gt: (n,) closest ground-truth index per prediction (-1: none), in score order.
        best_cd: (n,) its Chamfer distance.
        threshold: metres.

    Returns:
        (n,) bool: the first prediction (in the given order) of each closest element
        among those within ``threshold``.
    """
    tp = np.zeros(len(best_gt), dtype=bool)
    within = np.flatnonzero((best_cd <= threshold) & (best_gt >= 0))
    if len(within):
        _, first = np.unique(best_gt[within], return_index=True)
        tp[within[first]] = True
    return tp


def precision_recall(tp: NDArray[np.bool_], n_gt: int) -> tuple[NDArrayFloat, NDArrayFloat]:
    """Cumulative precision and recall of score-ordered true/false positives.

    Args:
        tp: (n,) bool, in descending score order.
        n_gt: number of ground-truth elements (> 0).

    Returns:
        ``(precision (n,), recall (n,))``.
    """
    eps = np.finfo(np.float32).eps
    tp_cum = np.cumsum(tp, dtype=np.float64)
    fp_cum = np.cumsum(~tp, dtype=np.float64)
    recall = tp_cum / max(float(n_gt), eps)
    precision = tp_cum / np.maximum(tp_cum + fp_cum, eps)
    return precision, recall


def average_precision(precision: NDArrayFloat, recall: NDArrayFloat) -> float:
    """All-point-interpolated AP: area under the monotone precision envelope.

    Args:
        precision, recall: (n,) cumulative curves in score order.

    Returns:
        AP in [0, 1]; 0 for an empty curve.
    """
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    steps = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[steps + 1] - mrec[steps]) * mpre[steps + 1]))


def interpolated_curve(precision: NDArrayFloat, recall: NDArrayFloat) -> NDArrayFloat:
    """Interpolated precision (max precision at recall >= r) at :data:`PR_RECALL_LEVELS`.

    Returns:
        (101,) precision; 0 at recall levels the predictions never reach.
    """
    if len(recall) == 0:
        return np.zeros(len(PR_RECALL_LEVELS))
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    idx = np.searchsorted(recall, PR_RECALL_LEVELS - 1e-12, side="left")
    out = np.zeros(len(PR_RECALL_LEVELS))
    ok = idx < len(recall)
    out[ok] = envelope[idx[ok]]
    return out
