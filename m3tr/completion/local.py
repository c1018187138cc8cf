"""Per-sample completion of one log: the prior in every ego patch, the model's completed local map.

For every sample of an AV2-layout log (one per LiDAR sweep, as the labels take them):

1. the prior map's elements in the ego patch are cut exactly as the benchmark's labels are
   (:func:`m3tr.datasets.instances.sample_instances`, ``labels:`` parameters);
2. what the user says is outdated (:class:`~m3tr.completion.config.DropSpec`) is dropped:
   classes, lanelet ids, or a benchmark scenario's mask for this sample (the scenario
   cache's own rule, :func:`m3tr.scenarios.priors.build_scenarios`, on this sample's
   elements; a sample where the scenario is undefined, e.g. no ego lanelet, is skipped);
3. the model runs with the remaining elements as prior queries, with the sensor inputs its
   BEV encoder reads (:class:`m3tr.training.data.MapDataset`, fed from memory);
4. the completed local map is the prior elements (score 1) plus the elements of the
   queries that carried no prior element (``from_prior_query = False``) with their scores.
   The outputs of prior queries (the model's refinement of prior elements) are not used:
   the prior's own geometry is kept.

Bad input fails before any output: a map that does not cover a sample (ego farther than
``labels.map_margin_m`` outside the map's extent), a model that reads LiDAR or cameras the
log lacks, an unknown class, scenario or lanelet id.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from m3tr.completion.config import DropSpec
from m3tr.constants import CLASS_INDEX, EGO_SCENARIOS
from m3tr.datasets import av2
from m3tr.datasets.config import LabelsConfig
from m3tr.datasets.instances import SampleLabels, SampleSkipped, sample_instances
from m3tr.datasets.labels import instances_table, log_samples, mask_sources_table  # the label conversion's tables
from m3tr.errors import InputError, MissingFileError
from m3tr.geometry import element_points
from m3tr.maps.prior import PriorMap
from m3tr.scenarios.config import ScenariosConfig

log = logging.getLogger(__name__)

NDArrayFloat = NDArray[np.float64]


class CompletionInputError(InputError):
    """The inputs of a completion do not fit together (map, log, model); the message names them."""


@dataclass
class LogSamples:
    """The samples of one log.

    Attributes:
        log_dir: the log directory. log_id, city: from its name and map file.
        timestamps_ns: (S,) sample times. city_from_ego: (S, 4, 4) poses.
        lidar_paths: (S,) absolute LiDAR sweep paths (``""``: none near the sample time).
        camera_names, camera_paths: per sample, the camera images nearest the sample time.
    """

    log_dir: Path
    log_id: str
    city: str
    timestamps_ns: NDArray[np.int64]
    city_from_ego: NDArrayFloat
    lidar_paths: list[str]
    camera_names: list[list[str]]
    camera_paths: list[list[str]]

    @property
    def sample_ids(self) -> list[str]:
        return [f"{self.log_id}_{int(t)}" for t in self.timestamps_ns]

    def __len__(self) -> int:
        return len(self.timestamps_ns)


def read_log_samples(log_dir: str | Path, labels: LabelsConfig) -> LogSamples:
    """Sample times (``labels.sample_source``), poses and sensor files of an AV2-layout log.

    Raises:
        MissingFileError: the log directory does not exist.
        CompletionInputError: no sample, or a sample without an ego pose near its time.
    """
    log_dir = Path(log_dir).resolve()
    if not log_dir.is_dir():
        raise MissingFileError(f"log directory not found: {log_dir}")
    log = av2.AV2Log.from_dir(log_dir)
    ts, poses, valid = log_samples(log, labels)
    if len(ts) == 0:
        raise CompletionInputError(f"{log_dir}: no samples ({labels.sample_source} source: no sweeps under sensors/lidar/)")
    if not valid.all():
        t = int(ts[int(np.argmin(valid))])
        raise CompletionInputError(f"{log_dir}: sample {t} has no ego pose within 0.2 s in {av2.POSES_FILE}")
    lidar_ts = av2.lidar_timestamps(log_dir)
    lidar_paths = [""] * len(ts)
    if len(lidar_ts):
        for i, j in enumerate(av2.nearest(lidar_ts, ts)):
            if abs(int(lidar_ts[j]) - int(ts[i])) <= 50_000_000:
                lidar_paths[i] = str(log_dir / av2.LIDAR_DIR / f"{int(lidar_ts[j])}.feather")
    cams = av2.camera_timestamps(log_dir)
    names = sorted(cams)
    cam_paths: list[list[str]] = [[] for _ in ts]
    for name in names:
        cts, suffix = cams[name]
        for i, j in enumerate(av2.nearest(cts, ts)):
            cam_paths[i].append(str(log_dir / av2.CAMERA_DIR / name / f"{int(cts[j])}{suffix}"))
    # the prior is the --map file: a log may come without a map of its own (city unknown)
    city = log.city if any((log_dir / "map").glob(av2.MAP_GLOB)) else "unknown"
    return LogSamples(log_dir, log.log_id, city, ts, poses, lidar_paths, [list(names) for _ in ts], cam_paths)


def check_sensors(samples: LogSamples, bev_encoder: str, model_dir: str | Path) -> None:
    """The log has what the model's BEV encoder reads at every sample (else a named error)."""
    if bev_encoder == "lidar_bev":
        missing = [t for t, p in zip(samples.timestamps_ns.tolist(), samples.lidar_paths) if not p]
        if missing:
            raise CompletionInputError(
                f"model {model_dir} reads LiDAR (bev_encoder lidar_bev), but log {samples.log_dir} has no sweep "
                f"under sensors/lidar/ within 50 ms of {len(missing)} of its {len(samples)} sample(s) (e.g. {missing[0]})"
            )
    elif bev_encoder == "camera_lss":
        if not samples.camera_names[0]:
            raise CompletionInputError(
                f"model {model_dir} reads camera images (bev_encoder camera_lss), but log {samples.log_dir} "
                "has no images under sensors/cameras/"
            )
        cal = samples.log_dir / "calibration" / "intrinsics.feather"
        if not cal.is_file():
            raise CompletionInputError(f"model {model_dir} reads camera images, but {cal} is missing")


@dataclass
class SamplePrior:
    """The prior of one sample (ego frame).

    Attributes:
        labels: every prior-map element in the patch (and the ego lanelet columns).
        dropped: (M,) True where the element is outdated (not given to the model).
        defined: False where the drop scenario is undefined for the sample (skipped).
    """

    labels: SampleLabels
    dropped: NDArray[np.bool_]
    defined: bool = True

    @property
    def kept(self) -> list:
        return [inst for inst, d in zip(self.labels.instances, self.dropped) if not d]


def _scenario_masks(sample_ids: list[str], labels: list[SampleLabels], scenario: str,
                    scen_cfg: ScenariosConfig) -> tuple[list[NDArray[np.bool_]], list[bool]]:
    """Per sample, the instances the scenario masks, and whether it is defined (the cache's rule).

    The instances and the mask sources (divider pieces the label rules left out, which still
    mask what lies beside them) are the tables the label conversion writes for the
    benchmark, so a sample's mask is the scenario cache's.
    """
    from m3tr.scenarios.priors import build_scenarios

    samples = pa.table({
        "sample_id": sample_ids,
        "ego_lanelet_id": pa.array([lab.ego_lanelet_id for lab in labels], pa.int64()),
        "ego_lane_lanelet_ids": pa.array([lab.ego_lane_lanelet_ids for lab in labels], pa.list_(pa.int64())),
        "ego_road_lanelet_ids": pa.array([lab.ego_road_lanelet_ids for lab in labels], pa.list_(pa.int64())),
    })
    rows = [(sid, 0, lab) for sid, lab in zip(sample_ids, labels)]
    result = build_scenarios(samples, instances_table(rows), [scenario], ego_scenarios="on",
                             distance_m=scen_cfg.mask_distance_m, boundaries_by_lanelet=scen_cfg.mask_boundaries_by_lanelet,
                             mask_sources=mask_sources_table(rows))
    defined = dict(zip(result.scenario_samples.column("sample_id").to_pylist(),
                       result.scenario_samples.column("defined").to_pylist()))
    in_prior = {(s, i): p for s, i, p in zip(result.scenarios.column("sample_id").to_pylist(),
                                              result.scenarios.column("instance_id").to_pylist(),
                                              result.scenarios.column("in_prior").to_pylist())}
    masks = [np.array([not in_prior.get((sid, k), True) for k in range(len(lab.instances))], dtype=bool)
             for sid, lab in zip(sample_ids, labels)]
    return masks, [bool(defined.get(sid, False)) for sid in sample_ids]


def sample_priors(prior: PriorMap, samples: LogSamples, labels: LabelsConfig, drop: DropSpec,
                  scen_cfg: ScenariosConfig = ScenariosConfig()) -> list[SamplePrior]:
    """The prior of every sample, with the outdated elements flagged.

    Raises:
        CompletionInputError: the map does not cover a sample; a dropped lanelet id is not in
            the map; the scenario is undefined for every sample.
    """
    if drop.lanelet_ids:
        layer = prior.elements.lanelet_map.laneletLayer
        unknown = [i for i in drop.lanelet_ids if not layer.exists(int(i))]
        if unknown:
            raise CompletionInputError(f"{prior.path}: lanelet id(s) {unknown} to drop are not in the map")
    out_labels = []
    for sid, pose in zip(samples.sample_ids, samples.city_from_ego):
        try:
            out_labels.append(sample_instances(prior.elements, pose, labels, sid))
        except SampleSkipped as err:
            raise CompletionInputError(f"map {prior.path} does not cover log {samples.log_dir}: {err}") from err
    if not any(lab.instances for lab in out_labels):
        raise CompletionInputError(f"map {prior.path} does not cover log {samples.log_dir}: no map element in any ego patch")
    drop_cls, drop_ids = set(drop.classes), {int(i) for i in drop.lanelet_ids}
    masks = []
    for lab in out_labels:
        masks.append(np.array([inst.cls in drop_cls or (inst.cls != "boundary" and bool(drop_ids & set(inst.lanelet_ids)))
                               for inst in lab.instances], dtype=bool))
    defined = [True] * len(out_labels)
    if drop.scenario is not None:
        scen_masks, defined = _scenario_masks(samples.sample_ids, out_labels, drop.scenario, scen_cfg)
        masks = [m | s for m, s in zip(masks, scen_masks)]
        if not any(defined):
            why = " (no sample's ego pose matched a lanelet)" if drop.scenario in EGO_SCENARIOS else ""
            raise CompletionInputError(f"scenario {drop.scenario} is undefined for every sample of log {samples.log_dir}{why}")
        if not all(defined):
            log.warning("scenario %s is undefined for %d of %d samples of %s: they are skipped", drop.scenario,
                        len(defined) - sum(defined), len(defined), samples.log_id)
    return [SamplePrior(lab, m, d) for lab, m, d in zip(out_labels, masks, defined)]


class PriorTables:
    """The arrays :class:`m3tr.training.data.MapDataset` reads, from per-sample priors in memory.

    Every row is a kept prior element (``in_prior`` True), resampled by arc length to the
    model's ``num_points`` and ``point_dims``; one scenario column (``completion``).
    """

    scenario_names = ["completion"]

    def __init__(self, samples: LogSamples, priors: list[SamplePrior], num_points: int, point_dims: int) -> None:
        self.sample_ids = np.asarray(samples.sample_ids, dtype=object)
        self.lidar_paths = np.asarray(samples.lidar_paths, dtype=object)
        self.camera_names = samples.camera_names
        self.camera_paths = samples.camera_paths
        kept = [pr.kept for pr in priors]
        counts = [len(k) for k in kept]
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        rows = [inst for k in kept for inst in k]
        self.points = np.zeros((len(rows), num_points, point_dims), dtype=np.float32)
        for r, inst in enumerate(rows):
            self.points[r] = element_points(inst.points, num_points, point_dims, inst.closed)
        self.labels = np.asarray([CLASS_INDEX[inst.cls] for inst in rows], dtype=np.int64)
        self.closed = np.asarray([inst.closed for inst in rows], dtype=bool)
        self.in_prior = np.ones((1, len(rows)), dtype=bool)
        self.defined = np.asarray([[pr.defined] for pr in priors], dtype=bool)


@dataclass
class SamplePrediction:
    """The model's elements of one sample from queries without prior (ego frame, by descending score)."""

    labels: NDArray[np.int64]
    scores: NDArray[np.float32]
    points: NDArray[np.float32]  # (Q, P, 3)
    n_prior_given: int
    n_prior_cut: int  # kept prior elements beyond the model's query count (not given)
    prior_probs: NDArray[np.float32] | None = None  # (n_prior_given, C) class probabilities of the prior queries
    prior_points: NDArray[np.float32] | None = None  # (n_prior_given, P, 3) their refined elements (ego frame)


def _xyz(points: NDArray[np.float32]) -> NDArray[np.float32]:
    """(..., 3) points: 2D points get z = 0."""
    if points.shape[-1] == 2:
        return np.concatenate([points, np.zeros(points.shape[:-1] + (1,), dtype=points.dtype)], axis=-1)
    return points


@torch.no_grad()
def run_model(model, samples: LogSamples, priors: list[SamplePrior], dataset_kwargs: dict,
              device: torch.device | str = "cpu", progress: bool = True) -> list[SamplePrediction | None]:
    """Run the model on every defined sample with its kept prior (``None`` for skipped samples).

    A model with prior queries also gives, per sample, what its prior queries made of the
    kept prior elements (kept element ``j`` is query ``j``): their class probabilities and
    refined points (:attr:`SamplePrediction.prior_probs`, :attr:`SamplePrediction.prior_points`).
    """
    from m3tr.training.data import MapDataset, collate, to_device

    cfg = model.cfg
    tables = PriorTables(samples, priors, cfg.num_points, cfg.point_dims)
    run = np.flatnonzero(tables.defined[:, 0])
    dataset = MapDataset(tables, run, np.zeros(len(run), dtype=np.int64), **dataset_kwargs)
    out: list[SamplePrediction | None] = [None] * len(samples)
    model.eval()
    for pos in tqdm(range(len(run)), desc=f"complete {samples.log_id[:8]}", unit="sample", disable=not progress):
        s = int(run[pos])
        batch = to_device(collate([dataset[pos]]), device)
        raw = model(batch)
        det = model.postprocess(raw)[0]
        keep = ~det["from_prior_query"].cpu().numpy()
        pts = _xyz(det["points"].float().cpu().numpy()[keep])
        n_kept = int(tables.offsets[s + 1] - tables.offsets[s])
        n_given = min(n_kept, cfg.num_queries)
        probs = prior_pts = None
        if cfg.use_prior:
            given = model.postprocess_prior(raw)[0]
            probs = given["probs"].float().cpu().numpy()
            prior_pts = _xyz(given["points"].float().cpu().numpy())
        out[s] = SamplePrediction(det["labels"].cpu().numpy()[keep], det["scores"].float().cpu().numpy()[keep], pts,
                                  n_given, max(0, n_kept - cfg.num_queries), probs, prior_pts)
    cut = sum(p.n_prior_cut for p in out if p is not None)
    if cut:
        log.warning("%d kept prior element(s) exceeded the model's %d queries and were not given to it", cut, cfg.num_queries)
    return out
