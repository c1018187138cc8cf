"""Evaluation of change detection: average precision of the outdated scores per change type.

Input: one row per prior element of an evaluated sample (:data:`ELEMENT_COLUMNS`), with
the truth (:func:`m3tr.changes.detect.outdated_elements`) and the prior model's and the
baseline's scores. Elements beyond the prior model's queries have no prior-model score and
are left out of both (the comparison is paired).

Per change type ``t`` the positives are the outdated elements explained by a change of
type ``t``, the negatives the current elements of the classes those positives have (a
shifted divider is ranked against current dividers and centerlines, not against crossings:
the scores' levels differ by class); ``all`` takes every outdated element against every
current one.
AP is scikit-learn's ``average_precision_score`` (step-wise, no interpolation); precision
and recall are read at ``changes.threshold``. Intervals: the study's paired bootstrap over
samples (:func:`m3tr.evaluation.bootstrap.draw`, ``evaluate.bootstrap_*``): every
resample weights the same samples for both scores, so the difference has its own interval.

The completed map on the changed areas (:func:`changed_area_metrics`): per sample, the
true elements near a change (``changes.attribution_m`` of its geometry, either side) are
the ground truth; the completed local map's elements near one are the predictions (kept
prior elements with score 1, the model's new elements with theirs), for three masks
(:data:`MASKS`); the project's Chamfer AP over all elements (``evaluate:``), paired
bootstrap intervals of the differences.

The groups are :data:`GROUPS` on stale priors; annotated logs (:mod:`m3tr.changes.tbv`) have
their own, and may be scored without a baseline (the prior model's score alone).
"""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pyarrow as pa
from sklearn.metrics import average_precision_score

from m3tr.changes.config import CHANGES_IN_PRIOR
from m3tr.evaluation.bootstrap import BootstrapParams, draw, interval_dict
from m3tr.evaluation.evaluate import EvalParams, evaluate_predictions

ELEMENT_COLUMNS = ("log_id", "sample_id", "element", "cls", "outdated", "change_type", "change_id", "distance_m",
                   "score_model", "score_baseline")
SCORES = ("score_model", "score_baseline")
GROUPS = (*CHANGES_IN_PRIOR, "other", "all")


def _ap(y: np.ndarray, s: np.ndarray, w: np.ndarray | None = None) -> float:
    if w is not None:
        keep = w > 0
        y, s, w = y[keep], s[keep], w[keep]
    if not y.any() or y.all():
        return float("nan")
    return float(average_precision_score(y, s, sample_weight=w))


def _precision_recall(y: np.ndarray, s: np.ndarray, threshold: float, w: np.ndarray | None = None) -> tuple[float, float]:
    w = np.ones(len(y)) if w is None else w.astype(np.float64)
    hit = s >= threshold
    tp = float((w * (hit & y)).sum())
    flagged, pos = float((w * hit).sum()), float((w * y).sum())
    return (tp / flagged if flagged else float("nan")), (tp / pos if pos else float("nan"))


def change_metrics(elements: pl.DataFrame, boot: BootstrapParams, threshold: float,
                   groups: tuple[str, ...] = GROUPS, scores: tuple[str, ...] = SCORES) -> dict:
    """Per group (default :data:`GROUPS`; a change type, ``other`` or ``all``): counts, AP of
    each score and of their difference with intervals, precision and recall at ``threshold``
    (JSON-ready; APs as fractions). ``scores``: :data:`SCORES` or only ``score_model`` (no
    baseline: no difference)."""
    scored = elements.filter(pl.col("score_model").is_not_nan())
    samples = sorted(set(scored["sample_id"].to_list()))
    draws = draw(samples, boot) if boot.samples else None
    index = {s: i for i, s in enumerate(samples)}
    row_sample = np.array([index[s] for s in scored["sample_id"].to_list()], dtype=np.int64)
    outdated = scored["outdated"].to_numpy()
    kind = np.asarray(scored["change_type"].to_list(), dtype=object)
    cls = np.asarray(scored["cls"].to_list(), dtype=object)
    out: dict = {"elements": int(len(elements)), "scored": int(len(scored)), "samples": len(samples),
                 "threshold": threshold, "bootstrap": None if draws is None else draws.describe(), "groups": {}}
    for group in groups:
        if group == "all":
            rows = np.ones(len(outdated), dtype=bool)
        else:
            positive = outdated & (kind == group)
            rows = positive | (~outdated & np.isin(cls, np.unique(cls[positive])))
        y = outdated[rows]
        entry: dict = {"positives": int(y.sum()), "negatives": int((~y).sum()),
                       "classes": sorted(set(cls[rows & outdated].tolist()))}
        reps = {}
        for score in scores:
            s = scored[score].to_numpy()[rows]
            p, r = _precision_recall(y, s, threshold)
            entry[score] = {"AP": _ap(y, s), "precision": p, "recall": r}
            if draws is not None and y.any():
                weights = draws.weights[:, row_sample[rows]]
                reps[score] = np.array([_ap(y, s, w) for w in weights])
                entry[score]["AP_ci"] = interval_dict(reps[score], boot.ci_level)
                pr = np.array([_precision_recall(y, s, threshold, w) for w in weights])
                entry[score]["precision_ci"] = interval_dict(pr[:, 0], boot.ci_level)
                entry[score]["recall_ci"] = interval_dict(pr[:, 1], boot.ci_level)
        if len(scores) == 2:
            a, b = entry["score_model"]["AP"], entry["score_baseline"]["AP"]
            entry["AP_difference"] = {"value": a - b if np.isfinite(a) and np.isfinite(b) else float("nan"),
                                      "ci": interval_dict(reps["score_model"] - reps["score_baseline"], boot.ci_level)
                                      if len(reps) == 2 else None}
        out["groups"][group] = entry
    return out


#: The masks a completion on the changed areas is compared with: the stale prior kept as it
#: is, the elements the prior model judged outdated dropped, the truly outdated ones dropped.
MASKS = ("none", "detected", "given")


def changed_area_metrics(gt: pa.Table, predictions: dict[str, pa.Table], samples: list[str], params: EvalParams,
                         boot: BootstrapParams) -> dict:
    """AP of the completed local maps on the changed areas, per mask of :data:`MASKS`.

    Args:
        gt: the true elements in the changed areas (``instances`` columns), every sample.
        predictions: per mask, the completed local maps' elements in the changed areas: the
            kept prior elements (score 1) and the model's new elements (``predictions`` columns).
        samples: every evaluated sample (a sample without a changed area counts for the
            false positives of its predictions only).

    Returns:
        Per mask ``{"mAP", "AP", "mAP_ci", "counts"}`` and the paired differences
        ``detected - none``, ``given - none``, ``detected - given`` with intervals (fractions).
    """
    draws = draw(samples, boot) if boot.samples else None
    out: dict = {"masks": {}, "differences": {}, "samples": len(samples),
                 "bootstrap": None if draws is None else draws.describe()}
    reps = {}
    for mask in MASKS:
        res = evaluate_predictions(gt, predictions[mask], params, samples=samples, bootstrap=draws)["all"]
        entry = {"mAP": res["mAP"], "AP": res["AP"], "counts": res["counts"]}
        if "replicates" in res:
            reps[mask] = res["replicates"]["mAP"]
            entry["mAP_ci"] = interval_dict(reps[mask], boot.ci_level)
        out["masks"][mask] = entry
    for a, b in (("detected", "none"), ("given", "none"), ("detected", "given")):
        va, vb = out["masks"][a]["mAP"], out["masks"][b]["mAP"]
        value = None if va is None or vb is None else va - vb
        ci = interval_dict(reps[a] - reps[b], boot.ci_level) if a in reps and b in reps else None
        out["differences"][f"{a} - {b}"] = {"value": value, "ci": ci}
    return out
def json_finite(obj):
    """``obj`` with every non-finite float as ``None`` (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_finite(v) for v in obj]
    return obj
