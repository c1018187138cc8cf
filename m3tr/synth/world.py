"""The synthetic world end to end: cities, logs, sensors, written in the AV2 sensor layout.

Seeding: every city and every log draws from its own ``numpy`` generator derived from
``(seed, purpose, city, log)``, so the output does not depend on the number of worker
processes, and maps/poses do not depend on sensor parameters (image size, LiDAR beams).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import shutil
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from tqdm import tqdm

from m3tr.synth import av2_writer
from m3tr.synth.config import GenerateConfig
from m3tr.synth.roads import CityMap, generate_city
from m3tr.synth.routes import plan_route, poses_at
from m3tr.synth.sensors import (
    Appearance,
    HeightGrid,
    Scene,
    build_texture,
    lidar_pose,
    lidar_rays,
    make_cameras,
    place_vehicles,
    render_camera,
    simulate_lidar,
)

logger = logging.getLogger(__name__)

#: AV2 timestamps are nanoseconds of GPS-like time around 3.16e17.
BASE_TIMESTAMP_NS = 315_966_000_000_000_000
_CITY, _ROUTE, _SENSORS, _LOG_ID, _SPLIT = range(5)


def _rng(cfg: GenerateConfig, purpose: int, *keys: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([cfg.seed, purpose, *keys]))


@dataclass(frozen=True)
class LogPlan:
    """What a log is before it is generated: city, id, original split, start time."""

    city_index: int
    log_index: int
    log_id: str
    split: str
    start_ns: int
    archive_number: int


def plan_logs(cfg: GenerateConfig) -> list[LogPlan]:
    """Log ids, cities, start times and the random original split of every log."""
    keys = [(c, k) for c in range(cfg.num_cities) for k in range(cfg.logs_per_city)]
    n = len(keys)
    names = [s for s in ("train", "val", "test") if cfg.split_fractions.get(s, 0.0) > 0]
    counts = {s: int(round(cfg.split_fractions[s] * n)) for s in names}
    if n >= len(names):
        for s in names:
            counts[s] = max(counts[s], 1)
    while sum(counts.values()) > n:
        counts[max(counts, key=counts.get)] -= 1
    while sum(counts.values()) < n:
        counts[names[0]] += 1
    labels = [s for s in names for _ in range(counts[s])]
    order = _rng(cfg, _SPLIT).permutation(n)
    plans = []
    for pos, (c, k) in enumerate(keys):
        rng = _rng(cfg, _LOG_ID, c, k)
        log_id = str(uuid.UUID(bytes=rng.bytes(16), version=4))
        start = BASE_TIMESTAMP_NS + int(rng.integers(0, 30_000_000)) * 1_000_000_000 + int(rng.integers(0, 1000)) * 1_000_000
        plans.append(LogPlan(c, k, log_id, labels[order[pos]], start, int(rng.integers(10_000, 99_999))))
    return plans


def generate_cities(cfg: GenerateConfig) -> list[CityMap]:
    """All cities of the configuration (deterministic in ``cfg.seed``)."""
    return [generate_city(cfg, c, _rng(cfg, _CITY, c)) for c in range(cfg.num_cities)]


def _local_map(city: CityMap, path: np.ndarray, margin_m: float):
    line = LineString(path[:: max(1, len(path) // 200)] if len(path) > 2 else np.vstack([path, path + 1e-3]))
    lane_ids = list(city.lanes)
    geoms = [LineString(np.vstack([city.lanes[i].left, city.lanes[i].right[::-1]])) for i in lane_ids]
    near = shapely.distance(np.array(geoms, dtype=object), line) <= margin_m
    lanes = [city.lanes[i] for i, ok in zip(lane_ids, near) if ok]
    crossings = [c for c in city.crossings.values() if Polygon(c.polygon).distance(line) <= margin_m]
    areas = [a for a in city.drivable_areas.values() if Polygon(a.boundary).distance(line) <= margin_m]
    return lanes, crossings, areas


def _bounds(arrays: list[np.ndarray], margin: float) -> tuple[float, float, float, float]:
    xy = np.concatenate(arrays, axis=0)
    lo = xy.min(axis=0) - margin
    hi = xy.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def generate_log(cfg: GenerateConfig, city: CityMap, plan: LogPlan, root: Path) -> dict:
    """Generate one log and write it to ``root/{split}/{log_id}`` (complete or not at all).

    Returns:
        Counts and timings of the log.
    """
    t_start = time.perf_counter()
    route = plan_route(city, cfg, _rng(cfg, _ROUTE, plan.city_index, plan.log_index))
    rng = _rng(cfg, _SENSORS, plan.city_index, plan.log_index)

    n_poses = cfg.poses_per_log
    pose_dt_ns = int(round(1e9 / cfg.pose_rate_hz))
    pose_ts = plan.start_ns + np.arange(n_poses, dtype=np.int64) * pose_dt_ns
    key_ts = pose_ts[:: cfg.keyframe_every]
    cam_offsets_ns = (np.arange(len(cfg.cameras)) * cfg.camera_offset_ms * 1e6).astype(np.int64)
    cam_ts = key_ts[:, None] + cam_offsets_ns[None, :]
    all_ts = np.unique(np.concatenate([pose_ts, cam_ts.ravel()]))
    poses = poses_at(route, city, (all_ts - plan.start_ns) / 1e9)
    pose_of = {int(t): i for i, t in enumerate(all_ts)}

    final = root / plan.split / plan.log_id
    tmp = root / plan.split / f".{plan.log_id}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    (tmp / "map").mkdir(parents=True)

    try:
        counts = _write_log(cfg, city, plan, route, rng, tmp, poses, all_ts, key_ts, cam_ts, pose_of)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # no half-written log stays behind
        raise
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    return {
        "log_id": plan.log_id,
        "city": city.name,
        "split": plan.split,
        "samples": int(len(key_ts)),
        "poses": int(len(all_ts)),
        **counts,
        "route_length_m": float(route.cum_m[-1]),
        "seconds": time.perf_counter() - t_start,
    }


def _write_log(cfg, city, plan, route, rng, tmp, poses, all_ts, key_ts, cam_ts, pose_of) -> dict:
    """Write map, poses, calibration and sensor files of one log into ``tmp``; returns counts."""
    # map, poses, calibration
    driven = poses[:, :2, 3]
    lanes, crossings, areas = _local_map(city, driven, cfg.map_margin_m)
    archive = av2_writer.map_archive(lanes, crossings, areas, city.ground)
    elements = [ls.left for ls in lanes] + [ls.right for ls in lanes] + [a.boundary for a in areas] + [driven]
    av2_writer.write_map(tmp / "map", plan.log_id, city.name, plan.archive_number, archive, city.ground,
                         _bounds(elements, 5.0), cfg.ground_height_res_m)
    av2_writer.write_poses(tmp / "city_SE3_egovehicle.feather", all_ts, poses)
    cameras = make_cameras(cfg, rng)
    av2_writer.write_calibration(tmp / "calibration", cameras, {"up_lidar": lidar_pose()})

    # scene seen by the sensors
    region = _bounds([driven], cfg.view_range_m)
    texture = build_texture(city, region, cfg.texture_res_m)
    boxes = place_vehicles(cfg, city, route.path, _bounds([driven], min(cfg.view_range_m, 60.0)), rng)
    scene = Scene(HeightGrid.from_ground(city.ground, region), texture, boxes, Appearance.random(rng), cfg.kerb_height_m)
    rays = lidar_rays(cfg)
    cam_rays = [c.pixel_rays() for c in cameras]
    (tmp / "sensors" / "lidar").mkdir(parents=True)
    for cam in cameras:
        (tmp / "sensors" / "cameras" / cam.name).mkdir(parents=True)
    n_points = 0
    for k, ts in enumerate(key_ts):
        sweep = simulate_lidar(cfg, rays, poses[pose_of[int(ts)]], scene, rng)
        n_points += len(sweep["x"])
        av2_writer.write_sweep(tmp / "sensors" / "lidar" / f"{int(ts)}.feather", sweep)
        for c, cam in enumerate(cameras):
            image = render_camera(cam, cam_rays[c], poses[pose_of[int(cam_ts[k, c])]], scene, rng)
            av2_writer.write_image(tmp / "sensors" / "cameras" / cam.name / f"{int(cam_ts[k, c])}.jpg", image,
                                   cfg.jpeg_quality)
    return {
        "images": int(len(key_ts) * len(cameras)),
        "lidar_points": int(n_points),
        "lane_segments": len(lanes),
        "pedestrian_crossings": len(crossings),
        "drivable_areas": len(areas),
    }


def _job(args) -> dict:
    cfg, city, plan, root = args
    return generate_log(cfg, city, plan, root)


def _dir_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def generate_dataset(cfg: GenerateConfig, root: str | Path, progress: bool = True) -> dict:
    """Generate every city and log of ``cfg`` into ``root`` (AV2 layout).

    Args:
        cfg: the ``generate`` parameters.
        root: dataset root; ``root/{train,val,test}/{log_id}/...`` are written.
        progress: show a progress bar over logs.

    Returns:
        A summary: counts per split and city, sizes, throughput (samples/s, images/s).
    """
    root = Path(root)
    t0 = time.perf_counter()
    cities = generate_cities(cfg)
    t_cities = time.perf_counter() - t0
    plans = plan_logs(cfg)
    for split in ("train", "val", "test"):
        (root / split).mkdir(parents=True, exist_ok=True)
    jobs = [(cfg, cities[p.city_index], p, root) for p in plans]
    bar = tqdm(total=len(jobs), desc="generate logs", unit="log", disable=not progress)
    logs = []
    if cfg.workers > 1:
        with multiprocessing.get_context("fork").Pool(cfg.workers) as pool:
            for res in pool.imap(_job, jobs):
                logs.append(res)
                bar.update()
    else:
        for job in jobs:
            logs.append(_job(job))
            bar.update()
    bar.close()
    elapsed = time.perf_counter() - t0
    samples = sum(r["samples"] for r in logs)
    images = sum(r["images"] for r in logs)
    summary = {
        "num_cities": cfg.num_cities,
        "num_logs": len(logs),
        "samples": samples,
        "images": images,
        "poses": sum(r["poses"] for r in logs),
        "lidar_points": sum(r["lidar_points"] for r in logs),
        "logs_per_split": {s: sum(r["split"] == s for r in logs) for s in ("train", "val", "test")},
        "samples_per_split": {s: sum(r["samples"] for r in logs if r["split"] == s) for s in ("train", "val", "test")},
        "city_lane_segments": {c.name: len(c.lanes) for c in cities},
        "city_pedestrian_crossings": {c.name: len(c.crossings) for c in cities},
        "city_area_km2": {
            c.name: round((c.bounds[2] - c.bounds[0]) * (c.bounds[3] - c.bounds[1]) / 1e6, 3) for c in cities
        },
        "bytes": _dir_bytes(root),
        "seconds": round(elapsed, 3),
        "seconds_cities": round(t_cities, 3),
        "workers": cfg.workers,
        "samples_per_s": round(samples / elapsed, 3) if elapsed > 0 else None,
        "images_per_s": round(images / elapsed, 3) if elapsed > 0 else None,
        "logs": logs,
    }
    logger.info("generated %d logs, %d samples, %d images in %.1f s (%.2f samples/s)", len(logs), samples, images,
                elapsed, summary["samples_per_s"] or 0.0)
    return summary
