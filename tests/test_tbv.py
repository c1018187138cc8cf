"""TbV change annotations (``m3tr.changes.tbv``): the reader on a file in the released format,
its errors, and change detection evaluated end to end on the real log in the TbV layout.

``tests/fixtures/tbv/annotations_format.json`` is written for these tests in the format of
``labeled_data/tbv_val_split_annotations.json`` of github.com/johnwlambert/tbv (its keys and
the variants the released file has: ``comment`` for ``_comment``, ``GPS Coordinates``,
stretches of ``start`` points only or without ``end``, endpoints without GPS or tile
coordinates, empty mark types, records without events); its ids and coordinates are made up,
no record is copied from the released file (whose code and data are CC BY-NC-SA 4.0).
"""

from __future__ import annotations

import copy
import json
import re

import numpy as np
import pytest

from conftest import FIXTURES
from m3tr.changes.config import ChangesConfig
from m3tr.changes.tbv import (
    ANNOTATED_GROUPS,
    OUTPUTS,
    TbvAnnotationError,
    evaluate_annotated,
    lane_change_type,
    read_tbv_annotations,
)
from m3tr.cli import main
from m3tr.datasets.config import LabelsConfig
from m3tr.errors import MissingFileError
from m3tr.evaluation.bootstrap import BootstrapParams
from m3tr.schema import read_table
from tests.training_world import tiny_model_dir

FORMAT = FIXTURES / "tbv" / "annotations_format.json"
LOG = "tbvFormatExampleLog000000000000{}__{}"


def test_the_released_format_reads_into_changes_named_by_what_happened_on_the_road():
    ann = read_tbv_annotations(FORMAT)
    ids = list(ann.logs)
    assert ids == [LOG.format(1, "Summer_2020"), LOG.format(2, "Autumn_2020"), LOG.format(3, "Winter_2021"),
                   LOG.format(4, "Spring_2020"), LOG.format(5, "Summer_2019")]
    painted, removed_later = ann.logs[ids[0]]  # two records of one log add up, in file order
    assert (painted.change_type, removed_later.change_type) == ("crossing_added", "crossing_removed")
    assert [c.change_id for c in ann.logs[ids[0]]] == [f"{ids[0]}:0", f"{ids[0]}:1"]
    assert len(painted.prior_xy) == 0 and painted.true_xy.tolist() == [[101, 18.5], [109, 18.5], [109, 21.5], [101, 21.5]]
    assert len(removed_later.true_xy) == 0 and len(removed_later.prior_xy) == 4
    (retyped,) = ann.logs[ids[1]]  # "comment", "GPS Coordinates", two "start" points
    assert retyped.change_type == "divider_type_changed"
    assert retyped.detail == "tbv lane_geometry_change: DASHED_WHITE (prior) -> SOLID_WHITE (road); dashed became solid"
    np.testing.assert_array_equal(retyped.prior_xy, [[-10, 5], [20, 5.5]])
    np.testing.assert_array_equal(retyped.true_xy, retyped.prior_xy)  # the annotated stretch, on both sides
    assert [c.change_type for c in ann.logs[ids[2]]] == ["crossing_removed", "crossing_removed", "boundary_moved"]
    assert ann.logs[ids[2]][2].detail.endswith("NONE (prior) -> NONE (road); curb moved into the road")
    assert ann.logs[ids[3]] == []  # annotated as unchanged
    untyped, shifted, painted_line = ann.logs[ids[4]]
    assert (untyped.change_type, untyped.detail) == ("lane_geometry_changed", "tbv lane_geometry_change")
    assert len(untyped.prior_xy) == 2  # start, middle: no end
    assert shifted.change_type == "divider_shifted" and len(shifted.prior_xy) == 4
    assert painted_line.change_type == "lane_geometry_changed"  # a marking painted where there was none
    assert all(c.av2_ids == () and c.offset_m == 0.0 for cs in ann.logs.values() for c in cs)


@pytest.mark.parametrize(("previous", "new", "expected"), [
    ("DASHED_WHITE", "SOLID_WHITE", "divider_type_changed"),
    ("SOLID_WHITE", "DASHED_WHITE", "divider_type_changed"),
    ("DASHED_WHITE", "SOLID_YELLOW", "divider_type_changed"),
    ("DOUBLE_SOLID_YELLOW", "DOUBLE_SOLID_YELLOW", "divider_shifted"),
    ("NONE", "NONE", "boundary_moved"),
    ("NONE", "DASHED_WHITE", "lane_geometry_changed"),
    ("DOUBLE_SOLID_YELLOW", "NONE", "lane_geometry_changed"),
    ("SOLID_WHITE", "SOLID_YELLOW", "lane_geometry_changed"),
    ("NONE", "DOUBLE_DASHED_YELLOW", "lane_geometry_changed"),
    ("", "", "lane_geometry_changed"),
    (None, "SOLID_WHITE", "lane_geometry_changed"),
])
def test_a_lane_change_is_typed_by_the_marks_of_the_map_and_the_road(previous, new, expected):
    assert lane_change_type(previous, new) == expected


def _with(mutate):
    data = json.loads(FORMAT.read_text())
    mutate(data)
    return data


BAD = {
    "top level": (lambda d: d.clear() or d.append(["not a record"]), r"record 0: expected an object, got list"),
    "log id": (lambda d: d[1].pop("log_id"), r"record 1: missing key 'log_id'"),
    "events": (lambda d: d[1].pop("events"), rf"record 1 \(log {LOG.format(2, 'Autumn_2020')}\): missing key 'events'"),
    "change type": (lambda d: d[2]["events"][1].pop("change_type"), r"record 2 \(log .*\): events\[1\]: missing key 'change_type'"),
    "unknown type": (lambda d: d[0]["events"][0].update(change_type="repaint"), r"events\[0\]: 'change_type': unknown 'repaint'"),
    "supercategory": (lambda d: d[0]["events"][0].update(supercategory="lane_geometry_change"),
                      r"events\[0\]: 'supercategory': 'lane_geometry_change' does not go with change_type 'insert_crosswalk'"),
    "polygon": (lambda d: d[2]["events"][0].pop("polygon"), r"record 2 .*events\[0\]: missing key 'polygon'"),
    "polygon point": (lambda d: d[2]["events"][0]["polygon"].__setitem__(2, [1.5]),
                      r"events\[0\]: polygon\[2\]: expected a point \[x, y\] of finite numbers, got \[1.5\]"),
    "endpoints": (lambda d: d[4]["events"][1]["change_endpoints"].__delitem__(slice(1, None)),
                  r"record 4 .*events\[1\]: 'change_endpoints': expected at least 2 points, got 1"),
    "city coords": (lambda d: d[4]["events"][1]["change_endpoints"][2].pop("City Coords"),
                    r"events\[1\]: change_endpoints\[2\]: missing key 'City Coords'"),
    "mark type": (lambda d: d[1]["events"][0].update(new_type="SPARKLY_WHITE"),
                  r"record 1 .*events\[0\]: 'new_type': unknown AV2 lane mark type 'SPARKLY_WHITE'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_what_cannot_be_read_is_one_line_naming_the_file_record_event_and_key(tmp_path, case):
    mutate, match = BAD[case]
    path = tmp_path / "annotations.json"
    path.write_text(json.dumps(_with(mutate)))
    with pytest.raises(TbvAnnotationError) as err:
        read_tbv_annotations(path)
    message = str(err.value)
    assert "\n" not in message and message.startswith(f"{path}: ") and re.search(match, message), message


def test_a_missing_or_malformed_file_is_named(tmp_path):
    with pytest.raises(MissingFileError, match="TbV annotation file not found"):
        read_tbv_annotations(tmp_path / "none.json")
    (tmp_path / "bad.json").write_text("[{")
    with pytest.raises(TbvAnnotationError, match="bad.json: not valid JSON"):
        read_tbv_annotations(tmp_path / "bad.json")
    (tmp_path / "dict.json").write_text("{}")
    with pytest.raises(TbvAnnotationError, match="dict.json: expected a list of log records, got dict"):
        read_tbv_annotations(tmp_path / "dict.json")


def _ring(crossing):
    pts = crossing["edge1"] + crossing["edge2"][::-1]
    return [[p["x"], p["y"]] for p in pts]


@pytest.fixture(scope="module")
def annotated(tbv_log, tmp_path_factory):
    """Annotations placed on the TbV-layout log's own map: crossing 2356431 removed, the first
    24 m of a solid divider of the ego's road turned dashed, a crossing painted far from the ego."""
    root = tmp_path_factory.mktemp("annotated")
    archive = json.loads(next((tbv_log / "map").glob("log_map_archive_*.json")).read_text())
    record = {"_comment": "placed on the fixture's map", "log_id": tbv_log.name, "events": [
        {"change_type": "delete_crosswalk", "supercategory": "crosswalk_change",
         "polygon": _ring(archive["pedestrian_crossings"]["2356431"])},
        {"change_type": "lane_geometry_change", "supercategory": "lane_geometry_change",
         "previous_type": "SOLID_YELLOW", "new_type": "DASHED_WHITE",
         "change_endpoints": [{"type": "start", "City Coords": [5227.0, 2385.3]},
                              {"type": "end", "City Coords": [5207.0, 2398.9]}]},
        {"change_type": "insert_crosswalk", "supercategory": "crosswalk_change",
         "polygon": [[5080.0, 2470.0], [5090.0, 2463.0], [5092.0, 2466.0], [5082.0, 2473.0]]},
    ]}
    path = root / "annotations.json"
    path.write_text(json.dumps([record, {"_comment": "another log", "log_id": LOG.format(9, "Autumn_2020"), "events": []}]))
    models = root / "models"
    return {"path": path, "model": tiny_model_dir(models / "prior", num_queries=24),
            "baseline": tiny_model_dir(models / "baseline", point_encoder="none", num_queries=24), "root": root}


def test_change_detection_on_an_annotated_log_scores_every_prior_element_against_the_annotations(tbv_log, annotated):
    ann = read_tbv_annotations(annotated["path"])
    result = evaluate_annotated(annotated["model"], [tbv_log], ann, annotated["baseline"], labels=LabelsConfig(),
                                cfg=ChangesConfig(), boot=BootstrapParams(samples=20), device="cpu", progress=False)
    el = result.elements
    assert el.height == 2 * 19 and set(el["log_id"].to_list()) == {tbv_log.name}  # 19 prior elements per sample
    out = el.filter(el["outdated"])
    assert sorted(zip(out["cls"].to_list(), out["change_type"].to_list())) == [
        ("divider_solid", "divider_type_changed")] * 2 + [("ped_crossing", "crossing_removed")] * 2
    assert set(out["change_id"].to_list()) == {f"{tbv_log.name}:0", f"{tbv_log.name}:1"}
    assert set(el.filter(~el["outdated"])["change_type"].to_list()) == {"none"}
    for score in ("score_model", "score_baseline"):
        s = el[score].to_numpy()
        assert np.isfinite(s).all() and (s >= 0).all() and (s <= 1).all()
    m = result.metrics
    assert list(m["groups"]) == list(ANNOTATED_GROUPS)
    assert m["groups"]["all"]["positives"] == 4 and m["groups"]["crossing_removed"]["classes"] == ["ped_crossing"]
    assert m["groups"]["divider_type_changed"]["positives"] == 2 and "AP_difference" in m["groups"]["all"]
    assert m["changes"]["crossing_added"] == 1 and m["logs"] == [tbv_log.name]
    alone = evaluate_annotated(annotated["model"], [tbv_log], ann, device="cpu", progress=False,
                               boot=BootstrapParams(samples=0))
    assert np.isnan(alone.elements["score_baseline"].to_numpy()).all() and alone.metrics["baseline"] is None
    np.testing.assert_array_equal(alone.elements["score_model"].to_numpy(), el["score_model"].to_numpy())
    assert "score_baseline" not in alone.metrics["groups"]["all"]


def test_m3tr_changes_writes_the_tables_and_metrics_and_refuses_a_log_without_annotations(tbv_log, annotated, capsys,
                                                                                         monkeypatch):
    out = annotated["root"] / "out"
    args = ["changes", "--model", str(annotated["model"]), "--baseline", str(annotated["baseline"]), "--log",
            str(tbv_log), "--annotations", str(annotated["path"]), "--device", "cpu", "--no-progress", "--out", str(out)]
    assert main(args) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS)
    elements = read_table(out / "elements.parquet", "change_elements")
    changes = read_table(out / "changes.parquet", "map_changes")
    metrics = json.loads((out / "metrics.json").read_text())
    assert elements.num_rows == 38 and changes.column("change_type").to_pylist() == [
        "crossing_removed", "divider_type_changed", "crossing_added"]
    assert metrics["groups"]["all"]["positives"] == 4
    assert "4 outdated of 38 scored prior elements" in capsys.readouterr().out
    assert main(args) == 0  # its own folder is replaced

    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    other = copy.deepcopy(json.loads(annotated["path"].read_text()))
    other[0]["log_id"] = LOG.format(8, "Autumn_2020")
    missing = annotated["root"] / "other.json"
    missing.write_text(json.dumps(other))
    for (flag, *values), match in ((["--annotations", str(missing)], r"other.json: no record of log\(s\) \['m3trFixture"),
                                   (["--map", str(FORMAT), str(FORMAT)], r"--map: 2 map\(s\) for 1 --log"),
                                   (["--model", str(annotated["baseline"])], r"--model .*baseline has no prior queries")):
        capsys.readouterr()
        argv = list(args)
        if flag in argv:
            argv[argv.index(flag) + 1] = values[0]
        else:
            argv += [flag, *values]
        assert main(argv) == 2
        lines = capsys.readouterr().err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and re.search(match, lines[0]), lines
    (out / "notes.txt").write_text("mine")
    assert main(args) == 2 and "did not write" in capsys.readouterr().err
