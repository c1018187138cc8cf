"""Parameters of the ``generate`` stage (section ``generate`` of ``params.yaml``).

Every size is checked in ``__post_init__``; a bad value raises ``ValueError`` naming the
key and the allowed range, unknown keys are rejected by :func:`m3tr.config.load_section`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

#: The seven AV2 ring cameras, in the order AV2 lists them.
RING_CAMERAS: tuple[str, ...] = (
    "ring_front_center",
    "ring_front_left",
    "ring_front_right",
    "ring_rear_left",
    "ring_rear_right",
    "ring_side_left",
    "ring_side_right",
)

_SPLIT_NAMES = ("train", "val", "test")


def _check_range(name: str, value: float, low: float | None = None, high: float | None = None, low_open: bool = False) -> None:
    if low is not None and (value < low or (low_open and value == low)):
        bound = f"> {low}" if low_open else f">= {low}"
        raise ValueError(f"generate.{name} = {value!r} is out of range; allowed: {bound}" + (f" and <= {high}" if high is not None else ""))
    if high is not None and value > high:
        raise ValueError(f"generate.{name} = {value!r} is out of range; allowed: <= {high}" + (f" and >= {low}" if low is not None else ""))


def _check_interval(name: str, value: tuple[float, float], low: float, high: float | None = None) -> None:
    lo, hi = value
    if lo > hi:
        raise ValueError(f"generate.{name} = {list(value)}: the first value must not exceed the second")
    _check_range(f"{name}[0]", lo, low, high)
    _check_range(f"{name}[1]", hi, low, high)


@dataclass(frozen=True)
class GenerateConfig:
    """The synthetic world: cities, logs, sensors.

    Attributes:
        seed: master seed; the same seed gives byte-identical maps and poses.
        num_cities: number of cities (each its own road network and city code).
        city_size_m: side of the square area a city's road grid covers.
        block_size_m: (min, max) spacing of the jittered junction grid.
        drop_edge_fraction: fraction of grid roads removed (turns 4-way into 3-way junctions).
        one_way_fraction: fraction of roads made one-way.
        curved_fraction: fraction of roads that bend (quadratic curves).
        lanes_per_direction: (min, max) lanes per driving direction.
        lane_width_m: (min, max) lane width; each road draws one width.
        segment_length_m: target length of a lane segment between junctions.
        crossing_probability: chance of a pedestrian crossing at a junction approach.
        edge_line_probability: chance that a road has painted SOLID_WHITE edge lines
            (otherwise its edge mark type is NONE and only the kerb marks it).
        double_yellow_probability: chance that a two-way road's centre line is
            DOUBLE_SOLID_YELLOW rather than SOLID_YELLOW.
        logs_per_city: ego logs per city.
        hotspots_per_city: logs start near one of this many points of their city, so
            logs of one city overlap geographically.
        hotspot_radius_m: radius around a hotspot in which a log starts.
        log_duration_s: length of a log.
        pose_rate_hz: rate of ``city_SE3_egovehicle`` poses.
        keyframe_every: write a LiDAR sweep and the camera images every n-th pose (a sample).
        speed_mps: (min, max) cruise speed of the ego vehicle.
        lane_change_probability: chance per eligible lane segment of a lane change.
        split_fractions: fractions of logs per original split (train/val/test), drawn
            at random by log as in AV2.
        map_margin_m: the log's local map keeps elements within this distance of its trajectory.
        cameras: which ring cameras to write (any subset of the 7 AV2 ring cameras).
        image_size_px: (width, height) of landscape ring cameras.
        front_portrait: render ``ring_front_center`` in portrait (height x width swapped) as AV2 does.
        camera_offset_ms: capture time of camera k is the sweep time plus k times this.
        jpeg_quality: JPEG quality of the camera images.
        lidar_beams: number of laser beams (laser_number 0..beams-1).
        lidar_azimuth_steps: shots per beam and revolution.
        lidar_max_range_m: returns beyond this range are dropped.
        texture_res_m: resolution of the ground texture the cameras and LiDAR see.
        view_range_m: ground texture margin around the trajectory.
        vehicles_per_log: parked/stopped box vehicles placed on lanes around a log.
        ground_height_res_m: cell size of the written ground-height raster.
        max_slope: largest terrain slope (rise over run) of the gentle hills.
        kerb_height_m: height of sidewalks above the road surface.
        workers: processes generating logs in parallel (output does not depend on it).
    """

    seed: int = 0
    num_cities: int = 4
    city_size_m: float = 1000.0
    block_size_m: tuple[float, float] = (150.0, 220.0)
    drop_edge_fraction: float = 0.15
    one_way_fraction: float = 0.2
    curved_fraction: float = 0.3
    lanes_per_direction: tuple[int, int] = (1, 3)
    lane_width_m: tuple[float, float] = (2.8, 3.9)
    segment_length_m: float = 30.0
    crossing_probability: float = 0.6
    edge_line_probability: float = 0.6
    double_yellow_probability: float = 0.5
    logs_per_city: int = 16
    hotspots_per_city: int = 3
    hotspot_radius_m: float = 200.0
    log_duration_s: float = 15.0
    pose_rate_hz: float = 10.0
    keyframe_every: int = 5
    speed_mps: tuple[float, float] = (6.0, 12.0)
    lane_change_probability: float = 0.15
    split_fractions: dict[str, float] = field(default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15})
    map_margin_m: float = 80.0
    cameras: tuple[str, ...] = RING_CAMERAS
    image_size_px: tuple[int, int] = (320, 240)
    front_portrait: bool = True
    camera_offset_ms: float = 3.0
    jpeg_quality: int = 90
    lidar_beams: int = 32
    lidar_azimuth_steps: int = 720
    lidar_max_range_m: float = 100.0
    texture_res_m: float = 0.05
    view_range_m: float = 100.0
    vehicles_per_log: int = 25
    ground_height_res_m: float = 1.0
    max_slope: float = 0.03
    kerb_height_m: float = 0.15
    workers: int = 1

    def __post_init__(self) -> None:
        _check_range("num_cities", self.num_cities, 1, 26)
        _check_range("city_size_m", self.city_size_m, 100.0)
        _check_interval("block_size_m", self.block_size_m, 60.0)
        if self.block_size_m[1] > self.city_size_m:
            raise ValueError(f"generate.block_size_m = {list(self.block_size_m)} must not exceed generate.city_size_m = {self.city_size_m}")
        for name in ("drop_edge_fraction", "one_way_fraction", "curved_fraction", "crossing_probability",
                     "edge_line_probability", "double_yellow_probability", "lane_change_probability"):
            _check_range(name, getattr(self, name), 0.0, 1.0)
        _check_range("drop_edge_fraction", self.drop_edge_fraction, 0.0, 0.5)
        _check_interval("lanes_per_direction", self.lanes_per_direction, 1, 4)
        _check_interval("lane_width_m", self.lane_width_m, 2.0, 6.0)
        _check_range("segment_length_m", self.segment_length_m, 5.0)
        _check_range("logs_per_city", self.logs_per_city, 1)
        _check_range("hotspots_per_city", self.hotspots_per_city, 1)
        _check_range("hotspot_radius_m", self.hotspot_radius_m, 0.0, low_open=True)
        _check_range("log_duration_s", self.log_duration_s, 0.0, 600.0, low_open=True)
        _check_range("pose_rate_hz", self.pose_rate_hz, 0.0, 1000.0, low_open=True)
        _check_range("keyframe_every", self.keyframe_every, 1)
        _check_interval("speed_mps", self.speed_mps, 0.5, 40.0)
        unknown = sorted(set(self.split_fractions) - set(_SPLIT_NAMES))
        if unknown:
            raise ValueError(f"generate.split_fractions: unknown split(s) {unknown}; allowed: {list(_SPLIT_NAMES)}")
        for name, frac in self.split_fractions.items():
            _check_range(f"split_fractions.{name}", frac, 0.0, 1.0)
        if abs(sum(self.split_fractions.values()) - 1.0) > 1e-6:
            raise ValueError(f"generate.split_fractions = {self.split_fractions} must sum to 1")
        _check_range("map_margin_m", self.map_margin_m, 0.0, low_open=True)
        if not self.cameras:
            raise ValueError(f"generate.cameras is empty; allowed values: {list(RING_CAMERAS)}")
        bad = [c for c in self.cameras if c not in RING_CAMERAS]
        if bad:
            raise ValueError(f"generate.cameras: unknown camera(s) {bad}; allowed values: {list(RING_CAMERAS)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"generate.cameras lists a camera twice: {list(self.cameras)}")
        _check_range("image_size_px[0]", self.image_size_px[0], 16, 4096)
        _check_range("image_size_px[1]", self.image_size_px[1], 16, 4096)
        _check_range("camera_offset_ms", self.camera_offset_ms, 0.0, 24.0 / max(1, len(RING_CAMERAS) - 1))
        _check_range("jpeg_quality", self.jpeg_quality, 1, 100)
        _check_range("lidar_beams", self.lidar_beams, 1, 255)
        _check_range("lidar_azimuth_steps", self.lidar_azimuth_steps, 8)
        _check_range("lidar_max_range_m", self.lidar_max_range_m, 1.0)
        _check_range("texture_res_m", self.texture_res_m, 0.01, 1.0)
        _check_range("view_range_m", self.view_range_m, 10.0)
        _check_range("vehicles_per_log", self.vehicles_per_log, 0)
        _check_range("ground_height_res_m", self.ground_height_res_m, 0.1, 10.0)
        _check_range("max_slope", self.max_slope, 0.0, 0.15)
        _check_range("kerb_height_m", self.kerb_height_m, 0.0, 0.5)
        _check_range("workers", self.workers, 1, 64)

    @property
    def poses_per_log(self) -> int:
        """Number of 10 Hz-style poses of a log."""
        return int(round(self.log_duration_s * self.pose_rate_hz))

    @property
    def samples_per_log(self) -> int:
        """Number of samples (LiDAR sweeps) per log."""
        return len(range(0, self.poses_per_log, self.keyframe_every))

    @property
    def num_logs(self) -> int:
        return self.num_cities * self.logs_per_city
