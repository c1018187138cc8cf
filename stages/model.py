"""Stage ``model@<model>``: train one entry of the ``models:`` section, then predict and score it.

One process trains the model, predicts the eval split under each scenario it is evaluated
on and scores the predictions (``docs/architecture.md``, "Stage start-up"); the training's
outputs, the predictions and the metrics stay outputs of their own.

Training: reads the model's plan file, which the ``check`` stage writes
(:func:`m3tr.study.planned_model`; its ``training`` carries the ``models:`` entry and the
``model:``, ``train:``, ``base:`` and validation ``evaluate:`` parameters as the model sees
them, :func:`m3tr.training.config.training_identity`), and the tables under ``data/``;
writes ``models/<model>/checkpoint.pt`` (the final training state), ``best.pt`` and
``run.json`` (MLflow run id, epochs, parameters), and the per-epoch training loss and
validation mAP (``--loss-curve``, ``--val-curve``: DVC plots). While it trains, the resume
state is in ``checkpoints/<model>/<fingerprint>/`` (outside the DVC output, which DVC
deletes before a re-run): a killed ``dvc repro`` / ``dvc exp run`` continues from it when
run again. The finished training stays there, so a re-run for ``predict:`` or ``evaluate:``
alone restores ``models/<model>/`` from it and trains nothing
(:func:`m3tr.training.pipeline.restore_finished`). Runs in MLflow: ``$MLFLOW_TRACKING_URI``
or ``sqlite:///mlflow.db`` (``train.mlflow: tables``: recorded, written to MLflow by ``tables``).

Evaluation (rank 0 alone under ``torchrun``; the other ranks end after the training): the
``predict:`` and ``evaluate:`` sections and ``models/<model>/best.pt`` (or ``checkpoint.pt``
with ``predict.checkpoint: last``); writes ``predictions/<model>/predictions.parquet``
(schema ``predictions``, with ``from_prior_query``), ``metrics/<model>.json`` (with the
precision-recall curves and bootstrap intervals per scenario, and the training's run id),
``bootstrap/<model>.parquet`` (the bootstrap replicates of mAP^C and mAP, for the intervals
of differences in the tables) and ``plots/pr/<model>/<scenario>.json`` (the curves as DVC
plot rows), each atomically.

Usage: ``python stages/model.py --model m3tr_generalist --model-plan reports/plan/m3tr_generalist.json
--data data --models models --loss-curve plots/train/m3tr_generalist.json --val-curve plots/val/m3tr_generalist.json
--predictions predictions --metrics metrics --bootstrap bootstrap --curves plots/pr``
(or ``torchrun --nproc_per_node 2 stages/model.py ...`` for DDP).
"""

from __future__ import annotations

import logging
import os

from m3tr.config import Params
from m3tr.errors import run_main
from m3tr.evaluation.config import EvaluateConfig
from m3tr.evaluation.pipeline import evaluate_model_with_replicates, pr_curve_rows
from m3tr.io import atomic_dir, write_json
from m3tr.schema import write_table
from m3tr.stages import parse_stage_args, stage_parser
from m3tr.study import planned_model
from m3tr.training.config import check_planned_training
from m3tr.training.pipeline import predict_model, train_model, training_curves


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__, model=True, data="root of labels/, split/, scenarios/",
                          models="the training's outputs go to MODELS/<model>/",
                          loss_curve="the training loss per epoch (JSON rows) to write",
                          val_curve="the validation mAP per epoch (JSON rows) to write",
                          predictions="writes PREDICTIONS/<model>/predictions.parquet",
                          metrics="writes METRICS/<model>.json", bootstrap="writes BOOTSTRAP/<model>.parquet",
                          curves="writes CURVES/<model>/<scenario>.json")
    parser.add_argument("--no-mlflow", action="store_true", help="do not track the training's run in MLflow")
    args = parse_stage_args(parser, argv)
    params = Params.load(args.params)
    cfg = params.section(EvaluateConfig, "evaluate")
    planned = planned_model(args.model, params, args.model_plan)
    check_planned_training(args.model, params, args.model_plan)
    summary = train_model(args.model, params, args.data, args.models, track=not args.no_mlflow)
    if os.environ.get("RANK", "0") != "0":
        return 0
    loss, validation = training_curves(summary["history"])
    write_json(args.loss_curve, loss)
    write_json(args.val_curve, validation)
    logging.getLogger("model").info(
        "%s: %d steps%s, best %s = %s (epoch %s), run %s", args.model, summary["global_step"],
        f" (restored from {summary['restored_from']})" if summary["restored_from"] else "",
        summary["best_metric"], summary["best_value"], summary["best_epoch"], summary["run_id"],
    )
    predict_model(args.model, params, args.data, args.models, args.predictions)
    merge = cfg.prior_merge_m if planned.regime == "no_prior" else None  # the prior-free baseline, merged with the prior
    metrics, replicates = evaluate_model_with_replicates(args.model, planned.dataset, cfg, args.data, args.predictions,
                                                         args.models, merge_prior_m=merge)
    write_table(replicates, args.bootstrap / f"{args.model}.parquet", "bootstrap")
    with atomic_dir(args.curves / args.model) as tmp:
        for scenario, rows in pr_curve_rows(metrics).items():
            write_json(tmp / f"{scenario}.json", rows)
    write_json(args.metrics / f"{args.model}.json", metrics)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
