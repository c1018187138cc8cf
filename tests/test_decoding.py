"""The two decodings of the detector's O2O queries (released M3TR / MapTRv2): ``argmax`` (one
class per query: mAP^C, the completion) and ``topk`` over query x class (AP over all elements),
and how the predictions table carries and the evaluation reads them."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
import torch

from m3tr.constants import CLASSES, MapClass
from m3tr.evaluation.bootstrap import BootstrapParams, draw
from m3tr.evaluation.evaluate import EvalParams, evaluate_predictions
from m3tr.model import build_model
from m3tr.model.config import ModelConfig
from m3tr.schema import SchemaError, read_table, rows_of_decoding, validate, write_table

CROSSING = CLASSES.index(MapClass.PED_CROSSING.value)
BOUNDARY = CLASSES.index(MapClass.BOUNDARY.value)
Q, P = 6, 8


def _model():
    model, _ = build_model(ModelConfig(num_queries=Q, num_points=P, o2m_k=0, point_encoder="none",
                                       embed_dim=32, ffn_dim=64, num_heads=4, decoder_layers=1))
    return model


def _ring(cx: float, cy: float, half: float = 2.0) -> np.ndarray:
    """A square crossing ring of P distinct points (metres)."""
    t = np.linspace(0.0, 4.0, P, endpoint=False)
    side, f = np.floor(t).astype(int), t - np.floor(t)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1], [-1, -1]], dtype=float) * half
    xy = corners[side] + (corners[side + 1] - corners[side]) * f[:, None]
    return np.concatenate([xy + [cx, cy], np.zeros((P, 1))], axis=1)


def _outputs(model) -> tuple[dict, np.ndarray]:
    """A hand-made O2O output: every query's argmax is ``boundary``; crossing is every
    query's second class. Query j's points are a crossing ring at x = 5 j - 12."""
    logits = torch.full((1, Q, len(CLASSES)), -6.0)
    logits[0, :, BOUNDARY] = torch.linspace(2.0, 0.5, Q)
    logits[0, :, CROSSING] = torch.linspace(1.5, 0.0, Q)
    rings = np.stack([_ring(5.0 * j - 12.0, 0.0) for j in range(Q)])
    lo, hi = np.array(model.cfg.pc_range_m[:3]), np.array(model.cfg.pc_range_m[3:])
    points_n = torch.tensor((rings - lo) / (hi - lo), dtype=torch.float32)[None]
    return {"pred_logits": logits, "pred_points": points_n, "is_prior_query": torch.zeros(1, Q, dtype=torch.bool)}, rings


def test_topk_yields_a_class_that_never_wins_an_argmax_and_several_classes_per_query():
    model = _model()
    outputs, _ = _outputs(model)
    argmax = model.postprocess(outputs)[0]
    assert set(argmax["labels"].tolist()) == {BOUNDARY}  # no crossing at all
    topk = model.postprocess_topk(outputs, max_num=2 * Q)[0]
    assert len(topk["scores"]) == 2 * Q and bool((topk["scores"][:-1] >= topk["scores"][1:]).all())
    crossing = topk["labels"] == CROSSING
    assert int(crossing.sum()) == Q
    for j in range(Q):  # query j gives a boundary and a crossing, both with its points
        rows = topk["query"] == j
        assert sorted(topk["labels"][rows].tolist()) == [BOUNDARY, CROSSING]
        torch.testing.assert_close(topk["points"][rows][0], topk["points"][rows][1])
    assert len(model.postprocess_topk(outputs, max_num=3)[0]["scores"]) == 3
    assert len(model.postprocess_topk(outputs, max_num=1000)[0]["scores"]) == Q * len(CLASSES)
    # top-k scores are the query x class probabilities, argmax rows each query's maximum
    prob = outputs["pred_logits"][0].sigmoid()
    torch.testing.assert_close(topk["scores"], prob[topk["query"], topk["labels"]])
    torch.testing.assert_close(argmax["scores"], prob.max(-1).values[argmax["query"]])


def _table(model, outputs, max_num: int, with_decoding: bool = True) -> pa.Table:
    rows = []
    decoded = {"argmax": model.postprocess(outputs)[0], "topk": model.postprocess_topk(outputs, max_num)[0]}
    for decoding, det in decoded.items():
        for i in range(len(det["scores"])):
            rows.append({"sample_id": "s0", "scenario": "no_prior", "cls": CLASSES[int(det["labels"][i])],
                         "score": float(det["scores"][i]), "points": det["points"][i].tolist(),
                         "from_prior_query": bool(det["from_prior_query"][i]), "decoding": decoding,
                         "query": int(det["query"][i])})
    table = pa.Table.from_pylist(rows)
    return validate(table if with_decoding else table.drop_columns(["decoding", "query"]), "predictions")


def _gt(rings: np.ndarray) -> pa.Table:
    rows = [{"sample_id": "s0", "instance_id": j, "cls": MapClass.PED_CROSSING.value, "points": rings[j].tolist(),
             "closed": True, "lanelet_ids": []} for j in range(0, Q, 2)]
    rows.append({"sample_id": "s0", "instance_id": Q, "cls": MapClass.BOUNDARY.value,
                 "points": [[x, 8.0, 0.0] for x in np.linspace(-20, 20, P)], "closed": False, "lanelet_ids": []})
    return validate(pa.Table.from_pylist(rows), "instances")


def test_plain_map_reads_topk_rows_and_map_c_the_argmax_rows():
    model = _model()
    outputs, rings = _outputs(model)
    gt = _gt(rings)
    table = _table(model, outputs, max_num=2 * Q)
    in_prior = np.zeros(len(gt), dtype=bool)
    in_prior[0] = True  # one crossing is in the prior: mAP^C scores the other two
    res = evaluate_predictions(gt, table, EvalParams(), gt_in_prior=in_prior)
    assert res["all"]["AP"]["ped_crossing"] > 0.5
    assert res["all"]["counts"]["pred"]["ped_crossing"] == Q
    assert res["counts"]["pred_topk"] == 2 * Q and res["counts"]["pred_argmax"] == Q
    # mAP^C is the argmax rows' own result: the topk rows change nothing
    argmax_only = rows_of_decoding(table, "argmax").drop_columns(["decoding", "query"])
    alone = evaluate_predictions(gt, argmax_only, EvalParams(), gt_in_prior=in_prior)
    assert res["completion"] == alone["completion"]
    assert res["completion"]["AP"]["ped_crossing"] == 0.0 and res["completion"]["counts"]["pred"]["ped_crossing"] == 0
    # plain mAP is the topk rows' own result
    topk_only = rows_of_decoding(table, "topk").drop_columns(["decoding", "query"])
    assert res["all"] == evaluate_predictions(gt, topk_only, EvalParams())["all"]
    # without a decoding column (a user's table) every row serves both metrics, as before
    user = _table(model, outputs, max_num=2 * Q, with_decoding=False)
    both = evaluate_predictions(gt, user, EvalParams(), gt_in_prior=in_prior)
    assert both["all"]["counts"]["pred"]["boundary"] == 2 * Q and both["completion"]["counts"]["pred"]["ped_crossing"] == Q


def test_bootstrap_replicates_use_the_rows_of_their_metric():
    model = _model()
    outputs, rings = _outputs(model)
    gt = pa.concat_tables([_gt(rings), _gt(rings).set_column(0, "sample_id", pa.array(["s1"] * (Q // 2 + 1)))])
    table = _table(model, outputs, max_num=2 * Q)
    table = pa.concat_tables([table, table.set_column(0, "sample_id", pa.array(["s1"] * len(table)))])
    in_prior = np.zeros(len(gt), dtype=bool)
    in_prior[0] = True
    draws = draw(["s0", "s1"], BootstrapParams(samples=20, seed=0))
    res = evaluate_predictions(gt, table, EvalParams(), gt_in_prior=in_prior, bootstrap=draws)
    topk = evaluate_predictions(gt, rows_of_decoding(table, "topk"), EvalParams(), bootstrap=draws)
    argmax = evaluate_predictions(gt, rows_of_decoding(table, "argmax"), EvalParams(), gt_in_prior=in_prior,
                                  bootstrap=draws)
    np.testing.assert_array_equal(res["all"]["replicates"]["mAP"], topk["all"]["replicates"]["mAP"])
    np.testing.assert_array_equal(res["completion"]["replicates"]["mAP"], argmax["completion"]["replicates"]["mAP"])
    assert not np.array_equal(res["all"]["replicates"]["mAP"], argmax["all"]["replicates"]["mAP"])


def test_per_sample_cap_applies_within_each_decoding():
    model = _model()
    outputs, rings = _outputs(model)
    gt = _gt(rings)
    table = _table(model, outputs, max_num=2 * Q)
    res = evaluate_predictions(gt, table, EvalParams(max_predictions_per_sample=Q), gt_in_prior=np.zeros(len(gt), bool))
    assert res["counts"]["pred_topk"] == Q and res["counts"]["pred_argmax"] == Q


def test_predictions_table_round_trips_its_schema_with_the_optional_columns(tmp_path):
    model = _model()
    outputs, _ = _outputs(model)
    table = _table(model, outputs, max_num=2 * Q)
    write_table(table, tmp_path / "p.parquet", "predictions")
    back = read_table(tmp_path / "p.parquet", "predictions")
    assert back.equals(table)
    assert back.schema.field("query").type == pa.int32() and back.schema.field("decoding").type == pa.string()
    plain = table.drop_columns(["decoding", "query"])
    write_table(plain, tmp_path / "plain.parquet", "predictions")
    assert read_table(tmp_path / "plain.parquet", "predictions").column_names == plain.column_names
    bad = table.set_column(table.column_names.index("decoding"), "decoding", pa.array(["best"] * len(table)))
    with pytest.raises(SchemaError, match=r"predictions.decoding has unknown value\(s\) \['best'\]"):
        validate(bad, "predictions")
    nulls = table.set_column(table.column_names.index("query"), "query", pa.array([None] * len(table), pa.int32()))
    with pytest.raises(SchemaError, match="predictions.query has null values"):
        validate(nulls, "predictions")


def test_qualitative_figures_draw_the_argmax_rows(tmp_path):
    from m3tr.reports.report import _read_predictions

    model = _model()
    outputs, _ = _outputs(model)
    write_table(_table(model, outputs, max_num=2 * Q), tmp_path / "gen" / "predictions.parquet", "predictions")
    drawn = _read_predictions(tmp_path, "gen")
    assert set(drawn.column("decoding").to_pylist()) == {"argmax"} and drawn.num_rows == Q
