"""Stage ``stale@<dataset>``: the stale map priors of one split's logs of an AV2-layout dataset, with their changes.

Reads ``params.yaml`` sections ``stale`` and ``datasets.<dataset>.root``, the split and samples
tables of the dataset (which logs are in ``stale.split``), each log's map JSON and poses; writes
``OUT/<log_id>/<map file>`` (the stale prior, AV2 map JSON), ``OUT/changes.parquet``
(table ``map_changes``) and the summary (change counts by type). See :mod:`m3tr.changes.stale`.

Usage: ``python stages/stale.py --dataset av2 --data data --out data/stale/av2 --summary data/stale/av2_summary.json``
"""

from __future__ import annotations

from m3tr.changes.stage import write_stale_priors
from m3tr.config import Params
from m3tr.errors import run_main
from m3tr.stages import parse_stage_args, stage_parser


def main(argv: list[str] | None = None) -> int:
    parser = stage_parser(__doc__, dataset=True, data="root of labels/, split/", out="writes OUT/<log_id>/ and OUT/changes.parquet",
                          summary="metrics file to write")
    args = parse_stage_args(parser, argv)
    write_stale_priors(Params.load(args.params), args.dataset, args.data, args.out, args.summary)
    return 0


if __name__ == "__main__":
    raise SystemExit(run_main(main))
