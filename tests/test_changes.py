"""Stale priors and change detection (m3tr/changes) on the hand-built road of
:mod:`tests.synthetic_av2_map`: each change type does what it says to the map, the truth
of a prior element follows the true map, the scores and their AP behave at the extremes."""

from __future__ import annotations

import copy

import numpy as np
import polars as pl
import pytest

from m3tr.changes.config import CHANGE_TYPES, ChangesConfig, StaleConfig
from m3tr.changes.detect import (
    CHANGE_CLASSES,
    annotated_outdated,
    baseline_scores,
    outdated_elements,
    prior_model_scores,
)
from m3tr.changes.evaluate import GROUPS, change_metrics, changed_area_metrics, json_finite
from m3tr.changes.stale import MapChange, stale_archive
from m3tr.completion.local import SamplePrediction
from m3tr.config import from_dict
from m3tr.constants import ANNOTATED_CHANGE_TYPES, CLASS_INDEX, CLASSES
from m3tr.datasets.instances import Instance
from m3tr.errors import ConfigError
from m3tr.evaluation.bootstrap import BootstrapParams
from m3tr.evaluation.evaluate import EvalParams
from m3tr.geometry import element_points
from tests.synthetic_av2_map import CROSSING_ID, IDS, road_map

TRAJECTORY = np.array([[x, 5.25] for x in range(0, 101, 5)], dtype=np.float64)


def _only(change_type: str, **kw) -> StaleConfig:
    return StaleConfig(rates={t: (1.0 if t == change_type else 0.0) for t in CHANGE_TYPES}, min_spacing_m=0.0, **kw)


def _xy(points):
    return np.array([[p["x"], p["y"]] for p in points])


def test_the_true_map_is_left_alone_and_the_same_seed_gives_the_same_prior():
    true = road_map()
    before = copy.deepcopy(true)
    cfg = StaleConfig(rates={t: 0.5 for t in CHANGE_TYPES})
    a, ca = stale_archive(true, "log-a", TRAJECTORY, cfg)
    b, cb = stale_archive(true, "log-a", TRAJECTORY, cfg)
    assert true == before
    assert a == b and [c.change_id for c in ca] == [c.change_id for c in cb]
    assert [c.change_type for c in ca] == sorted((c.change_type for c in ca), key=CHANGE_TYPES.index)


def test_a_shifted_divider_moves_in_both_lanes_that_share_it():
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, _only("divider_shifted", shift_m=(1.0, 1.0)))
    assert changes and all(c.change_type == "divider_shifted" for c in changes)
    c = changes[0]
    assert abs(c.offset_m) == pytest.approx(1.0)
    a, b = (str(i) for i in c.av2_ids)
    seg = stale["lane_segments"]
    # the two members of the group share the same (moved) polyline, one as left and one as right bound
    bounds = {k: {s: _xy(seg[k][f"{s}_lane_boundary"]) for s in ("left", "right")} for k in (a, b)}
    true = road_map()["lane_segments"]
    moved = [(k, s) for k in (a, b) for s in ("left", "right")
             if not np.allclose(bounds[k][s], _xy(true[k][f"{s}_lane_boundary"]))]
    assert len(moved) == 2
    (k1, s1), (k2, s2) = moved
    p1, p2 = bounds[k1][s1], bounds[k2][s2]
    assert np.allclose(p1, p2) or np.allclose(p1, p2[::-1])
    shift = p1 - _xy(true[k1][f"{s1}_lane_boundary"])
    assert np.allclose(np.linalg.norm(shift, axis=1), 1.0, atol=0.01)
    assert seg[k1][f"{s1}_lane_mark_type"] == true[k1][f"{s1}_lane_mark_type"]


def test_a_changed_divider_type_swaps_dashed_and_solid_on_both_sides():
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, _only("divider_type_changed"))
    assert changes
    true = road_map()["lane_segments"]
    for c in changes:
        for key in map(str, c.av2_ids):
            for side in ("left", "right"):
                old, new = true[key][f"{side}_lane_mark_type"], stale["lane_segments"][key][f"{side}_lane_mark_type"]
                if old != new:
                    assert {old, new} == {"DASHED_WHITE", "SOLID_WHITE"}
        assert "DASHED_WHITE" in c.detail and "SOLID_WHITE" in c.detail


def test_an_added_crossing_is_missing_from_the_prior_and_a_removed_one_is_still_there():
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, _only("crossing_added"))
    assert str(CROSSING_ID) not in stale["pedestrian_crossings"]
    assert changes[0].av2_ids == (CROSSING_ID,) and len(changes[0].prior_xy) == 0 and len(changes[0].true_xy) == 4
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, _only("crossing_removed"))
    added = set(stale["pedestrian_crossings"]) - set(road_map()["pedestrian_crossings"])
    assert len(added) == len(changes) >= 1
    ring = np.concatenate([_xy(stale["pedestrian_crossings"][k]["edge1"]) for k in added])
    assert ring[:, 1].min() == pytest.approx(0.0, abs=0.05) and ring[:, 1].max() == pytest.approx(14.0, abs=0.05)


def test_an_added_lane_is_missing_from_the_prior_with_its_references():
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, _only("lane_added"))
    assert changes
    seg = stale["lane_segments"]
    for c in changes:
        removed, neighbour = (str(i) for i in c.av2_ids)
        assert removed not in seg and removed in road_map()["lane_segments"]
        assert seg[neighbour]["right_neighbor_id"] is None
        assert seg[neighbour]["right_lane_mark_type"] == road_map()["lane_segments"][removed]["right_lane_mark_type"]
        assert all(int(removed) not in ls["successors"] + ls["predecessors"] for ls in seg.values())
    assert {int(k) for k in seg} <= set(IDS.values())


def test_a_moved_road_edge_moves_within_its_stretch_and_not_beyond_the_largest_shift():
    cfg = _only("boundary_moved", shift_m=(1.0, 2.0), stretch_m=30.0)
    stale, changes = stale_archive(road_map(), "log", TRAJECTORY, cfg)
    assert len(changes) == 1
    (area_id,) = changes[0].av2_ids
    moved = _xy(stale["drivable_areas"][str(area_id)]["area_boundary"])
    import shapely

    true = shapely.Polygon(_xy(road_map()["drivable_areas"][str(area_id)]["area_boundary"]))
    d = shapely.distance(shapely.points(moved), true.exterior)
    assert 1.0 <= d.max() <= 2.0 + 1e-6
    assert (d > 0.01).sum() >= 3 and (d < 0.01).sum() > len(d) // 2  # a stretch moved, the rest is where it was


def test_rates_name_only_known_change_types():
    with pytest.raises(ConfigError, match="rates"):
        from_dict(StaleConfig, {"rates": {"divider_moved": 0.1}}, "params.yaml:stale")


def _inst(cls, pts, closed=False):
    return Instance(cls, np.c_[np.asarray(pts, dtype=np.float64), np.zeros(len(pts))], closed, [])


def test_an_element_is_outdated_where_the_true_map_has_nothing_of_its_class_nearby():
    truth = [_inst("divider_dashed", [[0, 0], [20, 0]]), _inst("boundary", [[0, -5], [20, -5]])]
    prior = [_inst("divider_dashed", [[0, 0], [20, 0]]),          # current
             _inst("divider_dashed", [[0, 1.0], [20, 1.0]]),      # shifted 1 m
             _inst("divider_solid", [[0, 0], [20, 0]]),           # type changed
             _inst("boundary", [[0, -5], [20, -5.1]])]            # within the tolerance
    change = MapChange("log:0", "divider_shifted", (1,), 1.0, "", np.array([[0, 1.0], [20, 1.0]]), np.array([[0, 0], [20, 0]]))
    t = outdated_elements(prior, truth, np.eye(4), [change], ChangesConfig(outdated_m=0.25))
    assert t.outdated.tolist() == [False, True, True, False]
    assert t.change_type == ["none", "divider_shifted", "divider_shifted", "none"]
    far = outdated_elements(prior, truth, np.eye(4), [], ChangesConfig())
    assert far.change_type[1] == "other"
    # a crossing that ends on the moved road edge is nearer, but a boundary is explained by the edge's move
    moved = _inst("boundary", [[0, -6], [20, -6]])
    edge = MapChange("log:1", "boundary_moved", (9,), 1.0, "", np.array([[0, -6.5], [20, -6.5]]), np.array([[0, -5], [20, -5]]))
    crossing = MapChange("log:2", "crossing_added", (8,), 0.0, "", np.zeros((0, 2)), np.array([[5, -6], [9, -6], [9, 0], [5, 0]]))
    t = outdated_elements([moved], truth, np.eye(4), [crossing, edge], ChangesConfig())
    assert t.change_type == ["boundary_moved"] and t.change_id == ["log:1"]


def test_every_change_type_names_the_classes_it_outdates():
    assert set(CHANGE_CLASSES) == set(ANNOTATED_CHANGE_TYPES)
    assert all(set(classes) <= set(CLASSES) for classes in CHANGE_CLASSES.values())
    assert CHANGE_CLASSES["crossing_added"] == ()  # a gap in the prior: nothing in it is outdated


def test_an_annotated_change_outdates_the_prior_elements_of_its_classes_near_it():
    city_from_ego = np.eye(4)
    city_from_ego[:3, 3] = [100.0, 50.0, 0.0]
    to_city = np.array([100.0, 50.0])
    prior = [_inst("ped_crossing", [[10, -6], [13, -6], [13, 6], [10, 6]], closed=True),
             _inst("ped_crossing", [[13, 6], [25, 6], [25, 9], [13, 9]], closed=True),  # meets it at a corner
             _inst("divider_dashed", [[-20, 1.75], [20, 1.75]]),
             _inst("centerline", [[-20, 0.0], [20, 0.0]]),
             _inst("boundary", [[-20, -5.0], [20, -5.0]])]
    drawn = np.array([[10.3, -6], [13.3, -6], [13.3, 6], [10.3, 6]]) + to_city  # hand-drawn, 0.3 m off
    removed = MapChange("log:0", "crossing_removed", (), 0.0, "", drawn, np.zeros((0, 2)))
    stretch = np.array([[-10, 1.75], [10, 1.75]]) + to_city
    retyped = MapChange("log:1", "divider_type_changed", (), 0.0, "", stretch, stretch)
    t = annotated_outdated(prior, city_from_ego, [removed, retyped])
    assert t.outdated.tolist() == [True, False, True, False, False]
    assert t.change_type == ["crossing_removed", "none", "divider_type_changed", "none", "none"]
    assert t.change_id[:3] == ["log:0", "", "log:1"]
    assert t.distance_m[0] == 0.0 and t.distance_m[1] == pytest.approx(np.hypot(19 - 13.3, 7.5 - 6))  # its centre
    assert t.distance_m[3] == np.inf  # no change of a class a centerline has
    moved = np.array([[-10, 1.0], [10, 1.0]]) + to_city  # repainted 0.75 m to the right
    shifted = MapChange("log:2", "divider_shifted", (), 0.0, "", moved, moved)
    t = annotated_outdated(prior, city_from_ego, [shifted])
    assert t.change_type == ["none", "none", "divider_shifted", "divider_shifted", "none"]  # centerlines move too
    assert annotated_outdated(prior, city_from_ego, [shifted], ChangesConfig(annotation_m=0.5)).outdated.tolist() == \
        [False, False, False, False, False]
    added = MapChange("log:3", "crossing_added", (), 0.0, "", np.zeros((0, 2)), drawn)
    assert not annotated_outdated(prior, city_from_ego, [added]).outdated.any()  # a gap, not an outdated element


def _prediction(prior, probs, points, labels=(), scores=(), pts=()):
    return SamplePrediction(np.asarray(labels, dtype=np.int64), np.asarray(scores, dtype=np.float32),
                            np.asarray(pts, dtype=np.float32).reshape(len(labels), 20, 3), len(probs), 0,
                            np.asarray(probs, dtype=np.float32), np.asarray(points, dtype=np.float32))


def test_scores_of_a_query_that_keeps_or_moves_its_prior_and_of_a_baseline_that_sees_it_or_not():
    prior = [_inst("divider_dashed", [[0, 0], [20, 0]]), _inst("boundary", [[0, -5], [20, -5]])]
    p = 20
    kept = element_points(prior[0].points, p, 3, False)
    moved = kept + np.array([0.0, 2.0, 0.0])
    probs = np.zeros((2, 5))
    probs[0, CLASS_INDEX["divider_dashed"]] = 0.9
    probs[1, CLASS_INDEX["boundary"]] = 0.9
    m = prior_model_scores(prior, _prediction(prior, probs, [kept, moved]), p, 3, 1.0)
    assert m[0] == pytest.approx(0.1, abs=1e-5)
    assert m[1] > 0.95  # the boundary's query went 5+ m away from it
    seen = _prediction(prior, probs, [kept, kept], labels=[CLASS_INDEX["divider_dashed"]], scores=[0.8], pts=[kept])
    b = baseline_scores(prior, seen, p, 3, 1.0)
    assert b[0] == pytest.approx(0.2, abs=1e-5) and b[1] == 1.0  # no boundary predicted: all disagreement


def _elements(n_samples=40, seed=0, informative=True):
    rng = np.random.default_rng(seed)
    rows = []
    for s in range(n_samples):
        for j in range(6):
            out = j < 2
            kind = ("divider_shifted" if j == 0 else "boundary_moved") if out else "none"
            good = (0.8 if out else 0.2) + 0.1 * rng.standard_normal()
            rows.append({"log_id": "l", "sample_id": f"s{s:03d}", "element": j, "cls": "boundary", "outdated": out,
                         "change_type": kind, "change_id": "", "distance_m": 0.0,
                         "score_model": good if informative else rng.random(), "score_baseline": rng.random()})
    rows.append({**rows[0], "element": 99, "score_model": float("nan")})
    return pl.DataFrame(rows)


def test_change_metrics_separate_an_informative_score_from_a_random_one_with_paired_intervals():
    m = change_metrics(_elements(), BootstrapParams(samples=200, seed=0), threshold=0.5)
    assert m["scored"] == m["elements"] - 1
    assert set(m["groups"]) == set(GROUPS)
    g = m["groups"]["all"]
    assert g["positives"] == 80 and g["negatives"] == 160
    assert g["score_model"]["AP"] > 0.95 and g["score_baseline"]["AP"] < 0.6
    assert g["AP_difference"]["ci"]["lo"] > 0.3
    assert m["groups"]["divider_shifted"]["positives"] == 40
    assert m["groups"]["crossing_removed"]["positives"] == 0 and np.isnan(m["groups"]["crossing_removed"]["score_model"]["AP"])
    assert g["score_model"]["precision"] > 0.9 and g["score_model"]["recall"] > 0.9


def test_change_metrics_of_chosen_groups_and_of_the_prior_model_alone():
    m = change_metrics(_elements(), BootstrapParams(samples=20, seed=0), 0.5, groups=("boundary_moved", "all"),
                       scores=("score_model",))
    assert list(m["groups"]) == ["boundary_moved", "all"]
    g = m["groups"]["all"]
    assert "score_baseline" not in g and "AP_difference" not in g and g["score_model"]["AP"] > 0.95
    assert m["groups"]["boundary_moved"]["positives"] == 40


def test_the_report_section_has_a_row_per_change_type_with_intervals_and_the_figure(tmp_path):
    import json

    from m3tr.reports.changes import changes_section
    from m3tr.reports.render import to_markdown

    m = change_metrics(_elements(), BootstrapParams(samples=50, seed=0), threshold=0.5)
    gt, preds, samples = _area_tables()
    m["changed_areas"] = json_finite(changed_area_metrics(gt, preds, samples, EvalParams(), BootstrapParams(samples=50)))
    metrics = {"model": "m3tr_generalist", "baseline": "maptrv2", "split": "val",
               "changes": {t: 1 for t in CHANGE_TYPES}, **m, "figure": str(tmp_path / "changes.png"), "figure_log": "l"}
    (tmp_path / "metrics").mkdir()
    (tmp_path / "metrics" / "m3tr_generalist.json").write_text(json.dumps(json_finite(metrics), allow_nan=False))
    table, figures = changes_section(tmp_path / "metrics")
    md = to_markdown(table)
    assert len(table.blocks[0].rows) == len(GROUPS)
    all_row = next(r for r in table.blocks[0].rows if r[1] == "all")
    assert all_row[2] == "80" and all_row[3] == "160" and "[" in all_row[4] and "model better" in all_row[6]
    assert "crossing_removed" in md and len(figures) == 1
    area = table.blocks[1]
    assert [r[1] for r in area.rows] == ["none", "detected", "given"] and "the changed areas" in area.title
    assert changes_section(tmp_path / "nothing") == (None, [])


def test_a_change_type_is_ranked_against_current_elements_of_its_own_classes():
    rows = _elements().to_dicts()
    # current crossings with high outdated scores: they would bury the boundary positives if pooled
    rows += [{**rows[2], "sample_id": f"s{k:03d}", "element": 50, "cls": "ped_crossing", "score_model": 0.99}
             for k in range(40)]
    m = change_metrics(pl.DataFrame(rows), BootstrapParams(samples=0), threshold=0.5)
    assert m["groups"]["divider_shifted"]["negatives"] == 160 and m["groups"]["divider_shifted"]["classes"] == ["boundary"]
    assert m["groups"]["divider_shifted"]["score_model"]["AP"] > 0.9
    assert m["groups"]["all"]["negatives"] == 200 and m["groups"]["all"]["score_model"]["AP"] < 0.9


def test_a_log_without_changes_writes_an_empty_change_table(tmp_path):
    from m3tr.changes.stage import changes_table, read_changes
    from m3tr.schema import write_table

    write_table(changes_table([], "log"), tmp_path / "changes.parquet", "map_changes")
    assert read_changes(tmp_path / "changes.parquet") == {}


def _area_tables():
    """Per sample a true divider at y = 0; the stale prior had it at y = 2: kept as it is (none),
    it is a false positive and the truth is missed; dropped (detected in half the samples,
    given in all), the model's new element at y = 0 finds it."""
    import pyarrow as pa

    line = lambda y: [[float(x), y, 0.0] for x in range(0, 21, 2)]  # noqa: E731
    samples = [f"s{k:02d}" for k in range(20)]
    gt = pa.table({"sample_id": samples, "cls": ["divider_dashed"] * 20, "points": [line(0.0)] * 20, "closed": [False] * 20})

    def preds(found):
        rows = [(s, 1.0, line(2.0)) if not f else (s, 0.9, line(0.0)) for s, f in zip(samples, found)]
        return pa.table({"sample_id": [r[0] for r in rows], "cls": ["divider_dashed"] * len(rows),
                         "score": pa.array([r[1] for r in rows], pa.float32()), "points": [r[2] for r in rows],
                         "from_prior_query": [False] * len(rows)})

    return gt, {"none": preds([False] * 20), "detected": preds([k % 2 == 0 for k in range(20)]),
                "given": preds([True] * 20)}, samples


def test_the_completed_map_on_the_changed_areas_is_better_with_the_outdated_elements_dropped():
    gt, preds, samples = _area_tables()
    m = changed_area_metrics(gt, preds, samples, EvalParams(), BootstrapParams(samples=100, seed=0))
    assert m["masks"]["none"]["mAP"] == 0.0 and m["masks"]["given"]["mAP"] == 1.0
    assert 0.0 < m["masks"]["detected"]["mAP"] < 1.0
    assert m["differences"]["given - none"]["ci"]["lo"] > 0.9
    assert m["differences"]["detected - given"]["ci"]["hi"] < 0.0


def test_the_stages_write_stale_priors_score_them_and_evaluate_on_a_hand_made_log(tmp_path, monkeypatch):
    """``stale@av2`` then ``changes@<model>`` on the road of :mod:`tests.synthetic_av2_map`
    driven in lane B, with small random models (plumbing: the numbers mean nothing)."""
    import json

    import pyarrow.parquet as pq
    import torch

    import m3tr.changes.stage as stage
    from m3tr.config import Params
    from m3tr.model import build_model
    from m3tr.model.config import ModelConfig
    from m3tr.training.checkpoint import save_checkpoint
    from tests.synthetic_av2_map import LOG_ID, pose_row, write_log
    from tests.training_world import TINY_MODEL

    poses = [pose_row(1_000_000_000 + 500_000_000 * k, float(x), 5.25) for k, x in enumerate(range(35, 66, 5))]
    write_log(tmp_path / "av2", road_map(), poses)
    for name, encoder in (("prior_model", "C"), ("baseline", "none")):
        raw = {**TINY_MODEL, "point_encoder": encoder, "num_queries": 12}
        torch.manual_seed(0)
        model, _ = build_model(from_dict(ModelConfig, raw, "test model"))
        (tmp_path / "models" / name).mkdir(parents=True)
        save_checkpoint(tmp_path / "models" / name / "best.pt", {"model": model.state_dict(), "config": {"model": raw}})
    monkeypatch.setattr(stage, "_logs", lambda data_root, split, dataset="av2": [(LOG_ID, "val")])
    rates = {t: 1.0 for t in CHANGE_TYPES}
    params = Params({
        "datasets": {"av2": {"kind": "av2", "root": str(tmp_path / "av2")}},
        "models": {"prior_model": {"method": "m3tr", "regime": "generalist", "dataset": "av2"},
                   "baseline": {"method": "maptrv2", "regime": "no_prior", "dataset": "av2"}},
        "stale": {"rates": rates, "min_spacing_m": 10.0},
        "changes": {"models": ["prior_model"], "baseline": "baseline", "device": "cpu"},
        "evaluate": {"bootstrap_samples": 20}, "labels": {},
    }, "params")
    summary = stage.write_stale_priors(params, "av2", tmp_path / "data", tmp_path / "stale", tmp_path / "stale.json")
    assert summary["logs"] == 1 and summary["changes"] >= 2
    assert json.loads((tmp_path / "stale.json").read_text()) == summary
    stale_map = next((tmp_path / "stale" / LOG_ID).glob("log_map_archive_*.json"))
    assert stale_map.name == next((tmp_path / "av2" / "val" / LOG_ID / "map").glob("*.json")).name
    assert pq.read_table(tmp_path / "stale" / "changes.parquet").num_rows == summary["changes"]
    metrics = stage.run_changes("prior_model", params, tmp_path / "data", tmp_path / "models", tmp_path / "stale",
                                tmp_path / "out", tmp_path / "metrics.json", progress=False)
    written = json.loads((tmp_path / "metrics.json").read_text())
    assert written["groups"]["all"]["positives"] == metrics["groups"]["all"]["positives"] > 0
    assert set(written["changed_areas"]["masks"]) == {"none", "detected", "given"}
    rows = pq.read_table(tmp_path / "out" / "elements.parquet").to_pylist()
    assert len(rows) == metrics["elements"] and {r["change_type"] for r in rows} - {"none"}
    assert (tmp_path / "out" / "changes.png").stat().st_size > 10_000
    with pytest.raises(ConfigError, match="has no prior queries"):
        stage.run_changes("baseline", params, tmp_path / "data", tmp_path / "models", tmp_path / "stale",
                          tmp_path / "out2", tmp_path / "m2.json", progress=False)
    assert not (tmp_path / "out2").exists()
