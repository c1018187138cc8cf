"""Every prior element of a log's samples scored for being outdated, beside its truth.

Shared by the study's ``changes@<model>`` stage (stale priors, the truth from the true map:
:mod:`m3tr.changes.stage`) and ``m3tr changes`` (real logs with annotated changes, the truth
from the annotations: :mod:`m3tr.changes.tbv`). The prior model runs with the whole prior as
its prior; the baseline (prior-free, optional for ``m3tr changes``) on the sensors alone. Each
prior element of each sample gets both outdated scores (:mod:`m3tr.changes.detect`) and its
truth: one row of :data:`ELEMENT_SCHEMA` (table ``change_elements``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import torch

from m3tr.changes.config import ChangesConfig
from m3tr.changes.detect import ElementTruth, baseline_scores, prior_model_scores
from m3tr.completion.local import LogSamples, SamplePrior, run_model
from m3tr.completion.pipeline import load_model, resolve_device
from m3tr.errors import ConfigError

#: The columns of a scored prior element (table ``change_elements``), as polars types.
ELEMENT_SCHEMA = {"log_id": pl.String, "sample_id": pl.String, "element": pl.Int32, "cls": pl.String,
                  "outdated": pl.Boolean, "change_type": pl.String, "change_id": pl.String, "distance_m": pl.Float64,
                  "score_model": pl.Float64, "score_baseline": pl.Float64}
#: ``distance_m`` is capped here (an element with nothing of its class near has an infinite distance).
MAX_DISTANCE_M = 1e6


@dataclass
class ScoringModels:
    """The prior model (with prior queries) and the prior-free baseline, on one device.

    Attributes:
        prior: the model whose prior queries score the prior. baseline: ``None`` scores no baseline.
    """

    prior: torch.nn.Module
    baseline: torch.nn.Module | None
    device: torch.device


def load_scoring_models(prior_dir: Path, baseline_dir: Path | None, device: str, prior_name: str,
                        baseline_name: str = "") -> ScoringModels:
    """Load both models and check their kinds.

    Args:
        prior_dir, baseline_dir: model folders (``best.pt``); no baseline: ``None``.
        device: ``auto``, ``cpu`` or ``cuda``.
        prior_name, baseline_name: how an error names each (the parameter key or option and its value).

    Raises:
        ConfigError: the prior model has no prior queries, or the baseline has them.
        MissingFileError: a checkpoint is missing.
    """
    dev = resolve_device(device)
    prior = load_model(prior_dir, dev)
    if not prior.cfg.use_prior:
        raise ConfigError(f"{prior_name} has no prior queries: it cannot score a prior")
    baseline = None
    if baseline_dir is not None:
        baseline = load_model(baseline_dir, dev)
        if baseline.cfg.use_prior:
            raise ConfigError(f"{baseline_name} has prior queries; the baseline is prior-free")
    return ScoringModels(prior, baseline, dev)


def score_log(log_id: str, samples: LogSamples, priors: list[SamplePrior], truths: list[ElementTruth],
              models: ScoringModels, cfg: ChangesConfig = ChangesConfig(), progress: bool = True) -> list[dict]:
    """The rows of :func:`score_log_with_predictions`, without the predictions."""
    return score_log_with_predictions(log_id, samples, priors, truths, models, cfg, progress)[0]


def score_log_with_predictions(log_id: str, samples: LogSamples, priors: list[SamplePrior], truths: list[ElementTruth],
                               models: ScoringModels, cfg: ChangesConfig = ChangesConfig(),
                               progress: bool = True) -> tuple[list[dict], list]:
    """The rows of every prior element of every sample of one log (module docstring).

    Args:
        samples: the log's samples; priors: their priors (every element kept).
        truths: per sample, the truth of its kept prior elements.
        models: the prior model and the baseline.
        cfg: ``changes.displacement_scale_m`` (the scores' scale).

    Returns:
        One dict per element with the keys of :data:`ELEMENT_SCHEMA` (``score_baseline``
        NaN without a baseline), and the prior model's predictions per sample with the whole
        prior given (:class:`~m3tr.completion.local.SamplePrediction`, ``None`` where skipped).
    """
    from m3tr.training.pipeline import dataset_kwargs

    scale = cfg.displacement_scale_m
    pm = run_model(models.prior, samples, priors, dataset_kwargs(models.prior.cfg), models.device, progress)
    bl = (run_model(models.baseline, samples, priors, dataset_kwargs(models.baseline.cfg), models.device, progress)
          if models.baseline is not None else None)
    rows = []
    for s, sid in enumerate(samples.sample_ids):
        if pm[s] is None:  # a skipped sample (none with every prior element kept)
            continue
        prior = priors[s].kept
        t = truths[s]
        m = prior_model_scores(prior, pm[s], models.prior.cfg.num_points, models.prior.cfg.point_dims, scale)
        b = (baseline_scores(prior, bl[s], models.baseline.cfg.num_points, models.baseline.cfg.point_dims, scale)
             if bl is not None else np.full(len(prior), np.nan))
        for j, inst in enumerate(prior):
            rows.append({"log_id": log_id, "sample_id": sid, "element": j, "cls": inst.cls,
                         "outdated": bool(t.outdated[j]), "change_type": t.change_type[j], "change_id": t.change_id[j],
                         "distance_m": float(min(t.distance_m[j], MAX_DISTANCE_M)), "score_model": float(m[j]),
                         "score_baseline": float(b[j])})
    return rows, pm


def elements_frame(rows: list[dict]) -> pl.DataFrame:
    """The rows of :func:`score_log` as one frame of :data:`ELEMENT_SCHEMA`."""
    return pl.DataFrame(rows, schema=ELEMENT_SCHEMA)
