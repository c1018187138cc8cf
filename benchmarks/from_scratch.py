"""A prior expert and the prior-free baseline, both trained from scratch with the same steps: does the prior help?

    .venv/bin/python benchmarks/from_scratch.py --dataset nuscenes \
        --model nuscenes_m3tr_expert_centerlines_only --baseline nuscenes_maptrv2 \
        [--steps 3700] [--epochs 10] [--warmup 100] [--data data] [--work DIR]

The study's models start from the shared base (``base:`` of ``params.yaml``) and fine-tune a
few hundred steps, so a prior expert's prior embeddings, which start at zero, get only the
fine-tune's steps. Here both models train from random weights (``base.enabled: false``) for
``--steps`` optimizer steps (``--epochs`` x ``steps / epochs``, ``--warmup`` warm-up steps,
one validation at the end): 3,700 steps is the ladder's top rung in all (the 2,500-step base
plus the 4x rung's 1,200-step fine-tune). Each is trained, predicts the study's evaluation
split and is scored as ``model@`` scores it (``evaluate:`` of ``params.yaml``, the same
bootstrap draws, so the difference is paired), in ``--work`` (a temporary folder by
default; the study's models, predictions and checkpoints are not touched). Printed in
Markdown: per scenario of the expert (and ``no_prior``) the expert's mAP^C, the baseline's on
the same masked elements and the paired difference, then claim 1 in the paper's form (the
expert under its scenario against the baseline under ``no_prior``) and the per-class
differences; percent, 95 % intervals. With ``--work`` kept, ``--score-only`` scores that run's
predictions again (e.g. after a change of ``evaluate:``) without training or predicting.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path

from m3tr.config import Params
from m3tr.evaluation.bootstrap import interval, replicates_by_key
from m3tr.evaluation.config import EvaluateConfig
from m3tr.evaluation.pipeline import evaluate_model_with_replicates
from m3tr.formatting import percent_interval
from m3tr.training.pipeline import predict_model, train_model


def _ci(entry: dict) -> tuple[float, float] | None:
    ci = entry.get("mAP_C_ci")
    return None if not ci else (ci["lo"], ci["hi"])


def scratch_params(params: Params, names: list[str], steps: int, epochs: int, warmup: int,
                   scenarios: list[str]) -> Params:
    """``params`` with the base off and every model of ``names`` trained ``steps`` steps from
    random weights, evaluated under ``scenarios``."""
    if steps % epochs:
        raise SystemExit(f"--steps {steps} is not a multiple of --epochs {epochs}")
    data = copy.deepcopy(params.data)
    data.setdefault("base", {})["enabled"] = False
    for name in names:
        if name not in data["models"]:
            raise SystemExit(f"{params.where}: models: has no model {name!r}")
        spec = data["models"][name]
        spec["train"] = {**(spec.get("train") or {}), "epochs": epochs, "max_steps_per_epoch": steps // epochs,
                         "warmup_steps": warmup, "val_every_epochs": epochs}
        spec["eval_scenarios"] = list(scenarios)
    return Params(data, params.where)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--dataset", default="nuscenes")
    parser.add_argument("--model", required=True, help="the prior expert (a key of models:)")
    parser.add_argument("--baseline", required=True, help="the prior-free model (a key of models:)")
    parser.add_argument("--steps", type=int, default=3700)
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=100)
    parser.add_argument("--data", type=Path, default=Path("data"))
    parser.add_argument("--work", type=Path, default=None, help="where the two trainings go (default: a temporary folder)")
    parser.add_argument("--score-only", action="store_true",
                        help="score the predictions already in --work (a finished run's), without training or predicting")
    args = parser.parse_args()
    if args.score_only and (args.work is None or not (args.work / "predictions").is_dir()):
        raise SystemExit(f"--score-only needs --work with the predictions of a finished run (no {args.work}/predictions)")
    params = Params.load(args.params)
    cfg = params.section(EvaluateConfig, "evaluate")
    own = list(params.data["models"].get(args.model, {}).get("scenarios") or [])
    scenarios = ["no_prior", *own]
    run_params = scratch_params(params, [args.baseline, args.model], args.steps, args.epochs, args.warmup, scenarios)
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        models, predictions = work / "models", work / "predictions"
        results = {}
        for name in (args.baseline, args.model):
            t0 = t1 = time.perf_counter()
            if not args.score_only:
                train_model(name, run_params, args.data, models, track=False, checkpoints_root_dir=work / "checkpoints")
                t1 = time.perf_counter()
                predict_model(name, run_params, args.data, models, predictions)
            results[name] = evaluate_model_with_replicates(name, args.dataset, cfg, args.data, predictions, models)
            print(f"{name}: {args.steps} steps from scratch, trained in {(t1 - t0) / 60:.1f} min, "
                  f"predicted and scored in {(time.perf_counter() - t1) / 60:.1f} min", flush=True)
    (m_metrics, m_reps), (b_metrics, b_reps) = results[args.model], results[args.baseline]
    mine, base = replicates_by_key(m_reps), replicates_by_key(b_reps)
    print()
    print(f"| model ({args.steps} steps from scratch) | scenario | model mAP^C | {args.baseline} mAP^C | "
          f"Δ (model − baseline) |")
    print("|---|---|---|---|---|")
    for scenario in scenarios:
        m, b = m_metrics["scenarios"][scenario], b_metrics["scenarios"][scenario]
        d_ci = interval(mine[(scenario, "mAP_C")] - base[(scenario, "mAP_C")], cfg.ci_level)
        print(f"| {args.model} | {scenario} | {percent_interval(m['mAP_C'], _ci(m))} | "
              f"{percent_interval(b['mAP_C'], _ci(b))} | {percent_interval(m['mAP_C'] - b['mAP_C'], d_ci, signed=True)} |")
    b_np = b_metrics["scenarios"]["no_prior"]
    for scenario in own:  # claim 1 in the paper's form: the expert under its scenario, the baseline under no_prior
        m = m_metrics["scenarios"][scenario]
        d_ci = interval(mine[(scenario, "mAP_C")] - base[("no_prior", "mAP_C")], cfg.ci_level)
        print(f"| {args.model} under {scenario}, {args.baseline} under no_prior (claim 1) | {scenario} | "
              f"{percent_interval(m['mAP_C'], _ci(m))} | {percent_interval(b_np['mAP_C'], _ci(b_np))} | "
              f"{percent_interval(m['mAP_C'] - b_np['mAP_C'], d_ci, signed=True)} |")
    print()
    for scenario in scenarios:
        mine_c, base_c = m_metrics["scenarios"][scenario]["AP_C"], b_metrics["scenarios"][scenario]["AP_C"]
        diffs = [f"{c} {100 * (v - base_c[c]):+.1f}" for c, v in mine_c.items()
                 if v is not None and base_c.get(c) is not None]
        print(f"per class, {scenario} (AP^C, model − baseline):", ", ".join(diffs))


if __name__ == "__main__":
    main()
