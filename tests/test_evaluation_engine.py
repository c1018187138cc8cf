"""The evaluation's compute engine: NumPy and numba only (no torch), numba imported when a
kernel first runs, exact decisions of the pair distances, results independent of threads."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from m3tr.config import Params
from m3tr.constants import CLASSES
from m3tr.evaluation import evaluate as evaluate_module
from m3tr.evaluation.chamfer import chamfer_distance, pair_chamfer
from m3tr.evaluation.evaluate import EvalParams, evaluate_predictions
from m3tr.schema import validate, write_table

REPO = Path(__file__).resolve().parents[1]


def _line(y: float, x0: float = 0.0, x1: float = 10.0, n: int = 5) -> list:
    return [[float(x), y, 0.0] for x in np.linspace(x0, x1, n)]


def _tiny_study(root: Path) -> dict[str, Path]:
    """Ground truth, predictions of two scenarios and their scenario cache, as an
    ``model@`` stage's evaluation reads them (``data/``, ``predictions/m/``, ``models/m/``)."""
    data = root / "data"
    gt_rows = [("v1", 0, "boundary", _line(0.0)), ("v1", 1, "divider_solid", _line(8.0)),
               ("v2", 0, "boundary", _line(-4.0)), ("t1", 0, "boundary", _line(0.0))]
    gt = validate(pa.table({
        "sample_id": [r[0] for r in gt_rows], "instance_id": [r[1] for r in gt_rows],
        "cls": [r[2] for r in gt_rows], "points": [r[3] for r in gt_rows],
        "closed": [False] * len(gt_rows), "lanelet_ids": [[] for _ in gt_rows],
    }), "instances")
    write_table(gt, data / "labels" / "av2" / "instances.parquet", "instances")
    splits = pa.table({"sample_id": ["v1", "v2", "t1"], "log_id": ["a", "a", "b"], "split": ["val", "val", "train"]})
    write_table(splits, data / "split" / "av2" / "sample_splits.parquet", "sample_splits")
    scen_ids = ("no_prior", "no_boundaries")
    scen = pa.table({
        "sample_id": [r[0] for s in scen_ids for r in gt_rows], "scenario": [s for s in scen_ids for _ in gt_rows],
        "instance_id": [r[1] for s in scen_ids for r in gt_rows],
        "in_prior": [s == "no_boundaries" and r[2] != "boundary" for s in scen_ids for r in gt_rows],
    })
    write_table(scen, data / "scenarios" / "av2" / "scenarios.parquet", "scenarios")
    ids = ["v1", "v2", "t1"]
    ss = pa.table({"sample_id": ids * 2, "scenario": [s for s in scen_ids for _ in ids], "defined": [True] * 6,
                   "n_prior": [0] * 6, "n_masked": [0] * 6})
    write_table(ss, data / "scenarios" / "av2" / "scenario_samples.parquet", "scenario_samples")
    pred_rows = [("v1", "boundary", 0.9, _line(0.2), False), ("v1", "divider_solid", 0.8, _line(8.6), False),
                 ("v2", "boundary", 0.7, _line(-3.0), False), ("v2", "boundary", 0.4, _line(5.0), True),
                 ("t1", "boundary", 0.9, _line(0.1), False)]
    pred = validate(pa.table({
        "sample_id": [r[0] for s in scen_ids for r in pred_rows], "scenario": [s for s in scen_ids for _ in pred_rows],
        "cls": [r[1] for s in scen_ids for r in pred_rows], "score": [r[2] for s in scen_ids for r in pred_rows],
        "points": [r[3] for s in scen_ids for r in pred_rows],
        "from_prior_query": [r[4] for s in scen_ids for r in pred_rows],
    }), "predictions")
    write_table(pred, root / "predictions" / "m" / "predictions.parquet", "predictions")
    write_table(pred.filter(pa.compute.equal(pred.column("scenario"), "no_prior")), root / "pred.parquet",
                "predictions")
    (root / "models" / "m").mkdir(parents=True)
    (root / "models" / "m" / "run.json").write_text(json.dumps({"run_id": "abc"}))
    bad = pred.to_pydict()
    bad["cls"][1] = "lane"
    write_table(gt, root / "gt.parquet", "instances")
    pa.parquet.write_table(pa.table(bad), root / "bad_pred.parquet")
    return {"gt": root / "gt.parquet", "pred": root / "pred.parquet", "bad": root / "bad_pred.parquet",
            "scen": data / "scenarios" / "av2"}


def _run_python(code: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, timeout=300)


def test_m3tr_evaluate_never_imports_torch_and_imports_numba_only_to_compute(tmp_path):
    """``--help`` and an input error import neither torch nor numba; evaluations with and
    without a scenario cache and with ``--bootstrap`` import numba (the kernels) but not torch."""
    p = _tiny_study(tmp_path)
    gt, pred = str(p["gt"]), str(p["pred"])
    code = f"""
import contextlib, io, json, sys
from m3tr.cli import main

def loaded():
    return {{name: name in sys.modules for name in ("torch", "numba")}}

with contextlib.redirect_stdout(io.StringIO()):
    try:
        main(["evaluate", "--help"])
    except SystemExit as exit:
        assert exit.code == 0, exit.code
assert loaded() == {{"torch": False, "numba": False}}, ("--help", loaded())
assert main(["evaluate", "--gt", {gt!r}, "--pred", {str(p["bad"])!r}]) == 2
assert loaded() == {{"torch": False, "numba": False}}, ("input error", loaded())
runs = [
    ["--gt", {gt!r}, "--pred", {pred!r}, "--out", "all.json"],
    ["--gt", {gt!r}, "--pred", {pred!r}, "--dims", "2", "--bootstrap", "50", "--out", "all2d.json"],
    ["--gt", {gt!r}, "--pred", {pred!r}, "--scenarios", {str(p["scen"])!r}, "--scenario", "no_prior",
     "--bootstrap", "50", "--out", "scen.json"],
]
for args in runs:
    assert main(["evaluate", *args]) == 0, args
assert loaded() == {{"torch": False, "numba": True}}, ("evaluations", loaded())
print(json.dumps({{"ok": True}}))
"""
    proc = _run_python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"ok": True}
    scen = json.loads((tmp_path / "scen.json").read_text())
    assert scen["completion"]["mAP_ci"] is not None and scen["all"]["counts"]["tp"]["boundary"]["1.5"] == 3
    assert json.loads((tmp_path / "all.json").read_text())["all"]["AP"]["divider_solid"] == pytest.approx(2 / 3)


def test_the_evaluation_never_imports_torch(tmp_path):
    """The scoring of ``model@<model>`` (``evaluate_model_with_replicates``, with the
    training config it reads) runs without torch; only its prediction half needs it."""
    _tiny_study(tmp_path)
    from m3tr.study import check_study, write_plan

    plan = check_study(Params.load(REPO / "params.yaml"), ["av2", "nuscenes"])
    write_plan(plan, tmp_path / "reports" / "study_plan.json", tmp_path / "reports" / "plan")
    code = f"""
import json, sys
sys.path.insert(0, {str(REPO)!r})
from m3tr.config import Params
from m3tr.evaluation.config import EvaluateConfig
from m3tr.evaluation.pipeline import evaluate_model_with_replicates
from m3tr.study import planned_model
params = Params.load({str(REPO / "params.yaml")!r})
planned = planned_model("maptrv2", params, "reports/plan/maptrv2.json")
metrics, replicates = evaluate_model_with_replicates("maptrv2", planned.dataset, params.section(EvaluateConfig, "evaluate"),
                                                     "data", "predictions", "models", merge_prior_m=1.0)
json.dump(metrics, open("metrics.json", "w"))
assert "torch" not in sys.modules, "torch was imported"
"""
    (tmp_path / "models" / "maptrv2").symlink_to(tmp_path / "models" / "m")
    (tmp_path / "predictions" / "maptrv2").symlink_to(tmp_path / "predictions" / "m")
    proc = _run_python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert set(metrics["scenarios"]) == {"no_prior", "no_boundaries"}
    # the prior-free model merged with the kept prior: scored under the prior scenario only
    assert "mAP_C_prior_merged" in metrics["scenarios"]["no_boundaries"]
    assert "mAP_C_prior_merged" not in metrics["scenarios"]["no_prior"]


def _parallel_copies(rng, n_pairs: int, offsets_m: np.ndarray, origin_m: float, dims: int):
    """Straight 100-point segments and copies shifted sideways by ``offsets_m`` (Chamfer
    distance = the offset), plus random wiggly pairs, all around ``origin_m``."""
    t = np.linspace(0.0, 12.0, 100)
    base = []
    for _ in range(n_pairs):
        heading = rng.uniform(-np.pi, np.pi)
        seg = np.stack([t * np.cos(heading), t * np.sin(heading), rng.normal(0, 0.01) + 0 * t], 1)
        base.append(seg + rng.uniform(-20, 20, 3) * [1, 1, 0.05] + origin_m)
    base = np.array(base)
    normal = np.stack([-np.sin(np.arctan2(base[:, 1, 1] - base[:, 0, 1], base[:, 1, 0] - base[:, 0, 0])),
                       np.cos(np.arctan2(base[:, 1, 1] - base[:, 0, 1], base[:, 1, 0] - base[:, 0, 0])),
                       np.zeros(n_pairs)], 1)
    shifted = base + normal[:, None, :] * offsets_m[:, None, None]
    wiggly = base + rng.normal(0, 0.4, base.shape) * [1, 1, 0.1]
    return base[..., :dims], np.concatenate([shifted, wiggly])[..., :dims]


@pytest.mark.parametrize("dims,origin_m", [(3, 0.0), (2, 0.0), (3, 400.0)])
def test_pair_distances_decide_every_threshold_as_exact_arithmetic(dims, origin_m):
    """Kept pairs, the closest ground truth of each prediction and every ``<= t`` decision
    equal those of the float64 reference, also for pairs within 1e-7 m of a threshold and
    far from the origin (where the float32 intervals are wide)."""
    rng = np.random.default_rng(dims + int(origin_m))
    thresholds = (0.5, 1.0, 1.5)
    near = np.array([t + s for t in thresholds for s in (-1e-3, -1e-7, 1e-7, 1e-3)])
    offsets = np.concatenate([near, rng.uniform(0.0, 2.0, 24)])
    gt, pred = _parallel_copies(rng, len(offsets), offsets, origin_m, dims)
    pi, gj = (a.ravel() for a in np.meshgrid(np.arange(len(pred)), np.arange(len(gt)), indexing="ij"))
    kp, kg, cd = pair_chamfer(pred, gt, pi, gj, max(thresholds), thresholds)
    exact = np.array([[chamfer_distance(a, b) for b in gt] for a in pred])
    assert set(zip(kp.tolist(), kg.tolist())) == set(zip(*np.nonzero(exact <= max(thresholds))))
    for t in thresholds:
        assert ((cd <= t) == (exact[kp, kg] <= t)).all(), t
    for p in np.unique(kp):
        mine = kg[kp == p][np.argmin(cd[kp == p])]
        assert exact[p, mine] == exact[p].min(), p
    np.testing.assert_allclose(cd, exact[kp, kg], atol=5e-3)


def test_results_do_not_depend_on_threads_or_sample_chunks(monkeypatch):
    rng = np.random.default_rng(7)
    gt_rows, pred_rows = [], []
    samples = [f"s{i:02d}" for i in range(23)]
    for s in samples:
        for _ in range(int(rng.integers(1, 6))):
            cls = CLASSES[int(rng.integers(0, 4))]
            pts = np.cumsum(rng.normal(size=(6, 3)) * [3, 3, 0.1], axis=0) + rng.uniform(-15, 15, 3)
            gt_rows.append((s, cls, pts))
            for _ in range(int(rng.integers(0, 4))):
                pred_rows.append((s, cls, pts + rng.normal(size=pts.shape) * rng.uniform(0.05, 1.0),
                                  float(rng.random()), bool(rng.random() < 0.3)))
    gt = validate(pa.table({
        "sample_id": [r[0] for r in gt_rows], "instance_id": list(range(len(gt_rows))),
        "cls": [r[1] for r in gt_rows], "points": [r[2].tolist() for r in gt_rows],
        "closed": [False] * len(gt_rows), "lanelet_ids": [[] for _ in gt_rows],
    }), "instances")
    pred = validate(pa.table({
        "sample_id": [r[0] for r in pred_rows], "scenario": ["no_prior"] * len(pred_rows),
        "cls": [r[1] for r in pred_rows], "score": [r[3] for r in pred_rows],
        "points": [r[2].tolist() for r in pred_rows], "from_prior_query": [r[4] for r in pred_rows],
    }), "predictions")
    in_prior = rng.random(len(gt_rows)) < 0.5
    one = evaluate_predictions(gt, pred, EvalParams(), samples=samples, gt_in_prior=in_prior, threads=1)
    monkeypatch.setattr(evaluate_module, "SAMPLES_PER_CHUNK", 4)
    for threads in (1, 3):
        other = evaluate_predictions(gt, pred, EvalParams(), samples=samples, gt_in_prior=in_prior, threads=threads)
        assert other == one, threads
    assert one["all"]["counts"]["tp"]["boundary"]["1.5"] > 0
