"""TbV map-change annotations, and change detection evaluated on logs that have them.

The Argoverse 2 Map Change dataset (Trust, but Verify, TbV; Lambert & Hays, NeurIPS 2021
Datasets and Benchmarks) gives each log the map it was driven with, and annotates, for its
val split, where the road no longer matches that map:
``labeled_data/tbv_val_split_annotations.json`` of the TbV code (github.com/johnwlambert/tbv).
The map is the prior; there is no true map. :func:`read_tbv_annotations` reads the file the
way ``tbv/evaluation/eval_map_change_detection.py`` reads it: a JSON list of records
``{"_comment", "log_id", "events": [...]}``, each event with a ``change_type`` (its
``supercategory`` in brackets) and its geometry in the city frame:

* ``insert_crosswalk``, ``delete_crosswalk`` (``crosswalk_change``): the crosswalk's
  ``polygon`` ``[[x, y], ...]``;
* ``lane_geometry_change`` (``lane_geometry_change``): ``change_endpoints``, a list of
  ``{"type": "start" | "middle" | "end", "City Coords": [x, y]}``, the changed stretch in the
  order listed; optionally ``previous_type`` / ``new_type``, the lane mark type of the map and
  of the road (av2-api's ``LaneMarkType`` names), and a ``description`` or ``note``.

Nothing else is read, so the released file's variants pass: ``comment`` for ``_comment``,
``GPS Coordinates`` for ``GPS Coords``, endpoints without GPS or tile coordinates, stretches
of ``start`` points only or without an ``end`` (an endpoint's ``type`` is not used), empty
mark types. A record without events is a log annotated as unchanged; records of the same log
add up. Anything else that cannot be read is one error naming the file, the record (index and
log id), the event and the key.

Each event becomes a :class:`~m3tr.changes.stale.MapChange` of the project's types, named by
what happened on the road (:data:`TBV_CHANGE_TYPES`, :func:`lane_change_type`), with TbV's
type, the mark types and the note in ``detail``: a removed crossing's polygon is in the
prior (``prior_xy``), a painted one's on the road (``true_xy``); a lane change's stretch is
both (the annotation says where, not how far the geometry moved). Unlike TbV's evaluation,
which scores every ``lane_geometry_change`` as one class, the mark types split it where the
project has a type for it.

:func:`evaluate_annotated` runs change detection on such logs (:mod:`m3tr.changes.scoring`)
with the truth from the annotations (:func:`m3tr.changes.detect.annotated_outdated`) and
evaluates it (:func:`m3tr.changes.evaluate.change_metrics`).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from m3tr.changes.config import ChangesConfig
from m3tr.changes.detect import annotated_outdated
from m3tr.changes.evaluate import change_metrics, json_finite
from m3tr.changes.scoring import elements_frame, load_scoring_models, score_log
from m3tr.changes.stage import changes_table
from m3tr.changes.stale import MapChange
from m3tr.completion.config import DropSpec
from m3tr.completion.local import check_sensors, read_log_samples, sample_priors
from m3tr.constants import ANNOTATED_CHANGE_TYPES, ANNOTATED_ONLY_CHANGE_TYPES, CHANGES_IN_PRIOR
from m3tr.datasets.av2 import AV2Log
from m3tr.datasets.config import LabelsConfig
from m3tr.datasets.lanelet2_map import SUBTYPE_CLASS, mark_type_tags
from m3tr.errors import InputError, MissingFileError
from m3tr.evaluation.bootstrap import BootstrapParams
from m3tr.io import atomic_dir, write_json
from m3tr.maps.prior import load_prior_map
from m3tr.schema import write_table

log = logging.getLogger(__name__)

#: TbV's change types: their supercategory and the project's type (``None``: decided by
#: :func:`lane_change_type` from the mark types).
TBV_CHANGE_TYPES: dict[str, tuple[str, str | None]] = {
    "insert_crosswalk": ("crosswalk_change", "crossing_added"),
    "delete_crosswalk": ("crosswalk_change", "crossing_removed"),
    "lane_geometry_change": ("lane_geometry_change", None),
}
#: The groups :func:`evaluate_annotated` reports (no ``other``: every outdated element has its change).
ANNOTATED_GROUPS: tuple[str, ...] = (*CHANGES_IN_PRIOR, *ANNOTATED_ONLY_CHANGE_TYPES, "all")


class TbvAnnotationError(InputError):
    """A TbV annotation file cannot be read; the message names the file, record, event and key."""


@dataclass(frozen=True)
class TbvAnnotations:
    """The annotated changes of an annotation file.

    Attributes:
        path: the file. logs: log id -> its changes (empty: annotated as unchanged), in file order.
    """

    path: Path
    logs: dict[str, list[MapChange]] = field(default_factory=dict)


def _divider_class(mark_type: str, where: str) -> str | None:
    """The divider class of an AV2 lane mark type (``None``: no paint), as the labels read it."""
    try:
        tags = mark_type_tags(mark_type)
    except InputError as err:
        raise TbvAnnotationError(f"{where}: {err}") from err
    return SUBTYPE_CLASS[tags["subtype"]] if tags["type"] == "line_thin" else None


def lane_change_type(previous_type: str | None, new_type: str | None, where: str = "lane change") -> str:
    """The project's type of a TbV ``lane_geometry_change`` from its mark types.

    Args:
        previous_type, new_type: the lane mark type of the map (the prior) and of the road
            (``None`` or empty: not annotated).
        where: names the event in an error.

    Returns:
        ``divider_type_changed`` where the divider class changed (dashed <-> solid),
        ``divider_shifted`` where the same marking was painted elsewhere (the same mark type),
        ``boundary_moved`` where neither side has paint (the edge of the road moved: a kerb,
        bollards), else ``lane_geometry_changed`` (no mark types, a marking painted where there
        was none or removed, a colour change).

    Raises:
        TbvAnnotationError: an unknown mark type (named with ``where``).
    """
    if not previous_type or not new_type:
        return "lane_geometry_changed"
    before = _divider_class(previous_type, f"{where}: 'previous_type'")
    after = _divider_class(new_type, f"{where}: 'new_type'")
    if before is None and after is None:
        return "boundary_moved"
    if previous_type == new_type:
        return "divider_shifted"
    if before is not None and after is not None and before != after:
        return "divider_type_changed"
    return "lane_geometry_changed"


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _xy(value, where: str) -> np.ndarray:
    """(2,) a city-frame point ``[x, y]`` (a third coordinate is ignored)."""
    if not isinstance(value, list) or len(value) not in (2, 3) or not all(_number(v) for v in value):
        raise TbvAnnotationError(f"{where}: expected a point [x, y] of finite numbers, got {value!r:.80}")
    return np.asarray(value[:2], dtype=np.float64)


def _key(obj: dict, key: str, where: str, kind: type):
    if key not in obj:
        raise TbvAnnotationError(f"{where}: missing key {key!r}")
    if not isinstance(obj[key], kind):
        raise TbvAnnotationError(f"{where}: {key!r}: expected a {kind.__name__}, got {type(obj[key]).__name__}")
    return obj[key]


def _event_change(event, change_id: str, where: str) -> MapChange:
    if not isinstance(event, dict):
        raise TbvAnnotationError(f"{where}: expected an object, got {type(event).__name__}")
    tbv_type = _key(event, "change_type", where, str)
    if tbv_type not in TBV_CHANGE_TYPES:
        raise TbvAnnotationError(f"{where}: 'change_type': unknown {tbv_type!r}; known: {list(TBV_CHANGE_TYPES)}")
    supercategory, ours = TBV_CHANGE_TYPES[tbv_type]
    if event.get("supercategory", supercategory) != supercategory:
        raise TbvAnnotationError(f"{where}: 'supercategory': {event['supercategory']!r} does not go with change_type "
                                 f"{tbv_type!r} (expected {supercategory!r})")
    if supercategory == "crosswalk_change":
        polygon = _key(event, "polygon", where, list)
        if len(polygon) < 3:
            raise TbvAnnotationError(f"{where}: 'polygon': expected at least 3 points, got {len(polygon)}")
        ring = np.stack([_xy(p, f"{where}: polygon[{k}]") for k, p in enumerate(polygon)])
        none = np.zeros((0, 2))
        prior_xy, true_xy = (ring, none) if ours == "crossing_removed" else (none, ring)
        return MapChange(change_id, ours, (), 0.0, f"tbv {tbv_type}", prior_xy, true_xy)
    endpoints = _key(event, "change_endpoints", where, list)
    if len(endpoints) < 2:
        raise TbvAnnotationError(f"{where}: 'change_endpoints': expected at least 2 points, got {len(endpoints)}")
    stretch = []
    for k, p in enumerate(endpoints):
        if not isinstance(p, dict):
            raise TbvAnnotationError(f"{where}: change_endpoints[{k}]: expected an object, got {type(p).__name__}")
        stretch.append(_xy(_key(p, "City Coords", f"{where}: change_endpoints[{k}]", list),
                           f"{where}: change_endpoints[{k}]: 'City Coords'"))
    types = []
    for key in ("previous_type", "new_type"):
        value = event.get(key)
        if value is not None and not isinstance(value, str):
            raise TbvAnnotationError(f"{where}: {key!r}: expected a lane mark type name, got {value!r:.80}")
        types.append(value or None)
    ours = lane_change_type(*types, where=where)
    detail = f"tbv {tbv_type}"
    if types[0] and types[1]:
        detail += f": {types[0]} (prior) -> {types[1]} (road)"
    note = event.get("description") or event.get("note")
    if isinstance(note, str) and note:
        detail += f"; {note}"
    xy = np.stack(stretch)
    return MapChange(change_id, ours, (), 0.0, detail, xy, xy.copy())


def read_tbv_annotations(path: str | Path) -> TbvAnnotations:
    """The changes of every log of a TbV annotation file (module docstring).

    Raises:
        MissingFileError: no such file.
        TbvAnnotationError: the file is no JSON list of records, or a record, event or point
            cannot be read (one line naming the file, record index and log id, event and key).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingFileError(f"TbV annotation file not found: {path}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise TbvAnnotationError(f"{path}: not valid JSON: {err}") from err
    if not isinstance(data, list):
        raise TbvAnnotationError(f"{path}: expected a list of log records, got {type(data).__name__}")
    logs: dict[str, list[MapChange]] = {}
    for i, record in enumerate(data):
        where = f"{path}: record {i}"
        if not isinstance(record, dict):
            raise TbvAnnotationError(f"{where}: expected an object, got {type(record).__name__}")
        log_id = _key(record, "log_id", where, str)
        if not log_id:
            raise TbvAnnotationError(f"{where}: 'log_id': empty")
        where = f"{where} (log {log_id})"
        changes = logs.setdefault(log_id, [])
        for j, event in enumerate(_key(record, "events", where, list)):
            changes.append(_event_change(event, f"{log_id}:{len(changes)}", f"{where}: events[{j}]"))
    return TbvAnnotations(path, logs)


@dataclass
class AnnotatedEvaluation:
    """Change detection on logs with annotated changes (:func:`evaluate_annotated`).

    Attributes:
        elements: every prior element of every sample (table ``change_elements``).
        changes: the evaluated logs' annotated changes (log id -> changes).
        metrics: :func:`~m3tr.changes.evaluate.change_metrics` of :data:`ANNOTATED_GROUPS`,
            with the models, the annotation file, the logs and the changes per type.
    """

    elements: pl.DataFrame
    changes: dict[str, list[MapChange]]
    metrics: dict


def evaluate_annotated(model_dir: str | Path, log_dirs: list[Path], annotations: TbvAnnotations,
                       baseline_dir: str | Path | None = None, map_paths: list[Path] | None = None,
                       labels: LabelsConfig = LabelsConfig(), cfg: ChangesConfig = ChangesConfig(),
                       boot: BootstrapParams = BootstrapParams(), device: str = "auto",
                       progress: bool = True) -> AnnotatedEvaluation:
    """Score every prior element of every sample of the logs and evaluate against the annotations.

    Args:
        model_dir: the prior model (with prior queries). baseline_dir: the prior-free
            baseline, or ``None`` (then only the prior model's score is evaluated).
        log_dirs: AV2-layout log directories (TbV: ``{root}/{log_id}``).
        annotations: the changes of (at least) these logs.
        map_paths: each log's prior; default the log's own map (TbV's: the map it was driven with).
        labels: how the prior is cut per sample (the benchmark's rules).
        cfg: the ``changes:`` parameters (scores' scale, threshold, ``annotation_m``).
        boot: the paired bootstrap over samples.

    Raises:
        TbvAnnotationError: a log without a record in the annotation file.
        InputError: a log given twice.
        MissingFileError, CompletionInputError, ConfigError: as ``m3tr complete`` (model, log,
            map), and a prior model without prior queries or a baseline with them.
    """
    if map_paths is not None and len(map_paths) != len(log_dirs):
        raise ValueError(f"{len(map_paths)} map(s) for {len(log_dirs)} log(s)")
    logs = [Path(d) for d in log_dirs]
    ids = [d.resolve().name for d in logs]  # as read_log_samples names the log
    twice = sorted({lid for lid in ids if ids.count(lid) > 1})
    if twice:
        raise InputError(f"log(s) {twice} given more than once")
    missing = [lid for lid in ids if lid not in annotations.logs]
    if missing:
        raise TbvAnnotationError(f"{annotations.path}: no record of log(s) {missing}: a log's truth comes from its "
                                 "annotations (a record with no events: annotated as unchanged)")
    models = load_scoring_models(Path(model_dir), None if baseline_dir is None else Path(baseline_dir), device,
                                 f"--model {model_dir}", f"--baseline {baseline_dir}")
    rows: list[dict] = []
    for k, log_dir in enumerate(logs):
        samples = read_log_samples(log_dir, labels)
        for name, m in ((model_dir, models.prior), (baseline_dir, models.baseline)):
            if m is not None:
                check_sensors(samples, m.cfg.bev_encoder, name)
        map_path = map_paths[k] if map_paths is not None else AV2Log.from_dir(samples.log_dir).map_path
        prior = load_prior_map(map_path, None, labels)
        priors = sample_priors(prior, samples, labels, DropSpec())
        changes = annotations.logs[samples.log_id]
        truths = [annotated_outdated(pr.kept, pose, changes, cfg) for pr, pose in zip(priors, samples.city_from_ego)]
        rows += score_log(samples.log_id, samples, priors, truths, models, cfg, progress)
    elements = elements_frame(rows)
    scores = ("score_model", "score_baseline") if models.baseline is not None else ("score_model",)
    evaluated = {lid: annotations.logs[lid] for lid in ids}
    metrics = {"model": str(model_dir), "baseline": None if baseline_dir is None else str(baseline_dir),
               "annotations": str(annotations.path), "logs": ids,
               "changes": {t: sum(c.change_type == t for cs in evaluated.values() for c in cs)
                           for t in ANNOTATED_CHANGE_TYPES},
               "annotation_m": cfg.annotation_m,
               **change_metrics(elements, boot, cfg.threshold, ANNOTATED_GROUPS, scores)}
    g = metrics["groups"]["all"]
    log.info("%d outdated of %d scored prior elements on %d annotated log(s); AP %s", g["positives"],
             metrics["scored"], len(ids), g["score_model"]["AP"])
    return AnnotatedEvaluation(elements, evaluated, metrics)


#: The files :func:`write_annotated` writes.
OUTPUTS = ("elements.parquet", "changes.parquet", "metrics.json")


def write_annotated(result: AnnotatedEvaluation, out: Path) -> None:
    """``out/elements.parquet`` (``change_elements``), ``out/changes.parquet`` (``map_changes``,
    the annotated changes) and ``out/metrics.json``, all at once (the folder is replaced)."""
    tables = [changes_table(cs, lid) for lid, cs in result.changes.items()]
    with atomic_dir(out) as tmp:
        write_table(result.elements.to_arrow(), tmp / "elements.parquet", "change_elements")
        write_table(pa.concat_tables(tables) if tables else changes_table([], ""), tmp / "changes.parquet",
                    "map_changes")
        write_json(tmp / "metrics.json", json_finite(result.metrics))
