"""The ``m3tr`` user command.

Subcommands (each implemented in the library package it belongs to):

* ``m3tr show``      render one sample (cameras + BEV map) as PNG  (``m3tr.viz``)
* ``m3tr evaluate``  mAP / mAP^C of a prediction table              (``m3tr.evaluation.cli``)
* ``m3tr profile``   print a profile's overrides as ``-S`` arguments for ``dvc exp run``
* ``m3tr complete``  complete an outdated map of a log with a trained model  (``m3tr.completion.cli``)
* ``m3tr changes``   change detection on logs with annotated map changes (TbV)  (``m3tr.changes.cli``)
* ``m3tr seeds``     spread of a model's metric over training seeds (DVC experiments) (``m3tr.reports.seeds``)

Every subcommand runs through :func:`m3tr.errors.run_main`: an error a user can cause is
one line ``error: <message>`` on stderr and exit status 2 (``--debug`` or
``M3TR_DEBUG=1``: with its traceback). A module of :data:`SUBCOMMANDS` imports only what
its ``add_arguments`` needs at the top, so that ``m3tr`` starts quickly.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from m3tr.errors import DEBUG_ENV, DEBUG_FLAG, run_main

#: subcommand -> (module, help). Each module provides ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "show": ("m3tr.viz", "render one sample (camera images and BEV map) as PNG"),
    "evaluate": ("m3tr.evaluation.cli", "compute mAP and prior-aware mAP^C of a prediction table"),
    "profile": ("m3tr.profiles", "print the dvc exp run -S overrides of a profile"),
    "complete": ("m3tr.completion.cli", "complete an existing, outdated HD map of a log with a trained model"),
    "changes": ("m3tr.changes.cli", "evaluate change detection on logs with annotated map changes (TbV)"),
    "seeds": ("m3tr.reports.seeds", "spread of a model's mAP^C over training seeds, from 'dvc exp show --json'"),
    "ladder": ("m3tr.reports.ladder", "the claims per training budget: queue the ladder's DVC experiments, summarise them"),
}


def main(argv: list[str] | None = None) -> int:
    """``m3tr [-v] [--debug] SUBCOMMAND ...``; returns the exit status."""
    return run_main(_main, argv)


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="m3tr", description="HD map completion benchmark toolkit")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument(DEBUG_FLAG, action="store_true",
                        help=f"show the traceback of an error (also {DEBUG_ENV}=1); accepted anywhere on the line")
    sub = parser.add_subparsers(dest="command", required=True)
    # Only the chosen subcommand's module is imported (its arguments are all that is parsed).
    chosen = next((a for a in argv if a in SUBCOMMANDS), None)
    modules = {}
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text)
        if name != chosen:
            continue
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as err:
            if err.name != module_name:
                raise
            continue
        module.add_arguments(sp)
        modules[name] = module
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.command not in modules:
        parser.error(f"subcommand {args.command!r} is not available in this installation")
    return int(modules[args.command].run(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
