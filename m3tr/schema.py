"""The tables passed between stages: their Parquet schemas, written down once and checked on read.

| table | one row per | produced by |
|---|---|---|
| ``samples`` | sample (keyframe) | ``convert_labels`` |
| ``instances`` | ground-truth map element of a sample | ``convert_labels`` |
| ``mask_sources`` | divider piece of a sample left out of the ground truth | ``convert_labels`` |
| ``sensors`` | log: the sensor files its samples name (the training stages' data dependency) | ``convert_labels`` |
| ``log_splits`` | log | ``split`` |
| ``sample_splits`` | sample | ``split`` |
| ``scenarios`` | sample x scenario x instance | ``scenarios`` |
| ``scenario_samples`` | sample x scenario | ``scenarios`` |
| ``predictions`` | predicted element | ``evaluate`` (or any user's model) |
| ``local_maps`` | element of a sample's completed local map | ``m3tr complete`` |
| ``completed_map`` | element of a log's merged, completed map | ``m3tr complete`` |
| ``prior_changes`` | prior element of a sample, its outdated score and decision | ``m3tr complete --detect-changes`` |
| ``bootstrap`` | scenario x metric x bootstrap resample | ``evaluate`` |
| ``map_changes`` | change of a log's map (stale prior vs true map, or annotated on a real log) | ``stale``, ``m3tr changes`` |
| ``change_elements`` | prior element of a sample, with its outdated scores and truth | ``changes``, ``m3tr changes`` |

Conventions:

* Points are ``[x, y, z]`` float32 metres in the sample's ego frame (x forward, y left,
  z up; for nuScenes-style data the lidar frame, as in MapTRv2). 2D datasets store z = 0.
* ``cls`` is one of :data:`m3tr.constants.CLASSES`; ``scenario`` one of
  :data:`m3tr.constants.SCENARIOS`.
* ``instance_id`` is unique within its sample (``(sample_id, instance_id)`` is the key).
* Sensor paths in ``samples`` are relative to the sample's ``dataset_root``.
* ``city_from_ego`` is the 4x4 SE(3) pose, row-major, 16 float64 values.
* ``local_maps`` points are in the sample's ego frame, ``completed_map`` points in the
  map's frame (the log's city frame); ``source`` is ``prior`` (an element of the map
  prior) or ``predicted`` (from a model query that carried no prior element).
* ``mask_sources`` are never ground truth and never prior elements: they are the divider
  pieces the label conversion drops (``reason``: ``near_boundary``, a divider duplicating a
  road boundary; ``short``, shorter than the minimum divider length), kept with their
  ``lanelet_ids`` because they still mask the boundaries and crossings beside them in the
  ego scenarios (the released M3TR converter masks before it removes them).
  ``source_id`` is unique within its sample.
* ``scenarios`` has rows only for defined (sample, scenario) pairs of samples with at
  least one instance; ``scenario_samples`` has one row per (sample, scenario) for every
  sample, with ``defined = False`` where the scenario cannot be built (e.g. no ego
  lanelet matched): such pairs are excluded from training and evaluation.
* ``predictions`` may carry the optional columns ``decoding`` (``argmax``: one row per O2O
  query, its most probable class; ``topk``: the highest scores over query x class, so one
  query can give several rows) and ``query`` (the O2O query index of the row); the
  ``evaluate`` stage writes both decodings. With ``decoding``, AP over all elements reads
  the ``topk`` rows and mAP^C and the completion the ``argmax`` rows
  (:func:`rows_of_decoding`); without it every row serves every metric. Optional columns
  (:data:`OPTIONAL`) are kept where present and never added.
* ``bootstrap`` holds one model's bootstrap replicates (``metric`` ``mAP_C``, ``mAP`` or ``mAP_C_prior_merged``,
  ``value`` a fraction, null where the resample has no ground truth); replicate ``b`` of
  every model of a study is computed on the same resampled samples (the ``bootstrap``
  entry of the metrics file names the draws), see :mod:`m3tr.evaluation.bootstrap`.
"""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from m3tr.constants import ANNOTATED_CHANGE_TYPES, CLASSES, DECODINGS, ELEMENT_CHANGE_TYPES, SCENARIOS, SPLITS, Decoding
from m3tr.errors import MissingFileError, SchemaError
from m3tr.io import atomic_path

POINT_TYPE = pa.list_(pa.float32(), 3)
POINTS_TYPE = pa.list_(POINT_TYPE)
ID_LIST_TYPE = pa.list_(pa.int64())

SAMPLES = pa.schema(
    [
        ("sample_id", pa.string()),
        ("log_id", pa.string()),
        ("city", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("city_from_ego", pa.list_(pa.float64(), 16)),
        ("original_split", pa.string()),
        ("dataset_root", pa.string()),
        ("lidar_path", pa.string()),
        ("camera_names", pa.list_(pa.string())),
        ("camera_paths", pa.list_(pa.string())),
        ("ego_lanelet_id", pa.int64()),  # null where no lanelet matched the ego
        ("ego_lane_lanelet_ids", ID_LIST_TYPE),
        ("ego_road_lanelet_ids", ID_LIST_TYPE),
    ]
)

INSTANCES = pa.schema(
    [
        ("sample_id", pa.string()),
        ("instance_id", pa.int32()),
        ("cls", pa.string()),
        ("points", POINTS_TYPE),
        ("closed", pa.bool_()),
        ("lanelet_ids", ID_LIST_TYPE),
    ]
)

#: Why a divider piece is a mask source instead of ground truth (``mask_sources.reason``).
MASK_SOURCE_REASONS: tuple[str, ...] = ("near_boundary", "short")

MASK_SOURCES = pa.schema(
    [
        ("sample_id", pa.string()),
        ("source_id", pa.int32()),
        ("cls", pa.string()),
        ("points", POINTS_TYPE),
        ("lanelet_ids", ID_LIST_TYPE),
        ("reason", pa.string()),
    ]
)

LOG_SPLITS = pa.schema([("log_id", pa.string()), ("split", pa.string())])

SAMPLE_SPLITS = pa.schema(
    [("sample_id", pa.string()), ("log_id", pa.string()), ("split", pa.string())]
)

SCENARIOS_TABLE = pa.schema(
    [
        ("sample_id", pa.string()),
        ("scenario", pa.string()),
        ("instance_id", pa.int32()),
        ("in_prior", pa.bool_()),
    ]
)

SCENARIO_SAMPLES = pa.schema(
    [
        ("sample_id", pa.string()),
        ("scenario", pa.string()),
        ("defined", pa.bool_()),
        ("n_prior", pa.int32()),
        ("n_masked", pa.int32()),
    ]
)

PREDICTIONS = pa.schema(
    [
        ("sample_id", pa.string()),
        ("scenario", pa.string()),
        ("cls", pa.string()),
        ("score", pa.float32()),
        ("points", POINTS_TYPE),
        ("from_prior_query", pa.bool_()),
    ]
)

LOCAL_MAPS = pa.schema(
    [
        ("sample_id", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("source", pa.string()),
        ("cls", pa.string()),
        ("score", pa.float32()),  # 1 for prior elements
        ("points", POINTS_TYPE),
        ("closed", pa.bool_()),
        ("lanelet_ids", ID_LIST_TYPE),  # the prior map's lanelets (empty for predicted elements)
    ]
)

COMPLETED_MAP = pa.schema(
    [
        ("element_id", pa.int32()),
        ("cls", pa.string()),
        ("source", pa.string()),
        ("score", pa.float32()),
        ("n_samples", pa.int32()),  # samples with a piece of the element
        ("n_members", pa.int32()),  # per-sample pieces merged into it
        ("points", POINTS_TYPE),  # map frame (float32: about 1 mm at 10 km from the origin)
        ("closed", pa.bool_()),
        ("lanelet_ids", ID_LIST_TYPE),
    ]
)

#: Columns a table may carry or not: kept (and cast) where present, never added.
#: ``predictions.decoding`` is ``argmax`` or ``topk`` (:class:`m3tr.constants.Decoding`),
#: ``predictions.query`` the O2O query a row came from.
OPTIONAL: dict[str, pa.Schema] = {
    "predictions": pa.schema([("decoding", pa.string()), ("query", pa.int32())]),
}

#: One row per log: what the log's samples name of sensor files (LiDAR sweeps, camera
#: images, the cameras' calibration), found or not, and a digest of their names, sizes and
#: modification times (:mod:`m3tr.datasets.manifest`).
SENSORS = pa.schema(
    [
        ("log_id", pa.string()),
        ("samples", pa.int32()),
        ("with_lidar", pa.int32()),  # samples whose LiDAR sweep exists
        ("with_cameras", pa.int32()),  # samples with at least one camera image, every one existing
        ("with_calibration", pa.int32()),  # of those, samples whose cameras the log's calibration holds
        ("files", pa.int32()),
        ("missing", pa.int32()),  # named files that do not exist
        ("bytes", pa.int64()),
        ("digest", pa.string()),  # sha256 over (path, size, mtime_ns) of every named file
    ]
)

BOOTSTRAP = pa.schema(
    [
        ("scenario", pa.string()),
        ("metric", pa.string()),
        ("replicate", pa.int32()),
        ("value", pa.float64()),
    ]
)

#: One row per prior element of a sample of ``m3tr complete --detect-changes``: its outdated
#: score (NaN: not scored) and decision (``change``: outdated, current, dropped, not_scored).
PRIOR_CHANGES = pa.schema(
    [
        ("sample_id", pa.string()),
        ("timestamp_ns", pa.int64()),
        ("cls", pa.string()),
        ("points", POINTS_TYPE),
        ("closed", pa.bool_()),
        ("lanelet_ids", ID_LIST_TYPE),
        ("change_score", pa.float32()),
        ("change", pa.string()),
    ]
)

#: One row per change of a log's map (:class:`m3tr.changes.stale.MapChange`, made for a stale
#: prior or read from annotations, :mod:`m3tr.changes.tbv`); points in the city frame, z = 0
#: (``prior_points``: as the prior has it, ``true_points``: as the road).
MAP_CHANGES = pa.schema(
    [
        ("log_id", pa.string()),
        ("change_id", pa.string()),
        ("change_type", pa.string()),
        ("av2_ids", ID_LIST_TYPE),
        ("offset_m", pa.float64()),
        ("detail", pa.string()),
        ("prior_points", POINTS_TYPE),
        ("true_points", POINTS_TYPE),
    ]
)

#: One row per prior element of an evaluated sample (:mod:`m3tr.changes.scoring`): ``element``
#: its index among the sample's prior elements, ``change_type`` ``none`` (current), a change
#: type or ``other``; ``distance_m`` from the true elements of its class (stale priors) or to
#: the nearest annotated change that outdates its class (annotated logs), capped at 1e6;
#: scores NaN where the element was not scored (beyond the queries; no baseline given).
CHANGE_ELEMENTS = pa.schema(
    [
        ("log_id", pa.string()),
        ("sample_id", pa.string()),
        ("element", pa.int32()),
        ("cls", pa.string()),
        ("outdated", pa.bool_()),
        ("change_type", pa.string()),
        ("change_id", pa.string()),
        ("distance_m", pa.float64()),
        ("score_model", pa.float64()),
        ("score_baseline", pa.float64()),
    ]
)

TABLES: dict[str, pa.Schema] = {
    "samples": SAMPLES,
    "instances": INSTANCES,
    "mask_sources": MASK_SOURCES,
    "sensors": SENSORS,
    "log_splits": LOG_SPLITS,
    "sample_splits": SAMPLE_SPLITS,
    "scenarios": SCENARIOS_TABLE,
    "scenario_samples": SCENARIO_SAMPLES,
    "predictions": PREDICTIONS,
    "local_maps": LOCAL_MAPS,
    "completed_map": COMPLETED_MAP,
    "bootstrap": BOOTSTRAP,
    "prior_changes": PRIOR_CHANGES,
    "map_changes": MAP_CHANGES,
    "change_elements": CHANGE_ELEMENTS,
}

#: Sources of a completed map's elements.
SOURCES: tuple[str, ...] = ("prior", "predicted")

#: Allowed values of categorical string columns, checked on read and write.
_CATEGORIES: dict[str, tuple[str, ...]] = {
    "cls": CLASSES,
    "scenario": SCENARIOS,
    "source": SOURCES,
    "reason": MASK_SOURCE_REASONS,
    "metric": ("mAP_C", "mAP", "mAP_C_prior_merged"),
    "decoding": DECODINGS,
}
#: Categorical columns whose allowed values depend on the table.
_TABLE_CATEGORIES: dict[tuple[str, str], tuple[str, ...]] = {
    ("map_changes", "change_type"): ANNOTATED_CHANGE_TYPES,
    ("change_elements", "change_type"): ELEMENT_CHANGE_TYPES,
    ("prior_changes", "change"): ("outdated", "current", "dropped", "not_scored"),
}
_SPLIT_VALUES = SPLITS + ("drop",)


def _full_schema(table: pa.Table, name: str) -> pa.Schema:
    """The schema of table ``name`` plus the optional columns ``table`` has."""
    schema = TABLES[name]
    optional = [f for f in OPTIONAL.get(name, pa.schema([])) if f.name in table.column_names]
    return pa.schema(list(schema) + optional) if optional else schema


def _check(table: pa.Table, name: str, where: str) -> pa.Table:
    schema = TABLES[name]
    missing = [f.name for f in schema if f.name not in table.column_names]
    if missing:
        raise SchemaError(
            f"{where}: {name} table lacks column(s) {missing}; expected {schema.names}"
        )
    schema = _full_schema(table, name)
    table = table.select(schema.names)
    try:
        table = table.cast(schema)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as err:
        raise SchemaError(f"{where}: {name} table does not cast to its schema: {err}") from err
    for column, allowed in _CATEGORIES.items():
        if column in schema.names:
            _check_values(table, column, allowed, name, where)
    for (table_name, column), allowed in _TABLE_CATEGORIES.items():
        if table_name == name:
            _check_values(table, column, allowed, name, where)
    if "split" in schema.names:
        _check_values(table, "split", _SPLIT_VALUES, name, where)
    for column in OPTIONAL[name].names if name in OPTIONAL else ():
        if column in table.column_names and table.column(column).null_count:
            raise SchemaError(f"{where}: {name}.{column} has null values")
    return table


def _check_values(table: pa.Table, column: str, allowed, name: str, where: str) -> None:
    values = table.column(column).unique().to_pylist()
    bad = sorted(v for v in values if v not in allowed and v is not None)
    if None in values:
        raise SchemaError(f"{where}: {name}.{column} has null values")
    if bad:
        raise SchemaError(
            f"{where}: {name}.{column} has unknown value(s) {bad[:10]}; allowed: {list(allowed)}"
        )


def validate(table: pa.Table, name: str, where: str = "<memory>") -> pa.Table:
    """Return ``table`` cast to the schema of table ``name``; raise :class:`SchemaError` if it cannot be."""
    if name not in TABLES:
        raise KeyError(f"unknown table {name!r}; known: {sorted(TABLES)}")
    return _check(table, name, where)


def write_table(table: pa.Table, path: str | os.PathLike, name: str) -> None:
    """Validate ``table`` as table ``name`` and write it to ``path`` atomically (Parquet, zstd)."""
    table = _check(table, name, str(path))
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")


def read_table(path: str | os.PathLike, name: str, columns: list[str] | None = None) -> pa.Table:
    """Read the Parquet file ``path`` as table ``name`` and check it against its schema.

    Raises:
        MissingFileError: ``path`` does not exist (the message names it).
        SchemaError: a column is missing, has the wrong type or an unknown category.
    """
    path = Path(path)
    if path.is_dir():
        raise SchemaError(f"{path}: is a directory; the {name} table is one Parquet file")
    if not path.is_file():
        raise MissingFileError(f"{name} table not found: {path}")
    try:
        table = pq.read_table(path)
    except pa.ArrowException as err:
        raise SchemaError(f"{path}: not a readable Parquet file: {err}") from err
    table = _check(table, name, str(path))
    if columns is not None:
        table = table.select(columns)
    return table


def rows_of_decoding(predictions: pa.Table, decoding: str | Decoding) -> pa.Table:
    """The rows of a predictions table decoded by ``decoding``; every row where the table has
    no ``decoding`` column (a user's own predictions serve every metric)."""
    if "decoding" not in predictions.column_names:
        return predictions
    return predictions.filter(pc.equal(predictions.column("decoding"), Decoding(decoding).value))


def empty_table(name: str) -> pa.Table:
    """An empty table with the schema of table ``name``."""
    return TABLES[name].empty_table()
