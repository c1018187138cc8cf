"""The report stage, end to end: stage outputs in, tables / figures / HTML / MLflow out.

:func:`collect_results` reads the metrics files of the study's models, the paper's numbers
(if the file exists) and the label features; :func:`write_report` writes
``reports/tables/*.md|.tex``, ``reports/figures/study/*.png`` and the self-contained
``reports/index.html``; :func:`publish_to_mlflow` logs the evaluation metrics into the
training runs they evaluate and groups the runs under a parent run.

**The parent run.** A parent created before training (and handed to the train stages)
would be a dependency of every train stage: a new parent id would re-run the whole study
on every ``dvc repro``. Instead the parent is created *lazily, at the end*, by the report
stage, which runs exactly when something changed. It gets one run per MLflow experiment the
study's training runs live in (MLflow nests runs only within one experiment), tagged
``m3tr.role=study``, ``m3tr.study_id`` (shared by the parents of one report), the git
commit, the DVC experiment name and the profile; the tables are its artifacts. Every
training run of the study that has no parent yet — the runs trained by this
``dvc repro`` / ``dvc exp run`` — is nested under it (``mlflow.parentRunId``); runs reused
from the DVC cache stay under the study that trained them, and the parent records every
run id it reports in its tables and in the ``m3tr.runs`` tag.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from m3tr.config import Params, from_dict
from m3tr.constants import CLASSES
from m3tr.errors import ConfigError, InputError, MissingFileError
from m3tr.formatting import percent_metrics
from m3tr.io import atomic_dir, read_json, write_text
from m3tr.reports import figures as F
from m3tr.reports.changes import changes_section
from m3tr.reports.completion import completion_section
from m3tr.reports.config import TablesConfig
from m3tr.reports.html import Figure, render_report
from m3tr.reports.labels import label_features
from m3tr.reports.render import Table, to_latex, to_markdown
from m3tr.reports.results import Replicates, StudyResults
from m3tr.reports.tables import build_tables
from m3tr.study import EVAL_SCENARIOS, Plan, Role, read_plan, resolve_roles, table_roles

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReportPaths:
    """Where the report stage reads and writes (relative to the repository root).

    Attributes:
        plan: the study plan the ``check`` stage wrote (``reports/study_plan.json``).
        metrics: ``metrics/<model>.json`` directory.
        bootstrap: ``bootstrap/<model>.parquet`` directory (bootstrap replicates).
        labels: ``data/labels`` (one directory per dataset).
        split: ``data/split`` (one directory per dataset).
        scenarios: ``data/scenarios`` (one directory per dataset).
        predictions: ``predictions`` (one entry per model).
        split_figures: ``reports/figures/split`` (the split stage's ``<dataset>/`` folders).
        tables: output folder of the tables.
        figures: output folder of the report's figures.
        html: output HTML file.
    """

    plan: Path = Path("reports/study_plan.json")
    metrics: Path = Path("metrics")
    bootstrap: Path = Path("bootstrap")
    labels: Path = Path("data/labels")
    split: Path = Path("data/split")
    scenarios: Path = Path("data/scenarios")
    predictions: Path = Path("predictions")
    split_figures: Path = Path("reports/figures/split")
    tables: Path = Path("reports/tables")
    figures: Path = Path("reports/figures/study")
    html: Path = Path("reports/index.html")
    models: Path = Path("models")

    @classmethod
    def under(cls, plan: Path, metrics: Path, bootstrap: Path, data: Path, predictions: Path, reports: Path,
              models: Path = Path("models")) -> ReportPaths:
        """The layout of the DVC graph below its folders: ``data/{labels,split,scenarios}``,
        ``reports/figures/split`` (the split stage's), ``reports/{tables,figures/study,index.html}``."""
        return cls(plan=plan, metrics=metrics, bootstrap=bootstrap, labels=data / "labels", split=data / "split",
                   scenarios=data / "scenarios", predictions=predictions, split_figures=reports / "figures" / "split",
                   tables=reports / "tables", figures=reports / "figures" / "study", html=reports / "index.html",
                   models=models)


@dataclass
class Report:
    """What :func:`write_report` produced."""

    tables: list[Table]
    figures: list[Figure] = field(default_factory=list)
    html: Path | None = None
    parent_runs: dict[str, str] = field(default_factory=dict)


# ---------------------------------------------------------------------------- inputs


def load_config(params: Params) -> TablesConfig:
    """The ``tables:`` section (absent: the defaults), parsed strictly (once)."""
    return params.parsed((TablesConfig, "tables"),
                         lambda: from_dict(TablesConfig, params.get("tables") or {}, f"{params.where}:tables"))


def load_paper(path: str | Path) -> dict[str, Any] | None:
    """The paper's numbers, or ``None`` (logged) when the file does not exist."""
    path = Path(path)
    if not path.is_file():
        log.info("paper results %s not found: the tables show our numbers only", path)
        return None
    data = yaml.safe_load(path.read_text())
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of paper tables, got {type(data).__name__}")
    return data


def reported_models(plan: Plan, datasets: list[str] | tuple[str, ...]) -> list[str]:
    """Names of the models the tables of ``datasets`` read, in plan order."""
    needed: set[str] = set()
    for ds in datasets:
        for roles in table_roles(ds, plan.kind(ds)).values():
            needed.update(m.name for m in resolve_roles(plan, roles).values())
    # the generalists' other scenarios and the figures read nothing beyond these
    return [name for name in plan.models if name in needed]


def load_metrics(paths: ReportPaths, names: list[str]) -> dict[str, dict[str, Any]]:
    """``{name: metrics mapping}``; a missing or malformed file raises naming it."""
    out = {}
    for name in names:
        path = paths.metrics / f"{name}.json"
        data = read_json(path, f"metrics of model {name!r} not found (run dvc repro model@{name})")
        if not isinstance(data.get("scenarios"), dict):
            raise InputError(f"{path}: key 'scenarios' missing or not a mapping (metrics file contract)")
        out[name] = data
    return out


def load_replicates(paths: ReportPaths, metrics: dict[str, dict[str, Any]]) -> dict[str, Replicates]:
    """The bootstrap replicates of every model whose metrics file names bootstrap draws.

    Raises:
        MissingFileError: a metrics file names draws but ``bootstrap/<model>.parquet`` is missing.
    """
    from m3tr.evaluation.bootstrap import read_replicates

    out = {}
    for name, data in metrics.items():
        boot = data.get("bootstrap")
        if not boot:
            continue
        path = paths.bootstrap / f"{name}.parquet"
        if not path.is_file():
            raise MissingFileError(
                f"{path}: bootstrap replicates of model {name!r} not found, but {paths.metrics / (name + '.json')} "
                f"names bootstrap draws (run dvc repro model@{name})"
            )
        out[name] = Replicates(read_replicates(path), str(boot["digest"]), float(boot["ci_level"]))
    return out


def collect_results(params: Params, paths: ReportPaths = ReportPaths()) -> tuple[StudyResults, TablesConfig]:
    """Everything the tables need, read from the stage outputs.

    The plan (which model plays which row, their datasets) is the one the ``check`` stage
    wrote (``paths.plan``; :func:`m3tr.study.check_study`); what each training did (epochs,
    steps, the base's steps, its sensors) comes from the ``training`` entry of its metrics
    file, which the evaluate stage copies from the run's ``run.json``.

    Raises:
        ConfigError: the plan was checked for other report datasets than ``tables.datasets``.
        FileNotFoundError: the plan or the metrics file of a reported model is missing.
    """
    cfg = load_config(params)
    plan = read_plan(paths.plan, cfg.datasets)
    names = reported_models(plan, cfg.datasets)
    metrics = load_metrics(paths, names)
    labels = {}
    for ds in cfg.datasets:
        feats = label_features(paths.labels / ds, paths.split / ds)
        if feats is not None:
            labels[ds] = feats
    from m3tr.reports.ladder_summary import read_ladder

    results = StudyResults(plan, metrics, tuple(cfg.datasets), cfg.profile, load_paper(cfg.paper_results), labels,
                           load_replicates(paths, metrics), read_ladder(cfg.ladder, profile=cfg.profile))
    return results, cfg


# ---------------------------------------------------------------------------- figures


def _read_predictions(root: Path, model: str):
    """A model's prediction rows to draw: the ``argmax`` decoding (one element per query)."""
    import pyarrow as pa

    from m3tr.constants import Decoding
    from m3tr.schema import read_table, rows_of_decoding

    path = root / model
    files = sorted(path.glob("*.parquet")) if path.is_dir() else [p for p in (root / f"{model}.parquet",) if p.is_file()]
    if not files:
        return None
    return pa.concat_tables([rows_of_decoding(read_table(f, "predictions"), Decoding.ARGMAX) for f in files])


def _elements(table, score_threshold: float | None = None) -> list[dict[str, Any]]:
    rows = table.to_pylist()
    if score_threshold is not None:
        rows = [r for r in rows if r["score"] >= score_threshold]
    return [{"cls": r["cls"], "points": r["points"], "closed": bool(r.get("closed", False))} for r in rows]


def qualitative_figure(results: StudyResults, cfg: TablesConfig, paths: ReportPaths, out: Path) -> Figure | None:
    """The paper-style qualitative grid for one sample (prior, expert, generalist, GT per scenario)."""
    import pyarrow.compute as pc

    from m3tr.schema import read_table

    q = cfg.qualitative
    ds = q.dataset
    if ds not in results.datasets:
        log.info("qualitative figure: dataset %s not reported; skipped", ds)
        return None
    plan = results.plan
    inst_path = paths.labels / ds / "instances.parquet"
    scen_path = paths.scenarios / ds / "scenarios.parquet"
    if not inst_path.is_file() or not scen_path.is_file():
        log.info("qualitative figure: %s or %s missing; skipped", inst_path, scen_path)
        return None
    generalist = resolve_roles(plan, [Role(ds, "m3tr", "generalist")])[Role(ds, "m3tr", "generalist")]
    gen_pred = _read_predictions(paths.predictions, generalist.name)
    if gen_pred is None or gen_pred.num_rows == 0:
        log.info("qualitative figure: no predictions of %s; skipped", generalist.name)
        return None
    instances = read_table(inst_path, "instances")
    sample_id = q.sample_id if q.sample_id is not None else _richest_sample(instances, gen_pred)
    if sample_id is None:
        return None
    gt = instances.filter(pc.equal(instances["sample_id"], sample_id))
    if gt.num_rows == 0:
        raise ConfigError(f"params.yaml:tables.qualitative.sample_id: sample {sample_id!r} has no instances in {inst_path}")
    gt_rows = gt.to_pylist()
    gt_elems = [{"cls": r["cls"], "points": r["points"], "closed": r["closed"]} for r in gt_rows]
    panels = _qualitative_panels(results, q, paths, read_table(scen_path, "scenarios"), sample_id, gt_rows, gt_elems,
                                 gen_pred)
    if not panels:
        return None
    extent = _extent(gt_elems)
    background = _hd_map_background(paths, ds, sample_id, extent) if plan.kind(ds) == "av2" else None
    if background is not None:
        for panel in panels:
            panel["background"] = background
    path = F.plot_qualitative(panels, extent, f"{ds}: sample {sample_id} (predictions with score >= {q.score_threshold})",
                              out / f"qualitative_{ds}.png",
                              ("prior", "M3TR expert", "M3TR generalist", "ground truth"))
    return Figure(f"Qualitative results on {plan.dataset_label(ds)}, sample {sample_id}: map prior, the M3TR expert of the "
                  f"scenario, the M3TR generalist and the ground truth, per scenario (BEV, x forward = up).", path,
                  "Qualitative results")


def _richest_sample(instances, predictions) -> str | None:
    """The predicted sample with the most ground-truth elements (ties: the first by id), or ``None``."""
    import polars as pl

    predicted = set(predictions.column("sample_id").to_pylist())
    counts = (
        pl.from_arrow(instances.select(["sample_id"])).filter(pl.col("sample_id").is_in(list(predicted)))
        .group_by("sample_id").len().sort(["len", "sample_id"], descending=[True, False])
    )
    return counts["sample_id"][0] if counts.height else None


def _qualitative_panels(results: StudyResults, q, paths: ReportPaths, scenarios, sample_id: str, gt_rows: list[dict],
                        gt_elems: list[dict], gen_pred) -> list[dict]:
    """One panel per shown scenario defined for the sample: its prior, the M3TR expert of the
    scenario (where the layout evaluates it), the generalist and the ground truth."""
    import pyarrow.compute as pc

    ds = q.dataset
    kind_scenarios = EVAL_SCENARIOS.get(results.plan.kind(ds), ())
    panels = []
    for s in q.scenarios:
        sc = scenarios.filter(pc.and_(pc.equal(scenarios["sample_id"], sample_id), pc.equal(scenarios["scenario"], s)))
        in_prior = {r["instance_id"]: r["in_prior"] for r in sc.to_pylist()}
        if not in_prior:
            continue
        prior = [e for e, r in zip(gt_elems, gt_rows) if in_prior.get(r["instance_id"], False)]
        expert_view = None
        if s in kind_scenarios:
            role = Role(ds, "m3tr", "expert", s)
            expert = resolve_roles(results.plan, [role])[role]
            pred = _read_predictions(paths.predictions, expert.name)
            if pred is not None:
                sel = pred.filter(pc.and_(pc.equal(pred["sample_id"], sample_id), pc.equal(pred["scenario"], s)))
                expert_view = _elements(sel, q.score_threshold)
        sel = gen_pred.filter(pc.and_(pc.equal(gen_pred["sample_id"], sample_id), pc.equal(gen_pred["scenario"], s)))
        gen_view = _elements(sel, q.score_threshold) if sel.num_rows else None
        panels.append({"scenario": s, "views": [prior, expert_view, gen_view, gt_elems], "background": gt_elems})
    return panels


def _hd_map_background(paths: ReportPaths, dataset: str, sample_id: str, extent: tuple[float, float, float, float]):
    """A function drawing the sample's HD map (AV2 layout, :func:`m3tr.viz.plot_static_map`), or ``None``."""
    import pyarrow.compute as pc

    from m3tr.schema import read_table

    try:
        from m3tr.viz import load_sample, plot_static_map
    except ImportError:
        return None
    samples = read_table(paths.labels / dataset / "samples.parquet", "samples")
    rows = samples.filter(pc.equal(samples["sample_id"], sample_id)).to_pylist()
    if not rows:
        return None
    row = rows[0]
    log_dir = Path(row["dataset_root"]) / Path(row["lidar_path"]).parents[2]
    try:
        view = load_sample(log_dir, timestamp_ns=int(row["timestamp_ns"]))
    except Exception as err:  # a log the map reader cannot open: fall back to the grey elements
        log.info("qualitative figure: no HD map background for %s (%s)", sample_id, err)
        return None
    x0, x1, y0, y1 = extent
    range_m = (max(abs(x0), abs(x1)), max(abs(y0), abs(y1)))
    return lambda ax: plot_static_map(ax, view.static_map, view.city_SE3_ego, range_m=range_m, centerlines=False)


def _extent(elements: list[dict[str, Any]]) -> tuple[float, float, float, float]:
    import numpy as np

    pts = np.concatenate([np.asarray(e["points"], dtype=float)[:, :2] for e in elements]) if elements else np.zeros((1, 2))
    x0, y0 = np.floor(pts.min(axis=0)) - 1.0
    x1, y1 = np.ceil(pts.max(axis=0)) + 1.0
    return float(x0), float(x1), float(y0), float(y1)


def pr_figures(results: StudyResults, out: Path) -> list[Figure]:
    """Precision-recall curves (AP^C) of MapTRv2, the experts and the generalist, per dataset."""
    figs = []
    for ds in results.datasets:
        scenarios = EVAL_SCENARIOS.get(results.plan.kind(ds), ())
        if not scenarios:
            continue
        s = scenarios[0]
        roles = {
            "MapTRv2": Role(ds, "maptrv2", "no_prior"),
            "MapEX expert": Role(ds, "mapex", "expert", s),
            "M3TR expert": Role(ds, "m3tr", "expert", s),
            "M3TR generalist": Role(ds, "m3tr", "generalist"),
        }
        assigned = resolve_roles(results.plan, list(roles.values()))
        series = {label: F.find_pr_curves(results.metrics.get(assigned[r].name, {}), s, "AP_C") for label, r in roles.items()}
        path = F.plot_pr_curves(series, f"{ds}: precision-recall (AP$^C$), scenario {s}", out / f"pr_{ds}_{s}.png")
        if path is not None:
            figs.append(Figure(f"Precision-recall curves of the completion AP (elements missing from the prior), {ds}, "
                               f"scenario {s}.", path, "Precision-recall curves"))
        else:
            log.info("no stored precision-recall curves for %s; figure skipped", ds)
    return figs


def training_figures(results: StudyResults, out: Path) -> list[Figure]:
    """Per model, validation mAP^C (mAP without a prior) and training loss against optimizer steps (MLflow)."""
    from m3tr import tracking

    figs = []
    for ds in results.datasets:
        histories: dict[str, dict[str, list[tuple[int, float]]]] = {}
        val_keys: dict[str, str] = {}
        for name, model in results.plan.models.items():
            if model.dataset != ds or name not in results.metrics:
                continue
            run_id = results.metrics[name].get("run_id")
            info = tracking.run_info(run_id) if run_id else None
            if info is None:
                continue
            keys = [k for k in info["metrics"] if k in ("train/loss", "val/mAP_C", "val/mAP")]
            histories[name] = {k: tracking.metric_history(run_id, k) for k in keys}
            val_keys[name] = "val/mAP" if model.regime == "no_prior" else "val/mAP_C"
        path = F.plot_training_curves(histories, f"{ds}: learning curves (MLflow)", out / f"training_{ds}.png", val_keys)
        if path is not None:
            figs.append(Figure(
                f"Learning curves of every {ds} model: validation mAP^C on the per-epoch validation subset "
                f"(mAP for models without a prior; the last value written at the end) and the training loss, "
                f"against optimizer steps (MLflow metric histories).", path, "Training curves"))
    return figs


def claims_figures(results: StudyResults, out: Path) -> list[Figure]:
    """Per dataset, the forest plot that opens the claims (each comparison's Δ and interval, the
    paper's Δ, and the budget ladder's rungs where it exists), then the ladder's own figure."""
    from m3tr.reports.claims import comparisons
    from m3tr.reports.ladder_summary import comparison_rows, plot_forest, plot_ladder

    figs = []
    ladder = results.ladder
    for ds in results.datasets:
        if results.plan.kind(ds) not in EVAL_SCENARIOS:
            continue
        series = [("this study", comparison_rows(comparisons(results, ds)))]
        if ladder is not None and ladder.get("dataset") == ds:
            series += [(f"ladder {r['rung']}", r["comparisons"]) for r in ladder["rungs"]]
        path = plot_forest(series, f"{ds}: the claims, Δ = A − B", out / f"claims_{ds}.png")
        figs.append(Figure(
            f"{ds}: each claim's difference Δ = A − B in mAP^C (percentage points) with its 95 % paired bootstrap "
            "interval, the paper's Δ as a cross" + (", and the budget ladder's rungs (reports/tables/ladder.md)"
                                                     if len(series) > 1 else "") + ". Right of 0: the claim's side.",
            path, "Claims", opens="claims"))
    if ladder is not None:
        path = plot_ladder(ladder, out / "ladder.png")
        figs.append(Figure(f"The budget ladder ({ladder['dataset']}): each claim per training budget, and each claim "
                           "model's mAP^C per rung (reports/tables/ladder.md).", path, "Budget ladder"))
    return figs


def split_figures(results: StudyResults, paths: ReportPaths) -> list[Figure]:
    """The split stage's maps (``reports/figures/split/<dataset>/*.png``)."""
    figs = []
    for ds in results.datasets:
        for png in sorted((paths.split_figures / ds).glob("*.png")):
            figs.append(Figure(f"Split of {ds}: {png.stem} (original split vs the geographic split used).", png, "Split maps"))
    return figs


# ---------------------------------------------------------------------------- outputs


def write_tables(tables: list[Table], directory: Path) -> None:
    """``<key>.md`` and ``<key>.tex`` per table into ``directory`` (replaced as a whole)."""
    with atomic_dir(directory) as tmp:
        for t in tables:
            (tmp / f"{t.key}.md").write_text(to_markdown(t))
            (tmp / f"{t.key}.tex").write_text(to_latex(t))


def report_meta(results: StudyResults, cfg: TablesConfig) -> list[str]:
    from m3tr import tracking

    meta = [
        f"Profile: {results.profile}; datasets: " + ", ".join(results.plan.dataset_label(d) for d in results.datasets),
        f"Git commit: {tracking.git_commit() or 'not committed'}; DVC experiment: {os.environ.get('DVC_EXP_NAME') or 'workspace'}",
        f"Paper numbers: {'from ' + cfg.paper_results if results.paper else 'not available (' + cfg.paper_results + ' absent)'}",
        f"Generated {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; MLflow: mlflow ui --backend-store-uri sqlite:///mlflow.db",
    ]
    return meta


def write_report(results: StudyResults, cfg: TablesConfig, paths: ReportPaths = ReportPaths()) -> Report:
    """Write the tables, figures and HTML report; returns what was written."""
    tables = build_tables(results)
    completion_table, completion_figures = completion_section(paths.metrics / "completion")
    if completion_table is not None:
        tables.append(completion_table)
    changes_table, changes_figures = changes_section(paths.metrics / "changes")
    if changes_table is not None:
        tables.append(changes_table)
    write_tables(tables, paths.tables)
    if results.ladder is not None:
        from m3tr.reports.ladder_summary import ladder_markdown

        write_text(paths.tables / "ladder.md", ladder_markdown(results.ladder))
    figures: list[Figure] = []
    with atomic_dir(paths.figures) as tmp:
        figures += claims_figures(results, tmp)
        figures += pr_figures(results, tmp)
        if cfg.mlflow:
            figures += training_figures(results, tmp)
        qual = qualitative_figure(results, cfg, paths, tmp)
        if qual is not None:
            figures.append(qual)
        names = [f.path.name for f in figures]
    figures = [dataclasses.replace(f, path=paths.figures / n) for f, n in zip(figures, names)]
    figures += split_figures(results, paths)
    figures += completion_figures
    figures += changes_figures
    write_text(paths.html, render_report("m3tr study: HD map completion", report_meta(results, cfg), tables, figures))
    log.info("wrote %d tables to %s, %d figures, %s", len(tables), paths.tables, len(figures), paths.html)
    return Report(tables, figures, paths.html)


# ---------------------------------------------------------------------------- MLflow


def evaluation_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """A metrics file as flat MLflow metrics ``<split>/evaluate/<scenario>/mAP_C``, ``.../AP_C/<cls>``, ...,
    in percent (the metrics file's fractions x 100: MLflow shows what the tables show).

    The ``evaluate`` level keeps the final evaluation apart from the per-epoch validation
    curves the trainer logs as ``val/<scenario>/mAP_C``. Bootstrap intervals are logged as
    ``.../mAP_C_ci_lo`` and ``.../mAP_C_ci_hi``.
    """
    split = metrics.get("split") or "eval"
    out: dict[str, float] = {}
    for scenario, entry in (metrics.get("scenarios") or {}).items():
        for name in ("mAP_C", "mAP"):
            if entry.get(name) is not None:
                out[f"{split}/evaluate/{scenario}/{name}"] = float(entry[name])
            ci = entry.get(f"{name}_ci")
            if ci is not None:
                out[f"{split}/evaluate/{scenario}/{name}_ci_lo"] = float(ci["lo"])
                out[f"{split}/evaluate/{scenario}/{name}_ci_hi"] = float(ci["hi"])
        for name in ("AP_C", "AP"):
            for cls in CLASSES:
                value = (entry.get(name) or {}).get(cls)
                if value is not None:
                    out[f"{split}/evaluate/{scenario}/{name}/{cls}"] = float(value)
    return percent_metrics(out)


def replay_training_runs(results: StudyResults, paths: ReportPaths = ReportPaths()) -> dict[str, str]:
    """The MLflow runs of the trainings recorded instead of tracked live (``train.mlflow: tables``).

    Every reported model whose metrics name no run and whose ``models/<model>/`` holds a
    recorded run (:data:`m3tr.tracking.RECORD`), and every base with one, is written to MLflow
    (:func:`m3tr.tracking.replay`: once; a record replayed before is found again). The models'
    run ids are set in ``results.metrics`` (in memory), so the learning curves and
    :func:`publish_to_mlflow` see the runs as they see live ones.

    Returns:
        ``{model name or base/<dataset>: run id}`` of the replayed records.
    """
    from m3tr import tracking

    out = {}
    for name, metrics in results.metrics.items():
        record = paths.models / name / tracking.RECORD
        if metrics.get("run_id") or not record.is_file():
            continue
        metrics["run_id"] = out[name] = tracking.replay(record)
    for ds in results.datasets:
        record = paths.models / "base" / ds / tracking.RECORD
        if record.is_file():
            out[f"base/{ds}"] = tracking.replay(record)
    if out:
        log.info("MLflow: %d recorded training runs written (%s)", len(out), ", ".join(out))
    return out


def publish_to_mlflow(results: StudyResults, report: Report, paths: ReportPaths = ReportPaths()) -> dict[str, str]:
    """Log evaluation metrics into the training runs, create the parent run(s), attach the tables.

    Returns:
        ``{experiment id: parent run id}``.
    """
    from m3tr import tracking

    study_id = uuid.uuid4().hex[:12]
    by_experiment: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for name, metrics in results.metrics.items():
        run_id = metrics.get("run_id")
        info = tracking.run_info(run_id) if run_id else None
        if info is None:
            log.warning("model %s: MLflow run %r not found; its metrics are not logged to MLflow", name, run_id)
            continue
        flat = evaluation_metrics(metrics)
        new = {k: v for k, v in flat.items() if info["metrics"].get(tracking.mlflow_key(k)) != v}
        if new:
            tracking.log_metrics_to_run(run_id, new)
        by_experiment.setdefault(info["experiment_id"], []).append((name, info))
    label = os.environ.get("DVC_EXP_NAME") or "workspace"
    parents: dict[str, str] = {}
    for exp_id, members in by_experiment.items():
        datasets = sorted({results.plan.models[n].dataset for n, _ in members})
        parent = tracking.start_run_in_experiment(
            exp_id, f"study {label} {time.strftime('%Y-%m-%d %H:%M:%S', time.gmtime())}",
            {"m3tr.role": "study", "m3tr.study_id": study_id, "profile": results.profile, "dataset": ",".join(datasets),
             "m3tr.runs": ",".join(f"{n}={i['run_id']}" for n, i in members)[:5000]},
        )
        parents[exp_id] = parent.run_id
        adopted = []
        for name, info in members:
            if "mlflow.parentRunId" not in info["tags"]:
                tracking.set_run_tags(info["run_id"], {"mlflow.parentRunId": parent.run_id, "m3tr.study_id": study_id})
                adopted.append(name)
        headline = {}
        for name, _ in members:
            for scenario, entry in results.metrics[name]["scenarios"].items():
                if entry.get("mAP_C") is not None:
                    headline[f"{name}/{scenario}/mAP_C"] = entry["mAP_C"]
        headline = percent_metrics(headline)
        parent.log_params({"models": ",".join(n for n, _ in members), "adopted": ",".join(adopted) or "none"})
        parent.log_metrics(headline)
        tracking.log_artifacts(parent.run_id, paths.tables, "tables")
        if report.html is not None and Path(report.html).is_file():
            parent.log_artifact(report.html, "report")
        for table in report.tables:
            for i, block in enumerate(b for b in table.blocks if b.source == "ours" and len(b.columns) > 1):
                tracking.log_table(parent.run_id, block.as_columns(), f"tables/{table.key}_{i}.json")
        parent.end()
        log.info("MLflow parent run %s in experiment %s: %d model runs, %d nested now", parent.run_id, exp_id,
                 len(members), len(adopted))
    report.parent_runs = parents
    return parents
