"""Reading Argoverse 2 sensor-dataset logs (real or synthetic) in the official layout.

Layout (``{root}/{split}/{log_id}/``; the Argoverse 2 Map Change dataset, TbV, has the
same files with its logs directly under the root, ``{root}/{log_id}/``)::

    city_SE3_egovehicle.feather            ego poses (timestamp_ns, qw..qz, tx_m..tz_m)
    calibration/egovehicle_SE3_sensor.feather, calibration/intrinsics.feather
    map/log_map_archive_{log_id}____{CITY}_city_{n}.json
    sensors/lidar/{timestamp_ns}.feather   x, y, z, intensity, ... in the ego frame
    sensors/cameras/{camera}/{timestamp_ns}.jpg   (may be absent)

A *sample* is one LiDAR sweep timestamp (the AV2 convention); for logs with few sweeps,
samples can also be taken at every n-th ego pose (:func:`sample_timestamps`). Poses at a
sample time are interpolated between the two nearest ego poses (linear translation,
spherical-linear rotation).

This is the project's one reader of the AV2 layout: the label conversion, the completion
of a log, the geographic split and the nuScenes-layout writer all read logs, poses, sweeps,
calibration, maps and the city code through it. The city code has one rule
(:func:`city_from_map_path`): the ``<CITY>`` of the map file name, or an error naming the file.

TbV logs (Lambert & Hays, "Trust, but Verify", NeurIPS 2021 Datasets and Benchmarks) are read
by the same functions: their ids (``<32 letters or digits>__<Season>_<year>``, e.g.
``iq1DbXgcmkBLNjBydqZ2b3uAVCESglqa__Summer_2020``) contain ``__``, each log has its own map
(``map/log_map_archive_<log_id>____<CITY>_city_<n>.json``), their sweeps lack ``offset_ns``
(never read here). :func:`list_logs` takes a TbV root as it is extracted (no split folders);
the TbV split of a log is av2-api's (:func:`tbv_split`).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow.feather as feather
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from m3tr.constants import SPLITS
from m3tr.errors import InputError, MissingFileError
from m3tr.geometry import se3_from_quat_translation

logger = logging.getLogger(__name__)

NDArrayFloat = NDArray[np.float64]
NDArrayInt = NDArray[np.int64]

POSES_FILE = "city_SE3_egovehicle.feather"
LIDAR_DIR = Path("sensors") / "lidar"
CAMERA_DIR = Path("sensors") / "cameras"
#: ``log_map_archive_<log_id>____<CITY>_city_<n>.json`` (the AV2 map file name).
MAP_FILE_RE = re.compile(r"^log_map_archive_(.+?)____([A-Za-z0-9]+)_city_(\d+)\.json$")
MAP_GLOB = "log_map_archive_*.json"
#: A TbV log id: 32 letters or digits, ``__``, the season and year of the drive.
TBV_LOG_ID_RE = re.compile(r"^[A-Za-z0-9]{32}__(Spring|Summer|Autumn|Winter)_\d{4}$")
_POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


class AV2FormatError(InputError):
    """A file of an AV2-style log is missing or malformed (the message names it)."""


def city_from_map_path(path: str | Path) -> str:
    """City code of an AV2 log from its map file name.

    ``log_map_archive_<log_id>____PIT_city_47896.json`` -> ``"PIT"``.

    Raises:
        AV2FormatError: the file name does not follow that pattern (named).
    """
    match = MAP_FILE_RE.match(Path(path).name)
    if match is None:
        raise AV2FormatError(
            f"{path}: not an AV2 map file name (expected log_map_archive_<log>____<CITY>_city_<n>.json)"
        )
    return match.group(2)


def tbv_split(log_id: str) -> str | None:
    """The TbV split (``train``, ``val``, ``test``) of a log id, from av2-api's lists
    (``av2.datasets.tbv.splits``); ``None`` for a log that is not one of TbV's."""
    from av2.datasets.tbv import splits

    for name, ids in (("train", splits.TRAIN), ("val", splits.VAL), ("test", splits.TEST)):
        if log_id in ids:
            return name
    return None


@dataclass(frozen=True)
class AV2Log:
    """One log of an AV2-style dataset root.

    Attributes:
        root: the dataset root.
        split: the original split directory (``train``, ``val`` or ``test``); empty for a log
            directly under the root (TbV's layout, :func:`tbv_split` gives its split).
        log_id: the log directory name.
    """

    root: Path
    split: str
    log_id: str

    @classmethod
    def from_dir(cls, log_dir: str | Path) -> AV2Log:
        """The log of a log directory: ``{root}/{split}/{log_id}`` where its parent is a
        split folder, else ``{root}/{log_id}`` (TbV, or a log on its own)."""
        log_dir = Path(log_dir)
        if log_dir.parent.name in SPLITS:
            return cls(log_dir.parents[1], log_dir.parent.name, log_dir.name)
        return cls(log_dir.parent, "", log_dir.name)

    @property
    def rel_dir(self) -> Path:
        """The log directory relative to the root (``{split}/{log_id}`` or ``{log_id}``)."""
        return Path(self.split) / self.log_id

    @property
    def log_dir(self) -> Path:
        return self.root / self.rel_dir

    @property
    def map_path(self) -> Path:
        """The log's vector-map JSON, the one ``map/log_map_archive_*.json``.

        Raises:
            AV2FormatError: none or several map files (named with their count).
        """
        found = sorted((self.log_dir / "map").glob(MAP_GLOB))
        if len(found) != 1:
            raise AV2FormatError(f"{self.log_dir / 'map'}: expected one {MAP_GLOB} map file, found {len(found)}")
        return found[0]

    @property
    def city(self) -> str:
        """City code from the map file name (:func:`city_from_map_path`)."""
        return city_from_map_path(self.map_path)


def list_logs(root: str | Path) -> list[AV2Log]:
    """All logs under ``root/{train,val,test}/``, sorted by split then log id; a root without
    split folders (TbV as extracted): the log directories directly under it (split ``""``).

    Raises:
        FileNotFoundError: ``root`` does not exist or holds no log.
    """
    root = Path(root)
    if not root.is_dir():
        raise MissingFileError(f"AV2 dataset root not found: {root}")
    splits = [split for split in SPLITS if (root / split).is_dir()]
    if splits:
        logs = [AV2Log(root, split, d.name) for split in splits for d in sorted((root / split).iterdir())
                if d.is_dir() and not d.name.startswith(".")]
    else:
        logs = [AV2Log(root, "", d.name) for d in sorted(root.iterdir())
                if d.is_dir() and not d.name.startswith(".") and (d / POSES_FILE).is_file()]
    if not logs:
        raise MissingFileError(f"{root}: no logs under {root}/{{{','.join(SPLITS)}}}/ nor log folders "
                               f"({POSES_FILE}) directly under it")
    return logs


def _read_columns(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise AV2FormatError(f"file not found: {path}")
    try:
        table = feather.read_table(path, columns=list(columns), memory_map=True)
    except (KeyError, ValueError, OSError) as err:
        raise AV2FormatError(f"{path}: cannot read columns {list(columns)}: {err}") from err
    return {c: table.column(c).to_numpy() for c in columns}


def read_poses(log_dir: str | Path) -> tuple[NDArrayInt, NDArrayFloat]:
    """Ego poses of a log, sorted by time, duplicates and non-finite rows removed (logged).

    Returns:
        timestamps_ns: (T,) int64.
        city_from_ego: (T, 4, 4) float64.
    """
    path = Path(log_dir) / POSES_FILE
    cols = _read_columns(path, _POSE_COLUMNS)
    ts = cols["timestamp_ns"].astype(np.int64)
    ts, first = np.unique(ts, return_index=True)
    vals = {k: v[first].astype(np.float64) for k, v in cols.items() if k != "timestamp_ns"}
    finite = np.logical_and.reduce([np.isfinite(v) for v in vals.values()]) if vals else np.zeros(0, bool)
    if not finite.all():
        logger.warning("%s: %d pose row(s) with non-finite values dropped", path, int((~finite).sum()))
        ts = ts[finite]
        vals = {k: v[finite] for k, v in vals.items()}
    if len(ts) == 0:
        raise AV2FormatError(f"{path}: no usable poses")
    poses = se3_from_quat_translation(
        vals["qw"], vals["qx"], vals["qy"], vals["qz"], vals["tx_m"], vals["ty_m"], vals["tz_m"]
    )
    return ts, poses


def interpolate_poses(
    timestamps_ns: NDArrayInt, city_from_ego: NDArrayFloat, query_ns: NDArrayInt, max_gap_ns: int = 200_000_000
) -> tuple[NDArrayFloat, NDArray[np.bool_]]:
    """Poses at ``query_ns``, interpolated between the neighbouring ego poses.

    Args:
        timestamps_ns: (T,) sorted pose times.
        city_from_ego: (T, 4, 4) poses.
        query_ns: (Q,) query times.
        max_gap_ns: a query farther than this from every pose is marked invalid.

    Returns:
        poses: (Q, 4, 4); queries outside the pose time range take the nearest pose.
        valid: (Q,) bool, False where no pose is within ``max_gap_ns``.
    """
    query_ns = np.asarray(query_ns, dtype=np.int64)
    if len(timestamps_ns) == 1:
        gap = np.abs(query_ns - timestamps_ns[0])
        return np.repeat(city_from_ego, len(query_ns), axis=0), gap <= max_gap_ns
    t = (timestamps_ns - timestamps_ns[0]).astype(np.float64)
    q = np.clip((query_ns - timestamps_ns[0]).astype(np.float64), t[0], t[-1])
    slerp = Slerp(t, Rotation.from_matrix(city_from_ego[:, :3, :3]))
    out = np.zeros((len(query_ns), 4, 4))
    out[:, :3, :3] = slerp(q).as_matrix()
    for d in range(3):
        out[:, d, 3] = np.interp(q, t, city_from_ego[:, d, 3])
    out[:, 3, 3] = 1.0
    idx = np.clip(np.searchsorted(timestamps_ns, query_ns), 1, len(timestamps_ns) - 1)
    gap = np.minimum(np.abs(query_ns - timestamps_ns[idx - 1]), np.abs(timestamps_ns[idx] - query_ns))
    return out, gap <= max_gap_ns


def lidar_timestamps(log_dir: str | Path) -> NDArrayInt:
    """Sorted timestamps of the LiDAR sweeps (``sensors/lidar/{ts}.feather``)."""
    lidar_dir = Path(log_dir) / LIDAR_DIR
    if not lidar_dir.is_dir():
        return np.zeros(0, dtype=np.int64)
    return np.array(sorted(int(p.stem) for p in lidar_dir.glob("*.feather") if p.stem.isdigit()), dtype=np.int64)


def camera_timestamps(log_dir: str | Path) -> dict[str, tuple[NDArrayInt, str]]:
    """Per camera: its sorted image timestamps and the file suffix (cameras may be absent)."""
    cam_dir = Path(log_dir) / CAMERA_DIR
    out: dict[str, tuple[NDArrayInt, str]] = {}
    if not cam_dir.is_dir():
        return out
    for d in sorted(cam_dir.iterdir()):
        if not d.is_dir():
            continue
        files = [p for p in d.iterdir() if p.stem.isdigit() and p.suffix in (".jpg", ".png", ".jpeg")]
        if files:
            out[d.name] = (np.array(sorted(int(p.stem) for p in files), dtype=np.int64), files[0].suffix)
    return out


def nearest(sorted_ts: NDArrayInt, query_ns: NDArrayInt) -> NDArrayInt:
    """Index of the nearest entry of ``sorted_ts`` (non-empty) for each query."""
    idx = np.clip(np.searchsorted(sorted_ts, query_ns), 1, max(len(sorted_ts) - 1, 1))
    if len(sorted_ts) == 1:
        return np.zeros(len(query_ns), dtype=np.int64)
    left = sorted_ts[idx - 1]
    right = sorted_ts[idx]
    return np.where(np.abs(query_ns - left) <= np.abs(right - query_ns), idx - 1, idx)


def sample_timestamps(
    log_dir: str | Path, source: str = "lidar", pose_stride: int = 10, max_samples: int = 0
) -> NDArrayInt:
    """Sample times of a log.

    Args:
        log_dir: the log directory.
        source: ``lidar`` (one sample per sweep) or ``poses`` (every ``pose_stride``-th pose).
        pose_stride: stride over the ego poses.
        max_samples: keep at most this many, evenly spaced (0 = all).
    """
    if source == "lidar":
        ts = lidar_timestamps(log_dir)
    elif source == "poses":
        ts = read_poses(log_dir)[0][::pose_stride]
    else:
        raise ValueError(f"sample source {source!r} unknown; allowed: ['lidar', 'poses']")
    if max_samples and len(ts) > max_samples:
        ts = ts[np.unique(np.linspace(0, len(ts) - 1, max_samples).round().astype(int))]
    return ts


@dataclass
class Calibration:
    """Sensor calibration of a log.

    Attributes:
        ego_from_sensor: sensor name -> (4, 4) SE(3).
        intrinsics: camera name -> (3, 3) pinhole matrix.
        image_size: camera name -> (height_px, width_px).
    """

    ego_from_sensor: dict[str, NDArrayFloat] = field(default_factory=dict)
    intrinsics: dict[str, NDArrayFloat] = field(default_factory=dict)
    image_size: dict[str, tuple[int, int]] = field(default_factory=dict)


def read_calibration(log_dir: str | Path) -> Calibration:
    """Extrinsics and intrinsics of ``log_dir/calibration/``."""
    cal_dir = Path(log_dir) / "calibration"
    ext = _read_columns(cal_dir / "egovehicle_SE3_sensor.feather", ("sensor_name",) + _POSE_COLUMNS[1:])
    poses = se3_from_quat_translation(ext["qw"], ext["qx"], ext["qy"], ext["qz"], ext["tx_m"], ext["ty_m"], ext["tz_m"])
    cal = Calibration(ego_from_sensor={str(n): p for n, p in zip(ext["sensor_name"], poses)})
    intr_path = cal_dir / "intrinsics.feather"
    if intr_path.is_file():
        cols = ("sensor_name", "fx_px", "fy_px", "cx_px", "cy_px", "height_px", "width_px")
        intr = _read_columns(intr_path, cols)
        for i, name in enumerate(intr["sensor_name"]):
            k = np.array([[intr["fx_px"][i], 0, intr["cx_px"][i]], [0, intr["fy_px"][i], intr["cy_px"][i]], [0, 0, 1.0]])
            cal.intrinsics[str(name)] = k
            cal.image_size[str(name)] = (int(intr["height_px"][i]), int(intr["width_px"][i]))
    return cal


LIDAR_COLUMNS: tuple[str, ...] = ("x", "y", "z", "intensity")


def read_lidar(path: str | Path, columns: tuple[str, ...] = LIDAR_COLUMNS) -> NDArray[np.float32]:
    """One LiDAR sweep (``sensors/lidar/{ts}.feather``) as (N, C) float32 in the ego frame.

    Args:
        path: the sweep file.
        columns: the columns in order, by default ``x, y, z, intensity``; AV2 sweeps also
            have ``laser_number`` and ``offset_ns``.

    Reads only those columns through a memory-mapped Feather table.
    """
    path = Path(path)
    cols = _read_columns(path, columns)
    out = np.empty((len(cols[columns[0]]), len(columns)), dtype=np.float32)
    for i, c in enumerate(columns):
        out[:, i] = cols[c]
    return out


def load_map_json(map_path: str | Path):
    """The log's vector map as an ``av2.map.map_api.ArgoverseStaticMap``.

    Built as ``ArgoverseStaticMap.from_json`` builds it (av2-api's element constructors, no
    raster layers), one element at a time, so that a bad element is named.

    Raises:
        AV2FormatError: the file is missing or not JSON, a layer is missing, or an element lacks
            a key or holds a bad value (named as ``<file>: lane_segments[<id>]: ...``).
    """
    from av2.map.drivable_area import DrivableArea
    from av2.map.lane_segment import LaneSegment
    from av2.map.map_api import ArgoverseStaticMap
    from av2.map.pedestrian_crossing import PedestrianCrossing

    map_path = Path(map_path)
    if not map_path.is_file():
        raise AV2FormatError(f"map file not found: {map_path}")
    try:
        data = json.loads(map_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise AV2FormatError(f"{map_path}: malformed map JSON: {err}") from err
    if not isinstance(data, dict):
        raise AV2FormatError(f"{map_path}: malformed map JSON: expected an object, got {type(data).__name__}")
    if "pedestrian_crossings" not in data:
        logger.warning("%s: no pedestrian_crossings layer; the map has no crossings", map_path)
    layers = {}
    for layer, parse in (("drivable_areas", DrivableArea.from_dict), ("lane_segments", LaneSegment.from_dict),
                         ("pedestrian_crossings", PedestrianCrossing.from_dict)):
        entries = data.get(layer, {} if layer == "pedestrian_crossings" else None)
        if entries is None:
            raise AV2FormatError(f"{map_path}: missing key {layer!r} in the map JSON")
        if not isinstance(entries, dict):
            raise AV2FormatError(f"{map_path}: {layer}: expected a mapping of element ids, got {type(entries).__name__}")
        layers[layer] = {}
        for key, entry in entries.items():
            try:
                element = parse(entry)
            except KeyError as err:
                raise AV2FormatError(f"{map_path}: {layer}[{key}]: missing key {err.args[0]!r}") from err
            except (ValueError, TypeError, IndexError, AttributeError) as err:
                raise AV2FormatError(f"{map_path}: {layer}[{key}]: malformed ({type(err).__name__}: {err})") from err
            layers[layer][element.id] = element
    return ArgoverseStaticMap(
        log_id=map_path.stem.split("log_map_archive_", 1)[-1],  # as from_json names it
        vector_drivable_areas=layers["drivable_areas"],
        vector_lane_segments=layers["lane_segments"],
        vector_pedestrian_crossings=layers["pedestrian_crossings"],
        raster_drivable_area_layer=None,
        raster_roi_layer=None,
        raster_ground_height_layer=None,
    )
