"""What the tables and claims read: the study's metrics files, the paper's numbers, provenance.

:class:`StudyResults` holds everything the builders of :mod:`m3tr.reports.tables` and
:mod:`m3tr.reports.claims` need, already read from the stage outputs by
:mod:`m3tr.reports.report`. Values are fractions in [0, 1] throughout (the metrics files'
unit); the paper's published percentages are converted on reading (:func:`paper_value`),
so that every number is written by the one formatter (:func:`m3tr.formatting.percent`).

**Intervals.** Each model's bootstrap replicates of mAP^C and mAP (``bootstrap/<model>.parquet``,
written by the evaluate stage) come as :class:`Replicates`; :func:`estimate` pairs a value
with its replicates, and :func:`mean_estimate` / :func:`difference` combine estimates
replicate by replicate. Replicates of two models are *paired* (replicate ``b`` of both was
computed on the same resampled samples) when their draws have the same digest
(:mod:`m3tr.evaluation.bootstrap`); combining unpaired or missing replicates gives an
estimate without an interval, never a wrong one.

**Provenance.** The notes say what the runs did, not what the plan asked for: steps, epochs,
the base's steps, the epoch of ``best.pt`` and the BEV encoder and sensors of each model come
from its metrics file's ``training`` entry (:class:`TrainingRecord`, copied by the evaluate
stage from ``models/<model>/run.json``); a metrics file without one is named as such.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from m3tr.constants import SCENARIOS
from m3tr.evaluation.bootstrap import interval
from m3tr.formatting import MISSING, percent
from m3tr.study import Plan, PlannedModel

PAPER_SOURCE = "Immel et al., M3TR, ICCV 2025"
#: Interval coverage assumed where no metrics file states one.
DEFAULT_CI_LEVEL = 0.95


@dataclass(frozen=True)
class Replicates:
    """One model's bootstrap replicates.

    Attributes:
        values: ``{(scenario, metric): (B,) fractions}`` with ``metric`` ``mAP_C`` or ``mAP``
            (NaN: the resample had no ground truth).
        digest: identifies the draws (equal digests: paired replicates).
        level: coverage of the intervals (``evaluate.ci_level``).
    """

    values: dict[tuple[str, str], np.ndarray]
    digest: str
    level: float = DEFAULT_CI_LEVEL


@dataclass(frozen=True)
class Estimate:
    """A value with its bootstrap replicates (if any).

    Attributes:
        value: the point estimate (fraction), ``None`` where there is none.
        replicates: (B,) replicate values, or ``None``.
        digest: the draws the replicates come from.
        level: interval coverage.
    """

    value: float | None
    replicates: np.ndarray | None = None
    digest: str | None = None
    level: float = DEFAULT_CI_LEVEL

    @property
    def interval(self) -> tuple[float, float] | None:
        """The percentile interval of the replicates, or ``None``."""
        if self.value is None or self.replicates is None:
            return None
        return interval(self.replicates, self.level)


def _paired(estimates: Sequence[Estimate]) -> bool:
    digests = {e.digest for e in estimates}
    return all(e.replicates is not None for e in estimates) and len(digests) == 1 and None not in digests


def mean_estimate(estimates: Sequence[Estimate]) -> Estimate:
    """The mean of the estimates that have a value, replicate by replicate where all are paired."""
    present = [e for e in estimates if e.value is not None]
    if not present:
        return Estimate(None)
    value = sum(e.value for e in present) / len(present)
    if not _paired(present):
        return Estimate(value, level=present[0].level)
    reps = np.mean(np.stack([e.replicates for e in present]), axis=0)
    return Estimate(value, reps, present[0].digest, present[0].level)


def difference(a: Estimate, b: Estimate) -> Estimate:
    """``a - b``; its replicates are the paired differences (none where ``a`` and ``b`` are not paired)."""
    if a.value is None or b.value is None:
        return Estimate(None)
    if not _paired([a, b]):
        return Estimate(a.value - b.value, level=a.level)
    return Estimate(a.value - b.value, a.replicates - b.replicates, a.digest, a.level)


@dataclass(frozen=True)
class StudyResults:
    """Everything the tables read.

    Attributes:
        plan: the models of the study and the datasets.
        metrics: ``{model name: metrics-file mapping}`` (contract format).
        datasets: datasets whose tables are filled (``tables.datasets``).
        profile: parameter profile name printed on the tables.
        paper: the parsed paper YAML (percent), or ``None``.
        labels: per dataset, the measured label features (table 6, :func:`m3tr.reports.labels.label_features`).
        bootstrap: ``{model name: replicates}`` of the models evaluated with bootstrap draws.
        ladder: the budget ladder's summary (:func:`m3tr.reports.ladder_summary.read_ladder`), or ``None``.
    """

    plan: Plan
    metrics: dict[str, dict[str, Any]]
    datasets: tuple[str, ...]
    profile: str = "default"
    paper: dict[str, Any] | None = None
    labels: dict[str, dict[str, Any]] = field(default_factory=dict)
    bootstrap: dict[str, Replicates] = field(default_factory=dict)
    ladder: dict[str, Any] | None = None

    def ci_level(self) -> float:
        """The interval coverage of the study (the first model's; one ``evaluate:`` section serves all)."""
        return next((r.level for r in self.bootstrap.values()), DEFAULT_CI_LEVEL)


def mean(values: Iterable[float | None]) -> float | None:
    """Mean of the values that exist (``None`` and NaN left out); ``None`` if none does."""
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(vals) / len(vals) if vals else None


def scenario_entry(metrics: dict[str, Any] | None, scenario: str) -> dict[str, Any] | None:
    """The ``scenarios.<scenario>`` entry of a metrics file, or ``None``."""
    if not metrics:
        return None
    return (metrics.get("scenarios") or {}).get(scenario)


def fraction(value: Any) -> float | None:
    """A stored value as a float fraction (``None`` stays ``None``)."""
    return None if value is None else float(value)


def estimate(results: StudyResults, model: PlannedModel, scenario: str, metric: str) -> Estimate:
    """``metric`` (``mAP_C`` or ``mAP``) of ``model`` under ``scenario`` with its replicates."""
    entry = scenario_entry(results.metrics.get(model.name), scenario)
    value = None if entry is None else fraction(entry.get(metric))
    reps = results.bootstrap.get(model.name)
    if value is None or reps is None or (scenario, metric) not in reps.values:
        return Estimate(value, level=results.ci_level())
    return Estimate(value, reps.values[(scenario, metric)], reps.digest, reps.level)


def paper_row(rows: list[dict[str, Any]], group: str, scenario: str) -> dict[str, Any] | None:
    """The paper's row of ``group`` (e.g. ``m3tr_expert``) under ``scenario``, or ``None``."""
    for row in rows:
        if row.get("method") == group and row.get("scenario") == scenario:
            return row
    return None


def from_paper(value: Any) -> float | None:
    """A published percentage as a fraction."""
    return None if value is None else float(value) / 100.0


def paper_value(paper: dict[str, Any] | None, section: str, group: str, scenario: str) -> float | None:
    """The paper's mAP (fraction) of ``group`` under ``scenario`` in table ``section``."""
    rows = ((paper or {}).get(section) or {}).get("rows", [])
    row = paper_row(rows, group, scenario)
    return None if row is None else from_paper(row.get("mAP"))


# ---------------------------------------------------------------------------- provenance


@dataclass(frozen=True)
class TrainingRecord:
    """What a metrics file records of the training it evaluates (its ``training`` entry, written
    by the evaluate stage from ``models/<model>/run.json``: :func:`m3tr.evaluation.pipeline.training_record`).

    Attributes:
        epochs: epochs the run trained.
        steps: optimizer steps the run did.
        fine_tuned: started from the dataset's shared base (else from scratch).
        base_steps: optimizer steps of that base (``None``: from scratch, or not recorded).
        best_epoch: the epoch of ``best.pt`` (``None``: not recorded).
        encoder: the BEV encoder (``lidar_bev``, ``camera_lss``; ``None``: not recorded).
        sensors: what the encoder reads (``lidar``, ``cameras``).
        backbone: the camera backbone (``None`` for the LiDAR encoder).
    """

    epochs: int
    steps: int
    fine_tuned: bool
    base_steps: int | None = None
    best_epoch: int | None = None
    encoder: str | None = None
    sensors: tuple[str, ...] = ()
    backbone: str | None = None

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainingRecord:
        bev = data.get("bev") or {}
        return cls(int(data["epochs"]), int(data["steps"]), bool(data["fine_tuned"]), data.get("base_steps"),
                   data.get("best_epoch"), bev.get("encoder"), tuple(bev.get("sensors") or ()), bev.get("backbone"))

    @property
    def bev_text(self) -> str:
        """``LiDAR-only BEV (lidar_bev)``, ``camera-only BEV (camera_lss, resnet50)``, or "not recorded"."""
        if self.encoder is None:
            return "BEV encoder not recorded"
        kind = {("lidar",): "LiDAR-only", ("cameras",): "camera-only"}.get(self.sensors, "camera + LiDAR")
        return f"{kind} BEV ({self.encoder}{', ' + self.backbone if self.backbone else ''})"


def training_record(results: StudyResults, model: PlannedModel) -> TrainingRecord | None:
    """The run record of ``model``'s training, or ``None`` where its metrics file has none."""
    data = (results.metrics.get(model.name) or {}).get("training")
    return None if not data else TrainingRecord.from_dict(data)


def epochs_text(epochs: Iterable[int | None]) -> str:
    """The epochs the runs trained (``3`` or ``3/24``); :data:`MISSING` where none is recorded."""
    values = sorted({e for e in epochs if e is not None})
    return "/".join(str(e) for e in values) if values else MISSING


def _steps_text(values: Iterable[int | None]) -> str:
    steps = sorted({v for v in values if v is not None})
    if not steps:
        return "an unrecorded number of steps"
    return "/".join(f"{v:,}" for v in steps) + (" step" if steps == [1] else " steps")


def _recorded(results: StudyResults, models: Iterable[PlannedModel]) -> tuple[dict[str, TrainingRecord], list[str]]:
    """``({name: record}, names without a record)`` of ``models`` (each once)."""
    records, missing = {}, []
    for m in {m.name: m for m in models}.values():
        record = training_record(results, m)
        if record is None:
            missing.append(m.name)
        else:
            records[m.name] = record
    return records, missing


def _unrecorded(names: list[str]) -> str:
    return f"not recorded for {', '.join(names)} (metrics file without a training record: re-run model@<model>)"


def training_note(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    """How a block's models were trained, as their runs record it (not as planned): "fine-tuned N
    steps from a shared prior-free base of M steps", or from scratch, and which epoch ``best.pt`` is."""
    records, missing = _recorded(results, models)
    tuned = [r for r in records.values() if r.fine_tuned]
    scratch = [r for r in records.values() if not r.fine_tuned]
    parts = []
    if tuned:
        parts.append(f"fine-tuned {_steps_text(r.steps for r in tuned)} from a shared prior-free base of "
                     f"{_steps_text(r.base_steps for r in tuned)} (the MapTRv2 configuration without a prior, one per "
                     f"dataset, every row from the same checkpoint; a CPU-budget deviation from the paper, which "
                     f"trains every model from scratch)")
    if scratch:
        parts.append(f"from scratch, {_steps_text(r.steps for r in scratch)}")
    if missing:
        parts.append(_unrecorded(missing))
    text = "Training: " + ("; ".join(parts) or "no model")
    early = [f"{name} (epoch {r.best_epoch} of {r.epochs})" for name, r in records.items()
             if r.best_epoch is not None and r.best_epoch != r.epochs]
    if records:
        text += ("; best.pt (the best validation, ties to the latest epoch) is an earlier epoch for " + ", ".join(early)
                 if early else "; best.pt is each run's last epoch")
    return text


def sensors_note(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    """Each model's BEV encoder and the sensors it reads, as its run records them."""
    records, missing = _recorded(results, models)
    by_text: dict[str, list[str]] = {}
    for name, record in records.items():
        by_text.setdefault(record.bev_text, []).append(name)
    if len(by_text) == 1 and not missing:
        parts = [f"{next(iter(by_text))} for every row"]
    else:
        parts = [f"{text}: {', '.join(names)}" for text, names in by_text.items()]
    if missing:
        parts.append(_unrecorded(missing))
    return "BEV encoder and sensors: " + ("; ".join(parts) or "no model")


def coverage_note(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    """How many samples each scenario evaluates, from the metrics files (``counts.samples``).

    A scenario is evaluated on the samples where it is defined: the ego scenarios leave out
    the samples without an ego lanelet (``docs/benchmark.md``), so their counts can be below
    ``no_prior``'s, which covers the whole split.
    """
    counts: dict[str, int] = {}
    for m in models:
        for scenario, entry in (results.metrics.get(m.name, {}).get("scenarios") or {}).items():
            n = ((entry or {}).get("counts") or {}).get("samples")
            if isinstance(n, int):
                counts[scenario] = max(n, counts.get(scenario, 0))
    if not counts:
        return "Evaluated samples per scenario: not recorded"
    order = [s for s in SCENARIOS if s in counts]
    whole = counts.get("no_prior")
    parts = []
    for s in order:
        short = f" ({whole - counts[s]} without it defined)" if whole is not None and counts[s] < whole else ""
        parts.append(f"{s} {counts[s]}{short}")
    return "Evaluated samples per scenario: " + ", ".join(parts)


def _splits(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    splits = sorted({str(results.metrics.get(m.name, {}).get("split")) for m in models if m.name in results.metrics})
    return ", ".join(splits) if splits else "not evaluated"


def _eval_params(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    seen: list[str] = []
    for m in models:
        params = results.metrics.get(m.name, {}).get("params") or {}
        text = ", ".join(f"{k}={v}" for k, v in sorted(params.items()))
        if text and text not in seen:
            seen.append(text)
    return "; ".join(seen) if seen else "not recorded"


def intervals_note(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    """How the intervals of a block were drawn (from the metrics files' ``bootstrap`` entries)."""
    seen: list[str] = []
    n_without = 0
    for m in {m.name: m for m in models}.values():
        boot = results.metrics.get(m.name, {}).get("bootstrap") if m.name in results.metrics else None
        if not boot or m.name not in results.bootstrap:
            n_without += m.name in results.metrics
            continue
        text = (f"{percent(boot['ci_level'], digits=0, unit=True)} percentile bootstrap over the "
                f"{boot['units']} {boot['unit']}s of the split (B = {boot['samples']}, seed {boot['seed']})")
        if text not in seen:
            seen.append(text)
    if not seen:
        return "Intervals: none (evaluated without bootstrap draws, evaluate.bootstrap_samples: 0)"
    text = "Intervals [lo, hi]: " + "; ".join(seen) + "; a Δ interval pairs the two models' resamples"
    if len(seen) > 1:
        text += " (several draws: models of different draws are not paired, their Δ has no interval)"
    if n_without:
        text += f"; {n_without} model(s) without intervals"
    return text


def our_notes(results: StudyResults, dataset: str, models: Iterable[PlannedModel], metric_text: str) -> list[str]:
    """The provenance lines of one of our blocks: dataset, profile and split, metric and evaluation parameters, intervals."""
    models = list(models)
    return [
        f"Dataset: {results.plan.dataset_label(dataset)}",
        f"Profile: {results.profile} · split: {_splits(results, models)} · epochs per row in the table",
        training_note(results, models),
        sensors_note(results, models),
        coverage_note(results, models),
        f"Metric: {metric_text}; evaluation parameters: {_eval_params(results, models)}",
        intervals_note(results, models),
    ]


def paper_notes(section: dict[str, Any], paper: dict[str, Any]) -> list[str]:
    """The provenance lines of a paper block."""
    notes = [f"Source: {PAPER_SOURCE}: {section.get('description', '')}".strip()]
    notes.append(f"Dataset: {section.get('dataset', '?')} (real data), geographic split")
    if paper.get("training_notes"):
        notes.append(f"Training: {paper['training_notes']}")
    if paper.get("sensors"):
        notes.append(f"BEV encoder and sensors: {paper['sensors']}")
    return notes
