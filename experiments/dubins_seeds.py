"""The quickstart's config over several training seeds: the headline numbers of the main job, with their spread.

    python -m experiments.dubins_seeds --jobs 2             # seeds 0 1 2, two at a time, one torch thread each

Each seed is a full ``run_quickstart`` in ``<output>/seed<N>`` (training resumes from its checkpoints there, and
a seed whose run trained with the config's hyperparameters and was evaluated on as many episodes is read back
instead of run again).
``benchmarks/results/dubins_seeds.json`` gets ``seeds`` (one ``results.json`` per seed), and ``mean`` and ``std``
(sample standard deviation) of the fields below, with the share of the PID's violations each seed keeps.
"""

from __future__ import annotations

import argparse
import json
import statistics
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import yaml

from benchmarks.common import save
from sb3_hjsafe.quickstart import ENV_ID, run_quickstart
from sb3_hjsafe.zoo.config import config_path, load_hyperparameters

#: the fields of results.json summarised over seeds, by their path in it
FIELDS = (
    "recoverable.shielded.violations_per_episode",
    "recoverable.unshielded.violations_per_episode",
    "recoverable.oracle.violations_per_episode",
    "recoverable.shielded.success_rate",
    "recoverable.unshielded.success_rate",
    "recoverable.shielded.interventions_per_episode",
    "shielded.violations_per_episode",
    "unshielded.violations_per_episode",
    "shielded.success_rate",
    "unshielded.success_rate",
    "shielded.interventions_per_episode",
    "brs_iou",
    "brs_unsafe_called_safe",
    "tau",
    "train_seconds",
    "wall_seconds",
)


def field(results: dict[str, Any], path: str) -> float:
    value: Any = results
    for key in path.split("."):
        value = value[key]
    return float(value)


def derived(results: dict[str, Any]) -> dict[str, float]:
    """Shares of the PID's numbers a seed's filter keeps (violations) and reaches (success)."""
    out = {}
    for prefix, where in (("recoverable.", results["recoverable"]), ("", results)):
        alone, kept = where["unshielded"], where["shielded"]
        out[f"{prefix}violation_share"] = kept["violations_per_episode"] / max(alone["violations_per_episode"], 1e-12)
        out[f"{prefix}success_share"] = kept["success_rate"] / max(alone["success_rate"], 1e-12)
    return out


def run_seed(output: Path, seed: int, config: str | None, threads: int, n_episodes: int) -> dict[str, Any]:
    folder = output / f"seed{seed}"
    done, trained = folder / "results.json", folder / "train" / "config.yml"
    if done.is_file() and trained.is_file():  # a finished seed trained with these hyperparameters is read back
        results = json.loads(done.read_text())
        wanted = yaml.safe_load(yaml.safe_dump(load_hyperparameters(config_path("hjdqn", config), ENV_ID)))
        if yaml.safe_load(trained.read_text()) == wanted and results.get("n_episodes") == n_episodes:
            return results
    return run_quickstart(folder, n_episodes=n_episodes, seed=seed, threads=threads, config=config, progress_bar=False)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--config", default=None, help="YAML with a sb3_hjsafe/DubinsCar-v0 entry (default: the quickstart's)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads per run (default: 1, the quickstart's)")
    parser.add_argument("--jobs", type=int, default=1, help="seeds run at the same time (default: 1)")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--output", default="runs/dubins_seeds", help="folder of the runs (default: runs/dubins_seeds)")
    parser.add_argument("--name", default="dubins_seeds", help="result file stem in benchmarks/results")
    args = parser.parse_args()
    if len(args.seeds) < 1 or args.jobs < 1:
        parser.error("--seeds needs at least one seed and --jobs at least 1")
    output = Path(args.output)
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(run_seed, output, s, args.config, args.threads, args.episodes) for s in args.seeds]
        seeds = [future.result() for future in futures]
    rows = [{**{path: field(r, path) for path in FIELDS}, **derived(r)} for r in seeds]
    keys = list(rows[0])
    summary = {
        "command": "python -m experiments.dubins_seeds "
        + " ".join(f"--{k} {v}" for k, v in (("config", args.config), ("threads", args.threads), ("jobs", args.jobs)) if v),
        "config": str(config_path("hjdqn", args.config)),
        "jobs": args.jobs,
        "seeds": seeds,
        "per_seed": rows,
        "mean": {k: statistics.fmean(row[k] for row in rows) for k in keys},
        "std": {k: statistics.stdev(row[k] for row in rows) if len(rows) > 1 else float("nan") for k in keys},
        "worst": {
            "recoverable.violation_share": max(row["recoverable.violation_share"] for row in rows),
            "recoverable.success_share": min(row["recoverable.success_share"] for row in rows),
        },
    }
    path = save(args.name, summary)
    for k in keys:
        print(f"{k:50s} {summary['mean'][k]:10.3f} +- {summary['std'][k]:.3f}")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
