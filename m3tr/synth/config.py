"""Parameters of the ``generate`` stage (section ``generate`` of ``params.yaml``).

Every range is declared on its field (:class:`m3tr.config.Range`); a bad value raises an
error naming its key path and the allowed range, unknown keys are rejected by
:func:`m3tr.config.load_section`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from m3tr.config import Ascending, Checked, FieldError, NonEmpty, Range, SumsTo, Unique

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


@dataclass(frozen=True)
class GenerateConfig(Checked):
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
        crossing_probability: chance of a pedestrian crossing at a junction approach
            (1: a crossing on every leg of every junction of three or more roads).
        midblock_crossing_probability: chance of a mid-block crossing in each slot of
            ``midblock_crossing_spacing_m`` along a road between its junction approaches.
        midblock_crossing_spacing_m: length of those slots (at most one crossing each).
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
    num_cities: Annotated[int, Range(ge=1, le=26)] = 4
    city_size_m: Annotated[float, Range(ge=100.0)] = 1000.0
    block_size_m: Annotated[tuple[float, float], Range(ge=60.0), Ascending(strict=False)] = (150.0, 220.0)
    drop_edge_fraction: Annotated[float, Range(ge=0.0, le=0.5)] = 0.15
    one_way_fraction: Annotated[float, Range(ge=0.0, le=1.0)] = 0.2
    curved_fraction: Annotated[float, Range(ge=0.0, le=1.0)] = 0.3
    lanes_per_direction: Annotated[tuple[int, int], Range(ge=1, le=4), Ascending(strict=False)] = (1, 3)
    lane_width_m: Annotated[tuple[float, float], Range(ge=2.0, le=6.0), Ascending(strict=False)] = (2.8, 3.9)
    segment_length_m: Annotated[float, Range(ge=5.0)] = 30.0
    crossing_probability: Annotated[float, Range(ge=0.0, le=1.0)] = 1.0
    midblock_crossing_probability: Annotated[float, Range(ge=0.0, le=1.0)] = 0.8
    midblock_crossing_spacing_m: Annotated[float, Range(ge=10.0)] = 12.0
    edge_line_probability: Annotated[float, Range(ge=0.0, le=1.0)] = 0.6
    double_yellow_probability: Annotated[float, Range(ge=0.0, le=1.0)] = 0.5
    logs_per_city: Annotated[int, Range(ge=1)] = 16
    hotspots_per_city: Annotated[int, Range(ge=1)] = 3
    hotspot_radius_m: Annotated[float, Range(gt=0.0)] = 200.0
    log_duration_s: Annotated[float, Range(gt=0.0, le=600.0)] = 15.0
    pose_rate_hz: Annotated[float, Range(gt=0.0, le=1000.0)] = 10.0
    keyframe_every: Annotated[int, Range(ge=1)] = 5
    speed_mps: Annotated[tuple[float, float], Range(ge=0.5, le=40.0), Ascending(strict=False)] = (6.0, 12.0)
    lane_change_probability: Annotated[float, Range(ge=0.0, le=1.0)] = 0.15
    split_fractions: Annotated[dict[str, float], Range(ge=0.0, le=1.0), SumsTo(1.0)] = field(
        default_factory=lambda: {"train": 0.7, "val": 0.15, "test": 0.15}
    )
    map_margin_m: Annotated[float, Range(gt=0.0)] = 80.0
    cameras: Annotated[tuple[str, ...], NonEmpty(), Unique()] = RING_CAMERAS
    image_size_px: Annotated[tuple[int, int], Range(ge=16, le=4096)] = (320, 240)
    front_portrait: bool = True
    camera_offset_ms: Annotated[float, Range(ge=0.0, le=24.0 / (len(RING_CAMERAS) - 1))] = 3.0
    jpeg_quality: Annotated[int, Range(ge=1, le=100)] = 90
    lidar_beams: Annotated[int, Range(ge=1, le=255)] = 32
    lidar_azimuth_steps: Annotated[int, Range(ge=8)] = 720
    lidar_max_range_m: Annotated[float, Range(ge=1.0)] = 100.0
    texture_res_m: Annotated[float, Range(ge=0.01, le=1.0)] = 0.05
    view_range_m: Annotated[float, Range(ge=10.0)] = 100.0
    vehicles_per_log: Annotated[int, Range(ge=0)] = 25
    ground_height_res_m: Annotated[float, Range(ge=0.1, le=10.0)] = 1.0
    max_slope: Annotated[float, Range(ge=0.0, le=0.15)] = 0.03
    kerb_height_m: Annotated[float, Range(ge=0.0, le=0.5)] = 0.15
    workers: Annotated[int, Range(ge=1, le=64)] = 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.block_size_m[1] > self.city_size_m:
            raise FieldError("block_size_m", f"{list(self.block_size_m)} must not exceed city_size_m = {self.city_size_m}")
        unknown = sorted(set(self.split_fractions) - set(_SPLIT_NAMES))
        if unknown:
            raise FieldError("split_fractions", f"unknown split(s) {unknown}; allowed: {list(_SPLIT_NAMES)}")
        bad = [c for c in self.cameras if c not in RING_CAMERAS]
        if bad:
            raise FieldError("cameras", f"unknown camera(s) {bad}; allowed values: {list(RING_CAMERAS)}")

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
