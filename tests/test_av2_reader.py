"""The one AV2 reader (``m3tr.datasets.av2``): the city rule, the map against av2-api, sweeps,
TbV logs (the real log in the TbV layout, ``tbv_log`` of ``conftest.py``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.feather as feather
import pytest
from av2.map.map_api import ArgoverseStaticMap

from m3tr.datasets.av2 import (
    MAP_FILE_RE,
    TBV_LOG_ID_RE,
    AV2FormatError,
    AV2Log,
    city_from_map_path,
    lidar_timestamps,
    list_logs,
    load_map_json,
    read_calibration,
    read_lidar,
    read_poses,
    tbv_split,
)
from synthetic_av2_map import IDS, pose_row, road_map, write_log


def test_city_from_map_file_name():
    assert city_from_map_path("map/log_map_archive_7fab2350-7eaf____PIT_city_47896.json") == "PIT"
    assert city_from_map_path("log_map_archive_log-1____SYN2_city_0.json") == "SYN2"
    for bad in ("map/7fab___img_Sim2_city.json", "log_map_archive_7fab____PIT.json", "log_map_archive_x____PIT_city_1.osm"):
        with pytest.raises(AV2FormatError, match="not an AV2 map file name"):
            city_from_map_path(bad)


def test_log_city_is_the_map_file_rule(tmp_path, real_av2_log):
    assert AV2Log(real_av2_log.parents[1], "val", real_av2_log.name).city == "PIT"
    log_dir = write_log(tmp_path, road_map(), [pose_row(1, 45.0, 5.25)])
    log = list_logs(tmp_path)[0]
    assert log.city == "TST"
    # one rule, one failure: a map file name without a city is an error naming the file
    log.map_path.rename(log_dir / "map" / "log_map_archive_road.json")
    with pytest.raises(AV2FormatError, match="log_map_archive_road.json: not an AV2 map file name"):
        _ = log.city
    (log_dir / "map" / "log_map_archive_road____TST_city_2.json").write_text("{}")
    with pytest.raises(AV2FormatError, match=r"expected one log_map_archive_\*.json map file, found 2"):
        _ = log.map_path


def _same_map(ours: ArgoverseStaticMap, ref: ArgoverseStaticMap) -> None:
    assert ours.log_id == ref.log_id
    for layer in ("vector_lane_segments", "vector_pedestrian_crossings", "vector_drivable_areas"):
        a, b = getattr(ours, layer), getattr(ref, layer)
        assert list(a) == list(b), layer
        for key in a:
            assert a[key] == b[key], (layer, key)
    for lid, seg in ours.vector_lane_segments.items():
        ref_seg = ref.vector_lane_segments[lid]
        np.testing.assert_array_equal(seg.left_lane_boundary.xyz, ref_seg.left_lane_boundary.xyz)
        np.testing.assert_array_equal(seg.right_lane_boundary.xyz, ref_seg.right_lane_boundary.xyz)


def test_map_equals_av2_api_from_json(tmp_path, real_av2_log):
    real = next((real_av2_log / "map").glob("log_map_archive_*.json"))
    _same_map(load_map_json(real), ArgoverseStaticMap.from_json(real))
    write_log(tmp_path, road_map(), [pose_row(1, 45.0, 5.25)])
    synthetic = list_logs(tmp_path)[0].map_path
    _same_map(load_map_json(synthetic), ArgoverseStaticMap.from_json(synthetic))


def test_bad_map_element_is_named(tmp_path):
    write_log(tmp_path, road_map(), [pose_row(1, 45.0, 5.25)])
    path = list_logs(tmp_path)[0].map_path
    m = road_map()
    m["lane_segments"][str(IDS["B1"])]["left_lane_mark_type"] = "SPARKLY_WHITE"
    path.write_text(json.dumps(m))
    with pytest.raises(AV2FormatError, match=rf"{path.name}: lane_segments\[{IDS['B1']}\]: malformed .*SPARKLY_WHITE"):
        load_map_json(path)
    m = road_map()
    del m["pedestrian_crossings"]
    m["drivable_areas"] = []
    path.write_text(json.dumps(m))
    with pytest.raises(AV2FormatError, match="drivable_areas: expected a mapping of element ids, got list"):
        load_map_json(path)
    path.write_text("{not json")
    with pytest.raises(AV2FormatError, match="malformed map JSON"):
        load_map_json(path)


def test_lidar_columns_in_order(tmp_path):
    path = tmp_path / "1.feather"
    feather.write_feather(pa.table({"x": np.float32([1, 2]), "y": np.float32([3, 4]), "z": np.float32([5, 6]),
                                    "intensity": np.uint8([7, 8]), "laser_number": np.uint8([9, 10])}), path)
    np.testing.assert_array_equal(read_lidar(path), [[1, 3, 5, 7], [2, 4, 6, 8]])
    out = read_lidar(path, ("laser_number", "x"))
    assert out.dtype == np.float32 and out.tolist() == [[9, 1], [10, 2]]
    with pytest.raises(AV2FormatError, match=r"1.feather: cannot read columns \['x', 'offset_ns'\]"):
        read_lidar(path, ("x", "offset_ns"))


def test_a_tbv_log_reads_as_the_av2_log_it_was_copied_from(tbv_log, real_av2_log):
    log_id = tbv_log.name
    assert TBV_LOG_ID_RE.match(log_id) and not TBV_LOG_ID_RE.match(real_av2_log.name)
    (log,) = list_logs(tbv_log.parent)  # TbV as extracted: no split folders
    assert log == AV2Log.from_dir(tbv_log) == AV2Log(tbv_log.parent, "", log_id)
    assert log.log_dir == tbv_log and log.rel_dir == Path(log_id)
    assert log.map_path.name == f"log_map_archive_{log_id}____PIT_city_47896.json" and log.city == "PIT"
    assert MAP_FILE_RE.match(log.map_path.name).group(1) == log_id  # the id's own "__" is not the separator
    _same_map(load_map_json(log.map_path), ArgoverseStaticMap.from_json(log.map_path))
    ts, poses = read_poses(tbv_log)
    ref_ts, ref_poses = read_poses(real_av2_log)
    np.testing.assert_array_equal(ts, ref_ts)
    np.testing.assert_array_equal(poses, ref_poses)
    np.testing.assert_array_equal(lidar_timestamps(tbv_log), lidar_timestamps(real_av2_log))
    assert sorted(read_calibration(tbv_log).intrinsics) == sorted(read_calibration(real_av2_log).intrinsics)
    # a log in a split folder stays one
    assert AV2Log.from_dir(real_av2_log) == AV2Log(real_av2_log.parents[1], "val", real_av2_log.name)


def test_tbv_splits_are_av2_apis():
    from av2.datasets.tbv import splits

    for name, ids in (("train", splits.TRAIN), ("val", splits.VAL), ("test", splits.TEST)):
        assert tbv_split(ids[0]) == name and tbv_split(ids[-1]) == name
        assert all(TBV_LOG_ID_RE.match(i) for i in ids)
    assert tbv_split("m3trFixture7fab23507eaf3b7ea39d6__Summer_2020") is None


def test_a_tbv_root_converts_to_labels_with_paths_below_it(tbv_log):
    from m3tr.datasets.config import LabelsConfig
    from m3tr.datasets.labels import convert_av2

    root = tbv_log.parent
    result = convert_av2(root, LabelsConfig(), progress=False)
    assert result.samples.num_rows == 2
    assert set(result.samples.column("log_id").to_pylist()) == {tbv_log.name}
    assert set(result.samples.column("original_split").to_pylist()) == {""}
    for path in result.samples.column("lidar_path").to_pylist():
        assert path.startswith(f"{tbv_log.name}/sensors/lidar/") and (root / path).is_file()
    assert result.summary["samples_per_city"] == {"PIT": 2}


def test_a_root_without_logs_is_named(tmp_path):
    (tmp_path / "notes").mkdir()
    with pytest.raises(FileNotFoundError, match=r"no logs under .*\{train,val,test\}/ nor log folders"):
        list_logs(tmp_path)
