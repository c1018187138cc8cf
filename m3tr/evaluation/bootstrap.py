"""Paired bootstrap intervals of AP, mAP and mAP^C over the evaluated samples.

**Why it is cheap.** The greedy matching (:mod:`m3tr.evaluation.ap`) is per sample: whether
a prediction is a true positive depends only on the predictions and ground truth of its
own sample. A bootstrap resample that draws a sample ``k`` times therefore holds ``k``
copies of its predictions with the same true-positive flags, and ``k`` copies of its
ground truth. AP of the resample follows from the flags fixed by one evaluation: in score
order (copies of one prediction are adjacent, tied in score), the cumulative true and
false positives grow by the prediction's *weight* ``k`` instead of 1, and the number of
ground-truth elements is the weighted sum over samples. Treating the ``k`` copies as one
step of weight ``k`` gives exactly the all-point-interpolated AP of the expanded resample
(within a run of true positives precision rises, so the interpolated precision of every
copy is that of the last; false positives add no recall), which the tests check against
re-evaluating the expanded tables from scratch. No distance is recomputed:
:func:`weighted_ap` is a numba kernel over the predictions sorted once, whose work per
resample is one pass over the predictions and two over the true positives.

**Pairing.** The draws are a function of the seed, the number of resamples and the sorted
list of the evaluation's *units* (the samples of the evaluated split, or their logs) only
(:func:`draw`), so every model evaluated on the same split gets identical resamples:
replicate ``b`` of two models' mAP^C is computed on the same resampled samples, and the
interval of a difference is the percentile interval of the replicate-wise differences.
Scenarios defined on a subset of the samples use the same draws restricted to their
samples, so means over scenarios pair as well. :attr:`Draws.digest` identifies the draws;
replicates of different digests are not paired.

**Unit.** ``sample`` (the default) resamples samples independently. Consecutive samples of
one log see the same stretch of road, so their errors are correlated and a sample-level
interval is narrower than a log-level one; ``log`` resamples whole logs (a cluster
bootstrap), the conservative choice when the val split holds many logs.

**Intervals.** Percentile intervals at ``ci_level`` (default 95 %). A replicate in which a
class has no ground truth leaves the class out of that replicate's mAP, as the point
estimate does; a replicate without any ground truth is NaN and ignored by the interval.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np
from numpy.typing import NDArray

from m3tr.errors import ConfigError
from m3tr.evaluation.jit import lazy_njit

if TYPE_CHECKING:
    import pyarrow as pa
from m3tr.schema import read_table

#: Precision denominator guard, as :func:`m3tr.evaluation.ap.precision_recall`.
_EPS = float(np.finfo(np.float32).eps)


@dataclass(frozen=True)
class BootstrapParams:
    """How the intervals are drawn.

    Attributes:
        samples: number of resamples B (0: no intervals).
        seed: seed of the draws (the same seed pairs every model of a study).
        ci_level: coverage of the percentile intervals, in (0, 1).
        unit: ``sample`` (resample samples) or ``log`` (resample whole logs).
    """

    samples: int = 1000
    seed: int = 0
    ci_level: float = 0.95
    unit: Literal["sample", "log"] = "sample"

    def __post_init__(self) -> None:
        if self.samples < 0:
            raise ConfigError(f"bootstrap_samples must be >= 0, got {self.samples}")
        if not 0.0 < self.ci_level < 1.0:
            raise ConfigError(f"ci_level must be in (0, 1), got {self.ci_level}")
        if self.unit not in ("sample", "log"):
            raise ConfigError(f"bootstrap_unit must be 'sample' or 'log', got {self.unit!r}")


@dataclass(frozen=True)
class Draws:
    """B resamples of the evaluation's units, as multiplicities per sample.

    Attributes:
        sample_ids: the samples the draws cover, sorted.
        weights: (B, len(sample_ids)) int32, how often each sample is in each resample
            (with ``unit='log'``, every sample of a log has the log's multiplicity).
        params: the parameters that made them.
        n_units: number of units drawn from (samples or logs).
        digest: hex digest of the params and the unit assignment; equal digests mean
            identical draws.
    """

    sample_ids: tuple[str, ...]
    weights: NDArray[np.int32]
    params: BootstrapParams
    n_units: int
    digest: str

    def columns(self, samples: Sequence[str]) -> NDArray[np.int32]:
        """(B, len(samples)) weights of ``samples`` (each must be covered by the draws)."""
        index = {s: i for i, s in enumerate(self.sample_ids)}
        missing = [s for s in samples if s not in index]
        if missing:
            raise ValueError(
                f"sample {missing[0]!r} is not among the {len(self.sample_ids)} samples the bootstrap draws cover "
                f"({len(missing)} such sample(s))"
            )
        return np.ascontiguousarray(self.weights[:, [index[s] for s in samples]])

    def describe(self) -> dict:
        """Plain-JSON form, stored in the metrics file beside the intervals."""
        return {
            "samples": self.params.samples,
            "seed": self.params.seed,
            "ci_level": self.params.ci_level,
            "unit": self.params.unit,
            "units": self.n_units,
            "digest": self.digest,
        }


def draw(sample_ids: Sequence[str], params: BootstrapParams, units: Sequence[str] | None = None) -> Draws:
    """The resamples of a sample list.

    Args:
        sample_ids: the evaluated samples (any order; duplicates are an error).
        params: number of resamples, seed, unit.
        units: with ``params.unit == 'log'``, the log id of each sample (same order).

    Returns:
        :class:`Draws` over ``sorted(sample_ids)``; the same inputs give the same draws.
    """
    order = np.argsort(np.asarray(sample_ids, dtype=object), kind="stable")
    ids = tuple(str(sample_ids[i]) for i in order)
    if len(set(ids)) != len(ids):
        raise ValueError("bootstrap: duplicate sample ids in the evaluated samples")
    if params.unit == "log":
        if units is None or len(units) != len(sample_ids):
            raise ValueError("bootstrap_unit 'log' needs the log id of every evaluated sample")
        unit_of = [str(units[i]) for i in order]
    else:
        unit_of = list(ids)
    unit_names = sorted(set(unit_of))
    unit_index = {u: i for i, u in enumerate(unit_names)}
    sample_unit = np.array([unit_index[u] for u in unit_of], dtype=np.int64)
    n_units = len(unit_names)
    rng = np.random.default_rng(params.seed)
    picks = rng.integers(0, max(n_units, 1), size=(params.samples, n_units))
    flat = (np.arange(params.samples)[:, None] * n_units + picks).reshape(-1)
    counts = np.bincount(flat, minlength=params.samples * n_units).reshape(params.samples, n_units)
    weights = np.ascontiguousarray(counts[:, sample_unit].astype(np.int32))
    h = hashlib.sha256()
    h.update(f"{params.samples}/{params.seed}/{params.unit}\n".encode())
    for s, u in zip(ids, unit_of):
        h.update(f"{s}\t{u}\n".encode())
    return Draws(ids, weights, params, n_units, h.hexdigest()[:16])


@lazy_njit(cache=True, nogil=True)
def _weighted_ap_kernel(weights, pred_sample, tp_index, tp_offsets, gt_per_sample, out):  # pragma: no cover - compiled
    n_rep = weights.shape[0]
    n = pred_sample.shape[0]
    n_thr = tp_offsets.shape[0] - 1
    total = np.empty(n)  # cumulative weight of the predictions up to i (true + false positives)
    prec = np.empty(max(tp_index.shape[0], 1))
    step = np.empty(max(tp_index.shape[0], 1))
    for b in range(n_rep):
        n_gt = 0.0
        for s in range(gt_per_sample.shape[0]):
            n_gt += weights[b, s] * gt_per_sample[s]
        if n_gt == 0.0:
            for t in range(n_thr):
                out[b, t] = np.nan
            continue
        cum = 0.0
        for i in range(n):
            cum += weights[b, pred_sample[i]]
            total[i] = cum
        for t in range(n_thr):
            lo, hi = tp_offsets[t], tp_offsets[t + 1]
            tp_cum = 0.0
            for k in range(lo, hi):
                i = tp_index[k]
                w = weights[b, pred_sample[i]]
                tp_cum += w
                prec[k - lo] = tp_cum / max(total[i], _EPS)
                step[k - lo] = w
            envelope = 0.0
            area = 0.0
            for k in range(hi - lo - 1, -1, -1):
                if prec[k] > envelope:
                    envelope = prec[k]
                area += step[k] * envelope
            out[b, t] = area / n_gt


def weighted_ap(
    weights: NDArray[np.integer],
    pred_sample: NDArray[np.integer],
    tp: NDArray[np.bool_],
    gt_per_sample: NDArray[np.integer],
) -> NDArray[np.float64]:
    """AP of one class in every resample, from fixed true-positive flags.

    Only true positives add recall (their weight / the resample's ground truth), and a false
    positive's precision is below its predecessor's, so the interpolated precision at each
    true positive is the running maximum, from the end, of the precisions at true positives:
    per resample one pass over the predictions (cumulative weight) and two over each
    threshold's true positives.

    Args:
        weights: (B, S) multiplicity of each evaluated sample in each resample.
        pred_sample: (n,) sample index (column of ``weights``) of each prediction, in
            descending score order (the evaluation's order).
        tp: (T, n) true-positive flag of each prediction per threshold.
        gt_per_sample: (S,) ground-truth elements of the class per sample.

    Returns:
        (B, T) AP per resample and threshold; NaN where the resample has no ground truth
        of the class.
    """
    weights = np.ascontiguousarray(weights, dtype=np.float64)
    tp = np.atleast_2d(np.asarray(tp, dtype=np.bool_))
    if tp.shape[1] != len(pred_sample):
        raise ValueError(f"tp has {tp.shape[1]} predictions per threshold, pred_sample {len(pred_sample)}")
    positions = [np.flatnonzero(row) for row in tp]
    tp_offsets = np.concatenate([[0], np.cumsum([len(p) for p in positions])]).astype(np.int64)
    tp_index = np.concatenate(positions).astype(np.int64) if positions else np.zeros(0, np.int64)
    out = np.empty((weights.shape[0], tp.shape[0]))
    _weighted_ap_kernel(weights, np.ascontiguousarray(pred_sample, dtype=np.int64), tp_index, tp_offsets,
                        np.ascontiguousarray(gt_per_sample, dtype=np.float64), out)
    return out


def interval(replicates: NDArray[np.floating] | None, level: float) -> tuple[float, float] | None:
    """Percentile interval of the finite replicates; ``None`` without any."""
    if replicates is None:
        return None
    values = np.asarray(replicates, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return None
    alpha = (1.0 - level) / 2.0
    lo, hi = np.quantile(values, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def interval_dict(replicates: NDArray[np.floating] | None, level: float) -> dict[str, float] | None:
    """:func:`interval` as ``{"lo", "hi"}`` (the metrics file's form), or ``None``."""
    bounds = interval(replicates, level)
    return None if bounds is None else {"lo": bounds[0], "hi": bounds[1]}


def read_replicates(path: str | Path) -> dict[tuple[str, str], np.ndarray]:
    """A model's ``bootstrap`` table as ``{(scenario, metric): (B,) values}`` (NaN for null).

    Raises:
        FileNotFoundError: ``path`` does not exist.
    """
    return replicates_by_key(read_table(path, "bootstrap"))


def replicates_by_key(table: pa.Table) -> dict[tuple[str, str], np.ndarray]:
    """A ``bootstrap`` table (e.g. the replicates ``evaluate_model_with_replicates`` returns)
    as ``{(scenario, metric): (B,) values}`` (NaN for null)."""
    out: dict[tuple[str, str], np.ndarray] = {}
    scen = table.column("scenario").to_pylist()
    metric = table.column("metric").to_pylist()
    rep = table.column("replicate").to_numpy()
    value = table.column("value").to_numpy(zero_copy_only=False).astype(np.float64)
    for key in sorted(set(zip(scen, metric))):
        sel = np.flatnonzero((np.asarray(scen) == key[0]) & (np.asarray(metric) == key[1]))
        values = np.full(int(rep[sel].max()) + 1, np.nan)
        values[rep[sel]] = value[sel]
        out[key] = values
    return out
