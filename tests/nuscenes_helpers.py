"""A tiny AV2-layout world whose nuScenes labels are known by construction (for the nuScenes tests).

A straight two-way road along +x (rotated by ``yaw_rad`` in the city frame), x in [0, 200],
two lanes per direction (3.5 m), each lane split into two segments at x = 100:

    y =  7.0  SOLID_WHITE          (road edge)
    y =  3.5  DASHED_WHITE         westbound lanes W2 | W1
    y =  0.0  DOUBLE_SOLID_YELLOW  (opposite directions)
    y = -3.5  DASHED_WHITE         eastbound lanes E1 | E2
    y = -7.0  SOLID_WHITE          (road edge)

plus one crossing at x in [110, 114] and one drivable-area rectangle. The ego drives east in
lane E1 (y = -1.75) from x = 95, 1 m per sweep at 10 Hz. A patch of 60 m x 30 m around the
ego at x ~ 100 therefore holds 2 dashed dividers, 1 solid divider, 2 boundaries,
4 centerlines and 1 crossing.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
from PIL import Image

from m3tr.geometry import quat_from_rotation

CAMERAS = ("ring_front_center", "ring_front_left", "ring_front_right", "ring_side_left", "ring_side_right",
           "ring_rear_left", "ring_rear_right")
CAMERA_YAW_DEG = (0, 45, -45, 90, -90, 153, -153)
LIDAR_T_M = (1.0, 0.0, 1.8)
LANE_W = 3.5


def _pts(xy: np.ndarray, z: float = 10.0) -> list[dict]:
    return [{"x": float(x), "y": float(y), "z": z} for x, y in xy]


def _lane(lid, left, right, lmark, rmark, succ, pred, intersection=False):
    return {
        "id": lid, "is_intersection": intersection, "lane_type": "VEHICLE",
        "left_lane_boundary": _pts(left), "left_lane_mark_type": lmark,
        "right_lane_boundary": _pts(right), "right_lane_mark_type": rmark,
        "successors": succ, "predecessors": pred, "right_neighbor_id": None, "left_neighbor_id": None,
    }


def road_map(origin=(1000.0, 500.0), yaw_rad: float = 0.0) -> dict:
    """The AV2 map JSON of the straight road (see the module docstring)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    rot = np.array([[c, -s], [s, c]])

    def tf(xy):
        return np.asarray(xy, dtype=float) @ rot.T + origin

    def line(y, x0, x1, n=11):
        return tf(np.stack([np.linspace(x0, x1, n), np.full(n, y)], axis=1))

    lanes = {}
    for k, (x0, x1) in enumerate(((0.0, 100.0), (100.0, 200.0))):
        e1, e2, w1, w2 = 11 + k, 21 + k, 31 + k, 41 + k
        nxt = k == 0
        lanes[e1] = _lane(e1, line(0.0, x0, x1), line(-LANE_W, x0, x1), "DOUBLE_SOLID_YELLOW", "DASHED_WHITE",
                          [e1 + 1] if nxt else [], [] if nxt else [e1 - 1])
        lanes[e2] = _lane(e2, line(-LANE_W, x0, x1), line(-2 * LANE_W, x0, x1), "DASHED_WHITE", "SOLID_WHITE",
                          [e2 + 1] if nxt else [], [] if nxt else [e2 - 1])
        # westbound lanes drive -x: their boundaries run from x1 to x0
        lanes[w1] = _lane(w1, line(0.0, x1, x0), line(LANE_W, x1, x0), "DOUBLE_SOLID_YELLOW", "DASHED_WHITE",
                          [] if nxt else [w1 - 1], [w1 + 1] if nxt else [])
        lanes[w2] = _lane(w2, line(LANE_W, x1, x0), line(2 * LANE_W, x1, x0), "DASHED_WHITE", "SOLID_WHITE",
                          [] if nxt else [w2 - 1], [w2 + 1] if nxt else [])
    area = tf([[0, -2 * LANE_W], [200, -2 * LANE_W], [200, 2 * LANE_W], [0, 2 * LANE_W]])
    crossing = {"id": 7, "edge1": _pts(tf([[110, -7], [110, 7]])), "edge2": _pts(tf([[114, -7], [114, 7]]))}
    return {
        "lane_segments": {str(k): v for k, v in lanes.items()},
        "pedestrian_crossings": {"7": crossing},
        "drivable_areas": {"5": {"id": 5, "area_boundary": _pts(area)}},
    }


def write_road_log(split_dir: Path, log_id: str, city: str = "PIT", n_sweeps: int = 11, yaw_rad: float = 0.0,
                   origin=(1000.0, 500.0), x0: float = 95.0, images: bool = True, seed: int = 0) -> Path:
    """Write one AV2-layout log on the straight road; returns the log directory."""
    rng = np.random.default_rng(seed)
    log_dir = split_dir / log_id
    (log_dir / "map").mkdir(parents=True)
    (log_dir / "map" / f"log_map_archive_{log_id}____{city}_city_00000.json").write_text(
        json.dumps(road_map(origin, yaw_rad))
    )
    ts = 315_966_000_000_000_000 + np.arange(n_sweeps, dtype=np.int64) * 100_000_000
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    xy = np.stack([x0 + np.arange(n_sweeps) * 1.0, np.full(n_sweeps, -LANE_W / 2)], axis=1)
    xy = xy @ np.array([[c, -s], [s, c]]).T + origin
    qw, qz = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    feather.write_feather(
        pa.table({"timestamp_ns": ts, "qw": np.full(n_sweeps, qw), "qx": np.zeros(n_sweeps), "qy": np.zeros(n_sweeps),
                  "qz": np.full(n_sweeps, qz), "tx_m": xy[:, 0], "ty_m": xy[:, 1], "tz_m": np.full(n_sweeps, 10.0)}),
        log_dir / "city_SE3_egovehicle.feather",
    )
    (log_dir / "calibration").mkdir()
    names, quats, trans = ["up_lidar"], [[1.0, 0.0, 0.0, 0.0]], [list(LIDAR_T_M)]
    # AV2 camera frame: x right, y down, z forward; rotate it to look along yaw
    base = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    for cam, yaw in zip(CAMERAS, CAMERA_YAW_DEG):
        a = np.deg2rad(yaw)
        rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        names.append(cam)
        quats.append(quat_from_rotation(rz @ base).tolist())
        trans.append([1.5 * np.cos(a), 1.0 * np.sin(a), 1.4])
    q, t = np.array(quats), np.array(trans)
    feather.write_feather(
        pa.table({"sensor_name": names, "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3],
                  "tx_m": t[:, 0], "ty_m": t[:, 1], "tz_m": t[:, 2]}),
        log_dir / "calibration" / "egovehicle_SE3_sensor.feather",
    )
    n = len(CAMERAS)
    feather.write_feather(
        pa.table({"sensor_name": list(CAMERAS), "fx_px": np.full(n, 20.0), "fy_px": np.full(n, 20.0),
                  "cx_px": np.full(n, 16.0), "cy_px": np.full(n, 12.0), "k1": np.zeros(n), "k2": np.zeros(n),
                  "k3": np.zeros(n), "height_px": np.full(n, 24), "width_px": np.full(n, 32)}),
        log_dir / "calibration" / "intrinsics.feather",
    )
    lidar_dir = log_dir / "sensors" / "lidar"
    lidar_dir.mkdir(parents=True)
    for t_ns in ts:
        m = 64
        feather.write_feather(
            pa.table({"x": rng.uniform(-30, 30, m).astype(np.float32), "y": rng.uniform(-15, 15, m).astype(np.float32),
                      "z": rng.uniform(-1, 2, m).astype(np.float32),
                      "intensity": rng.integers(0, 255, m).astype(np.uint8),
                      "laser_number": rng.integers(0, 32, m).astype(np.uint8),
                      "offset_ns": np.zeros(m, dtype=np.int32)}),
            lidar_dir / f"{t_ns}.feather",
        )
    if images:
        for k, cam in enumerate(CAMERAS):
            cam_dir = log_dir / "sensors" / "cameras" / cam
            cam_dir.mkdir(parents=True)
            for t_ns in ts:
                img = Image.new("RGB", (32, 24), (10 * k, 100, 200))
                img.save(cam_dir / f"{t_ns + 5_000_000}.jpg")
    return log_dir
