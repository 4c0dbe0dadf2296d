"""``sb3-hjsafe grid``: the experiment grid of one YAML file, here or on Ray."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
    gr = commands.add_parser("grid", help="the paper's experiment grid from one YAML file, here or on a Ray cluster")
    gr.add_argument("grid", help="grid file (zoo_configs/grids/*.yml; fields: docs/guide/grid.md)")
    gr.add_argument("--output", default=None, help="grid folder (default: runs/grid/<grid file name>); re-run to resume")
    gr.add_argument(
        "--backend", choices=("local", "ray"), default="local", help="run the steps here (default) or as Ray tasks"
    )
    gr.add_argument("--address", default=None, help="Ray cluster to join (with --backend ray; default: start a local one)")
    gr.add_argument("--dry-run", action="store_true", help="list the steps, done or not, with their commands; run nothing")
    gr.add_argument(
        "--only",
        nargs="+",
        default=None,
        metavar="PATTERN",
        help="run only the steps matching these shell patterns (a step's name or its cell: 'dinov2_cls-frozen-*'), "
        "with the steps they need",
    )


def _grid(args: argparse.Namespace) -> int:
    from sb3_hjsafe.grid import GridStepError, grid_status, load_grid, run_grid

    spec = load_grid(args.grid)
    output = Path(args.output or Path("runs/grid") / Path(args.grid).stem)
    if args.dry_run:
        status = grid_status(spec, output)
        for step in status["steps"]:
            print(f"[{'done' if step['done'] else '    '}] {step['name']}: {step['command']}")
        for reason in status["left_out"]:
            print(f"left out: {reason}")
        return 0
    try:
        plan = run_grid(spec, output, backend=args.backend, address=args.address, only=args.only or ())
    except GridStepError as error:
        print(
            f"sb3-hjsafe grid: {error}\nfix the cause and run the same command again: finished steps are skipped",
            file=sys.stderr,
        )
        return 1
    print(f"grid done: {len(plan.cells())} cells in {output}; its table: sb3-hjsafe report {output}")
    return 0


#: command -> handler
HANDLERS = {"grid": _grid}
