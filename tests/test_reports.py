"""The report stage: tables from hand-made metrics files, the study check, the HTML, MLflow."""

from __future__ import annotations

import json
import re
import zlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import yaml

from conftest import PAPER_RESULTS
from m3tr.config import ConfigError, Params
from m3tr.constants import CLASS_SCENARIOS, CLASSES, SCENARIOS
from m3tr.evaluation.pipeline import training_record
from m3tr.io import write_json
from m3tr.reports.figures import find_pr_curves
from m3tr.reports.labels import label_features
from m3tr.reports.report import ReportPaths, collect_results, publish_to_mlflow, write_report
from m3tr.schema import write_table
from m3tr.study import EVAL_SCENARIOS, check_study

DATASETS = {
    "av2": {"kind": "av2", "root": "data/synth/av2", "synthetic": True},
    "nuscenes": {"kind": "nuscenes", "root": "data/synth/nuscenes", "version": "v1.0-synthetic", "synthetic": True},
}
SYNTHETIC = {"generate": {"av2": "data/synth/av2"}, "generate_nuscenes": {"nuscenes": "data/synth/nuscenes"}}


def study_models() -> dict[str, dict]:
    """Every model the six tables need, named like the study's params.yaml."""
    models = {}
    for ds, scenarios in EVAL_SCENARIOS.items():
        models[f"{ds}_maptrv2"] = {"method": "maptrv2", "regime": "no_prior", "dataset": ds}
        for s in scenarios:
            for method in ("mapex", "m3tr"):
                models[f"{ds}_{method}_{s}"] = {"method": method, "regime": "expert", "scenarios": [s], "dataset": ds}
        models[f"{ds}_m3tr_generalist"] = {"method": "m3tr", "regime": "generalist", "dataset": ds}
        if ds == "av2":
            models["av2_m3tr_naive"] = {"method": "m3tr", "regime": "generalist_naive", "dataset": ds}
            for method in ("m3tr_b_smp", "m3tr_c_smp"):
                models[f"av2_{method}_ego_lane_masked"] = {
                    "method": method, "regime": "expert", "scenarios": ["ego_lane_masked"], "dataset": ds}
    return models


def value(model: str, scenario: str, cls: str) -> float:
    """A deterministic, distinct AP in [0, 1) per (model, scenario, class)."""
    return (zlib.crc32(f"{model}/{scenario}/{cls}".encode()) % 1000) / 1000.0


def fake_run(epochs: int = 3, steps_per_epoch: int = 2, best_epoch: int | None = 3, base_steps: int | None = None,
             encoder: str = "lidar_bev") -> dict:
    """A ``models/<model>/run.json`` as the trainer writes it (the parts the evaluate stage reads)."""
    camera = encoder == "camera_lss"
    return {
        "epochs": epochs, "global_step": epochs * steps_per_epoch, "best_epoch": best_epoch, "best_metric": "val/mAP_C",
        "history": [{"epoch": e + 1, "step": (e + 1) * steps_per_epoch} for e in range(epochs)],
        "init": None if base_steps is None else {"checkpoint": "models/base/av2/best.pt", "global_step": base_steps},
        "bev": {"encoder": encoder, "sensors": ["cameras" if camera else "lidar"], "backbone": "resnet50" if camera else None},
    }


def fake_metrics(name: str, spec: dict, run_id: str | None, run: dict | None = None) -> dict:
    kind = DATASETS[spec["dataset"]]["kind"]
    all_scenarios = SCENARIOS if kind == "av2" else CLASS_SCENARIOS
    scenarios = spec.get("scenarios") or list(all_scenarios)
    if spec["regime"] == "no_prior":
        scenarios = list(all_scenarios)
    entries = {}
    for s in scenarios:
        ap_c = {c: (None if (s == "boundaries_only" and c == "boundary") else value(name, s, c)) for c in CLASSES}
        present = [v for v in ap_c.values() if v is not None]
        entries[s] = {
            "mAP_C": sum(present) / len(present), "AP_C": ap_c,
            "mAP": 0.5, "AP": {c: 0.5 for c in CLASSES},
            "AP_C_by_threshold": {}, "counts": {},
        }
    return {"model": name, "dataset": spec["dataset"], "split": "test", "run_id": run_id,
            "training": training_record(fake_run() if run is None else run),
            "params": {"thresholds_m": [0.5, 1.0, 1.5]}, "bootstrap": dict(FAKE_DRAWS), "scenarios": entries}


#: The draws every fake model shares (as one evaluate: section gives every model of a study).
FAKE_DRAWS = {"samples": 200, "seed": 0, "ci_level": 0.95, "unit": "sample", "units": 50, "digest": "fake0"}
#: Per-replicate noise shared by all models (the resampled samples) and per model.
_COMMON = np.random.default_rng(0).normal(size=FAKE_DRAWS["samples"])


def write_fake_replicates(paths: ReportPaths, name: str) -> None:
    """Replicates of a metrics file's mAP^C and mAP: value x (1 + 4 % shared + 1 % own noise); 0 stays 0."""
    metrics = json.loads((paths.metrics / f"{name}.json").read_text())
    own = np.random.default_rng(zlib.crc32(name.encode())).normal(size=len(_COMMON))
    rows = {"scenario": [], "metric": [], "replicate": [], "value": []}
    for scenario, entry in metrics["scenarios"].items():
        for metric in ("mAP_C", "mAP", "mAP_C_prior_merged"):
            if metric not in entry:
                continue
            reps = entry[metric] * (1.0 + 0.04 * _COMMON + 0.01 * own)
            rows["scenario"] += [scenario] * len(reps)
            rows["metric"] += [metric] * len(reps)
            rows["replicate"] += list(range(len(reps)))
            rows["value"] += reps.tolist()
    write_table(pa.table(rows), paths.bootstrap / f"{name}.parquet", "bootstrap")


def replicates_of(paths: ReportPaths, name: str, scenario: str, metric: str = "mAP_C") -> np.ndarray:
    from m3tr.evaluation.bootstrap import read_replicates

    return read_replicates(paths.bootstrap / f"{name}.parquet")[(scenario, metric)]


def numbers(cell: str) -> list[float]:
    """The numbers of a cell such as ``56.2 [54.0, 58.3]`` or ``+4.3 [+1.2, +7.5]``."""
    return [float(x) for x in re.findall(r"[-+]?\d+\.\d", cell)]


MINI_PAPER = {
    "classes": list(CLASSES),
    "training_notes": "paper schedule",
    "av2_map_completion": {
        "description": "Table eval_av2", "metric": "AP_C", "dataset": "av2",
        "rows": [
            {"method": "maptrv2", "scenario": "no_prior", "AP": [37.9, 55.0, 49.7, 48.2, 41.7], "mAP": 46.5},
            {"method": "mapex_expert", "scenario": "ego_lane_masked", "AP": [45.3, 64.5, 53.4, 52.8, 44.9], "mAP": 52.2},
            {"method": "m3tr_expert", "scenario": "ego_lane_masked", "AP": [51.7, 69.4, 56.3, 55.4, 49.7], "mAP": 56.5},
        ],
    },
}


@pytest.fixture()
def study(tmp_path: Path):
    """A study directory with params, metrics of every model, and the paths of the report."""
    models = study_models()
    params = {
        "datasets": DATASETS,
        "synthetic": SYNTHETIC,
        "models": models,
        "train": {"epochs": 3},
        "tables": {"profile": "unit", "datasets": ["av2", "nuscenes"], "paper_results": str(tmp_path / "paper.yaml"),
                   "mlflow": False},
    }
    (tmp_path / "paper.yaml").write_text(yaml.safe_dump(MINI_PAPER))
    paths = ReportPaths(
        plan=tmp_path / "reports" / "study_plan.json", metrics=tmp_path / "metrics", bootstrap=tmp_path / "bootstrap",
        labels=tmp_path / "labels", split=tmp_path / "split",
        scenarios=tmp_path / "scenarios", predictions=tmp_path / "predictions",
        split_figures=tmp_path / "reports" / "figures", tables=tmp_path / "reports" / "tables",
        figures=tmp_path / "reports" / "figures" / "study", html=tmp_path / "reports" / "index.html",
    )
    paths.metrics.mkdir()
    for i, (name, spec) in enumerate(models.items()):
        (paths.metrics / f"{name}.json").write_text(json.dumps(fake_metrics(name, spec, f"{i:032x}")))
        write_fake_replicates(paths, name)
    return params, paths


def check(params: dict) -> dict:
    """The study check for the datasets the tables report."""
    return check_study(Params(params), params["tables"]["datasets"])


def collect(params: dict, paths: ReportPaths):
    """What the ``check`` and ``tables`` stages do in turn: write the plan, then read the results."""
    write_json(paths.plan, check(params))
    return collect_results(Params(params), paths)


def _table(paths: ReportPaths, stem: str) -> str:
    return (paths.tables / f"{stem}.md").read_text()


def _row(md: str, method: str, scenario: str, block: str = "Ours") -> list[str]:
    """Cells of the first row with this method and scenario in the first block whose title starts with ``block``."""
    tables = [t for t in re.split(r"\n## ", md)[1:] if t.startswith(block)]
    for line in tables[0].splitlines():
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", line.strip().strip("|"))]
        if len(cells) > 2 and cells[0] == method and cells[1] == scenario:
            return cells
    raise AssertionError(f"no row {method} / {scenario} in block {block}")


def test_six_tables_with_our_and_the_papers_numbers(study):
    params, paths = study
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    stems = sorted(p.stem for p in paths.tables.glob("*.md"))
    assert stems == sorted(t.key for t in report.tables) and len(stems) == 7  # claims + six tables
    assert sorted(p.stem for p in paths.tables.glob("*.tex")) == stems

    md = _table(paths, "table1_av2_map_completion")
    row = _row(md, "M3TR expert", "ego_lane_masked")
    expect = [f"{100 * value('av2_m3tr_ego_lane_masked', 'ego_lane_masked', c):.1f}" for c in CLASSES]
    assert row[2:7] == expect
    # mAP^C with its 95 % interval, Δ vs MapEX with the interval of the paired replicate differences
    ours = json.loads((paths.metrics / "av2_m3tr_ego_lane_masked.json").read_text())["scenarios"]["ego_lane_masked"]["mAP_C"]
    theirs = json.loads((paths.metrics / "av2_mapex_ego_lane_masked.json").read_text())["scenarios"]["ego_lane_masked"]["mAP_C"]
    reps = replicates_of(paths, "av2_m3tr_ego_lane_masked", "ego_lane_masked")
    m, lo, hi = numbers(row[7])
    assert m == round(100 * ours, 1) and lo < m < hi
    assert [lo, hi] == [round(100 * q, 1) for q in np.quantile(reps, [0.025, 0.975])]
    diff = reps - replicates_of(paths, "av2_mapex_ego_lane_masked", "ego_lane_masked")
    assert row[8] == "{:+.1f} [{:+.1f}, {:+.1f}]".format(100 * (ours - theirs), *(100 * np.quantile(diff, [0.025, 0.975])))
    assert "Intervals [lo, hi]: 95% percentile bootstrap over the 50 samples of the split (B = 200, seed 0)" in md
    assert row[9] == "O(\\|M_P\\|) = 5" and row[10] == "no"
    gen = _row(md, "M3TR generalist", "mean")
    assert gen[9] == "O(1) = 1" and gen[10] == "yes"
    # the no_prior row of the experts is MapTRv2's, with MapTRv2's run id
    assert _row(md, "MapEX expert", "no_prior")[2:8] == _row(md, "MapTRv2", "no_prior")[2:8]
    run_ids = json.loads((paths.metrics / "av2_maptrv2.json").read_text())["run_id"]
    assert _row(md, "MapEX expert", "no_prior")[-1] == run_ids
    # mean over scenarios ignores absent classes (boundary under boundaries_only)
    rows = [_row(md, "M3TR expert", s) for s in EVAL_SCENARIOS["av2"] + ("no_prior",)]
    boundary = [float(r[4]) for r in rows if r[4] != "–"]
    assert len(boundary) == 4
    assert float(_row(md, "M3TR expert", "mean")[4]) == pytest.approx(sum(boundary) / 4, abs=0.06)
    # provenance on the table: dataset nature, profile, split, epochs
    assert "synthetic" in md and "Profile: unit" in md and "split: test" in md
    assert row[11] == "3"
    # the paper block beside ours
    assert "## Paper: av2" in md and "56.5" in md and "Side by side" in md
    assert _row(md, "M3TR expert", "ego_lane_masked", block="Paper")[7] == "56.5"  # the paper: no interval
    side = _row(md, "M3TR expert", "ego_lane_masked", block="Side by side")
    assert side[2] == row[7] and side[3] == "56.5"

    enc = _table(paths, "table3_query_encoder_ablation")
    assert "av2_m3tr_b_smp_ego_lane_masked" in enc and "av2_m3tr_c_smp_ego_lane_masked" in enc
    nus = _table(paths, "table4_nuscenes_map_completion")
    assert "ego_lane_masked" not in nus.split("## Ours: nuscenes")[1].split("## ")[0] and "boundaries_only" in nus
    tex = (paths.tables / "table1_av2_map_completion.tex").read_text()
    assert "\\begin{tabular}" in tex and "$^C$" in tex and "\\_" in tex


def test_the_notes_report_the_runs_steps_epochs_and_sensors_not_the_plan(study):
    """The plan says 4 epochs of 5 steps from a base of 20; the runs' records say otherwise."""
    params, paths = study
    params["train"] = {"epochs": 4, "max_steps_per_epoch": 5}
    params["base"] = {"enabled": True, "train": {"epochs": 4, "max_steps_per_epoch": 5}}
    models = study_models()
    runs = {name: fake_run(epochs=3, steps_per_epoch=3, best_epoch=3, base_steps=1) for name in models}
    runs["av2_maptrv2"] = fake_run(epochs=3, steps_per_epoch=3, best_epoch=1, base_steps=1)  # every validation tied early
    runs["av2_m3tr_generalist"] = fake_run(epochs=9, steps_per_epoch=1, best_epoch=9, base_steps=1, encoder="camera_lss")
    for i, (name, spec) in enumerate(models.items()):
        write_json(paths.metrics / f"{name}.json", fake_metrics(name, spec, f"{i:032x}", runs[name]))
    results, cfg = collect(params, paths)
    assert {m.steps for m in results.plan.models.values()} == {20}  # the plan
    write_report(results, cfg, paths)
    md = _table(paths, "table1_av2_map_completion")
    ours = md.split("## Ours")[1].split("## ")[0]
    assert "Training: fine-tuned 9 steps from a shared prior-free base of 1 step" in ours
    assert "20 steps" not in ours
    assert "best.pt (the best validation, ties to the latest epoch) is an earlier epoch for av2_maptrv2 (epoch 1 of 3)" in ours
    assert "BEV encoder and sensors: LiDAR-only BEV (lidar_bev): av2_maptrv2, " in ours
    assert "camera-only BEV (camera_lss, resnet50): av2_m3tr_generalist" in ours
    assert _row(md, "M3TR expert", "ego_lane_masked")[11] == "3"
    assert _row(md, "M3TR generalist", "mean")[11] == "9"
    nus = _table(paths, "table4_nuscenes_map_completion").split("## Ours")[1].split("## ")[0]
    assert "BEV encoder and sensors: LiDAR-only BEV (lidar_bev) for every row" in nus
    side = md.split("## Side by side")[1].split("## ")[0]  # ours beside the paper's camera models
    assert "Ours: BEV encoder and sensors: LiDAR-only BEV (lidar_bev): " in side
    # a metrics file without a training record says so instead of falling back to the plan
    del runs["av2_maptrv2"]["global_step"]
    write_json(paths.metrics / "av2_maptrv2.json", fake_metrics("av2_maptrv2", models["av2_maptrv2"], "0" * 32,
                                                                   runs["av2_maptrv2"]))
    write_report(*collect(params, paths), paths)
    ours = _table(paths, "table1_av2_map_completion").split("## Ours")[1].split("## ")[0]
    assert "not recorded for av2_maptrv2 (metrics file without a training record" in ours
    assert _row(_table(paths, "table1_av2_map_completion"), "MapTRv2", "no_prior")[11] == "–"


def test_missing_paper_file_omits_the_paper_blocks(study):
    params, paths = study
    params["tables"]["paper_results"] = str(paths.metrics.parent / "does_not_exist.yaml")
    results, cfg = collect(params, paths)
    write_report(results, cfg, paths)
    for md in paths.tables.glob("*.md"):
        assert "## Paper" not in md.read_text(), md.name
    assert "52.3" not in _table(paths, "table1_av2_map_completion").split("## Ours")[0]


def test_the_published_paper_file_fills_every_paper_block(study):
    params, paths = study
    params["tables"]["paper_results"] = str(PAPER_RESULTS)
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    assert all(any(b.source == "paper" for b in t.blocks) for t in report.tables if t.key != "claims")
    side = _table(paths, "table1_av2_map_completion").split("## Side by side")[1]
    assert "Paper: BEV encoder and sensors: camera-only BEV (the surround cameras, ResNet-50 backbone)" in side
    md = _table(paths, "table2_masking_ablation")
    naive = "M3TR generalist, naive (no masking augmentation)"
    assert _row(md, naive, "mean", block="Paper")[7] == "51.5"
    # the paper's own Δ column (against MapEX) beside ours (against the full generalist)
    assert "Δ mAP<sup>C</sup> vs masking augmentation | Δ mAP<sup>C</sup> vs MapEX (the paper's column)" in md
    assert _row(md, naive, "mean", block="Paper")[8:10] == ["-0.6", "+1.6"]  # 51.5 - 52.1, 51.5 - 49.9
    assert _row(md, naive, "ego_lane_masked", block="Paper")[9] == "+3.8"  # 56.0 - 52.2 (MapEX expert)
    ours = _row(md, naive, "ego_lane_masked")
    m_naive = json.loads((paths.metrics / "av2_m3tr_naive.json").read_text())["scenarios"]["ego_lane_masked"]["mAP_C"]
    m_mapex = json.loads((paths.metrics / "av2_mapex_ego_lane_masked.json").read_text())["scenarios"]["ego_lane_masked"]["mAP_C"]
    assert ours[9].startswith(f"{100 * (m_naive - m_mapex):+.1f} [")


def test_html_report_is_self_contained(study):
    params, paths = study
    split_dir = paths.split_figures / "av2"
    split_dir.mkdir(parents=True)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [0, 1])
    fig.savefig(split_dir / "split_av2_city.png")
    plt.close(fig)
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    page = paths.html.read_text()
    assert page.startswith("<!DOCTYPE html>")
    for t in report.tables:
        assert f'id="{t.key}"' in page
    assert re.search(r'src="data:image/png;base64,[A-Za-z0-9+/=]{100,}"', page)
    assert not re.search(r'(src|href)="(https?:)?//', page)
    assert "<script" not in page and "@import" not in page and "<link" not in page
    assert re.search(r'<td class="(reproduced|contradicted|undecided)">', page)  # the claims' verdicts
    assert re.search(r"<td>\d+\.\d \[\d+\.\d, \d+\.\d\]</td>", page)  # mAP^C with its interval


def test_check_names_a_missing_table_model(study):
    params, _ = study
    del params["models"]["av2_m3tr_naive"]
    with pytest.raises(ConfigError, match="generalist_naive on dataset av2"):
        check(params)
    # a study that reports only nuScenes does not need the AV2 ablation models
    params["tables"]["datasets"] = ["nuscenes"]
    plan = check(params)
    assert set(plan["tables"]) == {"nuscenes_map_completion"}


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: m["av2_maptrv2"].update(dataset="kitti"), "unknown dataset 'kitti'"),
        (lambda m: m["av2_maptrv2"].update(method="maptr9"), "maptr9"),
        (lambda m: m["av2_m3tr_ego_lane_masked"].update(scenarios=["rainy"]), "rainy"),
        (lambda m: m["nuscenes_m3tr_generalist"].update(scenarios=["ego_lane_masked"]), "not defined for dataset 'nuscenes'"),
    ],
)
def test_check_names_unknown_dataset_method_scenario(study, edit, message):
    params, _ = study
    edit(params["models"])
    with pytest.raises((ConfigError, ValueError), match=message):
        check(params)


def test_check_rejects_unknown_report_dataset(study):
    params, _ = study
    params["tables"]["datasets"] = ["av2", "waymo"]
    with pytest.raises(ConfigError, match="waymo"):
        check(params)


def test_label_features_measured_from_tables(tmp_path: Path):
    pts3 = [[[0.0, 0.0, 0.0], [5.0, 0.0, 0.4]]]
    instances = pa.table({
        "sample_id": ["s"] * 3, "instance_id": pa.array([0, 1, 2], pa.int32()),
        "cls": ["divider_solid", "centerline", "boundary"], "points": pts3 * 3,
        "closed": [False] * 3, "lanelet_ids": [[1]] * 3,
    })
    write_table(instances, tmp_path / "labels" / "instances.parquet", "instances")
    (tmp_path / "split").mkdir()
    (tmp_path / "split" / "leakage.json").write_text(json.dumps(
        {"method": "auto_zones", "split": {"val/leak_share@5m": 0.0}, "original": {"val/leak_share@5m": 0.8}}))
    feats = label_features(tmp_path / "labels", tmp_path / "split")
    assert feats["fixed_gt_artifacts"] is None  # no summary.json: not measured
    (tmp_path / "labels" / "summary.json").write_text(json.dumps(
        {"params": {"dedup_points": 20}, "n_dividers_dropped_near_boundary": 12}))
    feats = label_features(tmp_path / "labels", tmp_path / "split")
    assert feats["fixed_gt_artifacts"] is True
    assert feats["evidence"]["fixed_gt_artifacts"] == "summary.json: n_dividers_dropped_near_boundary=12"
    assert feats["divider_types"] is False  # no dashed divider
    assert feats["lane_centerlines"] is True
    assert feats["instances_3d"] is True
    assert feats["geographic_split"] is True and "80.0%" in feats["evidence"]["geographic_split"]
    assert label_features(tmp_path / "nothing") is None


def test_pr_curves_read_from_the_evaluation_layout():
    recall = [i / 100 for i in range(101)]
    metrics = {"scenarios": {"ego_lane_masked": {"pr_curves": {
        "recall": recall,
        "completion": {"boundary": {"0.5": [1.0] * 101, "1.0": [0.5] * 101}},
        "all": {"boundary": {"1.0": [0.2] * 101}},
    }}}}
    curves = find_pr_curves(metrics, "ego_lane_masked", "AP_C")
    assert set(curves) == {"boundary"} and set(curves["boundary"]) == {"0.5", "1.0"}
    rec, prec = curves["boundary"]["1.0"]
    assert len(rec) == 101 and prec[0] == 0.5
    assert find_pr_curves(metrics, "ego_lane_masked", "AP")["boundary"]["1.0"][1][0] == 0.2
    assert find_pr_curves(metrics, "no_prior") == {}


def test_mlflow_parent_run_adopts_new_training_runs(study, tmp_path, monkeypatch):
    mlflow = pytest.importorskip("mlflow")
    from m3tr import tracking

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    monkeypatch.chdir(tmp_path)
    params, paths = study
    params["tables"]["mlflow"] = True
    params["tables"]["datasets"] = ["nuscenes"]  # 7 models keep the test fast
    runs = {}
    for name, spec in params["models"].items():
        if spec["dataset"] != "nuscenes":
            continue
        run = tracking.start_run(spec["dataset"], name, tags={"method": spec["method"], "regime": spec["regime"]})
        run.end()
        runs[name] = run.run_id
        (paths.metrics / f"{name}.json").write_text(json.dumps(fake_metrics(name, spec, run.run_id)))
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    parents = publish_to_mlflow(results, report, paths)
    assert len(parents) == 1  # one parent per experiment the runs live in (m3tr/nuscenes)
    client = mlflow.tracking.MlflowClient(tracking_uri=tracking.tracking_uri())  # not a global URI another test set
    for name, run_id in runs.items():
        run = client.get_run(run_id)
        assert run.data.tags["mlflow.parentRunId"] in parents.values()
        scenario = (params["models"][name].get("scenarios") or ["no_prior"])[0]
        entry = json.loads((paths.metrics / f"{name}.json").read_text())["scenarios"][scenario]
        # percent in MLflow, as in the tables (the metrics file holds the fraction)
        assert run.data.metrics[f"test/evaluate/{scenario}/mAP_C"] == pytest.approx(100 * entry["mAP_C"])
        assert run.data.metrics[f"test/evaluate/{scenario}/AP_C/divider_solid"] == pytest.approx(
            100 * entry["AP_C"]["divider_solid"])
    parent = client.get_run(next(iter(parents.values())))
    assert parent.data.metrics["nuscenes_maptrv2/no_prior/mAP_C"] == pytest.approx(
        100 * json.loads((paths.metrics / "nuscenes_maptrv2.json").read_text())["scenarios"]["no_prior"]["mAP_C"])
    assert parent.data.tags["m3tr.role"] == "study"
    artifacts = [a.path for a in client.list_artifacts(parent.info.run_id, "tables")]
    assert any(a.endswith("table4_nuscenes_map_completion.md") for a in artifacts)
    assert any(a.endswith(".json") for a in artifacts)  # mlflow.log_table
    # a second report: a new parent, but runs keep the study that trained them
    again = publish_to_mlflow(results, report, paths)
    assert set(again.values()).isdisjoint(parents.values())
    assert client.get_run(runs["nuscenes_maptrv2"]).data.tags["mlflow.parentRunId"] in parents.values()
    history = client.get_metric_history(runs["nuscenes_maptrv2"], "test/evaluate/no_prior/mAP_C")
    assert len(history) == 1  # unchanged metrics are not logged twice


def test_recorded_training_runs_are_written_by_the_report_once(study, tmp_path, monkeypatch):
    """train.mlflow: tables: a training records its run; the report writes it to MLflow, nests it and adds the metrics."""
    import dataclasses

    mlflow = pytest.importorskip("mlflow")
    from m3tr import tracking
    from m3tr.reports.report import replay_training_runs

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    params, paths = study
    paths = dataclasses.replace(paths, models=tmp_path / "models")
    params["tables"].update(mlflow=True, datasets=["nuscenes"])
    name = "nuscenes_maptrv2"
    out = paths.models / name
    out.mkdir(parents=True)
    run = tracking.RecordedRun(out / tracking.RECORD, "nuscenes", name, {"method": "maptrv2"}, {"train": {"lr": 0.002}})
    run.log_metrics_steps([({"train/loss": 2.0}, 1), ({"train/loss": 1.5}, 2)])
    (out / "config.json").write_text("{}")
    run.log_artifact(out / "config.json")
    run.end()
    (paths.metrics / f"{name}.json").write_text(json.dumps(fake_metrics(name, params["models"][name], None)))
    results, cfg = collect(params, paths)
    replayed = replay_training_runs(results, paths)
    assert list(replayed) == [name] and results.metrics[name]["run_id"] == replayed[name]
    parents = publish_to_mlflow(results, write_report(results, cfg, paths), paths)
    client = mlflow.tracking.MlflowClient(tracking_uri=tracking.tracking_uri())
    got = client.get_run(replayed[name])
    assert got.data.tags["mlflow.parentRunId"] in parents.values() and got.data.params["train.lr"] == "0.002"
    assert "test/evaluate/no_prior/mAP_C" in got.data.metrics
    assert [m.value for m in client.get_metric_history(got.info.run_id, "train/loss")] == [2.0, 1.5]
    assert [a.path for a in client.list_artifacts(got.info.run_id)] == ["config.json"]
    results, _ = collect(params, paths)  # the next report (the metrics still name no run) finds the same run
    assert replay_training_runs(results, paths) == replayed


def test_the_claims_open_with_a_forest_plot_and_show_the_ladder(study, tmp_path):
    import dataclasses

    from m3tr.reports.claims import comparisons
    from m3tr.reports.ladder_summary import comparison_rows

    params, paths = study
    results, _ = collect(params, paths)
    page = (write_report(results, load_cfg(params), paths).html).read_text()
    claims = page.split('<section id="claims">', 1)[1].split("</section>", 1)[0]
    assert claims.count("<img") == 2  # one forest plot per dataset, at the top of the claims
    assert "With more compute" not in _table(paths, "claims")  # no ladder: no ladder column
    rows = [{k: v for k, v in r.items() if k != "_est"} for r in comparison_rows(comparisons(results, "av2"))]
    four = [{**r, "change_from_1x": {"value": 0.01, "ci": [0.005, 0.02], "direction": "toward"}} for r in rows]
    ladder = {"dataset": "av2", "profile": "default", "reference": "1x", "rungs": [
        {"rung": r, "experiment": f"ladder-{r}", "rev": "a" * 40, "baseline": "b" * 40, "date": "2026-12-24",
         "comparisons": c, "models": {}} for r, c in (("1x", rows), ("4x", four))]}
    path = tmp_path / "ladder.json"
    path.write_text(json.dumps(ladder))
    params["tables"]["ladder"] = str(path)
    assert collect(params, paths)[0].ladder is None  # the ladder of another profile is not this study's
    ladder["profile"] = "unit"
    path.write_text(json.dumps(ladder))
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    md = _table(paths, "claims")
    assert "With more compute (ladder top rung; change from 1x)" in md and "4x: " in md and "toward (+1.0" in md
    assert "Budget ladder (reports/tables/ladder.md" in md
    assert (paths.tables / "ladder.md").read_text().startswith("# The budget ladder (av2)")
    assert any(f.section == "Budget ladder" for f in report.figures)
    assert dataclasses.replace(results, ladder=None).ladder is None


def load_cfg(params: dict):
    from m3tr.reports.report import load_config

    return load_config(Params(params))


def test_one_parameter_for_the_evaluated_split(study):
    params, _ = study
    params["predict"] = {"split": "val"}
    params["evaluate"] = {"split": "test"}
    with pytest.raises(ConfigError, match="predict.split: the predicted split is evaluate.split"):
        check(params)
    from m3tr.training.config import predict_config

    with pytest.raises(ConfigError, match=r"params:predict: unknown key\(s\) \['split'\]"):
        predict_config(Params(params))


def _set_mAP_C(paths, names, value) -> None:
    """Overwrite every scenario's mAP^C in the metrics files of ``names`` (value: name -> float), and the replicates."""
    for name in names:
        path = paths.metrics / f"{name}.json"
        metrics = json.loads(path.read_text())
        for entry in metrics["scenarios"].values():
            entry["mAP_C"] = value(name)
            if "mAP_C_prior_merged" in entry:
                entry["mAP_C_prior_merged"] = value(name)
        path.write_text(json.dumps(metrics))
        write_fake_replicates(paths, name)


def test_claims_are_decided_by_the_interval_of_the_difference(study):
    params, paths = study
    level = {"maptrv2": 0.30, "mapex": 0.40, "m3tr": 0.50, "generalist": 0.495, "generalist_naive": 0.45}
    models = params["models"]

    def key(name):
        spec = models[name]
        return spec["regime"] if spec["regime"].startswith("generalist") else spec["method"]

    def claims():
        results, cfg = collect(params, paths)
        table = write_report(results, cfg, paths).tables[0]
        assert table.key == "claims"
        return table.blocks[0]  # av2

    _set_mAP_C(paths, models, lambda name: level.get(key(name), 0.1))
    # MapTRv2 scored under a scenario (its prior elements are false positives there) is below its no_prior score
    maptrv2 = json.loads((paths.metrics / "av2_maptrv2.json").read_text())
    for scenario, entry in maptrv2["scenarios"].items():
        entry["mAP_C"] = 0.30 if scenario == "no_prior" else 0.55
        if scenario != "no_prior":  # merged with the kept prior: its re-predicted prior elements no longer count
            entry["mAP_C_prior_merged"] = 0.60
    (paths.metrics / "av2_maptrv2.json").write_text(json.dumps(maptrv2))
    write_fake_replicates(paths, "av2_maptrv2")
    block = claims()
    assert block.columns[:6] == ["Claim", "Compared (mAP^C)", "A", "B", "Δ = A − B [95% CI]", "Verdict"]
    # claims 1, 1b, 1c, 2: four scenarios and their mean; 3; 4: two comparisons
    assert len(block.rows) == 5 + 5 + 5 + 5 + 1 + 2
    assert [r[5] for r in block.rows[:5]] == ["reproduced"] * 5
    merged = block.rows[10]  # 1c: the expert (50.0) against MapTRv2 merged with the kept prior (60.0)
    assert merged[0].startswith("1c.") and merged[1] == "ego_lane_masked: M3TR expert (A) vs MapTRv2 merged with the kept prior (B)"
    assert numbers(merged[3])[0] == 60.0 and [r[5] for r in block.rows[10:15]] == ["contradicted"] * 5
    diff = replicates_of(paths, "av2_m3tr_ego_lane_masked", "ego_lane_masked") - \
        replicates_of(paths, "av2_maptrv2", "ego_lane_masked", "mAP_C_prior_merged")
    assert merged[4] == "-10.0 [{:+.1f}, {:+.1f}]".format(*(100 * np.quantile(diff, [0.025, 0.975])))
    first = block.rows[0]  # priors help, ego_lane_masked: the M3TR expert against MapTRv2 under no_prior
    assert first[1] == "ego_lane_masked: M3TR expert (A) vs MapTRv2 under no_prior (B)"
    assert numbers(first[2])[0] == 50.0 and numbers(first[3])[0] == 30.0
    diff = replicates_of(paths, "av2_m3tr_ego_lane_masked", "ego_lane_masked") - \
        replicates_of(paths, "av2_maptrv2", "no_prior")
    assert first[4] == "+20.0 [{:+.1f}, {:+.1f}]".format(*(100 * np.quantile(diff, [0.025, 0.975])))
    assert first[6:] == ["56.5", "46.5", "+10.0"]  # the paper's numbers (MapTRv2 under no_prior)
    same = block.rows[5]  # 1b: MapTRv2 on the same masked elements, 55.0 here: the expert is below it
    assert same[0].startswith("1b.") and same[1] == "ego_lane_masked: M3TR expert (A) vs MapTRv2 under the scenario (B)"
    assert numbers(same[3])[0] == 55.0 and same[6:8] == ["56.5", "–"]
    assert [r[5] for r in block.rows[15:]] == ["reproduced"] * 8
    block.rows[:] = block.rows[:5] + block.rows[15:]  # the rest of the test: claims 1, 2, 3, 4 as before
    gen = block.rows[10]
    assert gen[0].startswith("3. The generalist matches") and numbers(gen[3])[0] == 46.0  # (4 x 50 + 30) / 5
    # a generalist far below the experts neither matches them nor helps the no-prior case
    generalists = [n for n, spec in models.items() if spec["regime"] == "generalist"]
    _set_mAP_C(paths, generalists, lambda name: 0.2)
    assert [r[5] for r in claims().rows[20:]] == ["contradicted"] * 3
    # within the noise: undecided (claim 3: Δ + 1 pt around 0; claim 4: 45.2 against the naive 45.0)
    _set_mAP_C(paths, generalists, lambda name: 0.452)
    assert [r[5] for r in claims().rows[20:]] == ["undecided", "reproduced", "undecided"]
    # replicates of different draws are not paired: no interval, no decision
    meta = json.loads((paths.metrics / "av2_maptrv2.json").read_text())
    meta["bootstrap"]["digest"] = "other"
    (paths.metrics / "av2_maptrv2.json").write_text(json.dumps(meta))
    rows = claims().rows
    assert rows[0][4] == "+20.0" and rows[0][5] == "undecided" and rows[15][5] == "reproduced"
    # models that learned nothing (all 0) give no verdict rather than a spurious one
    _set_mAP_C(paths, [path.stem for path in paths.metrics.glob("*.json")], lambda name: 0.0)
    assert [r[5] for r in claims().rows] == ["n/a"] * 23


def test_check_stage_fails_with_the_message(study, tmp_path, capsys):
    import importlib.util

    from conftest import REPO

    spec = importlib.util.spec_from_file_location("check_stage", REPO / "stages" / "check.py")
    stage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(stage)
    params, _ = study
    good = tmp_path / "params.yaml"
    good.write_text(yaml.safe_dump(params))
    assert stage.main(["--params", str(good), "--out", str(tmp_path / "plan.json"), "--model-plans", str(tmp_path / "plan")]) == 0
    plan = json.loads((tmp_path / "plan.json").read_text())
    assert json.loads((tmp_path / "plan" / "av2_maptrv2.json").read_text())["name"] == "av2_maptrv2"
    assert plan["tables"]["av2_query_encoder_ablation"]["m3tr_b_smp expert of scenario ego_lane_masked on dataset av2"] == \
        "av2_m3tr_b_smp_ego_lane_masked"
    params["models"]["av2_maptrv2"]["regime"] = "oracle"
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(params))
    from m3tr.errors import run_main

    assert run_main(stage.main, ["--params", str(bad), "--out", str(tmp_path / "plan2.json"),
                                 "--model-plans", str(tmp_path / "plan2")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "oracle" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "plan2.json").exists()


def _paper_rows(ap_c: dict, ap_all: dict) -> dict:
    """A paper-results mapping with Table 1 (AP^C) and Table 5 (AP over all) rows."""
    return {
        "classes": list(CLASSES),
        "av2_map_completion": {"rows": [{"method": m, "scenario": s, "AP": ap} for (m, s), ap in ap_c.items()]},
        "av2_all_elements": {"rows": [{"method": m, "scenario": s, "AP": ap} for (m, s), ap in ap_all.items()]},
    }


def test_paper_implied_masked_shares_by_hand():
    from m3tr.reports.masked_shares import paper_implied_masked_shares

    paper = _paper_rows(
        {("m3tr_expert", "ego_lane_masked"): [50.0, 60.0, 58.0, 40.0, None]},
        {("m3tr_expert", "ego_lane_masked"): [90.0, 80.0, 96.0, 88.0, 70.0],
         ("m3tr_expert", "boundaries_only"): [1.0, 1.0, 98.0, 1.0, 1.0],
         ("m3tr_expert", "centerlines_only"): [1.0, 1.0, 1.0, 96.0, 1.0]},
    )
    shares = paper_implied_masked_shares(paper)["ego_lane_masked"]
    # dividers: ceiling 100 -> (100 - AP_all) / (100 - AP^C)
    assert shares["divider_dashed"]["m3tr_expert"] == pytest.approx(10 / 50)
    assert shares["divider_solid"]["m3tr_expert"] == pytest.approx(20 / 40)
    # boundary / centerline: the ceiling is the AP over all elements with the whole class in the prior
    assert shares["boundary"]["m3tr_expert"] == pytest.approx((98 - 96) / (98 - 58))
    assert shares["centerline"]["m3tr_expert"] == pytest.approx((96 - 88) / (96 - 40))
    assert "ped_crossing" not in shares  # no AP^C: nothing to derive
    assert "mapex_expert" not in shares["boundary"]


def test_paper_implied_masked_shares_of_the_published_tables():
    if not PAPER_RESULTS.is_file():
        pytest.skip(f"paper results not available at {PAPER_RESULTS}")
    from m3tr.reports.masked_shares import measured_masked_shares, paper_implied_masked_shares, shares_markdown

    paper = yaml.safe_load(PAPER_RESULTS.read_text())
    shares = paper_implied_masked_shares(paper)
    # M3TR expert, boundaries: (99.9 - 97.1) / (99.9 - 56.3) and (99.9 - 94.7) / (99.9 - 57.0)
    assert shares["ego_lane_masked"]["boundary"]["m3tr_expert"] == pytest.approx(2.8 / 43.6)
    assert shares["ego_road_masked"]["boundary"]["m3tr_expert"] == pytest.approx(5.2 / 42.9)
    report = {"scenarios": {"ego_lane_masked": {"classes": {
        c: {"in_prior": 3, "masked": 1} if c == "boundary" else {"in_prior": 0, "masked": 0} for c in CLASSES}}}}
    measured = measured_masked_shares(report)
    assert measured == {"ego_lane_masked": {c: (0.25 if c == "boundary" else None) for c in CLASSES}}
    md = shares_markdown({"toy": measured}, paper)
    assert "| ego_lane_masked | toy | – | – | 25.0 | – | – |" in md
    assert "| ego_lane_masked | paper (implied, 3 methods) |" in md and "| ego_road_masked | toy |" not in md


def _png_size(path: Path) -> tuple[int, int]:
    from PIL import Image

    with Image.open(path) as image:
        return image.size


def test_training_figure_shows_validation_against_optimizer_steps_per_model(study, tmp_path, monkeypatch):
    pytest.importorskip("mlflow")
    from m3tr import tracking
    from m3tr.reports import figures as F
    from m3tr.reports.report import training_figures

    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"sqlite:///{tmp_path / 'mlflow.db'}")
    params, paths = study
    params["tables"]["datasets"] = ["nuscenes"]
    names = [n for n, spec in params["models"].items() if spec["dataset"] == "nuscenes"]
    for name in names:
        run = tracking.start_run("nuscenes", name)
        for step in range(1, 7):  # as the trainer logs: losses per step, validation per epoch at its last step
            run.log_metrics({"train/loss": 10.0 / step}, step=step)
        for step, value in ((3, 10.0), (6, 20.0)):  # percent, as the trainer logs AP and mAP
            run.log_metrics({"val/mAP_C": value, "val/mAP": value + 5.0, "train/epoch": step / 3}, step=step)
        run.end()
        (paths.metrics / f"{name}.json").write_text(json.dumps(fake_metrics(name, params["models"][name], run.run_id)))
    results, _ = collect(params, paths)
    seen = {}
    plot = F.plot_training_curves

    def spy(histories, title, path, val_keys=None):
        seen.update(histories=histories, val_keys=val_keys)
        return plot(histories, title, path, val_keys)

    monkeypatch.setattr(F, "plot_training_curves", spy)
    figures = training_figures(results, tmp_path / "figures")
    assert len(figures) == 1 and "optimizer steps" in figures[0].caption
    assert set(seen["histories"]) == set(names)  # one panel per model
    assert seen["val_keys"]["nuscenes_maptrv2"] == "val/mAP"  # no prior: mAP
    assert seen["val_keys"]["nuscenes_m3tr_generalist"] == "val/mAP_C"
    assert [s for s, _ in seen["histories"]["nuscenes_m3tr_generalist"]["val/mAP_C"]] == [3, 6]
    width, height = _png_size(figures[0].path)
    assert width >= 4 * 300 and height >= 2 * 200  # 7 models: two rows of four panels


def test_qualitative_panels_are_large_enough_to_read(tmp_path):
    from m3tr.reports.figures import bev_panel_size_in, plot_qualitative

    assert bev_panel_size_in((-30.0, 30.0, -15.0, 15.0)) == pytest.approx((2.8, 5.6))
    width_in, height_in = bev_panel_size_in((-50.0, 50.0, -10.0, 10.0))  # long and narrow: capped height
    assert height_in == pytest.approx(6.5) and width_in == pytest.approx(1.3)
    element = {"cls": "boundary", "points": [[-25.0, 5.0, 0.0], [25.0, 5.0, 0.0]], "closed": False}
    panels = [{"scenario": s, "views": [[element], None, [element], [element]], "background": [element]}
              for s in ("ego_lane_masked", "boundaries_only")]
    path = plot_qualitative(panels, (-30.0, 30.0, -12.0, 12.0), "sample", tmp_path / "q.png")
    width, height = _png_size(path)
    assert width >= 4 * 280 and height >= 2 * 550  # each BEV panel about 300 px wide, 2.5 times as tall


def _dvc_rev(rev: str, name: str | None, seed: int | None, model_seed: int | None, value: float | None) -> dict:
    """One revision as 'dvc exp show --json' writes it (DVC 3)."""
    params = {"train": {"seed": seed}, "models": {"expert": {"train": {} if model_seed is None else {"seed": model_seed}}}}
    metrics = {} if value is None else {"metrics/expert.json": {"data": {"scenarios": {"ego_lane_masked": {
        "mAP_C": value, "mAP_C_ci": {"lo": value - 0.02, "hi": value + 0.02}}}}}}
    return {"rev": rev, "name": name, "data": {"rev": rev, "params": {"params.yaml": {"data": params}}, "metrics": metrics}}


def test_seed_spread_from_dvc_experiments(tmp_path, capsys):
    from m3tr.cli import main
    from m3tr.errors import InputError
    from m3tr.reports.seeds import experiments_from_dvc_json, seed_spread

    baseline = _dvc_rev("c0ffee", "main", 0, None, 0.30)
    baseline["experiments"] = [{"revs": [_dvc_rev("aaa", "seed-1", 0, 1, 0.33)], "name": "seed-1"},
                               {"revs": [_dvc_rev("bbb", "seed-2", 0, 2, 0.36)], "name": "seed-2"},
                               {"revs": [_dvc_rev("ccc", "other", 0, None, None)], "name": "other"}]
    data = [_dvc_rev("workspace", None, 0, 2, 0.36), baseline]  # the workspace repeats the last experiment
    spread = seed_spread(experiments_from_dvc_json(data), "expert")
    assert [(r.experiment, r.seed) for r in spread.runs] == [("main", 0), ("seed-1", 1), ("seed-2", 2)]
    assert spread.mean == pytest.approx(0.33) and spread.std == pytest.approx(0.03)
    assert (spread.low, spread.high) == (0.30, 0.36) and spread.half_width == pytest.approx(0.02)
    assert len(seed_spread(experiments_from_dvc_json(data, include_workspace=True), "expert").runs) == 4
    with pytest.raises(InputError, match="no experiment has metrics/nobody.json"):
        seed_spread(experiments_from_dvc_json(data), "nobody")
    with pytest.raises(InputError, match="no results for scenario 'no_prior'"):
        seed_spread(experiments_from_dvc_json(data), "expert", "no_prior")
    path = tmp_path / "exp.json"
    path.write_text(json.dumps(data))
    capsys.readouterr()
    assert main(["seeds", "--model", "nobody", "--exp-json", str(path)]) == 2  # the one error path
    assert capsys.readouterr().err == "error: no experiment has metrics/nobody.json; check --model (a key of the models: section)\n"
    assert main(["seeds", "--model", "expert", "--exp-json", str(path)]) == 0
    out = capsys.readouterr().out
    assert "seed-2" in out and "36.0 [34.0, 38.0]" in out
    assert "standard deviation over seeds 3.0" in out and "half-width of the bootstrap intervals 2.0" in out


def test_missing_bootstrap_replicates_name_the_file_and_the_stage(tmp_path):
    from m3tr.errors import MissingFileError
    from m3tr.reports.report import ReportPaths, load_replicates

    paths = ReportPaths(metrics=tmp_path / "metrics", bootstrap=tmp_path / "bootstrap")
    assert load_replicates(paths, {"m": {"bootstrap": None}}) == {}  # no draws: nothing to read
    with pytest.raises(MissingFileError, match=r"bootstrap/m.parquet: bootstrap replicates of model 'm' not found, "
                                              r"but .*metrics/m.json names bootstrap draws \(run dvc repro model@m\)"):
        load_replicates(paths, {"m": {"bootstrap": {"digest": "d", "ci_level": 0.95}}})


def test_the_notes_say_how_many_samples_each_scenario_evaluates(study):
    params, paths = study
    maptrv2 = json.loads((paths.metrics / "av2_maptrv2.json").read_text())
    for scenario, entry in maptrv2["scenarios"].items():
        entry["counts"] = {"samples": 231 if scenario.startswith("ego_") else 240}
    (paths.metrics / "av2_maptrv2.json").write_text(json.dumps(maptrv2))
    results, cfg = collect(params, paths)
    report = write_report(results, cfg, paths)
    claims = next(t for t in report.tables if t.key == "claims").blocks[0]
    line = next(n for n in claims.notes if n.startswith("Evaluated samples per scenario"))
    assert "no_prior 240" in line and "ego_lane_masked 231 (9 without it defined)" in line
    assert "boundaries_only 240," in line or line.endswith("boundaries_only 240")
    assert any(n.startswith("Training: ") for n in claims.notes)  # the budget the claims decided at
