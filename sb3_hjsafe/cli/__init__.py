"""The ``sb3-hjsafe`` command (also ``python -m sb3_hjsafe``), one module per group of commands (as rl-zoo3 keeps
``train.py`` and ``enjoy.py``): :mod:`~sb3_hjsafe.cli.train` (quickstart, train, config),
:mod:`~sb3_hjsafe.cli.evaluate`, :mod:`~sb3_hjsafe.cli.shield` (shield, export), :mod:`~sb3_hjsafe.cli.grid`,
:mod:`~sb3_hjsafe.cli.report` (report, probe-report, brs) and :mod:`~sb3_hjsafe.cli.data` (collect,
train-classifier, train-wm)."""

from __future__ import annotations

import argparse
import sys
import traceback
from collections.abc import Sequence

from sb3_hjsafe.cli import data, evaluate, grid, report, shield, train
from sb3_hjsafe.cli.common import NOMINAL_ALGOS
from sb3_hjsafe.cli_errors import DEBUG_VARIABLE, debug_requested, describe

#: the command groups, in the order ``sb3-hjsafe --help`` lists their commands
GROUPS = (train, evaluate, shield, grid, report, data)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sb3-hjsafe", description="Latent HJ safety filters for Stable-Baselines3.")
    parser.add_argument(
        "--debug", action="store_true", help=f"print the whole traceback of a failure (or set {DEBUG_VARIABLE}=1)"
    )
    commands = parser.add_subparsers(dest="command", required=True)
    for group in GROUPS:
        group.add_parsers(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {name: handler for group in GROUPS for name, handler in group.HANDLERS.items()}
    try:
        return handlers[args.command](args)
    except Exception as error:  # every failure is reported with its cause (cli_errors), never as a bare traceback
        if debug_requested(args.debug):
            traceback.print_exc()
        else:
            print(f"sb3-hjsafe {args.command}: error: {describe(error)}", file=sys.stderr)
        return 2


__all__ = ["NOMINAL_ALGOS", "build_parser", "main"]
