"""``m3tr complete`` on a hand-made AV2-layout log with a small randomly initialised model (plumbing).

The road of :mod:`tests.synthetic_av2_map` (x in [0, 100] m) driven in lane B from x = 35
to x = 65: every patch (60 m x 30 m) sees the whole width of the road and neither end.
"""

from __future__ import annotations

import argparse
import json
import re

import numpy as np
import pyarrow.parquet as pq
import pytest

from m3tr.changes.detect import Detection
from m3tr.cli import main
from m3tr.completion.cli import add_arguments, run
from m3tr.completion.config import DropSpec
from m3tr.completion.local import CompletionInputError
from m3tr.completion.pipeline import complete_log
from m3tr.errors import ConfigError, InputError
from m3tr.maps.geo import GeoOrigin
from m3tr.maps.lanelet2_osm import load_osm, tag_counts
from m3tr.maps.prior import av2_json_to_osm
from m3tr.schema import read_table
from tests.synthetic_av2_map import IDS, pose_row, road_map, write_log
from tests.training_world import tiny_model_dir

POSE_X = np.arange(35.0, 66.0, 5.0)


_model_dir = tiny_model_dir


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("complete")
    poses = [pose_row(1_000_000_000 + 500_000_000 * k, float(x), 5.25) for k, x in enumerate(POSE_X)]
    log_dir = write_log(root / "av2", road_map(), poses)
    models = root / "models"
    (models / "tiny").mkdir(parents=True)
    params = root / "params.yaml"  # the random model's scores are low: merge every prediction
    params.write_text("complete:\n  merge:\n    score_threshold: 0.0\n")
    return {"root": root, "log": log_dir, "map": next((log_dir / "map").glob("*.json")), "model": _model_dir(models / "tiny"),
            "params": params}


def _by(table, source):
    rows = table.filter(table.column("source").to_numpy(zero_copy_only=False) == source).to_pylist()
    return {c: sum(1 for r in rows if r["cls"] == c) for c in {r["cls"] for r in rows}}


def test_cli_completes_the_log_and_writes_every_output(world, capsys):
    out = world["root"] / "out"
    code = main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
                 "--drop-classes", "centerline", "--out", str(out), "--no-progress", "--min-score", "0.0",
                 "--params", str(world["params"])])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["completed_map.parquet", "local_maps.parquet", "completed_map.geojson", "completed_map.osm", "updated_map.osm",
         "completed_map.png", "summary.json"])
    merged = read_table(out / "completed_map.parquet", "completed_map")
    # the kept prior, merged over the 7 samples: 2 dashed + 1 solid divider, 2 road edges, 1 crossing
    assert _by(merged, "prior") == {"divider_dashed": 2, "divider_solid": 1, "boundary": 2, "ped_crossing": 1}
    prior_rows = [r for r in merged.to_pylist() if r["source"] == "prior"]
    assert all(r["n_samples"] == len(POSE_X) and r["score"] == 1.0 for r in prior_rows if r["cls"] != "ped_crossing")
    local = read_table(out / "local_maps.parquet", "local_maps")
    assert set(local.column("sample_id").to_pylist()) == {f"{world['log'].name}_{1_000_000_000 + 500_000_000 * k}"
                                                          for k in range(len(POSE_X))}
    n_prior = sum(_by(local, "prior").values())
    assert "centerline" not in _by(local, "prior")
    assert sum(_by(local, "predicted").values()) == len(POSE_X) * 12 - n_prior  # every query without a prior element
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"]["n_completed"] == len(POSE_X)
    assert summary["samples"]["prior_elements_dropped"] == summary["pieces"]["dropped"] > 0
    gj = json.loads((out / "completed_map.geojson").read_text())
    assert len(gj["features"]) == merged.num_rows and "m3tr:frame" in gj
    predicted = _by(merged, "predicted")
    assert sum(predicted.values()) > 0
    lmap, errors = load_osm(out / "completed_map.osm")
    assert errors == [] and sum(tag_counts(lmap).values()) == sum(predicted.values())
    assert "merged map" in capsys.readouterr().out


def test_an_empty_completion_says_why(world, tmp_path, capsys):
    """Every prediction under the thresholds: the OSM file has no predicted element, and the
    command says how many pieces there were, what reached which threshold and the highest score."""
    params = tmp_path / "params.yaml"
    params.write_text("complete:\n  merge:\n    score_threshold: 1.0\n")
    out = tmp_path / "out"
    assert main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
                 "--drop-classes", "centerline", "--out", str(out), "--no-progress", "--params", str(params)]) == 0
    err = capsys.readouterr().err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["osm"]["elements"] == 0 and summary["pieces"]["predicted_kept"] == 0
    top = summary["pieces"]["predicted_highest_score"]
    assert 0.0 < top < 1.0
    line = next(x for x in err.splitlines() if x.startswith("warning: completed_map.osm holds no predicted element"))
    assert f"of {summary['pieces']['predicted']} per-sample predicted pieces 0 reached" in line
    assert "score_threshold 1" in line and f"highest piece score is {top:.3f}" in line
    assert summary["warnings"] == [line[len("warning: "):]]


def _route(path, a: int, b: int):
    """The lanelet ids of the shortest vehicle route a -> b in the OSM map at ``path`` (``None``: no route)."""
    import lanelet2
    from lanelet2.projection import UtmProjector

    from m3tr.maps.lanelet2_osm import PLACEHOLDER_ORIGIN

    lmap = lanelet2.io.load(str(path), UtmProjector(lanelet2.io.Origin(PLACEHOLDER_ORIGIN.lat_deg, PLACEHOLDER_ORIGIN.lon_deg)))
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle)
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    path_ = graph.shortestPath(lmap.laneletLayer[a], lmap.laneletLayer[b])
    return lmap, None if path_ is None else [int(llt.id) for llt in path_]


@pytest.mark.parametrize("mode", ["remove", "tag"])
def test_the_updated_map_keeps_ids_and_routes_and_adds_the_new_elements(world, tmp_path, mode):
    """updated_map.osm: loads with lanelet2.io.load, keeps every kept lanelet with its id, a route
    between two kept lanelets that existed in the prior still exists, and the new elements are in it."""
    prior_osm = tmp_path / "prior.osm"
    av2_json_to_osm(world["map"], prior_osm)
    drop = [IDS["D1"], IDS["D2"]]  # the oncoming lane is outdated; A1 -> A2 does not use it
    out = tmp_path / "out"
    assert main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(prior_osm),
                 "--drop-ids", *map(str, drop), "--drop-classes", "divider_dashed", "--out", str(out), "--no-progress",
                 "--min-score", "0.0", "--params", str(world["params"]), "--update-mode", mode]) == 0
    prior, before = _route(prior_osm, IDS["A1"], IDS["A2"])
    updated, after = _route(out / "updated_map.osm", IDS["A1"], IDS["A2"])
    assert before == after == [IDS["A1"], IDS["A2"]]
    kept = {int(llt.id) for llt in prior.laneletLayer} - (set(drop) if mode == "remove" else set())
    assert {int(llt.id) for llt in updated.laneletLayer} == kept
    for lid in kept:  # the same tags (plus the outdated mark)
        attrs = {k: v for k, v in updated.laneletLayer[lid].attributes.items() if k != "m3tr:outdated"}
        assert attrs == dict(prior.laneletLayer[lid].attributes.items())
    summary = json.loads((out / "summary.json").read_text())["updated_map"]
    dashed = [ls for ls in updated.lineStringLayer if ls.attributes["type"] == "line_thin"
              and ls.attributes["subtype"] == "dashed" and "m3tr:source" not in ls.attributes]
    assert dashed and all(ls.attributes["m3tr:outdated"] == "yes" for ls in dashed)  # bounds of kept lanes: tagged
    new = [ls for ls in updated.lineStringLayer if "m3tr:source" in ls.attributes]
    osm, _ = load_osm(out / "completed_map.osm")
    assert len(new) == summary["elements_added"] == len(osm.lineStringLayer) > 0
    assert min(int(ls.id) for ls in new) > max(int(ls.id) for ls in prior.lineStringLayer)
    if mode == "remove":
        assert summary["lanelets_removed"] == sorted(drop)
    else:
        assert summary["lanelets_tagged_outdated"] == sorted(drop)
        assert all(updated.laneletLayer[i].attributes["m3tr:outdated"] == "yes" for i in drop)


def test_merged_prior_is_the_map_seen_by_the_patches(world):
    result = complete_log(world["model"], world["log"], world["map"], DropSpec(classes=("centerline",)), progress=False)
    dashed = [e for e in result.merged if e.source == "prior" and e.cls == "divider_dashed"]
    assert sorted(round(float(np.median(e.points[:, 1])), 3) for e in dashed) == [3.5, 7.0]
    for e in dashed:  # the patches reach x in [5, 95]
        assert e.points[:, 0].min() == pytest.approx(5.0, abs=1.0) and e.points[:, 0].max() == pytest.approx(95.0, abs=1.0)
        np.testing.assert_allclose(e.points[:, 2], 0.01 * e.points[:, 0], atol=0.02)  # z of the map (z = 0.01 x)
    assert {e.cls for e in result.dropped} == {"centerline"}


def test_a_tbv_log_is_read_and_completed_like_the_av2_log_it_was_copied_from(world, tbv_log, real_av2_log):
    from m3tr.completion.local import read_log_samples
    from m3tr.datasets.config import LabelsConfig

    samples = read_log_samples(tbv_log, LabelsConfig())
    ref = read_log_samples(real_av2_log, LabelsConfig())
    assert samples.log_id == tbv_log.name and samples.city == "PIT" and len(samples) == len(ref) == 2
    assert samples.sample_ids == [f"{tbv_log.name}_{int(t)}" for t in ref.timestamps_ns]
    np.testing.assert_array_equal(samples.city_from_ego, ref.city_from_ego)
    assert [p.replace(str(tbv_log), "") for p in samples.lidar_paths] == [p.replace(str(real_av2_log), "")
                                                                          for p in ref.lidar_paths]
    result = complete_log(world["model"], tbv_log, next((tbv_log / "map").glob("log_map_archive_*.json")),
                          DropSpec(classes=("centerline",)), progress=False)
    assert result.summary["samples"]["n_completed"] == 2 and {e.cls for e in result.dropped} == {"centerline"}


def test_lanelet2_prior_gives_the_same_completion(world, tmp_path):
    osm = av2_json_to_osm(world["map"], tmp_path / "prior.osm")
    a = complete_log(world["model"], world["log"], world["map"], DropSpec(classes=("centerline",)), progress=False)
    b = complete_log(world["model"], world["log"], osm, DropSpec(classes=("centerline",)), progress=False)
    assert [(e.cls, e.source, e.n_members) for e in a.merged] == [(e.cls, e.source, e.n_members) for e in b.merged]
    for ea, eb in zip(a.merged, b.merged):
        np.testing.assert_allclose(ea.points, eb.points, atol=0.05)
        assert ea.score == pytest.approx(eb.score, abs=1e-4)


def test_drop_by_scenario_and_lanelet_ids(world):
    ego = complete_log(world["model"], world["log"], world["map"], DropSpec(scenario="ego_lane_masked"), progress=False)
    # lane B's dividers (y = 3.5, 7.0) and centerline paths are masked; C|D (y = 10.5) stays
    dropped = {(e.cls, round(float(np.median(e.points[:, 1])), 2)) for e in ego.dropped}
    assert {("divider_dashed", 3.5), ("divider_dashed", 7.0)} <= dropped
    assert ("divider_solid", 10.5) in {(e.cls, round(float(np.median(e.points[:, 1])), 2)) for e in ego.merged
                                       if e.source == "prior"}
    by_id = complete_log(world["model"], world["log"], world["map"], DropSpec(lanelet_ids=(IDS["D1"], IDS["D2"])),
                         progress=False)
    assert all(IDS["D1"] not in e.lanelet_ids for e in by_id.merged if e.cls == "centerline")
    assert any(IDS["D1"] in e.lanelet_ids for e in by_id.dropped)


def test_origin_gives_wgs84_geojson(world, tmp_path):
    out = tmp_path / "out"
    main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
          "--origin", "40.44", "-80.01", "--drop-classes", "centerline", "--out", str(out), "--no-progress"])
    gj = json.loads((out / "completed_map.geojson").read_text())
    lon, lat, _ = gj["features"][0]["geometry"]["coordinates"][0]
    assert abs(lat - 40.44) < 0.01 and abs(lon + 80.01) < 0.01 and gj["m3tr:origin"] == [40.44, -80.01]
    back = GeoOrigin(40.44, -80.01).to_map_frame(np.array([[lon, lat]]))[0]
    first = pq.read_table(out / "completed_map.parquet").column("points")[0].as_py()[0]
    np.testing.assert_allclose(back, first[:2], atol=1e-3)


@pytest.mark.parametrize("case", ["unknown_class", "unknown_lanelet", "outside_map", "no_lidar", "camera_model"])
def test_bad_input_is_named_and_writes_nothing(world, tmp_path, capsys, monkeypatch, case):
    out = tmp_path / "out"
    args = ["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
            "--out", str(out), "--no-progress"]
    if case == "unknown_class":
        args += ["--drop-classes", "lane_divider"]
        error, match = ConfigError, r"--drop-classes: unknown class\(es\) \['lane_divider'\]"
    elif case == "unknown_lanelet":
        args += ["--drop-ids", "424242"]
        error, match = CompletionInputError, r"lanelet id\(s\) \[424242\] to drop are not in the map"
    elif case == "outside_map":
        far = write_log(tmp_path / "far", road_map(), [pose_row(0, 2000.0, 5.0)])
        args[4] = str(far)
        error, match = CompletionInputError, "does not cover log .*outside the map"
    elif case == "no_lidar":
        bare = write_log(tmp_path / "bare", road_map(), [pose_row(0, 40.0, 5.0)], lidar=False)
        args[4] = str(bare)
        error, match = CompletionInputError, r"no samples \(lidar source"
    else:
        cam = tmp_path / "cam"
        cam.mkdir()
        args[2] = str(_model_dir(cam, bev_encoder="camera_lss", camera={"backbone": "resnet18"}))
        error, match = CompletionInputError, r"reads camera images \(bev_encoder camera_lss\).*no images"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(error, match=match):  # the library raises an expected error ...
        run(parser.parse_args(args[1:]))
    assert issubclass(error, (ConfigError, InputError))
    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    capsys.readouterr()
    assert main(args) == 2  # ... which m3tr reports in one line, exit status 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and re.search(match, lines[0]) and lines[0].startswith("error: "), lines
    assert not out.exists() and not list(tmp_path.glob(".out*"))


def _snapshot(path):
    """Every file under ``path`` (or the file itself) with its bytes."""
    if path.is_file():
        return path.read_bytes()
    return {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


def _no_work(*args, **kwargs):
    raise AssertionError("the completion ran although its output was refused")


@pytest.mark.parametrize("case", ["out_is_log", "out_is_model", "out_inside_log", "out_contains_map", "out_is_params",
                                  "user_folder", "out_is_file", "out_under_file", "out_is_cwd", "min_score_nan"])
def test_an_out_that_would_destroy_an_input_or_cannot_be_written_is_refused_first(world, tmp_path, capsys, monkeypatch,
                                                                                  case):
    args = {"--model": world["model"], "--log": world["log"], "--map": world["map"], "--params": world["params"],
            "--out": tmp_path / "out"}
    kept = None  # the path that must survive byte for byte
    if case == "out_is_log":
        args["--out"] = kept = world["log"]
        match = r"--out .*: is the input --log; an output may not be, contain or lie inside an input"
    elif case == "out_is_model":
        args["--out"] = kept = world["model"]
        match = "is the input --model"
    elif case == "out_inside_log":
        args["--out"], kept = world["log"] / "completed", world["log"]
        match = "lies inside the input --log"
    elif case == "out_contains_map":
        kept = tmp_path / "maps"
        kept.mkdir()
        args["--map"] = kept / world["map"].name
        args["--map"].write_bytes(world["map"].read_bytes())
        args["--out"] = kept
        match = "contains the input --map"
    elif case == "out_is_params":
        args["--out"] = kept = world["params"]
        match = "is the input --params"
    elif case == "user_folder":
        kept = args["--out"]
        kept.mkdir()
        (kept / "notes.txt").write_text("the user's own file\n")
        match = r"an existing folder that holds no completion \(no summary.json of m3tr complete\).*--force"
    elif case == "out_is_file":
        kept = args["--out"] = tmp_path / "out_is_file"
        kept.write_text("a file\n")
        match = "out_is_file: is a file; expected the path of a folder"
    elif case == "out_under_file":
        kept = tmp_path / "a_file"
        kept.write_text("a file\n")
        args["--out"] = kept / "out"
        match = f"cannot be created: {kept} is a file"
    elif case == "out_is_cwd":
        monkeypatch.chdir(tmp_path)
        kept = tmp_path / "mine.txt"
        kept.write_text("in the current folder\n")
        args["--out"] = "."
        match = "contains the current folder"
    else:
        kept = world["model"]
        match = r"--min-score: must be a score in \[0, 1\], got nan"
    before = _snapshot(kept)
    monkeypatch.setattr("m3tr.completion.pipeline.complete_log", _no_work)
    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    argv = ["complete", "--no-progress", *[str(v) for kv in args.items() for v in kv]]
    if case == "min_score_nan":
        argv += ["--min-score", "nan"]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and re.search(match, lines[0]), lines
    assert _snapshot(kept) == before
    assert not list(tmp_path.glob(".*.old")) and not list(world["root"].rglob(".*.old"))


def test_force_replaces_a_user_folder_and_an_own_completion_is_replaced_without_it(world, tmp_path, monkeypatch):
    from m3tr.completion.outputs import OUTPUTS, is_completion_folder

    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file\n")
    inputs = ["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
              "--no-progress", "--params", str(world["params"])]
    argv = inputs + ["--out", str(out)]
    assert main(argv + ["--force"]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(OUTPUTS) and is_completion_folder(out)

    class Reached(Exception):
        pass

    def reached(*args, **kwargs):
        raise Reached
    monkeypatch.setattr("m3tr.completion.pipeline.complete_log", reached)
    with pytest.raises(Reached):  # the folder of a completion passes the check without --force
        main(argv)
    (tmp_path / "empty").mkdir()
    with pytest.raises(Reached):  # and so does an empty folder
        main(inputs + ["--out", str(tmp_path / "empty")])


@pytest.mark.parametrize("what", ["--map", "--params", "--model"])
def test_a_directory_or_file_where_the_other_is_expected_is_named_as_such(world, tmp_path, capsys, monkeypatch, what):
    args = {"--model": world["model"], "--log": world["log"], "--map": world["map"], "--params": world["params"]}
    if what == "--model":
        args[what] = world["model"] / "best.pt"
        match = "best.pt: is a file; --model takes the model folder"
    else:
        args[what] = tmp_path / "folder.json"
        args[what].mkdir()
        match = "folder.json: is a directory; expected a file"
    monkeypatch.delenv("M3TR_DEBUG", raising=False)
    argv = ["complete", "--no-progress", "--out", str(tmp_path / "out"), *[str(v) for kv in args.items() for v in kv]]
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and match in lines[0] and "not found" not in lines[0], lines
    assert not (tmp_path / "out").exists()


def test_an_outdated_linestring_is_removed_unless_a_kept_lanelet_needs_it():
    from lanelet2.core import AttributeMap, Lanelet, LaneletMap, LineString3d, Point3d

    from m3tr.maps.update import OUTDATED_TAG, outdated_primitives, updated_lanelet_map

    def line(i, y, tags):
        return LineString3d(i, [Point3d(10 * i + k, float(k), y, 0.0) for k in range(3)], AttributeMap(tags))

    left = line(1, 3.0, {"type": "line_thin", "subtype": "dashed"})
    right = line(2, 0.0, {"type": "line_thin", "subtype": "solid"})
    border = line(3, -2.0, {"type": "road_border"})
    prior = LaneletMap()
    prior.add(Lanelet(7, left, right, AttributeMap({"type": "lanelet", "subtype": "road"})))
    prior.add(border)
    outdated = outdated_primitives(prior, {"divider_dashed", "boundary"}, [])
    assert outdated.linestrings == {1, 3} and outdated.lanelets == set()
    new = [(np.array([[0.0, 5.0, 0.0], [9.0, 5.0, 0.0]]), False, {"type": "line_thin", "m3tr:source": "predicted"})]
    updated, counts = updated_lanelet_map(prior, outdated, new, "remove")
    assert counts["linestrings_removed"] == [3] and counts["linestrings_tagged_outdated"] == [1]
    assert updated.laneletLayer.exists(7) and not updated.lineStringLayer.exists(3)
    assert updated.lineStringLayer[1].attributes[OUTDATED_TAG] == "yes" and counts["elements_added"] == 1
    assert max(int(ls.id) for ls in updated.lineStringLayer) > 7
    with pytest.raises(ValueError, match="update mode"):
        updated_lanelet_map(prior, outdated, [], "delete")


def _detect(world, out, *extra):
    return main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
                 "--drop-classes", "centerline", "--out", str(out), "--no-progress", "--min-score", "0.0",
                 "--params", str(world["params"]), "--detect-changes", *extra])


@pytest.mark.parametrize("threshold", ["0.0", "0.5", "1.0"])
def test_detect_changes_scores_every_kept_element_and_drops_those_over_the_threshold(world, tmp_path, capsys, threshold):
    out = tmp_path / "out"
    assert _detect(world, out, "--change-threshold", threshold) == 0
    assert {"prior_changes.parquet", "changes.geojson"} <= {p.name for p in out.iterdir()}
    rows = read_table(out / "prior_changes.parquet", "prior_changes").to_pylist()
    t = float(threshold)
    for r in rows:
        if r["cls"] == "centerline":
            assert r["change"] == "dropped"  # the user's drop comes first and is not scored
        else:
            assert r["change"] == ("outdated" if r["change_score"] >= t else "current"), r
            assert 0.0 <= r["change_score"] <= 1.0
    summary = json.loads((out / "summary.json").read_text())
    outdated = sum(r["change"] == "outdated" for r in rows)
    assert summary["changes"]["outdated"] == outdated
    assert summary["changes"]["scored"] == sum(r["change"] in ("outdated", "current") for r in rows)
    local = read_table(out / "local_maps.parquet", "local_maps")
    assert sum(_by(local, "prior").values()) == summary["changes"]["scored"] - outdated  # what is left is given
    if t == 0.0:
        assert outdated == summary["changes"]["scored"] > 0
    if t == 1.0:  # p * exp(-d) > 0: no score reaches 1
        assert outdated == 0
    gj = json.loads((out / "completed_map.geojson").read_text())
    changes = json.loads((out / "changes.geojson").read_text())
    assert len(changes["features"]) == summary["changes"]["scored"]
    assert {f["properties"]["m3tr:change"] for f in changes["features"]} <= {"outdated", "current"}
    assert gj["features"] and f"change detection: {outdated} of" in capsys.readouterr().out


def test_detect_changes_needs_a_prior_model_and_the_threshold_needs_detection(world, tmp_path, capsys):
    code = main(["complete", "--model", str(world["model"]), "--log", str(world["log"]), "--map", str(world["map"]),
                 "--out", str(tmp_path / "a"), "--no-progress", "--change-threshold", "0.5"])
    assert code != 0 and "--change-threshold: only with --detect-changes" in capsys.readouterr().err
    no_prior = _model_dir(world["root"] / "no_prior_model", point_encoder="none")
    with pytest.raises(CompletionInputError, match="no prior queries"):
        complete_log(no_prior, world["log"], world["map"], DropSpec(), detection=Detection())
    assert not (tmp_path / "a").exists()
