"""``m3tr changes``: change detection evaluated on real logs with annotated map changes (TbV).

    m3tr changes --model models/<prior model> [--baseline models/<prior-free model>] \
        --log <TbV log dir> [<log dir> ...] [--map <map JSON> ...] --annotations tbv_val_split_annotations.json \
        [--params params.yaml] [--device auto] --out changes_tbv/

Every prior element of every sample of the logs (the prior: each log's own map, or ``--map``,
one per log) is scored for being outdated by the prior model's queries and, with
``--baseline``, by the prior-free baseline; the truth comes from the annotations
(:func:`m3tr.changes.detect.annotated_outdated`); AP per change type with paired bootstrap
intervals (:mod:`m3tr.changes.tbv`, ``docs/completion.md``). ``--params`` takes the
``labels:``, ``changes:`` and ``evaluate:`` (bootstrap) sections from a parameter file (a
section it lacks keeps the project's defaults).

``--out`` is checked before any work (:func:`m3tr.io.check_outputs`); an existing folder is
replaced only if this command wrote it (exactly its files) or with ``--force``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, type=Path, help="the prior model's folder (with prior queries, best.pt)")
    parser.add_argument("--baseline", type=Path, help="a prior-free model's folder: its predictions' disagreement with "
                        "the prior is scored too")
    parser.add_argument("--log", required=True, type=Path, nargs="+", help="AV2-layout log directories (TbV: {root}/{log_id})")
    parser.add_argument("--map", type=Path, nargs="+", help="each log's prior map (default: the log's own map JSON)")
    parser.add_argument("--annotations", required=True, type=Path,
                        help="the TbV annotation file (labeled_data/tbv_val_split_annotations.json)")
    parser.add_argument("--params", type=Path, help="read labels:, changes:, evaluate: from this parameter file")
    parser.add_argument("--device", default=None, choices=("auto", "cpu", "cuda"))
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--out", required=True, type=Path, help="output folder (replaced as a whole)")
    parser.add_argument("--force", action="store_true", help="replace an existing --out folder this command did not write")


def run(args: argparse.Namespace) -> int:
    from m3tr.changes.config import ChangesConfig
    from m3tr.changes.tbv import OUTPUTS, evaluate_annotated, read_tbv_annotations, write_annotated
    from m3tr.config import from_dict, load_yaml
    from m3tr.datasets.config import LabelsConfig
    from m3tr.errors import ConfigError
    from m3tr.evaluation.config import EvaluateConfig
    from m3tr.io import FOLDER, check_outputs, require_file

    if args.map is not None and len(args.map) != len(args.log):
        raise ConfigError(f"--map: {len(args.map)} map(s) for {len(args.log)} --log folder(s): give one per log, or none")
    inputs = {"--model": args.model, "--baseline": args.baseline, "--annotations": args.annotations,
              "--params": args.params}
    inputs.update({f"--log {p}": p for p in args.log})
    inputs.update({f"--map {p}": p for p in args.map or []})
    check_outputs({"--out": (args.out, FOLDER)}, inputs)
    if args.out.is_dir() and sorted(p.name for p in args.out.iterdir()) not in ([], sorted(OUTPUTS)) and not args.force:
        raise ConfigError(f"--out {args.out}: an existing folder that m3tr changes did not write (not exactly "
                          f"{', '.join(OUTPUTS)}); it would be replaced as a whole: give a new folder, or --force")

    labels, changes, evaluate = LabelsConfig(), ChangesConfig(), EvaluateConfig()
    if args.params is not None:
        data = load_yaml(require_file(args.params, "parameter file not found"))
        sections = {"labels": LabelsConfig, "changes": ChangesConfig, "evaluate": EvaluateConfig}
        parsed = {name: from_dict(cls, data[name], f"{args.params}:{name}") if name in data else cls()
                  for name, cls in sections.items()}
        labels, changes, evaluate = parsed["labels"], parsed["changes"], parsed["evaluate"]
    annotations = read_tbv_annotations(require_file(args.annotations, "TbV annotation file not found"))
    result = evaluate_annotated(args.model, args.log, annotations, args.baseline, args.map, labels, changes,
                                evaluate.bootstrap(), args.device or changes.device, progress=not args.no_progress)
    write_annotated(result, args.out)
    m = result.metrics
    lines = [f"change detection on {len(m['logs'])} annotated log(s), {m['samples']} samples: "
             f"{m['groups']['all']['positives']} outdated of {m['scored']} scored prior elements"]
    for group, g in m["groups"].items():
        if g["positives"]:
            ap = " ".join(f"{name} AP {g[name]['AP']:.3f}" for name in ("score_model", "score_baseline") if name in g)
            lines.append(f"  {group:<22} {g['positives']:>5} outdated {g['negatives']:>6} current  {ap}")
    lines.append(f"outputs in {args.out}: {', '.join(OUTPUTS)}")
    sys.stdout.write("\n".join(lines) + "\n")
    return 0
