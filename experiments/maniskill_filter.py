"""G1 apple-in-bowl filters around the scripted nominal: tau on validation seeds, then the trade-off on test seeds.

Each filter is a critic run (``sb3-hjsafe train --algo hjddpg --env sb3_hjsafe/G1PlaceAppleInBowl-v0 ...``),
optionally with its own tau grid in the units of its margin (a failure classifier's ``h``). The protocol and the
shield rule are files (``--protocol``, default ``zoo_configs/protocols/maniskill.yml``: tau chosen on 12
validation episodes as the fewest violations that keep half the script's success rate, then 50 test episodes of
100 steps; ``--rule``, default ``zoo_configs/rules/auto_tau.yml``), run by
:func:`sb3_hjsafe.eval.under_protocol.tradeoff_under`: the nominal alone and under the filter at every tau of the
grid drive the test seeds, each policy with a script of its own (the same per-episode noise). The nominal reads
the simulator; the critic the head-camera frames and the joints. Results: ``results/maniskill_filter.json`` (both
files' hashes and the commit); the trade-off figure ``docs/figures/maniskill_tau_tradeoff.png``.

    python -m experiments.maniskill_filter --filter "classifier h(z), seed 0=runs/g1_hj" \\
        --filter "classifier h(z), seed 1=runs/g1_hj_s1"
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.bench_maniskill import ENV_ID, FIGURES, summary_row
from benchmarks.common import save
from experiments.car_goal_filter import tradeoff_figure
from experiments.common import filter_results, over_seeds, parse_filter, protocol_and_rule, tradeoff_rows
from sb3_hjsafe.envs.maniskill_apple import PickAndPlaceScript
from sb3_hjsafe.eval.pass_log import PassLog
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule
from sb3_hjsafe.eval.under_protocol import tradeoff_under
from sb3_hjsafe.hj.algorithms import load_safety_model

CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
PROTOCOL_FILE, RULE_FILE = CONFIGS / "protocols" / "maniskill.yml", CONFIGS / "rules" / "auto_tau.yml"
#: each run's evaluation, kept in its folder per rule (``maniskill_<output name of the rule>.json``)
CACHE = "maniskill"


def make_env(**env_kwargs: Any) -> gym.Env:
    """The evaluation env, with ``env_kwargs`` (a protocol's options)."""
    return gym.make(ENV_ID, **env_kwargs)


def evaluate_filter(run: Path, protocol: EvaluationProtocol, rule: ShieldRule, log: PassLog | None = None) -> dict[str, Any]:
    critic = load_safety_model(run / "model.zip", device="cpu")
    envs = partial(make_env, **protocol.env_kwargs)
    made = tradeoff_under(protocol, rule, envs, PickAndPlaceScript, {"final": critic}, log=log)
    return tradeoff_rows(made, summary_row)


def main(
    filters: list[tuple[str, Path, list[float] | None]],
    protocol_file: Path = PROTOCOL_FILE,
    rule_file: Path = RULE_FILE,
    protocol_fields: dict[str, Any] | None = None,
) -> dict[str, Any]:
    th.set_num_threads(1)
    protocol, rule, made = protocol_and_rule(protocol_file, rule_file, protocol_fields)
    results = filter_results(
        filters,
        protocol,
        {"rule": made["rule"]},
        f"{CACHE}_{rule.output_name(protocol)}.json",
        lambda run, own, log: evaluate_filter(run, own, rule, log),
        progress=("success_rate", "success"),
    )
    save("maniskill_filter", {"env": ENV_ID, **made, "filters": results, "over_seeds": over_seeds(results, "success")})
    tradeoff_figure(
        FIGURES / "maniskill_tau_tradeoff.png",
        results,
        x_key="success_rate",
        x_label="success rate (apple in the bowl)",
        y_label="violations per episode (steps with a hand on the bowl)",
        title="scripted nominal alone (star) and shielded, over tau (bold: chosen on validation)",
    )
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--filter", type=parse_filter, action="append", required=True, help="NAME=RUN[:TAU,TAU,...]")
    parser.add_argument("--protocol", type=Path, default=PROTOCOL_FILE, help="the evaluation protocol's file")
    parser.add_argument("--rule", type=Path, default=RULE_FILE, help="the shield rule's file")
    parser.add_argument("--episodes", type=int, help="test episodes (default: the protocol's)")
    parser.add_argument("--validation-episodes", type=int, help="validation episodes (default: the protocol's)")
    args = parser.parse_args()
    fields = {"test_episodes": args.episodes, "validation_episodes": args.validation_episodes}
    for name, result in main(args.filter, args.protocol, args.rule, fields).items():
        kept = f"kept {result['kept_violations']:.0%} of the violations at {result['kept_success']:.0%} of the success rate"
        print(name, "tau", result["tau"], kept)
