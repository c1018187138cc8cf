"""Stage ``base@<dataset>``: train the shared prior-free base of one dataset.

Reads ``params.yaml`` sections ``base`` (enabled, which checkpoint the models start from,
the base's own ``train`` overrides), ``model`` (with the ``maptrv2`` method preset: no
prior) and ``train``, and the dataset's tables under ``data/``; writes
``models/base/<dataset>/checkpoint.pt``, ``best.pt`` and ``run.json``, which every model
of the dataset starts from (``model@<model>`` depends on this folder). With
``base.enabled: false`` it trains nothing and ``run.json`` says so. It first reads the
base's plan file, which the ``check`` stage writes (:func:`m3tr.study.planned_base`). While
it trains, the resume state is in ``checkpoints/base/<dataset>/<fingerprint>/``: a killed
``dvc repro`` continues from it when run again.

Usage: ``python stages/base.py --dataset av2 --base-plan reports/plan/base/av2.json --data data --models models``
"""

from __future__ import annotations

import logging

from m3tr.config import Params
from m3tr.errors import run_main
from m3tr.stages import parse_stage_args, stage_parser
from m3tr.study import planned_base
from m3tr.training.config import base_train_config
from m3tr.training.pipeline import train_base


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__, dataset=True, base_plan="the base's plan file (written by check)",
                          data="root of labels/, split/, scenarios/", models="outputs go to MODELS/base/<dataset>/")
    parser.add_argument("--no-mlflow", action="store_true", help="do not track the run in MLflow")
    args = parse_stage_args(parser, argv)
    params = Params.load(args.params)
    base_train_config(params)  # a bad base: key fails here, naming it
    planned_base(args.dataset, params, args.base_plan)
    summary = train_base(args.dataset, params, args.data, args.models, track=not args.no_mlflow)
    if summary["enabled"]:
        logging.getLogger("base").info("base of %s: %d steps, run %s", args.dataset, summary["global_step"],
                                       summary["run_id"])
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
