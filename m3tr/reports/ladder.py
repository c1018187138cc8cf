"""``m3tr ladder``: the claims as a function of training compute (the budget ladder).

Every model of the default study is a short fine-tune from a shared base, so a claim the
study decides one way may turn with more compute. The ladder trains the claim models of one
dataset (MapTRv2, the MapEX and M3TR experts, the generalist and the naive generalist) at
several budgets, as DVC experiments of the committed study, and decides every claim on each
rung with the same paired bootstrap as ``reports/tables/claims.md``.

Rungs (``--scales``, ``--base-scales``):

* ``1x``, ``2x``, ``4x``: every claim model's fine-tune with its optimizer steps per epoch
  multiplied (``++models.<name>.train.max_steps_per_epoch``; the epochs, and so the
  generalists' 54/24 ratio, stay); the base is the study's.
* ``base2x``: the base's steps per epoch doubled (``base.train.max_steps_per_epoch``), the
  fine-tunes at 1x.

``m3tr ladder queue`` queues one experiment per rung (``dvc exp run --queue -n ladder-<rung>``
with the overrides, targets the claim models' ``model@`` stages, so nothing else runs) and
``dvc queue start`` runs them one after the other; ``--dry-run`` prints the commands instead.
``m3tr ladder summarise`` reads each finished rung's metrics and bootstrap replicates from its
experiment (``dvc.api``: the metrics from git, the replicates from the DVC cache) and writes
``reports/ladder/ladder.md``, ``ladder.json`` and the figure ``ladder.png``; commit them, and
the next ``dvc repro`` puts the table in ``reports/tables/ladder.md`` and the rungs into the
claims table and its forest plot (:mod:`m3tr.reports.ladder_summary`).
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
from dataclasses import dataclass
from pathlib import Path

from m3tr.errors import InputError

#: experiment names are ``ladder-<rung>``
PREFIX = "ladder-"
#: the methods and regimes the claims compare (the query-encoder ablations are left out)
CLAIM_METHODS = ("maptrv2", "mapex", "m3tr")
CLAIM_REGIMES = ("no_prior", "expert", "generalist", "generalist_naive")


@dataclass(frozen=True)
class Rung:
    """One budget of the ladder.

    Attributes:
        name: ``1x``, ``2x``, ``4x`` (fine-tune scale) or ``base2x`` (base scale).
        scale: multiplier of every claim model's fine-tune steps per epoch.
        base_scale: multiplier of the base's steps per epoch.
    """

    name: str
    scale: int
    base_scale: int = 1

    @property
    def experiment(self) -> str:
        return PREFIX + self.name


def rungs(scales: list[int], base_scales: list[int]) -> list[Rung]:
    """The rungs of ``--scales`` (fine-tune multipliers) then ``--base-scales`` (base multipliers, 1x fine-tunes)."""
    out = [Rung(f"{s}x", s) for s in scales] + [Rung(f"base{b}x", 1, b) for b in base_scales]
    for r in out:
        if r.scale < 1 or r.base_scale < 1:
            raise InputError(f"ladder rung {r.name}: a scale must be a whole number >= 1")
    names = [r.name for r in out]
    if len(set(names)) != len(names):
        raise InputError(f"ladder rungs repeat: {names}")
    return out


def claim_models(params_path: str | Path, dataset: str) -> dict[str, int]:
    """``{claim model of dataset: its fine-tune steps per epoch}`` from ``params.yaml``.

    Raises:
        InputError: the dataset has no claim model; a claim model's steps per epoch are not
            fixed (``max_steps_per_epoch: null`` trains whole epochs, which cannot be scaled).
    """
    from m3tr.config import Params

    params = Params.load(params_path)
    raw = params.data
    default_steps = (raw.get("train") or {}).get("max_steps_per_epoch")
    out = {}
    for name, spec in (raw.get("models") or {}).items():
        spec = spec or {}
        if spec.get("dataset") != dataset or spec.get("method") not in CLAIM_METHODS:
            continue
        if spec.get("regime") not in CLAIM_REGIMES:
            continue
        steps = (spec.get("train") or {}).get("max_steps_per_epoch", default_steps)
        if steps is None:
            raise InputError(f"{params_path}: models.{name}: the ladder scales max_steps_per_epoch, "
                             "which is null (whole epochs); set it (train.max_steps_per_epoch)")
        out[name] = int(steps)
    if not out:
        raise InputError(f"{params_path}: no claim model of dataset {dataset!r} in models:")
    return out


def base_steps(params_path: str | Path) -> int:
    """The base's optimizer steps per epoch (``base.train.max_steps_per_epoch``, else ``train.``'s)."""
    from m3tr.config import Params

    raw = Params.load(params_path).data
    steps = ((raw.get("base") or {}).get("train") or {}).get(
        "max_steps_per_epoch", (raw.get("train") or {}).get("max_steps_per_epoch"))
    if steps is None:
        raise InputError(f"{params_path}: base.train.max_steps_per_epoch is null; the ladder scales it")
    return int(steps)


def queue_command(rung: Rung, models: dict[str, int], base: int) -> list[str]:
    """The ``dvc exp run --queue`` command line of one rung."""
    cmd = ["dvc", "exp", "run", "--queue", "-n", rung.experiment]
    for name, steps in models.items():
        if rung.scale != 1:
            cmd += ["-S", f"++models.{name}.train.max_steps_per_epoch={steps * rung.scale}"]
    if rung.base_scale != 1:
        cmd += ["-S", f"base.train.max_steps_per_epoch={base * rung.base_scale}"]
    return cmd + [f"model@{name}" for name in models]


def run_queue(args: argparse.Namespace) -> int:
    models = claim_models(args.params, args.dataset)
    base = base_steps(args.params)
    commands = [queue_command(r, models, base) for r in rungs(args.scales, args.base_scales)]
    if not args.dry_run:
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        if dirty:
            raise InputError("the ladder's experiments see only committed files: commit or stash the "
                             f"changes first ({dirty.splitlines()[0].strip()} ...)")
    for cmd in commands:
        print(shlex.join(cmd))
        if not args.dry_run:
            subprocess.run(cmd, check=True)
    if not args.dry_run:
        print(f"queued {len(commands)} experiments; run them with: dvc queue start  (then: m3tr ladder summarise)")
    return 0


def _ints(text: str) -> list[int]:
    try:
        return [int(t) for t in text.split(",") if t.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected whole numbers separated by commas, got {text!r}") from err


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="ladder_command", required=True)
    q = sub.add_parser("queue", help="queue one DVC experiment per rung (then: dvc queue start)")
    q.add_argument("--params", default="params.yaml")
    q.add_argument("--dataset", default="av2", help="the dataset whose claim models climb the ladder")
    q.add_argument("--scales", type=_ints, default=[1, 2, 4], help="fine-tune multipliers (default 1,2,4)")
    q.add_argument("--base-scales", type=_ints, default=[2], help="base multipliers, fine-tunes at 1x (default 2)")
    q.add_argument("--dry-run", action="store_true", help="print the commands, queue nothing")
    s = sub.add_parser("summarise", help="reports/ladder/ladder.md, ladder.json and ladder.png from the finished rungs")
    s.add_argument("--dataset", default="av2")
    s.add_argument("--repo", default=".", help="the repository holding the experiments")
    s.add_argument("--paper", default="reports/paper/m3tr_results.yaml", help="the paper's numbers (paper Δ)")
    s.add_argument("--out", default="reports/ladder", help="the folder of ladder.md, ladder.json, ladder.png")


def run(args: argparse.Namespace) -> int:
    if args.ladder_command == "queue":
        return run_queue(args)
    from m3tr.reports.ladder_summary import summarise

    summarise(args)
    return 0

