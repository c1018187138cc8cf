"""The six tables of the M3TR paper, rebuilt from our metrics files, beside the paper's numbers.

Inputs are the evaluation's metrics files (``metrics/<model>.json``, the format of the
project contract: values in [0, 1], ``null`` where a class has no ground truth), the study
plan (:mod:`m3tr.reports.study`: which model plays which row), the label statistics of
each dataset (table 6) and, when present, the paper's published numbers
(``m3tr_results.yaml``, percent). Every table is a list of :class:`Block` s — ours first,
then the paper's — rendered as Markdown (:func:`to_markdown`) and LaTeX
(:func:`to_latex`); the HTML report renders the same blocks.

Conventions follow the paper (Immel et al., ICCV 2025, tables eval_av2, eval_gen_fix_prior,
map_query_enc_full, eval_nusc, eval_av2_all_elements, label_comparison):

* AP^C counts only the elements missing from the prior; the ``no_prior`` row of an expert
  block is MapTRv2 (the expert of the empty prior).
* ``mean`` rows average each column over the block's scenarios, ignoring classes that
  are absent (``null``) in a scenario; the all-elements table averages over the prior
  scenarios only (no ``no_prior`` row), as the paper does.
* Percent with one decimal; ``–`` marks a class without ground truth, ``n/a`` a scenario
  the model was not evaluated on.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any, Iterable

from m3tr.constants import CLASSES
from m3tr.reports.study import ABLATION_SCENARIO, EVAL_SCENARIOS, Plan, PlannedModel, Role, resolve_roles

log = logging.getLogger(__name__)

CLASS_LABELS: dict[str, str] = {
    "divider_dashed": "dashed",
    "divider_solid": "solid",
    "boundary": "boundary",
    "centerline": "centerline",
    "ped_crossing": "ped. crossing",
}
METHOD_LABELS: dict[str, str] = {
    "maptrv2": "MapTRv2",
    "mapex_expert": "MapEX expert",
    "m3tr_expert": "M3TR expert",
    "m3tr_generalist": "M3TR generalist",
    "m3tr_generalist_naive": "M3TR generalist, naive (no masking augmentation)",
}
PAPER_SOURCE = "Immel et al., M3TR, ICCV 2025"
ABSENT = "–"
NOT_EVALUATED = "n/a"


@dataclass
class Block:
    """One rectangular block of a table.

    Attributes:
        title: heading, e.g. ``Ours: av2 (synthetic, av2 layout)``.
        columns: column headers (``^C`` marks a superscript C).
        rows: cell strings, ``len(columns)`` per row.
        notes: lines printed under the heading (dataset, profile, split, epochs, ...).
        source: ``ours`` or ``paper``.
    """

    title: str
    columns: list[str]
    rows: list[list[str]]
    notes: list[str] = field(default_factory=list)
    source: str = "ours"

    def as_columns(self) -> dict[str, list[str]]:
        """``{column: [cell, ...]}``, e.g. for ``mlflow.log_table`` (duplicate headers get a suffix)."""
        out: dict[str, list[str]] = {}
        for i, name in enumerate(self.columns):
            key = name if name not in out else f"{name} ({i})"
            out[key] = [row[i] for row in self.rows]
        return out


@dataclass
class Table:
    """A paper table: ours and the paper's blocks.

    Attributes:
        key: file stem under ``reports/tables/`` (e.g. ``table1_av2_map_completion``).
        number: 1..6, the order of the report.
        title: caption.
        blocks: ours first, then the paper's (absent without the paper YAML).
        notes: caption lines shared by every block.
    """

    key: str
    number: int
    title: str
    blocks: list[Block]
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class StudyResults:
    """Everything the tables read.

    Attributes:
        plan: the models of the study and the datasets.
        metrics: ``{model name: metrics-file mapping}`` (contract format).
        datasets: datasets whose tables are filled (``tables.datasets``).
        profile: parameter profile name printed on the tables.
        paper: the parsed paper YAML, or ``None``.
        labels: per dataset, the measured label features (table 6, :func:`label_features`).
    """

    plan: Plan
    metrics: dict[str, dict[str, Any]]
    datasets: tuple[str, ...]
    profile: str = "default"
    paper: dict[str, Any] | None = None
    labels: dict[str, dict[str, Any]] = field(default_factory=dict)


# ---------------------------------------------------------------------------- numbers


def pct(value: float | None) -> str:
    """A [0, 1] value as percent with one decimal (``–`` for ``None``)."""
    return ABSENT if value is None else f"{100.0 * value:.1f}"


def paper_pct(value: float | None) -> str:
    """A paper value (already percent) with one decimal."""
    return ABSENT if value is None else f"{float(value):.1f}"


def signed(value: float | None) -> str:
    """A difference in percentage points with its sign."""
    return ABSENT if value is None else f"{value:+.1f}"


def _mean(values: Iterable[float | None]) -> float | None:
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    return sum(vals) / len(vals) if vals else None


@dataclass
class Line:
    """One row before formatting: percent values per class plus the mean, and provenance.

    ``ap`` holds one value per class (``None``: class absent), ``m`` the mAP; ``missing``
    says the scenario was not evaluated for this model.
    """

    group: str
    scenario: str
    ap: list[float | None]
    m: float | None
    models: list[PlannedModel] = field(default_factory=list)
    run_ids: list[str | None] = field(default_factory=list)
    missing: bool = False


def _scenario_entry(metrics: dict[str, Any] | None, scenario: str) -> dict[str, Any] | None:
    if not metrics:
        return None
    return (metrics.get("scenarios") or {}).get(scenario)


def _our_line(results: StudyResults, group: str, scenario: str, model: PlannedModel, metric: str) -> Line:
    """Percent values of ``model`` under ``scenario``; ``metric`` is ``AP_C`` or ``AP``."""
    metrics = results.metrics.get(model.name)
    entry = _scenario_entry(metrics, scenario)
    run_id = (metrics or {}).get("run_id")
    if entry is None:
        return Line(group, scenario, [None] * len(CLASSES), None, [model], [run_id], missing=True)
    per_class = entry.get(metric) or {}
    ap = [None if per_class.get(c) is None else 100.0 * float(per_class[c]) for c in CLASSES]
    m = entry.get(f"m{metric}")
    return Line(group, scenario, ap, None if m is None else 100.0 * float(m), [model], [run_id])


def _mean_line(group: str, lines: list[Line]) -> Line:
    ap = [_mean(line.ap[i] for line in lines if not line.missing) for i in range(len(CLASSES))]
    models = [m for line in lines for m in line.models]
    return Line(group, "mean", ap, _mean(line.m for line in lines if not line.missing), models, [])


def _paper_line(rows: list[dict[str, Any]], group: str, scenario: str) -> Line | None:
    for row in rows:
        if row.get("method") == group and row.get("scenario") == scenario:
            return Line(group, scenario, [None if v is None else float(v) for v in row["AP"]], row.get("mAP"))
    return None


# ---------------------------------------------------------------------------- provenance


def _epochs(lines: list[Line]) -> str:
    epochs = sorted({m.epochs for line in lines for m in line.models if m.epochs is not None})
    return "/".join(str(e) for e in epochs) if epochs else ABSENT


def _runs(line: Line) -> str:
    if line.scenario == "mean":
        return "mean of the rows above"
    ids = [r for r in line.run_ids if r]
    return ", ".join(ids) if ids else "not logged"


def _splits(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    splits = sorted({str(results.metrics.get(m.name, {}).get("split")) for m in models if m.name in results.metrics})
    return ", ".join(splits) if splits else "not evaluated"


def _eval_params(results: StudyResults, models: Iterable[PlannedModel]) -> str:
    seen: list[str] = []
    for m in models:
        params = results.metrics.get(m.name, {}).get("params") or {}
        text = ", ".join(f"{k}={v}" for k, v in sorted(params.items()))
        if text and text not in seen:
            seen.append(text)
    return "; ".join(seen) if seen else "not recorded"


def _our_notes(results: StudyResults, dataset: str, models: Iterable[PlannedModel], metric_text: str) -> list[str]:
    models = list(models)
    return [
        f"Dataset: {results.plan.dataset_label(dataset)}",
        f"Profile: {results.profile} · split: {_splits(results, models)} · epochs per row in the table",
        f"Metric: {metric_text}; evaluation parameters: {_eval_params(results, models)}",
    ]


def _paper_notes(section: dict[str, Any], paper: dict[str, Any]) -> list[str]:
    notes = [f"Source: {PAPER_SOURCE}: {section.get('description', '')}".strip()]
    nature = "real data"
    notes.append(f"Dataset: {section.get('dataset', '?')} ({nature}), geographic split")
    if paper.get("training_notes"):
        notes.append(f"Training: {paper['training_notes']}")
    return notes


# ---------------------------------------------------------------------------- completion tables

COMPLETION_COLUMNS_HEAD = ["Method", "Scenario"]


def _class_columns(metric: str) -> list[str]:
    sup = "^C" if metric == "AP_C" else ""
    return [f"AP{sup} {CLASS_LABELS[c]}" for c in CLASSES] + [f"mAP{sup}"]


def _deployment(group: str, n_scenarios: int) -> tuple[str, str]:
    """(models needed to serve ``n_scenarios`` prior scenarios, variable prior without oracle)."""
    if group == "maptrv2":
        return "1 (ignores the prior)", ABSENT
    if group.endswith("_expert"):
        return f"O(|M_P|) = {n_scenarios}", "no"
    return "O(1) = 1", "yes"


def _completion_lines(
    results: StudyResults, dataset: str, metric: str, scenarios: tuple[str, ...], with_no_prior: bool
) -> dict[str, list[Line]]:
    """Our lines per method group for one dataset (``mean`` rows included)."""
    plan = results.plan
    roles = {"maptrv2": Role(dataset, "maptrv2", "no_prior"), "m3tr_generalist": Role(dataset, "m3tr", "generalist")}
    for method in ("mapex", "m3tr"):
        for s in scenarios:
            roles[f"{method}_expert/{s}"] = Role(dataset, method, "expert", s)
    assigned = resolve_roles(plan, list(roles.values()))
    maptrv2 = assigned[roles["maptrv2"]]
    groups: dict[str, list[Line]] = {"maptrv2": [_our_line(results, "maptrv2", "no_prior", maptrv2, metric)]}
    for method in ("mapex", "m3tr"):
        group = f"{method}_expert"
        lines = [_our_line(results, group, s, assigned[roles[f"{group}/{s}"]], metric) for s in scenarios]
        if with_no_prior:
            lines.append(_our_line(results, group, "no_prior", maptrv2, metric))
        groups[group] = lines + [_mean_line(group, lines)]
    generalist = assigned[roles["m3tr_generalist"]]
    lines = [_our_line(results, "m3tr_generalist", s, generalist, metric) for s in scenarios]
    if with_no_prior:
        lines.append(_our_line(results, "m3tr_generalist", "no_prior", generalist, metric))
    groups["m3tr_generalist"] = lines + [_mean_line("m3tr_generalist", lines)]
    return groups


def _paper_completion_lines(section: dict[str, Any], scenarios: tuple[str, ...], with_no_prior: bool) -> dict[str, list[Line]]:
    rows = section.get("rows", [])
    groups: dict[str, list[Line]] = {}
    wanted = {
        "maptrv2": ["no_prior"],
        "mapex_expert": list(scenarios) + (["no_prior"] if with_no_prior else []) + ["mean"],
        "m3tr_expert": list(scenarios) + (["no_prior"] if with_no_prior else []) + ["mean"],
        "m3tr_generalist": list(scenarios) + (["no_prior"] if with_no_prior else []) + ["mean"],
    }
    for group, names in wanted.items():
        lines = [line for s in names if (line := _paper_line(rows, group, s)) is not None]
        if lines:
            groups[group] = lines
    return groups


def _delta(line: Line, reference: dict[str, Line]) -> str:
    ref = reference.get(line.scenario)
    if ref is None or ref.m is None or line.m is None:
        return ABSENT
    return signed(line.m - ref.m)


def _completion_block(
    title: str,
    groups: dict[str, list[Line]],
    metric: str,
    n_scenarios: int,
    reference_group: str,
    delta_label: str,
    notes: list[str],
    source: str,
) -> Block:
    ours = source == "ours"
    reference = {line.scenario: line for line in groups.get(reference_group, [])}
    columns = COMPLETION_COLUMNS_HEAD + _class_columns(metric) + [delta_label, "Models for |M_P| priors", "Variable prior w/o oracle"]
    if ours:
        columns += ["Epochs", "MLflow run"]
    rows = []
    fmt = pct_of_percent
    for group, lines in groups.items():
        deploy, oracle = _deployment(group, n_scenarios)
        for line in lines:
            if line.missing:
                values = [NOT_EVALUATED] * (len(CLASSES) + 1)
            else:
                values = [fmt(v) for v in line.ap] + [fmt(line.m)]
            delta = ABSENT if group in (reference_group, "maptrv2") else _delta(line, reference)
            row = [METHOD_LABELS.get(group, group), line.scenario] + values + [delta, deploy, oracle]
            if ours:
                row += [_epochs([line]), _runs(line)]
            rows.append(row)
    return Block(title, columns, rows, notes, source)


def _side_by_side_blocks(
    ours_groups: list[tuple[str, dict[str, list[Line]]]], paper_label: str, paper: dict[str, list[Line]], metric_label: str
) -> list[Block]:
    """One :func:`_side_by_side` block per dataset of ``ours_groups`` that has rows in common with the paper."""
    blocks = []
    for dataset, ours in ours_groups:
        side = _side_by_side(
            f"Side by side: {metric_label} of {dataset} (ours) and {paper_label} (paper)", ours, paper, metric_label
        )
        if side is not None:
            blocks.append(side)
    return blocks


def _side_by_side(title: str, ours: dict[str, list[Line]], paper: dict[str, list[Line]], metric_label: str) -> Block | None:
    """mAP of every (method, scenario) row in ours and in the paper, next to each other."""
    paper_index = {(g, line.scenario): line for g, lines in paper.items() for line in lines}
    rows = []
    for group, lines in ours.items():
        for line in lines:
            ref = paper_index.get((group, line.scenario))
            if ref is None:
                continue
            ours_m = NOT_EVALUATED if line.missing else pct_of_percent(line.m)
            rows.append([METHOD_LABELS.get(group, group), line.scenario, ours_m, pct_of_percent(ref.m)])
    if not rows:
        return None
    return Block(title, ["Method", "Scenario", f"{metric_label} ours", f"{metric_label} paper"], rows, [], "ours")


def pct_of_percent(value: float | None) -> str:
    """A value already in percent, one decimal (``–`` for ``None``)."""
    return ABSENT if value is None else f"{value:.1f}"


def _absent_block(dataset_kind: str, results: StudyResults) -> Block:
    note = f"No dataset of the {dataset_kind} layout is part of this study (tables.datasets = {list(results.datasets)})."
    return Block("Ours", ["Note"], [[note]], [], "ours")


def _datasets_of_kind(results: StudyResults, kind: str) -> list[str]:
    return [d for d in results.datasets if results.plan.kind(d) == kind]


def completion_table(results: StudyResults, kind: str) -> Table:
    """Table 1 (``kind='av2'``) or table 4 (``kind='nuscenes'``): map completion, AP^C."""
    scenarios = EVAL_SCENARIOS[kind]
    number, key, section_key = (
        (1, "table1_av2_map_completion", "av2_map_completion")
        if kind == "av2"
        else (4, "table4_nuscenes_map_completion", "nuscenes_map_completion")
    )
    n_priors = len(scenarios) + 1
    metric_text = "AP^C, Chamfer AP over the elements missing from the prior (percent)"
    blocks = []
    ours_groups: list[tuple[str, dict[str, list[Line]]]] = []
    for dataset in _datasets_of_kind(results, kind):
        groups = _completion_lines(results, dataset, "AP_C", scenarios, with_no_prior=True)
        ours_groups.append((dataset, groups))
        models = [m for lines in groups.values() for line in lines for m in line.models]
        blocks.append(
            _completion_block(
                f"Ours: {results.plan.dataset_label(dataset)}",
                groups, "AP_C", n_priors, "mapex_expert", "Δ mAP^C vs MapEX",
                _our_notes(results, dataset, models, metric_text), "ours",
            )
        )
        extra = _generalist_other_scenarios(results, dataset, kind, scenarios)
        if extra is not None:
            blocks.append(extra)
    if not blocks:
        blocks.append(_absent_block(kind, results))
    section = (results.paper or {}).get(section_key)
    if section:
        groups = _paper_completion_lines(section, scenarios, with_no_prior=True)
        blocks.append(
            _completion_block(
                f"Paper: {section.get('dataset', kind)}", groups, "AP_C", n_priors, "mapex_expert",
                "Δ mAP^C vs MapEX", _paper_notes(section, results.paper), "paper",
            )
        )
        blocks += _side_by_side_blocks(ours_groups, section.get("dataset", kind), groups, "mAP^C")
    layout = "AV2-style" if kind == "av2" else "nuScenes-style"
    return Table(
        key, number, f"Table {number}: {layout} map completion (AP^C per class, mAP^C)", blocks,
        [
            "Experts: one model per prior scenario (the no_prior expert is MapTRv2); generalist: one model for all scenarios.",
            "'Models for |M_P| priors': models to deploy to serve the table's prior scenarios; "
            "'variable prior w/o oracle': works when the prior scenario of a drive is not known in advance.",
        ],
    )


def _generalist_other_scenarios(results: StudyResults, dataset: str, kind: str, shown: tuple[str, ...]) -> Block | None:
    """Our generalist on the scenarios the paper table does not show (it trains on all)."""
    generalist = resolve_roles(results.plan, [Role(dataset, "m3tr", "generalist")])[Role(dataset, "m3tr", "generalist")]
    entries = (results.metrics.get(generalist.name) or {}).get("scenarios") or {}
    others = [s for s in entries if s not in shown and s != "no_prior"]
    if not others:
        return None
    lines = [_our_line(results, "m3tr_generalist", s, generalist, "AP_C") for s in others]
    columns = COMPLETION_COLUMNS_HEAD + _class_columns("AP_C") + ["Epochs", "MLflow run"]
    rows = [
        [METHOD_LABELS["m3tr_generalist"], line.scenario] + [pct_of_percent(v) for v in line.ap] + [pct_of_percent(line.m), _epochs([line]), _runs(line)]
        for line in lines
    ]
    return Block(f"Ours: {dataset}, the generalist on its other training scenarios (no expert trained)", columns, rows, [], "ours")


# ---------------------------------------------------------------------------- table 2


def masking_ablation_table(results: StudyResults) -> Table:
    """Table 2: the generalist without map masking as augmentation (naive split by scenario)."""
    scenarios = EVAL_SCENARIOS["av2"]
    blocks = []
    ours_groups: list[tuple[str, dict[str, list[Line]]]] = []
    for dataset in _datasets_of_kind(results, "av2"):
        roles = [Role(dataset, "m3tr", "generalist"), Role(dataset, "m3tr", "generalist_naive")]
        assigned = resolve_roles(results.plan, roles)
        groups = {}
        for group, role in zip(("m3tr_generalist", "m3tr_generalist_naive"), roles):
            lines = [_our_line(results, group, s, assigned[role], "AP_C") for s in scenarios + ("no_prior",)]
            groups[group] = lines + [_mean_line(group, lines)]
        # naive first, as in the paper's table
        groups = {"m3tr_generalist_naive": groups["m3tr_generalist_naive"], "m3tr_generalist": groups["m3tr_generalist"]}
        models = list(assigned.values())
        ours_groups.append((dataset, groups))
        blocks.append(
            _ablation_block(
                f"Ours: {results.plan.dataset_label(dataset)}", groups, "m3tr_generalist", "Δ mAP^C vs masking augmentation",
                _our_notes(results, dataset, models, "AP^C (percent)"), "ours",
            )
        )
    if not blocks:
        blocks.append(_absent_block("av2", results))
    paper = results.paper or {}
    if paper.get("av2_no_augmentation_ablation"):
        naive = [line for s in scenarios + ("no_prior", "mean") if (line := _paper_line(paper["av2_no_augmentation_ablation"]["rows"], "m3tr_generalist_naive", s))]
        full = [line for s in scenarios + ("no_prior", "mean") if (line := _paper_line(paper.get("av2_map_completion", {}).get("rows", []), "m3tr_generalist", s))]
        groups = {"m3tr_generalist_naive": naive}
        if full:
            groups["m3tr_generalist"] = full
        blocks.append(
            _ablation_block(
                "Paper: av2", groups, "m3tr_generalist", "Δ mAP^C vs masking augmentation",
                _paper_notes(paper["av2_no_augmentation_ablation"], paper), "paper",
            )
        )
        blocks += _side_by_side_blocks(ours_groups, "av2", groups, "mAP^C")
    return Table(
        "table2_masking_ablation", 2, "Table 2: map masking as augmentation — the generalist trained naively (each training sample under one scenario) vs with masking augmentation (every sample under every scenario)",
        blocks, ["Both are single models for every scenario; the naive generalist sees the same data split into one part per scenario."],
    )


def _ablation_block(title: str, groups: dict[str, list[Line]], reference_group: str, delta_label: str, notes: list[str], source: str) -> Block:
    ours = source == "ours"
    reference = {line.scenario: line for line in groups.get(reference_group, [])}
    columns = COMPLETION_COLUMNS_HEAD + _class_columns("AP_C") + [delta_label]
    if ours:
        columns += ["Epochs", "MLflow run"]
    rows = []
    for group, lines in groups.items():
        for line in lines:
            values = [NOT_EVALUATED] * (len(CLASSES) + 1) if line.missing else [pct_of_percent(v) for v in line.ap] + [pct_of_percent(line.m)]
            delta = ABSENT if group == reference_group else _delta(line, reference)
            row = [METHOD_LABELS.get(group, group), line.scenario] + values + [delta]
            if ours:
                row += [_epochs([line]), _runs(line)]
            rows.append(row)
    return Block(title, columns, rows, notes, source)


# ---------------------------------------------------------------------------- table 3

ENCODER_ROWS: tuple[tuple[str, str, bool], ...] = (
    ("mapex", "A", False),
    ("m3tr_b_smp", "B", False),
    ("m3tr_c_smp", "C", False),
    ("m3tr", "C", True),
)


def query_encoder_table(results: StudyResults) -> Table:
    """Table 3: point query encoder (A, B, C) and O2M MMP, experts of ``ego_lane_masked``."""
    s = ABLATION_SCENARIO
    head = ["Point query encoder", "O2M MMP"] + _class_columns("AP_C") + ["Δ mAP^C vs A (MapEX)"]
    blocks = []
    for dataset in _datasets_of_kind(results, "av2"):
        roles = [Role(dataset, method, "expert", s) for method, _, _ in ENCODER_ROWS]
        assigned = resolve_roles(results.plan, roles)
        lines = [_our_line(results, method, s, assigned[r], "AP_C") for r, (method, _, _) in zip(roles, ENCODER_ROWS)]
        rows = []
        for line, (_, enc, mmp) in zip(lines, ENCODER_ROWS):
            values = [NOT_EVALUATED] * (len(CLASSES) + 1) if line.missing else [pct_of_percent(v) for v in line.ap] + [pct_of_percent(line.m)]
            delta = ABSENT if enc == "A" or line.m is None or lines[0].m is None else signed(line.m - lines[0].m)
            rows.append([enc, "yes" if mmp else "no"] + values + [delta, _epochs([line]), _runs(line), line.models[0].name])
        blocks.append(
            Block(
                f"Ours: {results.plan.dataset_label(dataset)}, scenario {s}", head + ["Epochs", "MLflow run", "Model"], rows,
                _our_notes(results, dataset, list(assigned.values()), "AP^C (percent)"),
            )
        )
    if not blocks:
        blocks.append(_absent_block("av2", results))
    section = (results.paper or {}).get("av2_query_encoder_ablation")
    if section:
        rows = []
        ref = None
        for row in section.get("rows", []):
            m = row.get("mAP")
            if row.get("point_encoder") == "A" and not row.get("o2m_mmp"):
                ref = m
            delta = ABSENT if ref is None or m is None or (row.get("point_encoder") == "A" and not row.get("o2m_mmp")) else signed(m - ref)
            rows.append([str(row.get("point_encoder")), "yes" if row.get("o2m_mmp") else "no"] + [paper_pct(v) for v in row["AP"]] + [paper_pct(m), delta])
        blocks.append(Block(f"Paper: av2, scenario {section.get('scenario', s)}", head, rows, _paper_notes(section, results.paper), "paper"))
    return Table(
        "table3_query_encoder_ablation", 3, f"Table 3: query-encoder ablation (experts of {s}, AP^C)", blocks,
        ["A: MapEX's prior query encoder; B: + learned prior embedding; C: M3TR's point query encoder; "
         "MMP: the prior also enters every one-to-many query group (A without MMP = MapEX, C with MMP = M3TR)."],
    )


# ---------------------------------------------------------------------------- table 5


def all_elements_table(results: StudyResults) -> Table:
    """Table 5 (supplementary): AP over all elements (prior elements included)."""
    scenarios = EVAL_SCENARIOS["av2"]
    blocks = []
    metric_text = "AP over all elements, prior elements included (percent)"
    ours_groups: list[tuple[str, dict[str, list[Line]]]] = []
    for dataset in _datasets_of_kind(results, "av2"):
        groups = _completion_lines(results, dataset, "AP", scenarios, with_no_prior=False)
        ours_groups.append((dataset, groups))
        models = [m for lines in groups.values() for line in lines for m in line.models]
        blocks.append(
            _completion_block(
                f"Ours: {results.plan.dataset_label(dataset)}", groups, "AP", len(scenarios) + 1, "mapex_expert",
                "Δ mAP vs MapEX", _our_notes(results, dataset, models, metric_text), "ours",
            )
        )
    if not blocks:
        blocks.append(_absent_block("av2", results))
    section = (results.paper or {}).get("av2_all_elements")
    if section:
        groups = _paper_completion_lines(section, scenarios, with_no_prior=False)
        blocks.append(
            _completion_block(
                "Paper: av2", groups, "AP", len(scenarios) + 1, "mapex_expert", "Δ mAP vs MapEX",
                _paper_notes(section, results.paper), "paper",
            )
        )
        blocks += _side_by_side_blocks(ours_groups, "av2", groups, "mAP")
    return Table(
        "table5_av2_all_elements", 5, "Table 5 (supplementary): AV2-style AP over all map elements, prior elements included",
        blocks, ["Mean rows average the four prior scenarios (no no_prior row), as in the paper."],
    )


# ---------------------------------------------------------------------------- table 6

FEATURE_COLUMNS: dict[str, str] = {
    "divider_types": "Divider types",
    "lane_centerlines": "Lane centerlines",
    "instances_3d": "3D instances",
    "fixed_gt_artifacts": "Fixed GT artifacts",
    "geographic_split": "Geographic split",
}
NOT_MEASURED = "not measured"


def _feature_text(value: Any) -> str:
    if value is True:
        return "yes"
    if value is False:
        return "no"
    if value is None:
        return NOT_MEASURED
    return str(value)


def label_feature_table(results: StudyResults) -> Table:
    """Table 6: features of the ground-truth labels, ours measured on our label tables."""
    blocks = []
    for dataset in results.datasets:
        feats = results.labels.get(dataset)
        kind = results.plan.kind(dataset)
        columns = list(FEATURE_COLUMNS) if kind == "av2" else ["divider_types", "lane_centerlines", "instances_3d", "geographic_split"]
        if feats is None:
            rows = [["m3tr labels (ours)"] + [NOT_MEASURED] * len(columns)]
            evidence = ["label statistics not found"]
        else:
            rows = [["m3tr labels (ours)"] + [_feature_text(feats.get(c)) for c in columns]]
            evidence = [f"{FEATURE_COLUMNS[c]}: {feats['evidence'][c]}" for c in columns if feats.get("evidence", {}).get(c)]
        blocks.append(
            Block(
                f"Ours: {results.plan.dataset_label(dataset)}, measured on the label tables",
                ["Labels"] + [FEATURE_COLUMNS[c] for c in columns], rows,
                [f"Profile: {results.profile}"] + evidence,
            )
        )
    paper = results.paper or {}
    for section_key, name in (("label_features_av2", "av2"), ("label_features_nuscenes", "nuscenes")):
        section = paper.get(section_key)
        if not section:
            continue
        cols = section.get("columns", [])
        rows = [[row["method"]] + [_feature_text(v) for v in row["values"]] for row in section.get("rows", [])]
        blocks.append(
            Block(
                f"Paper: {name}", ["Method"] + [FEATURE_COLUMNS.get(c, c) for c in cols], rows,
                [f"Source: {PAPER_SOURCE}: {section.get('description', '')}"], "paper",
            )
        )
    return Table(
        "table6_label_features", 6, "Table 6: features of the ground-truth labels", blocks,
        ["Ours is measured from the label and split outputs of this run, not asserted."],
    )


# ---------------------------------------------------------------------------- all tables


# ---------------------------------------------------------------------------- claims

#: The generalist "matches" the experts when its mean mAP^C is at most this far below theirs.
MATCH_TOLERANCE_PP = 1.0


def _mapc(results: StudyResults, model: PlannedModel, scenario: str) -> float | None:
    entry = _scenario_entry(results.metrics.get(model.name), scenario)
    value = None if entry is None else entry.get("mAP_C")
    return None if value is None else 100.0 * float(value)


def _paper_mapc(paper: dict[str, Any] | None, section: str, group: str, scenario: str) -> float | None:
    rows = ((paper or {}).get(section) or {}).get("rows", [])
    line = _paper_line(rows, group, scenario)
    return None if line is None else line.m


def _verdict(ok: list[bool], values: Iterable[float | None] = ()) -> str:
    """``yes`` / ``partly`` / ``no``; ``n/a`` without comparisons or when every value is 0 (nothing learned)."""
    values = [v for v in values if v is not None]
    if not ok or (values and not any(values)):
        return NOT_EVALUATED
    return "yes" if all(ok) else ("partly" if any(ok) else "no")


def _claim_rows(results: StudyResults, dataset: str) -> list[list[str]]:
    """One row per claim of the paper: our evidence, the paper's, and whether ours reproduces it."""
    kind = results.plan.kind(dataset)
    scenarios = EVAL_SCENARIOS[kind]
    section = "av2_map_completion" if kind == "av2" else "nuscenes_map_completion"
    paper = results.paper
    roles = {"maptrv2": Role(dataset, "maptrv2", "no_prior"), "gen": Role(dataset, "m3tr", "generalist")}
    for s in scenarios:
        roles[f"mapex/{s}"] = Role(dataset, "mapex", "expert", s)
        roles[f"m3tr/{s}"] = Role(dataset, "m3tr", "expert", s)
    if kind == "av2":
        roles["naive"] = Role(dataset, "m3tr", "generalist_naive")
    m = resolve_roles(results.plan, list(roles.values()))
    model = {k: m[r] for k, r in roles.items()}
    rows = []

    def fmt_pairs(pairs: list[tuple[str, float | None, float | None]]) -> str:
        return "; ".join(f"{s}: {pct_of_percent(a)} vs {pct_of_percent(b)}" for s, a, b in pairs)

    # 1. priors help: the M3TR expert of a scenario beats MapTRv2 on the same masked elements
    ours = [(s, _mapc(results, model[f"m3tr/{s}"], s), _mapc(results, model["maptrv2"], s)) for s in scenarios]
    ok = [a > b for _, a, b in ours if a is not None and b is not None]
    paper_pairs = [(s, _paper_mapc(paper, section, "m3tr_expert", s), _paper_mapc(paper, section, "maptrv2", "no_prior")) for s in scenarios]
    rows.append(["Priors help (M3TR expert vs MapTRv2, mAP^C on the masked elements)", fmt_pairs(ours),
                 fmt_pairs(paper_pairs) if paper else ABSENT, _verdict(ok, [v for _, a, b in ours for v in (a, b)])])
    # 2. M3TR experts beat MapEX experts
    ours = [(s, _mapc(results, model[f"m3tr/{s}"], s), _mapc(results, model[f"mapex/{s}"], s)) for s in scenarios]
    ok = [a > b for _, a, b in ours if a is not None and b is not None]
    paper_pairs = [(s, _paper_mapc(paper, section, "m3tr_expert", s), _paper_mapc(paper, section, "mapex_expert", s)) for s in scenarios]
    rows.append(["M3TR experts beat MapEX experts (mAP^C)", fmt_pairs(ours), fmt_pairs(paper_pairs) if paper else ABSENT,
                 _verdict(ok, [v for _, a, b in ours for v in (a, b)])])
    # 3. the generalist matches the experts (mean over the scenarios incl. no_prior, whose expert is MapTRv2)
    gen = [_mapc(results, model["gen"], s) for s in scenarios + ("no_prior",)]
    exp = [_mapc(results, model[f"m3tr/{s}"], s) for s in scenarios] + [_mapc(results, model["maptrv2"], "no_prior")]
    g, e = _mean(gen), _mean(exp)
    ok = [] if g is None or e is None else [g >= e - MATCH_TOLERANCE_PP]
    pg = _paper_mapc(paper, section, "m3tr_generalist", "mean")
    pe = _paper_mapc(paper, section, "m3tr_expert", "mean")
    rows.append([f"The generalist matches the experts (mean mAP^C, within {MATCH_TOLERANCE_PP:.1f} pt)",
                 f"generalist {pct_of_percent(g)} vs experts {pct_of_percent(e)}",
                 f"generalist {pct_of_percent(pg)} vs experts {pct_of_percent(pe)}" if paper else ABSENT, _verdict(ok, gen + exp)])
    # 4. masking as augmentation helps the no-prior case
    g0, b0 = _mapc(results, model["gen"], "no_prior"), _mapc(results, model["maptrv2"], "no_prior")
    ok = [] if g0 is None or b0 is None else [g0 > b0]
    text = f"generalist {pct_of_percent(g0)} vs MapTRv2 {pct_of_percent(b0)}"
    ptext = (f"generalist {pct_of_percent(_paper_mapc(paper, section, 'm3tr_generalist', 'no_prior'))} vs MapTRv2 "
             f"{pct_of_percent(_paper_mapc(paper, section, 'maptrv2', 'no_prior'))}")
    if "naive" in model:
        n0 = _mapc(results, model["naive"], "no_prior")
        if n0 is not None and g0 is not None:
            ok.append(g0 > n0)
        text += f", naive generalist {pct_of_percent(n0)}"
        ptext += f", naive generalist {pct_of_percent(_paper_mapc(paper, 'av2_no_augmentation_ablation', 'm3tr_generalist_naive', 'no_prior'))}"
    rows.append(["Masking as augmentation helps the no-prior case (mAP^C under no_prior)", text, ptext if paper else ABSENT,
                 _verdict(ok, [g0, b0])])
    return rows


def claims_table(results: StudyResults) -> Table:
    """The paper's four claims, checked on our numbers (and shown on the paper's)."""
    blocks = []
    for dataset in results.datasets:
        if results.plan.kind(dataset) not in EVAL_SCENARIOS:
            continue
        blocks.append(Block(
            f"Ours: {results.plan.dataset_label(dataset)}", ["Claim", "Ours", "Paper", "Reproduced"],
            _claim_rows(results, dataset),
            _our_notes(results, dataset, [m for m in results.plan.models.values() if m.dataset == dataset], "mAP^C (percent)")[1:2],
        ))
    return Table("claims", 0, "The paper's claims on our data", blocks,
                 ["'yes': holds in every scenario compared; 'partly': in some; 'no': in none; 'n/a': not comparable "
                  "(every value 0: the models have not learned yet, e.g. on the tiny profile). "
                  "MapTRv2's mAP^C under a scenario scores it on the same masked elements as the experts."])


def build_tables(results: StudyResults) -> list[Table]:
    """The claims summary and the six tables, in report order."""
    return [
        claims_table(results),
        completion_table(results, "av2"),
        masking_ablation_table(results),
        query_encoder_table(results),
        completion_table(results, "nuscenes"),
        all_elements_table(results),
        label_feature_table(results),
    ]


# ---------------------------------------------------------------------------- rendering


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("^C", "<sup>C</sup>").replace("\n", " ")


def to_markdown(table: Table) -> str:
    """The table as GitHub-flavoured Markdown (one heading, one pipe table per block)."""
    out = [f"# {_md_cell(table.title)}", ""]
    out += [f"{_md_cell(n)}  " for n in table.notes]
    for block in table.blocks:
        out += ["", f"## {_md_cell(block.title)}", ""]
        out += [f"- {_md_cell(n)}" for n in block.notes]
        if block.notes:
            out.append("")
        out.append("| " + " | ".join(_md_cell(c) for c in block.columns) + " |")
        out.append("|" + "|".join("---" for _ in block.columns) + "|")
        out += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in block.rows]
    return "\n".join(out) + "\n"


_TEX_ESCAPES = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
                "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def tex_escape(text: str) -> str:
    """Escape LaTeX specials; ``^C`` becomes a superscript, Δ / – / · their LaTeX forms."""
    parts = text.split("^C")
    escaped = ["".join(_TEX_ESCAPES.get(ch, ch) for ch in part) for part in parts]
    out = "$^C$".join(escaped)
    return out.replace("Δ", r"$\Delta$").replace("–", "--").replace("·", r"$\cdot$").replace("|M_P|", "$|M_P|$").replace(r"|M\_P|", "$|M_P|$")


def to_latex(table: Table) -> str:
    """The table as a LaTeX fragment (booktabs), one ``tabular`` per block."""
    out = [f"% {table.title}", r"\begin{table*}[t]", r"\centering", r"\scriptsize", f"\\caption{{{tex_escape(table.title)}}}",
           f"\\label{{tab:{table.key}}}"]
    for block in table.blocks:
        out.append(f"\\par\\medskip\\textbf{{{tex_escape(block.title)}}}\\par")
        for note in block.notes:
            out.append(f"{{\\tiny {tex_escape(note)}}}\\par")
        out.append(r"\begin{tabular}{" + "l" * 2 + "r" * max(len(block.columns) - 2, 0) + "}")
        out.append(r"\toprule")
        out.append(" & ".join(tex_escape(c) for c in block.columns) + r" \\")
        out.append(r"\midrule")
        for row in block.rows:
            cells = [tex_escape(c) if not _is_run_id(c) else f"\\texttt{{{c[:8]}}}" for c in row]
            out.append(" & ".join(cells) + r" \\")
        out.append(r"\bottomrule")
        out.append(r"\end{tabular}")
    for note in table.notes:
        out.append(f"\\par{{\\tiny {tex_escape(note)}}}")
    out.append(r"\end{table*}")
    return "\n".join(out) + "\n"


def _is_run_id(text: str) -> bool:
    return len(text) == 32 and all(ch in "0123456789abcdef" for ch in text)
