"""``m3tr evaluate`` on a user's tables: only the needed columns, lenient where it is safe,
strict where it matters, every error one line naming the file, column and row."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from m3tr.cli import main
from m3tr.errors import InputError
from m3tr.evaluation.inputs import first_duplicate, read_ground_truth, read_predictions
from m3tr.schema import SchemaError, read_table, validate, write_table


def line(y: float, n: int = 5, z: float | None = 0.0) -> list:
    return [[x, y] if z is None else [x, y, z] for x in np.linspace(0.0, 10.0, n)]


def square(cx: float, cy: float, z: float | None = 0.0) -> list:
    pts = [[cx - 2, cy - 2], [cx + 2, cy - 2], [cx + 2, cy + 2], [cx - 2, cy + 2]]
    return pts if z is None else [p + [z] for p in pts]


def write(tmp_path: Path, name: str, columns: dict) -> Path:
    path = tmp_path / name
    pq.write_table(pa.table(columns), path)
    return path


def minimal_gt(tmp_path: Path, z: float | None = 0.0) -> Path:
    """Only sample_id, cls, points: no lanelet_ids, closed or instance_id."""
    return write(tmp_path, "gt.parquet", {
        "sample_id": ["a", "a", "b"],
        "cls": ["boundary", "ped_crossing", "divider_solid"],
        "points": [line(0.0, z=z), square(0.0, 8.0, z=z), line(5.0, z=z)],
    })


def minimal_pred(tmp_path: Path, name: str = "pred.parquet", z: float | None = 0.0, **extra) -> Path:
    """Only sample_id, cls, score, points: no scenario, no from_prior_query."""
    columns = {
        "sample_id": ["a", "a", "b"],
        "cls": ["boundary", "ped_crossing", "divider_solid"],
        "score": [0.9, 0.8, 0.7],
        # a predicted polygon is an open polyline that repeats its first point
        "points": [line(0.1, z=z), square(0.0, 8.0, z=z) + square(0.0, 8.0, z=z)[:1], line(5.1, z=z)],
    }
    columns.update(extra)
    return write(tmp_path, name, columns)


def evaluate(tmp_path: Path, *args: str) -> tuple[int, dict | None]:
    out = tmp_path / "metrics.json"
    if out.exists():
        out.unlink()
    rc = main(["evaluate", *args, "--out", str(out)])
    return rc, json.loads(out.read_text()) if out.exists() else None


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: "), err
    return err


def test_minimal_tables_evaluate_with_default_closed_polygons(tmp_path):
    gt, pred = minimal_gt(tmp_path), minimal_pred(tmp_path)
    rc, res = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred))
    assert rc == 0
    assert res["all"]["AP"]["boundary"] == pytest.approx(1.0)
    assert res["all"]["AP"]["divider_solid"] == pytest.approx(1.0)
    # without a `closed` column the crossing is a polygon: the prediction that closes it matches
    assert res["all"]["AP"]["ped_crossing"] == pytest.approx(1.0)
    assert res["params"]["samples"] == "ground truth and predictions"
    # the default is a crossing closed, everything else open: the same as writing it out
    assert read_ground_truth(gt).table.column("closed").to_pylist() == [False, True, False]
    explicit = write(tmp_path, "gt_closed.parquet", {**pq.read_table(gt).to_pydict(), "closed": [False, True, False]})
    rc, res_explicit = evaluate(tmp_path, "--gt", str(explicit), "--pred", str(pred))
    assert rc == 0 and res_explicit["all"] == res["all"]
    flipped = write(tmp_path, "gt_flipped.parquet", {**pq.read_table(gt).to_pydict(), "closed": [True, False, True]})
    assert read_ground_truth(flipped).table.column("closed").to_pylist() == [True, False, True]


def test_two_coordinate_points_with_dims_2_equal_dropping_z(tmp_path):
    gt2, pred2 = minimal_gt(tmp_path, z=None), minimal_pred(tmp_path, z=None)
    rc, res2 = evaluate(tmp_path, "--gt", str(gt2), "--pred", str(pred2), "--dims", "2")
    assert rc == 0
    d3 = tmp_path / "3d"
    d3.mkdir()
    gt3, pred3 = minimal_gt(d3, z=7.0), minimal_pred(d3, z=-3.0)
    rc, res3 = evaluate(tmp_path, "--gt", str(gt3), "--pred", str(pred3), "--dims", "2")
    assert rc == 0 and res2["all"] == res3["all"]


def test_two_coordinate_points_with_dims_3_name_the_row(tmp_path, capsys):
    gt = minimal_gt(tmp_path, z=None)
    rc, _ = evaluate(tmp_path, "--gt", str(gt), "--pred", str(minimal_pred(tmp_path)), "--dims", "3")
    assert rc == 2
    err = one_line_error(capsys)
    assert "gt.parquet: ground-truth row 0: point 0 has 2 coordinate(s); expected 3 coordinates [x, y, z]" in err


def test_points_with_four_coordinates_name_row_and_point(tmp_path, capsys):
    bad = line(1.0)
    bad[2] = [4.0, 1.0, 0.0, 9.0]
    pred = minimal_pred(tmp_path, points=[line(0.1), bad, line(5.1)])
    rc, _ = evaluate(tmp_path, "--gt", str(minimal_gt(tmp_path)), "--pred", str(pred), "--dims", "2")
    assert rc == 2
    assert "prediction row 1: point 2 has 4 coordinate(s); expected 2 or 3" in one_line_error(capsys)


def test_prediction_on_a_sample_without_ground_truth_is_a_false_positive(tmp_path):
    gt = minimal_gt(tmp_path)
    extra = {
        "sample_id": ["a", "a", "b", "empty"],
        "cls": ["boundary", "ped_crossing", "divider_solid", "boundary"],
        "score": [0.9, 0.8, 0.7, 0.95],
        "points": [line(0.1), square(0.0, 8.0) + square(0.0, 8.0)[:1], line(5.1), line(0.1)],
    }
    pred = write(tmp_path, "pred_empty.parquet", extra)
    rc, res = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred))
    assert rc == 0
    # boundary: the FP on sample `empty` scores first, then the TP: precision 1/2 at recall 1
    assert res["all"]["AP"]["boundary"] == pytest.approx(0.5)
    assert res["counts"]["samples"] == 3


@pytest.mark.parametrize("fmt", ["txt", "parquet", "csv"])
def test_samples_file_restricts_the_evaluation(tmp_path, fmt):
    gt, pred = minimal_gt(tmp_path), minimal_pred(tmp_path)
    samples = tmp_path / f"samples.{fmt}"
    if fmt == "txt":
        samples.write_text("# evaluated samples\na\n\n")
    elif fmt == "parquet":
        pq.write_table(pa.table({"sample_id": ["a"], "split": ["val"]}), samples)
    else:
        samples.write_text("sample_id,split\na,val\n")
    rc, res = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred), "--samples", str(samples))
    assert rc == 0
    assert res["counts"]["samples"] == 1 and res["counts"]["pred_outside_samples"] == 1
    assert res["all"]["AP"]["divider_solid"] is None  # its only GT is on sample b
    assert res["params"]["samples"] == str(samples)


def test_duplicated_rows_are_refused_unless_allowed(tmp_path, capsys):
    gt, pred = minimal_gt(tmp_path), minimal_pred(tmp_path)
    twice = tmp_path / "twice.parquet"
    pq.write_table(pa.concat_tables([pq.read_table(pred)] * 2), twice)
    rc, _ = evaluate(tmp_path, "--gt", str(gt), "--pred", str(twice))
    assert rc == 2
    err = one_line_error(capsys)
    assert "twice.parquet: prediction row 3 repeats row 0 in every column (3 repeating row(s))" in err
    assert "--allow-duplicates" in err
    rc, res = evaluate(tmp_path, "--gt", str(gt), "--pred", str(twice), "--allow-duplicates")
    assert rc == 0 and res["counts"]["pred_duplicates"] == 3
    # each repeat is a second prediction of a matched element: a false positive
    assert res["all"]["counts"]["pred"]["boundary"] == 2 and res["all"]["counts"]["tp"]["boundary"]["1.0"] == 1


def test_rows_differing_in_one_extra_column_are_not_duplicates(tmp_path):
    pred = minimal_pred(tmp_path)
    table = pq.read_table(pred)
    both = pa.concat_tables([table.append_column("run", pa.array(["one"] * 3)),
                             table.append_column("run", pa.array(["two"] * 3))])
    path = tmp_path / "modes.parquet"
    pq.write_table(both, path)
    checked = read_predictions(path, dims=3)
    assert checked.n_duplicates == 0 and "run" in checked.table.column_names  # passed through
    assert first_duplicate(both.drop_columns(["run"])) == (3, 0, 3)


def test_rows_of_the_two_decodings_are_not_duplicates(tmp_path):
    table = pq.read_table(minimal_pred(tmp_path))
    both = pa.concat_tables([table.append_column("decoding", pa.array(["argmax"] * 3)),
                             table.append_column("decoding", pa.array(["topk"] * 3))])
    both = both.append_column("query", pa.array([0, 1, 2] * 2, pa.int32()))
    path = tmp_path / "decodings.parquet"
    pq.write_table(both, path)
    checked = read_predictions(path, dims=3)
    assert checked.n_duplicates == 0
    assert checked.table.column("decoding").to_pylist() == ["argmax"] * 3 + ["topk"] * 3
    pq.write_table(pa.concat_tables([both, both.slice(0, 1)]), path)
    with pytest.raises(InputError, match="prediction row 6 repeats row 0"):
        read_predictions(path, dims=3)


@pytest.mark.parametrize(("values", "message"), [
    (pa.array(["argmax", "best", "topk"]), "row 1: unknown decoding 'best'"),
    (pa.array(["argmax", None, "topk"]), "row 1: null decoding"),
    (pa.array([0, 1, 0]), "column 'decoding' has type int64"),
])
def test_bad_decoding_values_are_refused(tmp_path, values, message):
    table = pq.read_table(minimal_pred(tmp_path)).append_column("decoding", values)
    path = tmp_path / "bad_decoding.parquet"
    pq.write_table(table, path)
    with pytest.raises(InputError, match=message):
        read_predictions(path, dims=3)


def test_first_duplicate_compares_points_by_content_and_order():
    base = {"sample_id": ["a", "a", "a"], "score": [0.5, 0.5, 0.5]}
    reversed_pts = pa.table({**base, "points": [line(0.0), line(0.0)[::-1], line(0.0)]})
    assert first_duplicate(reversed_pts) == (2, 0, 1)
    shifted = pa.table({**base, "points": [line(0.0), line(0.0, n=6), line(1e-6)]})
    assert first_duplicate(shifted) is None


def test_string_scores_and_integer_flags_are_not_cast(tmp_path, capsys):
    gt = minimal_gt(tmp_path)
    pred = minimal_pred(tmp_path, name="strs.parquet", score=["0.9", "0.8", "0.7"])
    rc, _ = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred))
    assert rc == 2
    assert "strs.parquet: column 'score' has type string (row 0: '0.9'); expected numbers" in one_line_error(capsys)
    scen = tmp_path / "scen"
    pred = minimal_pred(tmp_path, name="ints.parquet", from_prior_query=[0, 1, 0], scenario=["no_prior"] * 3)
    gt_ids = write(tmp_path, "gt_ids.parquet", {**pq.read_table(gt).to_pydict(), "instance_id": [0, 1, 0]})
    _scenario_cache(scen, gt_ids)
    rc, _ = evaluate(tmp_path, "--gt", str(gt_ids), "--pred", str(pred), "--scenarios", str(scen),
                     "--scenario", "no_prior")
    assert rc == 2
    err = one_line_error(capsys)
    assert "ints.parquet: column 'from_prior_query' has type int64 (row 0: 0); expected booleans" in err


def _scenario_cache(directory: Path, gt_path: Path, in_prior=None) -> None:
    gt = pq.read_table(gt_path).to_pylist()
    in_prior = in_prior or [False] * len(gt)
    scen = validate(pa.table({"sample_id": [r["sample_id"] for r in gt], "scenario": ["no_prior"] * len(gt),
                              "instance_id": [r["instance_id"] for r in gt], "in_prior": in_prior}), "scenarios")
    ids = sorted({r["sample_id"] for r in gt})
    ss = validate(pa.table({"sample_id": ids, "scenario": ["no_prior"] * len(ids), "defined": [True] * len(ids),
                            "n_prior": [0] * len(ids), "n_masked": [0] * len(ids)}), "scenario_samples")
    write_table(scen, directory / "scenarios.parquet", "scenarios")
    write_table(ss, directory / "scenario_samples.parquet", "scenario_samples")


def test_completion_needs_the_prior_flag_and_instance_ids(tmp_path, capsys):
    gt = write(tmp_path, "gt_ids.parquet", {**pq.read_table(minimal_gt(tmp_path)).to_pydict(), "instance_id": [0, 1, 0]})
    scen = tmp_path / "scen"
    _scenario_cache(scen, gt, in_prior=[True, False, False])
    args = ["--scenarios", str(scen), "--scenario", "no_prior"]
    rc, _ = evaluate(tmp_path, "--gt", str(gt), "--pred", str(minimal_pred(tmp_path)), *args)
    assert rc == 2
    assert "the prediction table lacks column(s) ['from_prior_query']" in one_line_error(capsys)
    rc, _ = evaluate(tmp_path, "--gt", str(minimal_gt(tmp_path)), "--pred", str(minimal_pred(tmp_path)), *args)
    assert rc == 2
    assert "the ground-truth table lacks column(s) ['instance_id']" in one_line_error(capsys)
    pred = minimal_pred(tmp_path, name="flags.parquet", from_prior_query=[True, False, False])
    rc, res = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred), *args)
    assert rc == 0  # no scenario column: every row is a prediction of the asked scenario
    assert res["completion"]["counts"]["gt"]["boundary"] == 0 and res["completion"]["AP"]["ped_crossing"] == 1.0


def test_prediction_of_a_sample_outside_the_scenario_cache_names_it(tmp_path, capsys):
    gt = write(tmp_path, "gt_ids.parquet", {**pq.read_table(minimal_gt(tmp_path)).to_pydict(), "instance_id": [0, 1, 0]})
    scen = tmp_path / "scen"
    _scenario_cache(scen, gt)
    # row 0 is of another scenario: the row named is the file's, not the filtered table's
    pred = minimal_pred(tmp_path, name="zz.parquet", sample_id=["a", "b", "zz"], from_prior_query=[False] * 3,
                        scenario=["boundaries_only", "no_prior", "no_prior"])
    rc, _ = evaluate(tmp_path, "--gt", str(gt), "--pred", str(pred), "--scenarios", str(scen), "--scenario", "no_prior")
    assert rc == 2
    assert "zz.parquet: prediction row 2: sample 'zz' (scenario no_prior) is not in the scenario cache" in \
        one_line_error(capsys)


def test_unknown_class_is_reported_by_row(tmp_path, capsys):
    pred = minimal_pred(tmp_path, cls=["boundary", "lane", "lane"])
    rc, _ = evaluate(tmp_path, "--gt", str(minimal_gt(tmp_path)), "--pred", str(pred))
    assert rc == 2
    assert "pred.parquet: prediction row 1: unknown class 'lane' (2 such row(s)); known classes:" in one_line_error(capsys)


@pytest.mark.parametrize("column,value,message", [
    ("points", [[[0.0, 0.0, float("nan")], [1.0, 0.0, 0.0]]] * 3, "prediction row 0: non-finite coordinate"),
    ("score", [0.9, float("nan"), 0.7], "prediction row 1: non-finite score nan"),
    ("score", [0.9, None, 0.7], "prediction row 1: null score (1 such row(s))"),
    ("sample_id", [1, 2, 3], "column 'sample_id' has type int64 (row 0: 1); expected strings"),
    ("points", ["a", "b", "c"], "column 'points' has type string (row 0: a); expected a list of points"),
])
def test_bad_values_name_column_and_row(tmp_path, capsys, column, value, message):
    pred = minimal_pred(tmp_path, **{column: value})
    rc, _ = evaluate(tmp_path, "--gt", str(minimal_gt(tmp_path)), "--pred", str(pred))
    assert rc == 2
    assert message in one_line_error(capsys)


def test_missing_column_directory_missing_file_and_scenario_choice(tmp_path, capsys):
    gt = minimal_gt(tmp_path)
    no_score = write(tmp_path, "noscore.parquet", {"sample_id": ["a"], "cls": ["boundary"], "points": [line(0.0)]})
    cases = [
        (["--pred", str(no_score)], "noscore.parquet: the prediction table lacks column(s) ['score']"),
        (["--pred", str(tmp_path)], f"{tmp_path}: is a directory; give the prediction table as one Parquet file"),
        (["--pred", str(tmp_path / "missing.parquet")], "prediction table not found: "),
        (["--pred", str(minimal_pred(tmp_path, "two.parquet", scenario=["no_prior", "boundaries_only", "no_prior"]))],
         "predictions of several scenarios ['boundaries_only', 'no_prior']; choose one with --scenario"),
        (["--pred", str(minimal_pred(tmp_path, "one.parquet", scenario=["no_prior"] * 3)), "--scenario", "boundaries_only"],
         "no prediction row has scenario 'boundaries_only'; scenarios present: ['no_prior']"),
        (["--pred", str(minimal_pred(tmp_path)), "--scenarios", str(tmp_path)],
         "--scenarios needs --scenario"),
        (["--pred", str(minimal_pred(tmp_path)), "--samples", str(tmp_path / "nope.txt")], "sample list not found: "),
    ]
    for args, message in cases:
        rc, _ = evaluate(tmp_path, "--gt", str(gt), *args)
        assert rc == 2, args
        assert message in one_line_error(capsys), args


def test_project_tables_keep_their_strict_schema(tmp_path):
    pred = minimal_pred(tmp_path)
    with pytest.raises(SchemaError, match=r"predictions table lacks column\(s\) \['scenario', 'from_prior_query'\]"):
        read_table(pred, "predictions")
    with pytest.raises(InputError, match="is a directory"):
        read_predictions(tmp_path)


def test_evaluate_starts_without_torch(tmp_path):
    """Argument parsing, reading and checking the tables import no torch (fast start-up)."""
    pred = minimal_pred(tmp_path, cls=["boundary", "lane", "lane"])
    code = (
        "import sys\n"
        "from m3tr.cli import main\n"
        f"rc = main(['evaluate', '--gt', {str(minimal_gt(tmp_path))!r}, '--pred', {str(pred)!r}])\n"
        "assert rc == 2, rc\n"
        "assert 'torch' not in sys.modules, 'torch was imported'\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stderr.strip().startswith("error: ") and "unknown class 'lane'" in proc.stderr
