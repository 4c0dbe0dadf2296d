"""Where the spread of a filter's result over training seeds comes from, read from a trade-off results file.

A trade-off results file (``experiments.maniskill_filter``, ``experiments.car_goal_filter``) holds, for each
training seed of a filter (``"NAME, seed K"``), every test episode of the nominal alone and of the shielded nominal
at every tau of its grid, each episode under its own seed. Three sources of the seeds' spread are told apart:

* **the test episodes**: for each seed and tau, a paired bootstrap over the test seeds (a resample draws the same
  episode seeds for the nominal and the shielded run) of the share of the nominal's violations kept; its standard
  deviation is what 50 other test episodes would move that seed's number by, with the critic unchanged;
* **the tau choice**: the spread over the seeds at the taus each chose on its validation episodes, against the
  spread at each tau all seeds share;
* **the heavy tail**: the share of all violations in the worst tenth of the episodes, and the same two spreads for
  the share of episodes with a violation, a measure each episode moves by at most one.

Nothing is run again: the file's episodes are all it reads. Writes ``benchmarks/results/<--results>.json``.

    python -m experiments.filter_spread benchmarks/results/maniskill_filter.json --results maniskill_spread
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import save, spread
from experiments.common import SEED_SUFFIX

#: what a measure counts in one episode: its violation steps, or whether it had any
MEASURES = {"violations": lambda episode: float(episode["violations"]), "any_violation": lambda e: float(e["violations"] > 0)}
#: the worst share of episodes whose violations :func:`tail_share` sums
TAIL = 0.1


def paired_share(
    alone: list[dict[str, Any]], shielded: list[dict[str, Any]], measure: str, n_boot: int, seed: int
) -> dict[str, float]:
    """The shielded run's total of ``measure`` as a share of the nominal's, and its paired bootstrap spread.

    :param alone: the nominal's episodes (``seed``, ``violations``).
    :param shielded: the shielded nominal's episodes of the same seeds.
    :param measure: a key of :data:`MEASURES`.
    :param n_boot: bootstrap resamples.
    :param seed: the resampling generator's seed.
    :return: ``share`` (on the episodes as run), ``sd`` and the 2.5% / 97.5% quantiles ``low`` / ``high`` of the
        resampled shares (resamples where the nominal has none of ``measure`` are left out).
    """
    if measure not in MEASURES:
        raise ValueError(f"unknown measure {measure!r}; valid measures: {sorted(MEASURES)}")
    if isinstance(n_boot, bool) or not isinstance(n_boot, int) or n_boot < 2:
        raise ValueError(f"n_boot must be a whole number of resamples, at least 2; got {n_boot!r}")
    by_seed = {episode["seed"]: episode for episode in shielded}
    if sorted(by_seed) != sorted(episode["seed"] for episode in alone):
        raise ValueError("the shielded and the nominal's episodes must be of the same seeds, to be paired")
    count = MEASURES[measure]
    nominal = np.array([count(episode) for episode in alone])
    filtered = np.array([count(by_seed[episode["seed"]]) for episode in alone])
    if nominal.sum() == 0:
        raise ValueError(f"the nominal has no {measure} in these episodes: there is no share to take")
    rows = np.random.default_rng(seed).integers(0, len(nominal), (n_boot, len(nominal)))
    totals = nominal[rows].sum(axis=1)
    shares = filtered[rows].sum(axis=1)[totals > 0] / totals[totals > 0]
    return {
        "share": float(filtered.sum() / nominal.sum()),
        "sd": float(shares.std(ddof=1)),
        "low": float(np.quantile(shares, 0.025)),
        "high": float(np.quantile(shares, 0.975)),
    }


def tail_share(episodes: list[dict[str, Any]], fraction: float = TAIL) -> float:
    """The share of all violations in the worst ``fraction`` of the episodes (at least one episode; 0 without any)."""
    violations = np.sort([episode["violations"] for episode in episodes])[::-1]
    total = violations.sum()
    return float(violations[: max(1, math.ceil(fraction * len(violations)))].sum() / total) if total else 0.0


def seed_draws(results: dict[str, Any], name: str) -> dict[str, dict[str, Any]]:
    """The filters of a results file that are training seeds of the filter ``name`` (``"NAME, seed K"``)."""
    draws = {
        key: value for key, value in results["filters"].items() if SEED_SUFFIX in key and key.partition(SEED_SUFFIX)[0] == name
    }
    if len(draws) < 2:
        groups = sorted({key.partition(SEED_SUFFIX)[0] for key in results["filters"] if SEED_SUFFIX in key})
        raise ValueError(f"no two training seeds of a filter named {name!r} in the results file; filters with seeds: {groups}")
    return draws


def spread_sources(results: dict[str, Any], name: str, n_boot: int = 2000, seed: int = 0) -> dict[str, Any]:
    """Each seed's shares with their bootstrap spreads, and the spread over seeds at chosen and at common taus.

    :param results: a trade-off results file's contents.
    :param name: the filter whose seeds to compare.
    :param n_boot: bootstrap resamples per seed, tau and measure.
    :param seed: the resampling seed.
    """
    draws = seed_draws(results, name)
    per_seed: dict[str, Any] = {}
    for key, draw in draws.items():
        alone = draw["alone"]["episodes"]
        per_seed[key] = {
            "chosen_tau": draw["tau"],
            "taus": {
                tau: {measure: paired_share(alone, row["episodes"], measure, n_boot, seed) for measure in MEASURES}
                | {"tail_share": tail_share(row["episodes"])}
                for tau, row in draw["shielded"].items()
            },
        }
    first = next(iter(draws.values()))
    common = sorted(set.intersection(*(set(draw["shielded"]) for draw in draws.values())), key=float)
    summary: dict[str, Any] = {}
    for measure in MEASURES:
        chosen = [per_seed[key]["taus"][str(draw["tau"])][measure] for key, draw in draws.items()]
        summary[measure] = {
            "over_seeds_at_chosen_taus": spread([row["share"] for row in chosen]),
            "test_episode_sd_at_chosen_taus": float(np.sqrt(np.mean([row["sd"] ** 2 for row in chosen]))),
            "over_seeds_at_each_tau": {
                tau: spread([per_seed[key]["taus"][tau][measure]["share"] for key in draws]) for tau in common
            },
        }
    alone = first["alone"]["episodes"]
    nominal = {
        "violations_per_episode": float(np.mean([episode["violations"] for episode in alone])),
        "violations_sd": float(np.std([episode["violations"] for episode in alone], ddof=1)),
        "episodes": len(alone),
        "tail_share": tail_share(alone),
    }
    return {
        "filter": name,
        "n_boot": n_boot,
        "tail_fraction": TAIL,
        "nominal": nominal,
        "per_seed": per_seed,
        "summary": summary,
    }


def main(results_file: Path, name: str, results_name: str, n_boot: int = 2000) -> dict[str, Any]:
    record = spread_sources(json.loads(Path(results_file).read_text()), name, n_boot)
    save(results_name, {"source": str(results_file), **record})
    return record["summary"]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("source", type=Path, help="a trade-off results file (benchmarks/results/maniskill_filter.json)")
    parser.add_argument("--filter", default="classifier h(z)", help="the filter whose training seeds to compare")
    parser.add_argument("--results", default="filter_spread", help="name of the results file written")
    parser.add_argument("--n-boot", type=int, default=2000, help="bootstrap resamples")
    args = parser.parse_args()
    for measure, row in main(args.source, args.filter, args.results, args.n_boot).items():
        print(measure, json.dumps(row))
