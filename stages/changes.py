"""Stage ``changes@<model>``: change detection on the stale priors, against a prior-free baseline.

Reads the model's plan file (from the ``check`` stage), ``params.yaml`` sections ``changes``,
``stale``, ``labels``, ``evaluate`` (bootstrap) and ``datasets.av2.root``; the split and
samples tables of ``av2``; ``models/<model>/best.pt`` and the baseline's; the stale priors
(``stale`` stage) and each log's sensor files and true map. Writes ``OUT/<model>/elements.parquet``
(table ``change_elements``: every prior element of every sample, its truth and both scores),
``OUT/<model>/changes.png`` and ``METRICS/<model>.json`` (AP per change type, both scores,
paired intervals). See :mod:`m3tr.changes.stage`.

Usage: ``python stages/changes.py --model m3tr_generalist --model-plan reports/plan/m3tr_generalist.json
--data data --models models --stale data/stale/av2 --out changes --metrics metrics/changes``
"""

from __future__ import annotations

from m3tr.changes.stage import run_changes
from m3tr.config import Params
from m3tr.errors import run_main
from m3tr.stages import parse_stage_args, stage_parser
from m3tr.study import planned_model


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__, model=True, data="root of labels/, split/", models="reads MODELS/<model>/best.pt",
                          stale="the stale priors (stale stage)", out="writes OUT/<model>/",
                          metrics="writes METRICS/<model>.json")
    args = parse_stage_args(parser, argv)
    params = Params.load(args.params)
    planned_model(args.model, params, args.model_plan)
    run_changes(args.model, params, args.data, args.models, args.stale, args.out / args.model,
                args.metrics / f"{args.model}.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
