"""The report's change-detection section: the ``changes@<model>`` stages' numbers and figures.

Input: ``metrics/changes/<model>.json`` of every ``changes@<model>`` stage
(:func:`m3tr.changes.stage.run_changes`) and the PNG files they name. Without them (a study
with ``changes.models: []``) the section is left out. Per change type: the outdated prior
elements and the current ones, AP of the prior model's and the baseline's outdated scores
with their intervals, the paired difference, precision and recall at the threshold.
"""

from __future__ import annotations

import json
from pathlib import Path

from m3tr.constants import CLASSES
from m3tr.errors import InputError
from m3tr.formatting import percent, percent_interval
from m3tr.reports.html import Figure
from m3tr.reports.render import Block, Table

SECTION = "Change detection on stale priors (changes@)"
TABLE_KEY = "change_detection"


def _ci(entry: dict | None, key: str) -> str:
    if not entry:
        return percent(None)
    ci = entry.get(f"{key}_ci")
    return percent_interval(entry.get(key), None if not ci else (ci["lo"], ci["hi"]))


def _difference(entry: dict) -> str:
    d = entry.get("AP_difference") or {}
    ci = d.get("ci")
    text = percent_interval(d.get("value"), None if not ci else (ci["lo"], ci["hi"]), signed=True)
    if not ci:
        return text
    return text + (" model better" if ci["lo"] > 0 else " baseline better" if ci["hi"] < 0 else " undecided")


def changes_section(metrics_dir: Path) -> tuple[Table | None, list[Figure]]:
    """The change-detection table (per model and change type) and one figure per model."""
    files = sorted(Path(metrics_dir).glob("*.json")) if Path(metrics_dir).is_dir() else []
    if not files:
        return None, []
    columns = ["model", "change", "outdated", "current", "AP model", "AP baseline", "Δ AP (model − baseline)",
               "P / R model", "P / R baseline"]
    rows, figures, notes, area_rows = [], [], [], []
    area_columns = ["model", "mask", *CLASSES, "mAP", "Δ mAP vs none", "GT", "pred"]
    for path in files:
        try:
            m = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise InputError(f"{path}: not valid JSON: {err}") from err
        for group, e in m["groups"].items():
            pr = [f"{percent(e[s]['precision'])} / {percent(e[s]['recall'])}" for s in ("score_model", "score_baseline")]
            rows.append([m["model"], group, str(e["positives"]), str(e["negatives"]), _ci(e["score_model"], "AP"),
                         _ci(e["score_baseline"], "AP"), _difference(e), *pr])
        area = m.get("changed_areas")
        if area:
            diffs = {"detected": area["differences"].get("detected - none"), "given": area["differences"].get("given - none")}
            for mask, e in area["masks"].items():
                ci = e.get("mAP_ci")
                d = diffs.get(mask)
                area_rows.append([m["model"], mask, *[percent(e["AP"].get(c)) for c in CLASSES],
                                  percent_interval(e["mAP"], None if not ci else (ci["lo"], ci["hi"])),
                                  "–" if not d else percent_interval(d["value"], None if not d["ci"] else
                                                                     (d["ci"]["lo"], d["ci"]["hi"]), signed=True),
                                  str(sum(e["counts"]["gt"].values())), str(sum(e["counts"]["pred"].values()))])
        counts = ", ".join(f"{k} {v}" for k, v in m["changes"].items())
        notes.append(f"{m['model']} against the baseline {m['baseline']}: {m['samples']} samples of the {m['split']} "
                     f"logs, {m['scored']} of {m['elements']} prior elements scored (the rest are beyond the model's "
                     f"queries). Changes in the stale priors: {counts}.")
        if m.get("figure"):
            figures.append(Figure(f"{m['model']}: change detection on the stale prior of log {m.get('figure_log')} "
                                  f"(threshold {m['threshold']:g})", Path(m["figure"]), SECTION))
    notes += [
        "A prior element is outdated when one of its points lies farther than changes.outdated_m from every true element "
        "of its class in the sample; its change is the nearest change of the log (other: none within changes.attribution_m). "
        "Positives of a row: the outdated elements of that change; negatives: the current elements of the classes those "
        "positives have (all: every current element). crossing_added has no outdated element in the prior (the prior "
        "lacks it) and no row.",
        "AP: average precision of the outdated scores, percent, with the paired bootstrap interval over samples; "
        "P / R: precision and recall at changes.threshold.",
    ]
    blocks = [Block("Ours: outdated prior elements", columns, rows)]
    if area_rows:
        blocks.append(Block("Ours: the completed map on the changed areas", area_columns, area_rows))
        notes.append("Changed areas: per sample, the true elements within changes.attribution_m of a change are the ground "
                     "truth; the completed local map's elements there (kept prior elements with score 1, the model's new "
                     "elements) the predictions. Masks: none (the stale prior as it is), detected (the elements judged "
                     "outdated dropped, the model run again), given (the truly outdated ones dropped). AP over all "
                     "elements, percent; Δ with the paired bootstrap interval.")
    return Table(TABLE_KEY, 8, SECTION, blocks, notes), figures
