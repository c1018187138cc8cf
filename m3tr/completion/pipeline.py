"""``complete_log``: complete an outdated map prior of one log with a trained model.

Steps: load the model (``best.pt`` and its configuration), read the map file
(:func:`m3tr.maps.prior.load_prior_map`), the log's samples, check that the log has the
model's sensors, cut and drop the prior per sample and run the model
(:mod:`m3tr.completion.local`), move every sample's elements into the city frame and merge
them (:mod:`m3tr.completion.merge`). Nothing is written here: :func:`m3tr.completion.outputs.write_completion`
writes the result, all at once.

The dropped prior elements are merged by the same rule into :attr:`CompletionResult.dropped`:
where the prior is the log's own map, they are the ground truth that the merged predicted
elements are evaluated against (:mod:`m3tr.completion.evaluate`).
"""

from __future__ import annotations

import logging
import os
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from m3tr.changes.detect import Detection, detect_outdated
from m3tr.completion.config import DropSpec
from m3tr.completion.local import (
    CompletionInputError,
    LogSamples,
    SamplePrediction,
    SamplePrior,
    check_sensors,
    read_log_samples,
    run_model,
    sample_priors,
)
from m3tr.completion.merge import MergeConfig, MergedElement, Piece, merge_pieces, patch_polygon
from m3tr.config import to_dict
from m3tr.constants import CLASSES, MapClass
from m3tr.datasets.config import LabelsConfig
from m3tr.errors import MissingFileError
from m3tr.geometry import transform_points
from m3tr.maps.geo import GeoOrigin
from m3tr.maps.prior import PriorMap, load_prior_map
from m3tr.scenarios.config import ScenariosConfig

log = logging.getLogger(__name__)


@dataclass
class CompletionResult:
    """Everything a completion produced (in memory).

    Attributes:
        samples: the log's samples. priors: per sample, its prior and what was dropped.
        predictions: per sample, the model's elements from queries without prior (``None``: skipped).
        merged: the completed map of the log (city frame): prior and predicted elements.
        dropped: the dropped prior elements, merged by the same rule.
        prior: the map read. model_dir: the model. drop: what was dropped.
        summary: counts and parameters (JSON-ready).
    """

    samples: LogSamples
    priors: list[SamplePrior]
    predictions: list[SamplePrediction | None]
    merged: list[MergedElement]
    dropped: list[MergedElement]
    prior: PriorMap
    model_dir: Path
    drop: DropSpec
    patches: list = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    change_scores: list | None = None  # per sample, the outdated score of each prior element (--detect-changes)
    user_dropped: list | None = None  # per sample, what the user's drop left out (before detection)


def resolve_device(device: str) -> torch.device:
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cuda" and not torch.cuda.is_available():
        raise CompletionInputError("device cuda: no CUDA device is available")
    return torch.device(device)


def load_model(model_dir: str | os.PathLike, device: torch.device):
    """The trained model of ``model_dir`` (``best.pt``), in eval mode."""
    from m3tr.training.pipeline import load_trained

    path = Path(model_dir)
    if path.is_file():
        raise CompletionInputError(f"{path}: is a file; --model takes the model folder (models/<name>, with best.pt)")
    if not (path / "best.pt").is_file():
        raise MissingFileError(f"model checkpoint not found: {path / 'best.pt'} (train the model first)")
    model, _ = load_trained(path, "best", device)
    return model


def _pieces(samples: LogSamples, priors: list[SamplePrior], preds: list[SamplePrediction | None]):
    """City-frame pieces: the completed local maps' and the dropped prior elements'."""
    pieces, dropped = [], []
    for s, (pose, pr, pd) in enumerate(zip(samples.city_from_ego, priors, preds)):
        if pd is None:
            continue
        for inst, is_dropped in zip(pr.labels.instances, pr.dropped):
            piece = Piece(inst.cls, "prior", 1.0, transform_points(pose, inst.points), bool(inst.closed), s,
                          tuple(int(i) for i in inst.lanelet_ids))
            (dropped if is_dropped else pieces).append(piece)
        for label, score, pts in zip(pd.labels.tolist(), pd.scores.tolist(), pd.points):
            cls = CLASSES[label]
            pieces.append(Piece(cls, "predicted", float(score), transform_points(pose, pts.astype(np.float64)),
                                cls == MapClass.PED_CROSSING.value, s))
    return pieces, dropped


def complete_log(
    model_dir: str | os.PathLike,
    log_dir: str | os.PathLike,
    map_path: str | os.PathLike,
    drop: DropSpec = DropSpec(),
    origin: GeoOrigin | None = None,
    labels: LabelsConfig = LabelsConfig(),
    scenarios: ScenariosConfig = ScenariosConfig(),
    merge: MergeConfig = MergeConfig(),
    drivable_outline: str = "auto",
    device: str = "auto",
    progress: bool = True,
    detection: Detection | None = None,
) -> CompletionResult:
    """Complete the map prior of one log (module docstring).

    Args:
        model_dir: ``models/<name>`` with ``best.pt``.
        log_dir: an AV2-layout log directory (``{root}/{split}/{log_id}``).
        map_path: the prior: AV2 ``log_map_archive_*.json`` or Lanelet2 ``.osm``.
        drop: what of the prior is outdated.
        origin: WGS84 origin of the map frame (Lanelet2: its projection).
        labels: how elements are cut per sample (the benchmark's ``labels:``).
        scenarios: the scenario rule's parameters (for ``drop.scenario``).
        merge: the merge rule's parameters.
        drivable_outline: Lanelet2 priors, see :func:`m3tr.maps.lanelet2_osm.elements_from_lanelet_map`.
        device: ``auto``, ``cpu`` or ``cuda``.
        progress: a progress bar over the samples.
        detection: judge the kept prior elements with the model's own prior queries first
            (:func:`m3tr.changes.detect.detect_outdated`) and drop the outdated ones too:
            the model runs twice, the second time with what is left.

    Raises:
        MissingFileError: the model, log or map is missing.
        CompletionInputError: the map does not cover the log, the log lacks the model's
            sensors, a dropped lanelet is unknown, the scenario is undefined everywhere.
        ValueError: an unknown class or scenario to drop (from :class:`DropSpec`).
    """
    t0 = time.perf_counter()
    dev = resolve_device(device)
    model = load_model(model_dir, dev)
    samples = read_log_samples(log_dir, labels)
    check_sensors(samples, model.cfg.bev_encoder, model_dir)
    prior = load_prior_map(map_path, origin, labels, drivable_outline)
    pc = model.cfg.pc_range_m
    if (pc[0], pc[3]) != tuple(labels.patch.x_range_m) or (pc[1], pc[4]) != tuple(labels.patch.y_range_m):
        log.warning("model range x %s y %s differs from the label patch %s %s", (pc[0], pc[3]), (pc[1], pc[4]),
                    labels.patch.x_range_m, labels.patch.y_range_m)
    priors = sample_priors(prior, samples, labels, drop, scenarios)
    if not model.cfg.use_prior:
        log.warning("model %s has no prior queries (%s): the prior is not given to it", model_dir, model.cfg.point_encoder)
    from m3tr.training.pipeline import dataset_kwargs

    change_scores = user_dropped = None
    if detection is not None:
        if not model.cfg.use_prior:
            raise CompletionInputError(f"--detect-changes: model {model_dir} has no prior queries "
                                       f"({model.cfg.point_encoder}); only a prior model can judge the prior")
        user_dropped = [p.dropped.copy() for p in priors]
        first = run_model(model, samples, priors, dataset_kwargs(model.cfg), dev, progress)
        priors, change_scores = detect_outdated(priors, first, model.cfg.num_points, model.cfg.point_dims, detection)
        log.info("change detection: %d of %d scored prior elements judged outdated (threshold %g)",
                 sum(int(np.nansum(s >= detection.threshold)) for s in change_scores),
                 sum(int(np.isfinite(s).sum()) for s in change_scores), detection.threshold)
    preds = run_model(model, samples, priors, dataset_kwargs(model.cfg), dev, progress)
    patches = [patch_polygon(p, labels.patch.x_range_m, labels.patch.y_range_m) for p in samples.city_from_ego]
    pieces, dropped_pieces = _pieces(samples, priors, preds)
    merged = merge_pieces(pieces, patches, merge)
    dropped = merge_pieces(dropped_pieces, patches, merge)
    result = CompletionResult(samples, priors, preds, merged, dropped, prior, Path(model_dir), drop, patches,
                              change_scores=change_scores, user_dropped=user_dropped)
    result.summary = _summary(result, pieces, dropped_pieces, labels, merge, time.perf_counter() - t0)
    if detection is not None:
        result.summary["changes"] = _change_summary(result, detection)
    log.info("%s: %d samples, merged %s", samples.log_id, len(samples), result.summary["merged"]["by_source"])
    return result


def _counts(elements) -> dict:
    by = Counter((e.source, e.cls) for e in elements)
    return {src: {c: int(by.get((src, c), 0)) for c in CLASSES} for src in ("prior", "predicted")}


def _summary(result: CompletionResult, pieces, dropped_pieces, labels, merge, seconds: float) -> dict:
    ran = [p for p in result.predictions if p is not None]
    return {
        "log": {"dir": str(result.samples.log_dir), "log_id": result.samples.log_id, "city": result.samples.city},
        "map": result.prior.summary(),
        "model": str(result.model_dir),
        "drop": {"classes": list(result.drop.classes), "lanelet_ids": list(result.drop.lanelet_ids),
                 "scenario": result.drop.scenario, "described": result.drop.describe()},
        "samples": {
            "n": len(result.samples),
            "n_completed": len(ran),
            "skipped_undefined": [sid for sid, pr in zip(result.samples.sample_ids, result.priors) if not pr.defined],
            "prior_elements_given": int(sum(p.n_prior_given for p in ran)),
            "prior_elements_beyond_queries": int(sum(p.n_prior_cut for p in ran)),
            "prior_elements_dropped": int(sum(int(pr.dropped.sum()) for pr, p in zip(result.priors, result.predictions)
                                              if p is not None)),
        },
        "pieces": {"prior": sum(p.source == "prior" for p in pieces), "predicted": sum(p.source == "predicted" for p in pieces),
                   "dropped": len(dropped_pieces),
                   "predicted_kept": sum(p.source == "predicted" and p.score >= merge.score_threshold for p in pieces),
                   "predicted_highest_score": max((float(p.score) for p in pieces if p.source == "predicted"),
                                                  default=None)},
        "merged": {"n": len(result.merged), "by_source": _counts(result.merged)},
        "dropped_merged": {"n": len(result.dropped), "by_class": _counts(result.dropped)["prior"]},
        "params": {"labels": to_dict(labels), "merge": to_dict(merge)},
        "seconds": round(seconds, 2),
    }


def _change_summary(result: CompletionResult, detection: Detection) -> dict:
    by_class = Counter()
    scored = outdated = 0
    for pr, s in zip(result.priors, result.change_scores):
        finite = np.isfinite(s)
        scored += int(finite.sum())
        hit = finite & (np.nan_to_num(s, nan=-1.0) >= detection.threshold)
        outdated += int(hit.sum())
        by_class.update(inst.cls for inst, h in zip(pr.labels.instances, hit) if h)
    return {"threshold": detection.threshold, "displacement_scale_m": detection.displacement_scale_m,
            "scored": scored, "outdated": outdated, "outdated_by_class": {c: int(by_class.get(c, 0)) for c in CLASSES}}
