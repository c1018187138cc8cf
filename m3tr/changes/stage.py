"""The study's change-detection stages: stale priors of a split's logs, then the outdated scores.

``stale@<dataset>`` (:func:`write_stale_priors`, AV2-layout datasets of ``stale.datasets``):
for every log of ``stale.split`` of the dataset's split table, the stale prior of its map
(:func:`m3tr.changes.stale.stale_archive`) as an AV2 map JSON of the same name under
``<out>/<log_id>/``, and every change in ``<out>/changes.parquet`` (table ``map_changes``).

``changes@<model>`` (:func:`run_changes`): every sample of those logs is cut from the stale
prior and from the true map by the label rules; the prior model runs with the whole stale
prior as its prior, the baseline (``changes.baseline``, prior-free) on the sensors alone.
Each prior element gets both outdated scores and its truth (:mod:`m3tr.changes.detect`);
the rows go to ``<out>/elements.parquet``, the metrics (:func:`m3tr.changes.evaluate.change_metrics`)
to ``metrics/changes/<model>.json`` with a figure of the log with the most changes. The model
then completes every sample twice more, with the elements it judged outdated dropped and
with the truly outdated ones dropped, and the completed local maps are scored on the changed
areas against the stale prior kept as it is (:func:`m3tr.changes.evaluate.changed_area_metrics`).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from m3tr.changes.config import CHANGE_TYPES, ChangesConfig, StaleConfig
from m3tr.changes.detect import outdated_elements
from m3tr.changes.evaluate import MASKS, change_metrics, changed_area_metrics, json_finite
from m3tr.changes.scoring import elements_frame, load_scoring_models, score_log_with_predictions
from m3tr.changes.stale import MapChange, stale_archive
from m3tr.completion.config import DropSpec
from m3tr.completion.local import SamplePrior, read_log_samples, run_model, sample_priors
from m3tr.config import Params
from m3tr.constants import CLASSES
from m3tr.datasets import av2
from m3tr.datasets.config import LabelsConfig
from m3tr.datasets.instances import sample_instances
from m3tr.errors import ConfigError, InputError, MissingFileError
from m3tr.evaluation.config import EvaluateConfig
from m3tr.geometry import transform_points
from m3tr.io import atomic_dir, write_json
from m3tr.maps.prior import load_prior_map
from m3tr.schema import POINTS_TYPE, read_table, write_table

log = logging.getLogger(__name__)

DATASET = "av2"


def _logs(data_root: Path, split: str, dataset: str = DATASET) -> list[tuple[str, str]]:
    """``(log_id, original split folder)`` of every log of ``split`` in the dataset's split table."""
    splits = pl.from_arrow(read_table(data_root / "split" / dataset / "sample_splits.parquet", "sample_splits"))
    samples = pl.from_arrow(read_table(data_root / "labels" / dataset / "samples.parquet", "samples",
                                       columns=["log_id", "original_split"]))
    logs = sorted(set(splits.filter(pl.col("split") == split)["log_id"].to_list()))
    if not logs:
        raise ConfigError(f"stale.split: split {split!r} of {dataset} has no log")
    original = dict(samples.unique("log_id").select("log_id", "original_split").iter_rows())
    return [(lid, original[lid]) for lid in logs]


def _dataset_root(params: Params, dataset: str = DATASET) -> Path:
    spec = (params.get("datasets") or {}).get(dataset) or {}
    if spec.get("root") is None:
        raise ConfigError(f"{params.where}:datasets.{dataset}.root: missing (the logs' dataset root)")
    if spec.get("kind", "av2") != "av2":
        raise ConfigError(f"{params.where}:stale.datasets: {dataset!r} is a {spec.get('kind')} dataset; stale priors "
                          "are made from AV2 map JSON (AV2-layout datasets only)")
    return Path(spec["root"])


def changes_table(changes: list[MapChange], log_id: str) -> pa.Table:
    """The ``map_changes`` rows of one log."""
    def pts(xy):
        return [[float(x), float(y), 0.0] for x, y in xy]

    return pa.table({
        "log_id": [log_id] * len(changes),
        "change_id": [c.change_id for c in changes],
        "change_type": [c.change_type for c in changes],
        "av2_ids": [list(c.av2_ids) for c in changes],
        "offset_m": [c.offset_m for c in changes],
        "detail": [c.detail for c in changes],
        "prior_points": [pts(c.prior_xy) for c in changes],
        "true_points": [pts(c.true_xy) for c in changes],
    })


def read_changes(path: Path) -> dict[str, list[MapChange]]:
    """The ``map_changes`` table as ``{log_id: [MapChange]}``."""
    table = read_table(path, "map_changes").to_pylist()
    out: dict[str, list[MapChange]] = {}
    for r in table:
        xy = lambda p: np.asarray(p, dtype=np.float64).reshape(-1, 3)[:, :2]  # noqa: E731
        out.setdefault(r["log_id"], []).append(MapChange(r["change_id"], r["change_type"], tuple(r["av2_ids"]),
                                                         float(r["offset_m"]), r["detail"], xy(r["prior_points"]),
                                                         xy(r["true_points"])))
    return out


def write_stale_priors(params: Params, dataset: str, data_root: Path, out_root: Path, summary_path: Path) -> dict:
    """The ``stale@<dataset>`` stage (module docstring); returns the summary written to ``summary_path``."""
    cfg = params.section(StaleConfig, "stale")
    if dataset not in cfg.datasets:
        raise ConfigError(f"{params.where}:stale.datasets: {dataset!r} is not listed there ({list(cfg.datasets)})")
    root = _dataset_root(params, dataset)
    tables, counts = [], {t: 0 for t in CHANGE_TYPES}
    logs = _logs(data_root, cfg.split, dataset)
    with atomic_dir(out_root) as tmp:
        for log_id, original in logs:
            lg = av2.AV2Log(root, original, log_id)
            map_path = lg.map_path
            try:
                archive = json.loads(map_path.read_text())
            except json.JSONDecodeError as err:
                raise InputError(f"{map_path}: not valid JSON: {err}") from err
            _, poses = av2.read_poses(lg.log_dir)
            stale, changes = stale_archive(archive, log_id, poses[:, :2, 3], cfg)
            (tmp / log_id).mkdir()
            (tmp / log_id / map_path.name).write_text(json.dumps(stale))
            tables.append(changes_table(changes, log_id))
            for c in changes:
                counts[c.change_type] += 1
        write_table(pa.concat_tables(tables) if tables else pa.table({}), tmp / "changes.parquet", "map_changes")
    summary = {"dataset": dataset, "split": cfg.split, "logs": len(logs), "changes": sum(counts.values()), "by_type": counts}
    write_json(summary_path, summary)
    log.info("stale priors of %d %s logs: %s", len(logs), cfg.split, counts)
    return summary


def _near(pts_city: np.ndarray, zone) -> bool:
    """Whether an element (city frame) reaches into the changed areas ``zone`` (``None``: none)."""
    import shapely

    if zone is None:
        return False
    geom = shapely.LineString(pts_city[:, :2]) if len(pts_city) > 1 else shapely.Point(pts_city[0, :2])
    return bool(geom.intersects(zone))


def _changed_area_rows(area: dict, model, samples, priors, truths, full_prior_preds, log_rows: list[dict],
                       changes: list[MapChange], cfg: ChangesConfig, dev, progress: bool, kwargs: dict) -> None:
    """Complete a log's samples with each mask of :data:`MASKS` and keep, per sample, the true
    elements and the completed local map's elements near a change (``area`` collects them)."""
    import shapely

    zone = None
    if changes:
        zone = shapely.union_all([(shapely.LineString(c.where_xy) if len(c.where_xy) > 1 else shapely.Point(c.where_xy[0]))
                                  .buffer(cfg.attribution_m) for c in changes if len(c.where_xy)])
    by_sample: dict[str, dict[int, dict]] = {}
    for r in log_rows:
        by_sample.setdefault(r["sample_id"], {})[r["element"]] = r
    masks = {"none": [np.zeros(len(p.labels.instances), dtype=bool) for p in priors]}
    for name, key in (("given", "outdated"), ("detected", None)):
        masks[name] = []
        for sid, p in zip(samples.sample_ids, priors):
            rows = by_sample.get(sid, {})
            if key:
                m = [bool(rows[j]["outdated"]) if j in rows else False for j in range(len(p.labels.instances))]
            else:
                m = [bool(j in rows and np.isfinite(rows[j]["score_model"]) and rows[j]["score_model"] >= cfg.threshold)
                     for j in range(len(p.labels.instances))]
            masks[name].append(np.asarray(m, dtype=bool))
    preds = {"none": full_prior_preds}
    for name in ("given", "detected"):
        masked = [SamplePrior(p.labels, m, p.defined) for p, m in zip(priors, masks[name])]
        preds[name] = run_model(model, samples, masked, kwargs, dev, progress)
    for s, (sid, pose) in enumerate(zip(samples.sample_ids, samples.city_from_ego)):
        if full_prior_preds[s] is None:
            continue
        area["samples"].append(sid)
        for inst in truths[s]:
            if _near(transform_points(pose, inst.points), zone):
                area["gt"].append((sid, inst.cls, inst.points, inst.closed))
        for name in MASKS:
            pd = preds[name][s]
            for inst, dropped in zip(priors[s].labels.instances, masks[name][s]):
                if not dropped and _near(transform_points(pose, inst.points), zone):
                    area["pred"][name].append((sid, inst.cls, 1.0, inst.points))
            for label, score, pts in zip(pd.labels.tolist(), pd.scores.tolist(), pd.points):
                if _near(transform_points(pose, pts.astype(np.float64)), zone):
                    area["pred"][name].append((sid, CLASSES[label], float(score), pts))


def _points(rows) -> pa.Array:
    return pa.array([np.asarray(p, dtype=np.float32).reshape(-1, 3).tolist() for p in rows], type=POINTS_TYPE)


def _instances_table(rows: list[tuple]) -> pa.Table:
    return pa.table({"sample_id": pa.array([r[0] for r in rows], pa.string()), "cls": pa.array([r[1] for r in rows], pa.string()),
                     "points": _points([r[2] for r in rows]), "closed": pa.array([r[3] for r in rows], pa.bool_())})


def _predictions_table(rows: list[tuple]) -> pa.Table:
    return pa.table({"sample_id": pa.array([r[0] for r in rows], pa.string()), "cls": pa.array([r[1] for r in rows], pa.string()),
                     "score": pa.array([r[2] for r in rows], pa.float32()), "points": _points([r[3] for r in rows]),
                     "from_prior_query": pa.array([False] * len(rows), pa.bool_())})


def run_changes(model: str, params: Params, data_root: Path, models_root: Path, stale_root: Path, out_root: Path,
                metrics_path: Path, progress: bool = True) -> dict:
    """The ``changes@<model>`` stage (module docstring); returns the metrics written.

    Raises:
        ConfigError: ``model`` or the baseline is not a model of the study, or the baseline has prior queries.
        MissingFileError: a stale prior or a checkpoint is missing.
    """
    cfg = params.section(ChangesConfig, "changes")
    stale_cfg = params.section(StaleConfig, "stale")
    models = params.get("models") or {}
    for name, what in ((model, "changes.models"), (cfg.baseline, "changes.baseline")):
        if name not in models:
            raise ConfigError(f"{params.where}:{what}: {name!r} is not a key of models:")
    labels = params.section(LabelsConfig, "labels")
    boot = params.section(EvaluateConfig, "evaluate").bootstrap()
    scoring = load_scoring_models(models_root / model, models_root / cfg.baseline, cfg.device,
                                  f"{params.where}:changes.models: {model!r}",
                                  f"{params.where}:changes.baseline: {cfg.baseline!r}")

    all_changes = read_changes(stale_root / "changes.parquet")
    root = _dataset_root(params)
    from m3tr.training.pipeline import dataset_kwargs

    rows: list[dict] = []
    area = {"gt": [], "pred": {m: [] for m in MASKS}, "samples": []}
    figure_inputs = None
    for log_id, original in _logs(data_root, stale_cfg.split):
        lg = av2.AV2Log(root, original, log_id)
        stale_path = stale_root / log_id / lg.map_path.name
        if not stale_path.is_file():
            raise MissingFileError(f"stale prior not found: {stale_path} (run the stale@{DATASET} stage)")
        samples = read_log_samples(lg.log_dir, labels)
        stale = load_prior_map(stale_path, None, labels)
        true_map = load_prior_map(lg.map_path, None, labels)
        priors = sample_priors(stale, samples, labels, DropSpec())
        changes = all_changes.get(log_id, [])
        true_elements = [sample_instances(true_map.elements, pose, labels, sid).instances
                         for sid, pose in zip(samples.sample_ids, samples.city_from_ego)]
        truths = [outdated_elements(pr.kept, truth, pose, changes, cfg)
                  for pr, truth, pose in zip(priors, true_elements, samples.city_from_ego)]
        log_rows, full_prior = score_log_with_predictions(log_id, samples, priors, truths, scoring, cfg, progress)
        rows += log_rows
        _changed_area_rows(area, scoring.prior, samples, priors, true_elements, full_prior, log_rows, changes, cfg,
                           scoring.device, progress, dataset_kwargs(scoring.prior.cfg))
        if figure_inputs is None or len(changes) > len(figure_inputs[3]):
            figure_inputs = (log_id, samples, priors, changes, log_rows, true_map)
    elements = elements_frame(rows)
    metrics = change_metrics(elements, boot, cfg.threshold)
    metrics["changed_areas"] = changed_area_metrics(
        _instances_table(area["gt"]), {m: _predictions_table(area["pred"][m]) for m in MASKS}, area["samples"],
        params.section(EvaluateConfig, "evaluate").params_for(DATASET), boot)
    metrics = {"model": model, "baseline": cfg.baseline, "split": stale_cfg.split,
               "changes": {t: sum(c.change_type == t for cs in all_changes.values() for c in cs) for t in CHANGE_TYPES},
               **metrics}
    with atomic_dir(out_root) as tmp:
        write_table(elements.to_arrow(), tmp / "elements.parquet", "change_elements")
        if figure_inputs is not None:
            from m3tr.changes.figure import change_figure

            change_figure(*figure_inputs, threshold=cfg.threshold, path=tmp / "changes.png", model=model,
                          baseline=cfg.baseline)
            metrics["figure"] = str(out_root / "changes.png")
            metrics["figure_log"] = figure_inputs[0]
    write_json(metrics_path, json_finite(metrics))
    g = metrics["groups"]["all"]
    log.info("changes@%s: %d outdated of %d scored prior elements; AP %s vs baseline %s", model, g["positives"],
             metrics["scored"], g["score_model"]["AP"], g["score_baseline"]["AP"])
    return metrics
