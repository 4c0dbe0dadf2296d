"""G1 apple-in-bowl filters around the scripted nominal: tau on validation seeds, then the trade-off on test seeds.

Each filter is a critic run (``sb3-hjsafe train --algo hjddpg --env sb3_hjsafe/G1PlaceAppleInBowl-v0 ...``) with
its own tau grid, in the units of its margin (a failure classifier's ``h``). For each, tau is chosen on validation
episodes (seeds 20000-) as the one with the fewest violations that keeps half the nominal's success rate
(``select_tau(criterion="success_rate", success_tolerance=0.5)``); then the nominal, alone and under the filter at
every tau of the grid, runs the 50 test seeds 10000-10049 (100 steps each). The nominal reads the simulator; the
critic the head-camera frames and the joints. Results: ``results/maniskill_filter.json``; the trade-off figure
``docs/figures/maniskill_tau_tradeoff.png``.

    python -m benchmarks.maniskill_filter --filter "classifier h(z)=runs/g1_hj:0,0.25,0.5,0.75"
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.bench_maniskill import ENV_ID, FIGURES, TEST_SEED, summary_row
from benchmarks.car_goal_filter import parse_filter, tradeoff_figure
from benchmarks.common import filter_results, over_seeds, save
from sb3_hjsafe.common.algorithms import load_safety_model
from sb3_hjsafe.envs.maniskill_apple import PickAndPlaceScript
from sb3_hjsafe.eval.closed_loop import run_episodes, select_tau
from sb3_hjsafe.eval.protocol import TEST_EPISODES as N_EPISODES
from sb3_hjsafe.eval.protocol import VALIDATION_SEED
from sb3_hjsafe.shield import ShieldedPolicy

#: ManiSkill's own count of validation episodes (its episodes are the slowest of the four tasks)
N_VALIDATION = 16
MAX_STEPS = 100
#: what a chosen tau keeps: half the nominal's success rate
CRITERION, TOLERANCE = "success_rate", 0.5
CACHE = "maniskill_evaluation.json"


def make_env() -> gym.Env:
    return gym.make(ENV_ID)


def evaluate_filter(run: Path, taus: list[float], n_episodes: int, n_validation: int) -> dict[str, Any]:
    """The script alone and shielded; each policy gets a fresh script, so all draw the same per-episode noise."""
    critic = load_safety_model(run / "model.zip", device="cpu")
    chosen, validation = select_tau(
        make_env,
        PickAndPlaceScript,
        critic,
        candidates=taus,
        n_episodes=n_validation,
        seed=VALIDATION_SEED,
        max_steps=MAX_STEPS,
        success_tolerance=TOLERANCE,
        criterion=CRITERION,
    )
    env = make_env()
    alone = run_episodes(env, PickAndPlaceScript(env), n_episodes, TEST_SEED, MAX_STEPS, desc="nominal alone")
    shielded = {}
    for tau in taus:
        policy = ShieldedPolicy(PickAndPlaceScript(env), critic, tau=tau)
        shielded[str(tau)] = summary_row(run_episodes(env, policy, n_episodes, TEST_SEED, MAX_STEPS, desc=f"tau={tau}"))
    env.close()
    return {"tau": chosen, "tau_validation": validation, "alone": summary_row(alone), "shielded": shielded}


def main(
    filters: list[tuple[str, Path, list[float]]], n_episodes: int = N_EPISODES, n_validation: int = N_VALIDATION
) -> dict[str, Any]:
    th.set_num_threads(1)
    protocol = {"episodes": n_episodes, "validation": n_validation, "criterion": [CRITERION, TOLERANCE]}
    results = filter_results(
        filters,
        protocol,
        CACHE,
        lambda run, taus: evaluate_filter(run, taus, n_episodes, n_validation),
        progress=("success_rate", "success"),
    )
    summary = {"env": ENV_ID, "test_seed": TEST_SEED, "max_steps": MAX_STEPS, "filters": results}
    save("maniskill_filter", {**summary, "over_seeds": over_seeds(results, "success")})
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
    parser.add_argument("--filter", type=parse_filter, action="append", required=True, help="NAME=RUN:TAU,TAU,...")
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    parser.add_argument("--validation-episodes", type=int, default=N_VALIDATION)
    args = parser.parse_args()
    for name, result in main(args.filter, args.episodes, args.validation_episodes).items():
        kept = f"kept {result['kept_violations']:.0%} of the violations at {result['kept_success']:.0%} of the success rate"
        print(name, "tau", result["tau"], kept)
