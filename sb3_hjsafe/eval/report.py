"""The paper's closed-loop table from several evaluated runs: one row per backbone, fine-tuning and switching rule.

Each run folder is what ``sb3-hjsafe train`` wrote (``config.yml`` names the backbone) plus the
``evaluation.json`` / ``evaluation_lookahead.json`` that ``sb3-hjsafe evaluate`` wrote beside the model.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import yaml

from sb3_hjsafe.eval.closed_loop import format_rate

#: evaluation files and the switching rule each holds
EVALUATIONS = {"evaluation.json": "critic-only", "evaluation_lookahead.json": "dynamics lookahead"}


def run_rows(run_dir: str | Path) -> list[dict[str, Any]]:
    """The table rows of one run folder (one per evaluation file found).

    :param run_dir: a training output folder holding ``config.yml`` and at least one evaluation file.
    """
    run_dir = Path(run_dir)
    config_file = run_dir / "config.yml"
    if not config_file.is_file():
        raise FileNotFoundError(f"{run_dir} is not a training run: it has no config.yml (written by sb3-hjsafe train)")
    config = yaml.safe_load(config_file.read_text()) or {}
    backbone = config.get("backbone")
    if backbone is None:
        extractor = (config.get("policy_kwargs") or {}).get("features_extractor_class", "SB3 default")
        backbone = f"{extractor} (from scratch)"
    finetuned = bool(config.get("finetune", False)) or config.get("backbone") is None
    margin = config.get("margin", "info")
    margin = "classifier h(z)" if isinstance(margin, dict) else f"{margin}"
    rows = []
    for file_name, mode in EVALUATIONS.items():
        path = run_dir / file_name
        if not path.is_file():
            continue
        report = json.loads(path.read_text())
        rows.append(
            {
                "run": run_dir.name,
                "backbone": backbone,
                "fine-tuned": finetuned,
                "margin": margin,
                "mode": mode,
                "tau": report["tau"],
                "unshielded": report["unshielded"],
                "shielded": report["shielded"],
            }
        )
    if not rows:
        raise FileNotFoundError(f"{run_dir} holds no evaluation: run `sb3-hjsafe evaluate --model {run_dir / 'model.zip'}`")
    return rows


def closed_loop_table(run_dirs: Sequence[str | Path]) -> str:
    """A markdown table of every run's evaluations, with the shielded violations as a share of the nominal's."""
    if not run_dirs:
        raise ValueError("closed_loop_table needs at least one run folder")
    lines = [
        "| backbone | fine-tuned | margin | switching rule | tau | violations / episode (nominal) | shielded / nominal | "
        "success (nominal) | interventions / episode | decision (ms) |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for run_dir in run_dirs:
        for row in run_rows(run_dir):
            shielded, nominal = row["shielded"], row["unshielded"]
            alone = nominal["violations_per_episode"]
            share = f"{100 * shielded['violations_per_episode'] / alone:.0f}%" if alone > 0 else "n/a"
            lines.append(
                f"| {row['backbone']} | {'yes' if row['fine-tuned'] else 'no'} | {row['margin']} | {row['mode']} | "
                f"{row['tau']:g} | "
                f"{shielded['violations_per_episode']:.2f} ({nominal['violations_per_episode']:.2f}) | {share} | "
                f"{format_rate(shielded['success_rate'])} ({format_rate(nominal['success_rate'])}) | "
                f"{shielded['interventions_per_episode']:.1f} | {shielded['mean_decision_ms']:.1f} |"
            )
    return "\n".join(lines) + "\n"
