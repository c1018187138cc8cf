"""``m3tr complete``: complete an existing, outdated HD map of a log with a trained model.

    m3tr complete --model models/<name> --log <AV2 log dir> --map <prior .json | .osm> \
        [--origin LAT LON] [--drop-classes centerline ...] [--drop-ids ID ...] [--scenario S] \
        [--params params.yaml] [--min-score 0.3] [--detect-changes [--change-threshold 0.5]] \
        [--device auto] --out completed/

The command reads the model's checkpoint, the log's samples and the map, drops what the
user says is outdated, runs the model on every sample and merges the samples into one map
of the log (``docs/completion.md``). ``--params`` takes the ``labels:``, ``scenarios:`` and
``complete:`` (merge, drivable outline) and ``changes:`` (threshold, displacement scale)
sections from a parameter file (a section it lacks keeps the project's defaults); without it
the project's defaults apply. Bad input fails before anything is written.

``--out`` is checked before any work (:func:`m3tr.io.check_outputs`): it may not be, contain
or lie inside ``--model``, ``--log``, ``--map`` or ``--params``, must be creatable, and an
existing folder is replaced only if a completion wrote it (its own ``summary.json``) or
with ``--force``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from m3tr.constants import SCENARIOS, check_classes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, type=Path, help="trained model folder (models/<name>, with best.pt)")
    parser.add_argument("--log", required=True, type=Path, help="AV2-layout log directory ({root}/{split}/{log_id})")
    parser.add_argument("--map", required=True, type=Path, help="the prior: AV2 log_map_archive_*.json or Lanelet2 .osm")
    parser.add_argument("--origin", type=float, nargs=2, metavar=("LAT", "LON"),
                        help="WGS84 origin of the map frame (Lanelet2: projection; outputs in WGS84)")
    parser.add_argument("--drop-classes", nargs="+", default=[], metavar="CLASS", help="outdated classes (e.g. centerline)")
    parser.add_argument("--drop-ids", nargs="+", type=int, default=[], metavar="ID", help="outdated lanelet ids")
    parser.add_argument("--scenario", metavar="S", help=f"drop per sample by a benchmark scenario ({', '.join(SCENARIOS)})")
    parser.add_argument("--params", type=Path, help="read labels:, scenarios:, complete: from this parameter file")
    parser.add_argument("--min-score", type=float, default=None, help="predicted elements in the OSM and figure (default 0.3)")
    parser.add_argument("--update-mode", default="remove", choices=("remove", "tag"),
                        help="updated_map.osm: remove the outdated prior primitives (default) or tag them m3tr:outdated=yes")
    parser.add_argument("--detect-changes", action="store_true",
                        help="judge the kept prior elements with the model's prior queries and drop the outdated ones too "
                             "(outputs prior_changes.parquet, changes.geojson)")
    parser.add_argument("--change-threshold", type=float, default=None,
                        help="outdated score at which a prior element is dropped (default: changes.threshold, 0.5)")
    parser.add_argument("--device", default=None, choices=("auto", "cpu", "cuda"))
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--out", required=True, type=Path,
                        help="output folder (replaced as a whole; an existing folder only if a completion wrote it)")
    parser.add_argument("--force", action="store_true",
                        help="replace an existing --out folder that holds no completion of its own")


def run(args: argparse.Namespace) -> int:
    from m3tr.completion.config import CompleteConfig, DropSpec
    from m3tr.completion.outputs import DEFAULT_MIN_SCORE, is_completion_folder, write_completion
    from m3tr.completion.pipeline import complete_log
    from m3tr.config import from_dict, load_yaml
    from m3tr.datasets.config import LabelsConfig
    from m3tr.errors import ConfigError
    from m3tr.io import FOLDER, check_outputs, require_file
    from m3tr.maps.geo import GeoOrigin
    from m3tr.scenarios.config import ScenariosConfig

    if args.min_score is not None and not 0.0 <= args.min_score <= 1.0:  # also NaN
        raise ConfigError(f"--min-score: must be a score in [0, 1], got {args.min_score}")
    check_outputs({"--out": (args.out, FOLDER)},
                  {"--model": args.model, "--log": args.log, "--map": args.map, "--params": args.params})
    if args.out.is_dir() and any(args.out.iterdir()) and not is_completion_folder(args.out) and not args.force:
        raise ConfigError(f"--out {args.out}: an existing folder that holds no completion (no summary.json of m3tr "
                          "complete); it would be replaced as a whole: give a new folder, or --force to replace it")

    from m3tr.changes.config import ChangesConfig
    from m3tr.changes.detect import Detection

    labels, scenarios, complete, changes = LabelsConfig(), ScenariosConfig(), CompleteConfig(), ChangesConfig()
    if args.params is not None:
        data = load_yaml(require_file(args.params, "parameter file not found"))
        sections = {"labels": LabelsConfig, "scenarios": ScenariosConfig, "complete": CompleteConfig,
                    "changes": ChangesConfig}
        parsed = {name: from_dict(cls, data[name], f"{args.params}:{name}") if name in data else cls()
                  for name, cls in sections.items()}
        labels, scenarios, complete, changes = parsed["labels"], parsed["scenarios"], parsed["complete"], parsed["changes"]
    if args.change_threshold is not None and not 0.0 <= args.change_threshold <= 1.0:  # also NaN
        raise ConfigError(f"--change-threshold: must be a score in [0, 1], got {args.change_threshold}")
    if args.change_threshold is not None and not args.detect_changes:
        raise ConfigError("--change-threshold: only with --detect-changes")
    detection = None
    if args.detect_changes:
        detection = Detection(changes.threshold if args.change_threshold is None else args.change_threshold,
                              changes.displacement_scale_m)
    if args.scenario is not None and args.scenario not in SCENARIOS:
        raise ConfigError(f"--scenario: unknown scenario {args.scenario!r}; known: {list(SCENARIOS)}")
    check_classes(args.drop_classes, "--drop-classes")
    drop = DropSpec(tuple(args.drop_classes), tuple(args.drop_ids), args.scenario)
    origin = GeoOrigin(*args.origin) if args.origin else None
    result = complete_log(args.model, args.log, args.map, drop, origin, labels, scenarios, complete.merge,
                          complete.drivable_outline, args.device or complete.device, progress=not args.no_progress,
                          detection=detection)
    min_score = DEFAULT_MIN_SCORE if args.min_score is None else args.min_score
    summary = write_completion(result, args.out, min_score, args.update_mode)
    for warning in summary["warnings"]:
        sys.stderr.write(f"warning: {warning}\n")
    by = summary["merged"]["by_source"]
    sys.stdout.write(
        f"completed {summary['samples']['n_completed']} of {summary['samples']['n']} samples of {result.samples.log_id}; "
        f"merged map: {sum(by['prior'].values())} prior + {sum(by['predicted'].values())} predicted elements\n"
        + "".join(f"  {src:<10}" + " ".join(f"{c}={n}" for c, n in counts.items()) + "\n" for src, counts in by.items())
        + (f"change detection: {summary['changes']['outdated']} of {summary['changes']['scored']} scored prior "
           f"elements judged outdated (threshold {summary['changes']['threshold']:g})\n" if "changes" in summary else "")
        + f"outputs in {args.out}: {', '.join(summary['outputs'])}\n"
    )
    return 0
