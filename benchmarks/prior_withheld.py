"""Prior models with the prior withheld: does a model trained with a prior score below MapTRv2 without it?

    .venv/bin/python benchmarks/prior_withheld.py --dataset nuscenes \
        --models nuscenes_m3tr_expert_boundaries_only nuscenes_m3tr_expert_centerlines_only \
        --baseline nuscenes_maptrv2 [--data data] [--models-root models] [--bootstrap bootstrap]

Each model of ``--models`` (trained by the study, ``models/<model>/best.pt``) predicts the
study's evaluation split under ``no_prior`` (no prior query carries an element) and under its
own scenarios, into a temporary folder (the study's predictions are not touched); the
predictions are scored as ``model@`` scores them (``evaluate:`` of ``params.yaml``, the
same bootstrap draws). Printed in Markdown, per model: its mAP^C under ``no_prior`` against
the baseline's (``bootstrap/<baseline>.parquet``, the study's replicates: the same samples,
the same draws, so the difference is paired) and its own scenario's mAP^C against the
baseline on the same masked subset; percent, 95 % intervals; then the per-class differences.
"""

from __future__ import annotations

import argparse
import copy
import json
import tempfile
from pathlib import Path

from m3tr.config import Params
from m3tr.evaluation.bootstrap import interval, read_replicates, replicates_by_key
from m3tr.evaluation.config import EvaluateConfig
from m3tr.evaluation.pipeline import evaluate_model_with_replicates
from m3tr.formatting import percent_interval
from m3tr.training.pipeline import predict_model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--dataset", default="nuscenes")
    parser.add_argument("--models", nargs="+", required=True, help="prior models of the study (keys of models:)")
    parser.add_argument("--baseline", required=True, help="the prior-free model (its study replicates are read)")
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--models-root", type=Path, default=Path("models"))
    parser.add_argument("--bootstrap", type=Path, default=Path("bootstrap"), help="the study's bootstrap replicates")
    parser.add_argument("--metrics", type=Path, default=Path("metrics"), help="the study's metrics files")
    args = parser.parse_args()
    params = Params.load(args.params)
    cfg = params.section(EvaluateConfig, "evaluate")
    base = read_replicates(args.bootstrap / f"{args.baseline}.parquet")
    base_metrics = json.loads((args.metrics / f"{args.baseline}.json").read_text())["scenarios"]
    print(f"| model | scenario | model mAP^C | {args.baseline} mAP^C | Δ (model − baseline) |")
    print("|---|---|---|---|---|")
    per_class: list[str] = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models:
            data = copy.deepcopy(params.data)
            spec = data["models"][name]
            own = list(spec.get("scenarios") or [])
            spec["eval_scenarios"] = ["no_prior", *own]
            run_params = Params(data, params.where)
            predict_model(name, run_params, args.data, args.models_root, tmp)
            metrics, reps = evaluate_model_with_replicates(name, args.dataset, cfg, args.data, tmp, args.models_root)
            mine = replicates_by_key(reps)
            for scenario in ["no_prior", *own]:
                value = metrics["scenarios"][scenario]["mAP_C"]
                ci = metrics["scenarios"][scenario].get("mAP_C_ci")
                b = base_metrics[scenario]["mAP_C"]
                b_ci = base_metrics[scenario].get("mAP_C_ci")
                diff = mine[(scenario, "mAP_C")] - base[(scenario, "mAP_C")]
                d_ci = interval(diff, cfg.ci_level)
                print(f"| {name} | {scenario} | {percent_interval(value, None if not ci else (ci['lo'], ci['hi']))} | "
                      f"{percent_interval(b, None if not b_ci else (b_ci['lo'], b_ci['hi']))} | "
                      f"{percent_interval(value - b, d_ci, signed=True)} |")
                per_class.append(f"{name}, {scenario} (AP^C, model − baseline): " + ", ".join(
                    f"{c} {100 * (v - base_metrics[scenario]['AP_C'][c]):+.1f}"
                    for c, v in metrics["scenarios"][scenario]["AP_C"].items()
                    if v is not None and base_metrics[scenario]["AP_C"].get(c) is not None))
    print()
    for line in per_class:
        print(line)


if __name__ == "__main__":
    main()
