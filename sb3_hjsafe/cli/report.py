"""``sb3-hjsafe report``, ``probe-report`` and ``brs``: tables and figures of runs that were trained."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import yaml


def add_parsers(commands: Any) -> None:
    """Add this module's commands to ``sb3-hjsafe``'s subparsers."""
    rep = commands.add_parser(
        "report", help="a grid folder's tables and figures, or the closed-loop table of several evaluated training runs"
    )
    rep.add_argument(
        "runs",
        nargs="+",
        help="a grid folder (sb3-hjsafe grid), one or more results.json files of one grid (merged), or training "
        "folders holding evaluation.json",
    )
    rep.add_argument(
        "--output",
        default=None,
        help="grid: the report folder (default: <grid>/report); results files: the merged results file (*.json) or "
        "a markdown file; runs: a markdown file (default: print)",
    )
    pr = commands.add_parser(
        "probe-report", help="the paper's correlation table and accuracy figure of several failure-classifier runs"
    )
    pr.add_argument("runs", nargs="+", help="train-classifier output folders (each holds a metrics.json)")
    pr.add_argument("--output", required=True, help="folder for probe_table.md and accuracy.png")
    brs = commands.add_parser("brs", help="learned vs ground-truth BRS of a Dubins safety critic")
    brs.add_argument("--model", required=True)
    brs.add_argument("--theta", type=float, default=0.0)
    brs.add_argument("--output", default=None, help="figure path (default: brs.png beside the model)")


def _report(args: argparse.Namespace) -> int:
    from sb3_hjsafe.common.utils import write_text_atomic
    from sb3_hjsafe.eval.report import closed_loop_table

    if len(args.runs) == 1 and (Path(args.runs[0]) / "grid.yml").is_file():
        from sb3_hjsafe.grid.report import grid_report

        grid_report(args.runs[0], args.output)
        return 0
    if all(run.endswith(".json") for run in args.runs):  # results files of one grid (report's results.json)
        from sb3_hjsafe.common.utils import write_json_atomic
        from sb3_hjsafe.grid.report import closed_loop_markdown, closed_loop_rows, merge_results

        results = merge_results(args.runs)
        table = closed_loop_markdown(closed_loop_rows(results["cells"]))
        if args.output and args.output.endswith(".json"):  # the merged results file
            write_json_atomic(args.output, results)
            print(table)
            return 0
    elif any(run.endswith(".json") for run in args.runs):
        raise ValueError(f"give results files or training folders, not both: {args.runs}")
    else:
        table = closed_loop_table(args.runs)
    if args.output:
        write_text_atomic(args.output, table)
    print(table)
    return 0


def _probe_report(args: argparse.Namespace) -> int:
    from sb3_hjsafe.classifier import accuracy_scatter, probe_table
    from sb3_hjsafe.classifier.trainer import METRICS_FILE
    from sb3_hjsafe.common.utils import write_text_atomic

    results = []
    for run in map(Path, args.runs):
        if not (run / METRICS_FILE).is_file():
            raise FileNotFoundError(f"no {METRICS_FILE} in {run}: pass the output folders of train-classifier runs")
        result = json.loads((run / METRICS_FILE).read_text())
        if "backbone_kwargs" not in result and (run / "config.yml").is_file():  # a run from before metrics kept them
            result["backbone_kwargs"] = (yaml.safe_load((run / "config.yml").read_text()) or {}).get("backbone_kwargs")
        results.append(result)
    output = Path(args.output)
    table = probe_table(results)
    write_text_atomic(output / "probe_table.md", table + "\n")
    accuracy_scatter(results, output / "accuracy.png")
    print(table)
    return 0


def _brs(args: argparse.Namespace) -> int:
    from sb3_hjsafe.envs import DubinsCarEnv
    from sb3_hjsafe.eval.brs import brs_comparison, dubins_options_of
    from sb3_hjsafe.hj.algorithms import load_safety_model

    model = load_safety_model(args.model, device="cpu")
    figure = Path(args.output) if args.output else Path(args.model).parent / "brs.png"
    metrics = brs_comparison(model, DubinsCarEnv(**dubins_options_of(model)), figure_path=figure, theta=args.theta)
    print(json.dumps(metrics, indent=2))
    return 0


#: command -> handler
HANDLERS = {"report": _report, "probe-report": _probe_report, "brs": _brs}
