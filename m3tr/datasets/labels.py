"""Label conversion of a whole AV2-style dataset root -> ``samples``, ``instances``, ``mask_sources`` tables + summary.

Per log: the map JSON is read once (``av2``), converted once into a Lanelet2 map
(:mod:`m3tr.datasets.lanelet2_map`), then every sample's instances are cut from it
(:mod:`m3tr.datasets.instances`). The logs are labelled independently, one per worker process
(``labels.workers``, :func:`m3tr.parallel.ordered_map`): a worker returns its log's tables
(Arrow) and its share of the summary, and the tables are concatenated in log order, so the
output is the same on any number of workers and no per-sample Python object outlives its log.

Bad input never yields a silently empty label set: a log whose map cannot be read or
converted is skipped with an error log naming it; a sample whose pose is unusable or lies
outside its map is skipped with a warning naming it; both are listed in the summary, and a
run in which no sample survives raises :class:`LabelConversionError`. A sample whose patch
holds no element is a valid sample with no instance rows.
"""

from __future__ import annotations

import logging
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
from tqdm import tqdm

from m3tr.config import to_dict
from m3tr.constants import CLASSES
from m3tr.datasets import av2
from m3tr.datasets.config import LabelsConfig
from m3tr.datasets.instances import SampleLabels, SampleSkipped, sample_instances
from m3tr.datasets.lanelet2_map import Av2LaneletMap, MapConversionError
from m3tr.parallel import ordered_map, resolve_workers
from m3tr.schema import MASK_SOURCE_REASONS, POINT_TYPE, SAMPLES, validate

logger = logging.getLogger(__name__)

#: A pose-sampled sample uses the nearest LiDAR sweep only if it is this close in time.
LIDAR_MATCH_TOLERANCE_NS = 50_000_000
#: At most this many skipped samples are listed by name in the summary (all are counted).
MAX_LISTED_SKIPS = 100
#: Logs per worker process at least (fewer logs run in fewer processes, up to 31 in the stage's
#: own): a synthetic log of 30 samples takes about half a second to label, a worker 4-8 s on a
#: loaded 2-core machine to start and import the map code (benchmarks/bench_scale.py).
MIN_LOGS_PER_WORKER = 16


class LabelConversionError(RuntimeError):
    """No sample of the dataset could be labelled (the message says why)."""


@dataclass
class LabelResult:
    """Output of :func:`convert_av2`: the ``samples``, ``instances`` and ``mask_sources`` tables and the summary (JSON-ready)."""

    samples: pa.Table
    instances: pa.Table
    mask_sources: pa.Table
    summary: dict


def build_log_map(log: av2.AV2Log, cfg: LabelsConfig) -> Av2LaneletMap:
    """Read a log's map JSON and convert it to Lanelet2 (raises with the log named)."""
    static_map = av2.load_map_json(log.map_path)
    return Av2LaneletMap.from_static_map(
        static_map,
        log.log_id,
        merge_distance_m=cfg.merge_distance_m,
        mixed_mark_as=cfg.mixed_mark_as,
        divider_boundary_distance_m=cfg.divider_boundary_distance_m,
        boundary_lanelet_distance_m=cfg.boundary_lanelet_distance_m,
    )


def log_samples(log: av2.AV2Log, cfg: LabelsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sample timestamps of a log, their poses and whether each pose is usable.

    Returns:
        timestamps_ns (S,), city_from_ego (S, 4, 4), valid (S,) bool.
    """
    ts = av2.sample_timestamps(log.log_dir, cfg.sample_source, cfg.pose_stride, cfg.max_samples_per_log)
    pose_ts, poses = av2.read_poses(log.log_dir)
    if len(ts) == 0:
        return ts, np.zeros((0, 4, 4)), np.zeros(0, dtype=bool)
    city_from_ego, valid = av2.interpolate_poses(pose_ts, poses, ts)
    return ts, city_from_ego, valid


def _sensor_paths(log: av2.AV2Log, ts: np.ndarray, source: str):
    rel = log.rel_dir
    lidar_ts = av2.lidar_timestamps(log.log_dir)
    lidar_paths: list[str | None] = [None] * len(ts)
    if len(lidar_ts):
        idx = av2.nearest(lidar_ts, ts)
        for i, j in enumerate(idx):
            if source == "lidar" or abs(int(lidar_ts[j]) - int(ts[i])) <= LIDAR_MATCH_TOLERANCE_NS:
                lidar_paths[i] = str(rel / av2.LIDAR_DIR / f"{int(lidar_ts[j])}.feather")
    cams = av2.camera_timestamps(log.log_dir)
    names = sorted(cams)
    cam_paths = [[] for _ in range(len(ts))]
    for name in names:
        cts, suffix = cams[name]
        idx = av2.nearest(cts, ts)
        for i, j in enumerate(idx):
            cam_paths[i].append(str(rel / av2.CAMERA_DIR / name / f"{int(cts[j])}{suffix}"))
    return lidar_paths, names, cam_paths


def _points_column(pts: list[np.ndarray]) -> pa.Array:
    """A ``list<[x, y, z]>`` column from (N_i, 3) arrays."""
    pts = [np.asarray(p, dtype=np.float32).reshape(-1, 3) for p in pts]
    flat = np.concatenate(pts).reshape(-1) if pts else np.zeros(0, dtype=np.float32)
    point_arr = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float32()), 3)
    offsets = pa.array(np.concatenate([[0], np.cumsum([len(p) for p in pts])]).astype(np.int32))
    return pa.ListArray.from_arrays(offsets, point_arr, type=pa.list_(POINT_TYPE))


def instances_table(rows: list[tuple[str, int, SampleLabels]]) -> pa.Table:
    """The ``instances`` table (:mod:`m3tr.schema`, checked) of ``(sample_id, _, labels)`` rows:
    one row per instance, ``instance_id`` its index in ``labels.instances``."""
    sample_ids, inst_ids, classes, closed, lanelets, pts = [], [], [], [], [], []
    for sample_id, _, labels in rows:
        for k, inst in enumerate(labels.instances):
            sample_ids.append(sample_id)
            inst_ids.append(k)
            classes.append(inst.cls)
            closed.append(inst.closed)
            lanelets.append(inst.lanelet_ids)
            pts.append(inst.points)
    table = pa.table(
        {
            "sample_id": pa.array(sample_ids, type=pa.string()),
            "instance_id": pa.array(inst_ids, type=pa.int32()),
            "cls": pa.array(classes, type=pa.string()),
            "points": _points_column(pts),
            "closed": pa.array(closed, type=pa.bool_()),
            "lanelet_ids": pa.array(lanelets, type=pa.list_(pa.int64())),
        }
    )
    return validate(table, "instances")


def mask_sources_table(rows: list[tuple[str, int, SampleLabels]]) -> pa.Table:
    """The ``mask_sources`` table (:mod:`m3tr.schema`, checked) of ``(sample_id, _, labels)`` rows:
    one row per mask source, ``source_id`` its index in ``labels.mask_sources``."""
    cols: dict[str, list] = {"sample_id": [], "source_id": [], "cls": [], "points": [], "lanelet_ids": [], "reason": []}
    for sample_id, _, labels in rows:
        for k, src in enumerate(labels.mask_sources):
            for name, value in (("sample_id", sample_id), ("source_id", k), ("cls", src.cls), ("points", src.points),
                                ("lanelet_ids", src.lanelet_ids), ("reason", src.reason)):
                cols[name].append(value)
    table = pa.table(
        {
            "sample_id": pa.array(cols["sample_id"], type=pa.string()),
            "source_id": pa.array(cols["source_id"], type=pa.int32()),
            "cls": pa.array(cols["cls"], type=pa.string()),
            "points": _points_column(cols["points"]),
            "lanelet_ids": pa.array(cols["lanelet_ids"], type=pa.list_(pa.int64())),
            "reason": pa.array(cols["reason"], type=pa.string()),
        }
    )
    return validate(table, "mask_sources")


@dataclass
class LogLabels:
    """One log's labels and its share of the summary: what a worker of :func:`convert_av2` sends back.

    Attributes:
        log_id: the log.
        city: its city code (None when the log could not be read).
        samples, instances, mask_sources: its tables (None when the log was skipped).
        skipped_reason: why the log was skipped (None: it was not).
        skipped_samples: ``{"sample_id", "reason"}`` of every skipped sample, in time order.
        problems: the Lanelet2 validation problems of its map (None when no map was built).
        near_boundary: marked bounds along the road border in its map.
        per_class: instances per class.
        dropped: divider pieces near a boundary, per rule.
        sources: mask sources per reason.
        n_empty: samples without an instance.
        n_without_ego: samples without an ego lanelet.
        n_capped: samples whose centerline enumeration hit the cap.
        n_paths_cut: centerline paths cut by the cap.
    """

    log_id: str
    city: str | None = None
    samples: pa.Table | None = None
    instances: pa.Table | None = None
    mask_sources: pa.Table | None = None
    skipped_reason: str | None = None
    skipped_samples: list[dict] = field(default_factory=list)
    problems: list[str] | None = None
    near_boundary: int = 0
    per_class: Counter = field(default_factory=Counter)
    dropped: Counter = field(default_factory=Counter)
    sources: Counter = field(default_factory=Counter)
    n_empty: int = 0
    n_without_ego: int = 0
    n_capped: int = 0
    n_paths_cut: int = 0

    @property
    def n_samples(self) -> int:
        return 0 if self.samples is None else self.samples.num_rows


def convert_av2(root: str | Path, cfg: LabelsConfig, dataset_root: str | None = None, progress: bool = True) -> LabelResult:
    """Label every log under an AV2-style ``root``, one log per worker (``cfg.workers``).

    The logs are labelled independently (:func:`label_log`) and their tables concatenated
    in log order, so the tables do not depend on the number of workers.

    Args:
        root: dataset root (``{root}/{train,val,test}/{log_id}``).
        cfg: label parameters.
        dataset_root: the value stored in ``samples.dataset_root`` (default: ``str(root)``).
        progress: show a per-log progress bar.

    Returns:
        The ``samples``, ``instances`` and ``mask_sources`` tables and the summary.

    Raises:
        FileNotFoundError: ``root`` has no logs.
        LabelConversionError: no sample could be labelled.
    """
    t_start = time.perf_counter()
    logs = av2.list_logs(root)
    dataset_root = str(root) if dataset_root is None else dataset_root
    workers = resolve_workers(cfg.workers, len(logs), MIN_LOGS_PER_WORKER)
    per_log: list[LogLabels] = []
    results = ordered_map(label_log, logs, workers, cfg, dataset_root)
    for result in tqdm(results, total=len(logs), desc="convert_labels", unit="log", disable=not progress):
        _log_skips(result)
        per_log.append(result)
    done = [r for r in per_log if r.samples is not None]
    if not done:
        reasons = ([r.skipped_reason for r in per_log if r.skipped_reason][:3]
                   + [s["reason"] for r in per_log for s in r.skipped_samples][:3])
        raise LabelConversionError(f"{root}: no sample could be labelled ({len(logs)} log(s)); first reasons: {reasons}")
    samples = validate(pa.concat_tables([r.samples for r in done]), "samples")
    instances = validate(pa.concat_tables([r.instances for r in done]), "instances")
    mask_sources = validate(pa.concat_tables([r.mask_sources for r in done]), "mask_sources")
    summary = _summary(root, cfg, per_log, time.perf_counter() - t_start)
    summary["workers"] = workers
    logger.info("labelled %d samples, %d instances in %.1f s on %d worker(s)", samples.num_rows, summary["n_instances"],
                summary["seconds"], workers)
    return LabelResult(samples=samples, instances=instances, mask_sources=mask_sources, summary=summary)


def _log_skips(result: LogLabels) -> None:
    """Log what a worker skipped (the workers log nothing of their own)."""
    if result.skipped_reason is not None:
        logger.error("log %s skipped: %s", result.log_id, result.skipped_reason)
    for skip in result.skipped_samples:
        logger.warning("sample skipped: %s", skip["reason"])


def label_log(log: av2.AV2Log, cfg: LabelsConfig, dataset_root: str) -> LogLabels:
    """Build one log's map and label its samples (skips recorded in the result, never raised)."""
    out = LogLabels(log.log_id)
    try:
        lmap = build_log_map(log, cfg)
        city = log.city
        ts, poses, valid = log_samples(log, cfg)
    except (av2.AV2FormatError, MapConversionError, ValueError) as err:
        out.skipped_reason = str(err)
        return out
    out.city, out.problems, out.near_boundary = city, lmap.problems, lmap.n_dividers_near_boundary
    if len(ts) == 0:
        out.skipped_reason = f"no samples ({cfg.sample_source} source)"
        return out
    lidar_paths, cam_names, cam_paths = _sensor_paths(log, ts, cfg.sample_source)
    sample_cols: dict[str, list] = {name: [] for name in SAMPLES.names}
    rows: list[tuple[str, int, SampleLabels]] = []
    for i, t in enumerate(ts.tolist()):
        sample_id = f"{log.log_id}_{t}"
        try:
            if not valid[i]:
                raise SampleSkipped(f"{sample_id}: no ego pose within 0.2 s of the sample time")
            labels = sample_instances(lmap, poses[i], cfg, sample_id)
        except SampleSkipped as err:
            out.skipped_samples.append({"sample_id": sample_id, "reason": str(err)})
            continue
        rows.append((sample_id, t, labels))
        for name, value in (
            ("sample_id", sample_id), ("log_id", log.log_id), ("city", city), ("timestamp_ns", t),
            ("city_from_ego", poses[i].reshape(-1).tolist()), ("original_split", log.split),
            ("dataset_root", dataset_root), ("lidar_path", lidar_paths[i]), ("camera_names", cam_names),
            ("camera_paths", cam_paths[i]), ("ego_lanelet_id", labels.ego_lanelet_id),
            ("ego_lane_lanelet_ids", labels.ego_lane_lanelet_ids), ("ego_road_lanelet_ids", labels.ego_road_lanelet_ids),
        ):
            sample_cols[name].append(value)
    if not rows:
        return out
    out.samples = pa.table({k: pa.array(v, type=SAMPLES.field(k).type) for k, v in sample_cols.items()})
    out.instances = instances_table(rows)
    out.mask_sources = mask_sources_table(rows)
    for _, _, lab in rows:
        out.per_class.update(inst.cls for inst in lab.instances)
        out.dropped.update(lab.n_dividers_near_boundary)
        out.sources.update(src.reason for src in lab.mask_sources)
        out.n_empty += not lab.instances
        out.n_without_ego += lab.ego_lanelet_id is None
        out.n_capped += bool(lab.centerline_capped)
        out.n_paths_cut += lab.centerline_paths_cut
    return out


def _summary(root: str | Path, cfg: LabelsConfig, per_log: list[LogLabels], seconds: float) -> dict:
    """The label summary (JSON-ready): counts per class and city, caps, drops, problems, skips, speed."""
    per_class: Counter = Counter()
    per_city: dict[str, Counter] = defaultdict(Counter)
    samples_per_city: Counter = Counter()
    dropped: Counter = Counter()
    sources: Counter = Counter()
    for r in per_log:
        per_class.update(r.per_class)
        dropped.update(r.dropped)
        sources.update(r.sources)
        if r.n_samples:
            samples_per_city[r.city] += r.n_samples
            per_city[r.city].update(r.per_class)
    classes = [c for c in CLASSES if not (cfg.label_style == "maptrv2" and c == "centerline")]
    problems = {r.log_id: r.problems for r in per_log if r.problems is not None}
    skipped_logs = [{"log_id": r.log_id, "reason": r.skipped_reason} for r in per_log if r.skipped_reason is not None]
    skipped_samples = [s for r in per_log for s in r.skipped_samples]
    n_samples = sum(r.n_samples for r in per_log)
    return {
        "dataset_kind": "av2",
        "root": str(root),
        "label_style": cfg.label_style,
        "params": to_dict(cfg),
        "n_logs": len(per_log),
        "n_logs_converted": len(per_log) - len(skipped_logs),
        "n_samples": n_samples,
        "n_instances": int(sum(per_class.values())),
        "counts_per_class": {c: int(per_class.get(c, 0)) for c in classes},
        "samples_per_city": dict(sorted(samples_per_city.items())),
        "counts_per_city": {city: {c: int(cnt.get(c, 0)) for c in classes} for city, cnt in sorted(per_city.items())},
        "n_empty_samples": int(sum(r.n_empty for r in per_log)),
        "n_samples_without_ego_lanelet": int(sum(r.n_without_ego for r in per_log)),
        "centerline_cap": {
            "max_paths": cfg.centerline.max_paths,
            "max_seconds": cfg.centerline.max_seconds,
            "n_samples_capped": int(sum(r.n_capped for r in per_log)),
            "n_paths_cut": int(sum(r.n_paths_cut for r in per_log)),
        },
        "n_dividers_dropped_near_boundary": int(dropped.get(cfg.divider_boundary_rule, 0)) if cfg.label_style == "m3tr" else 0,
        "dividers_near_boundary": {
            "rule": cfg.divider_boundary_rule,
            "distance_m": cfg.divider_boundary_distance_m,
            "n_pieces_dropped": {rule: int(n) for rule, n in sorted(dropped.items())},
            "n_marked_bounds_along_boundary": int(sum(r.near_boundary for r in per_log)),
        },
        "mask_sources": {reason: int(sources.get(reason, 0)) for reason in MASK_SOURCE_REASONS},
        "lanelet2_validation": {
            "n_problems": int(sum(len(p) for p in problems.values())),
            "by_log": {k: v for k, v in problems.items() if v},
        },
        "skipped": {
            "n_logs": len(skipped_logs),
            "logs": skipped_logs,
            "n_samples": len(skipped_samples),
            "samples": skipped_samples[:MAX_LISTED_SKIPS],
        },
        "seconds": round(seconds, 3),
        "samples_per_second": round(n_samples / seconds, 2) if seconds > 0 else None,
    }
