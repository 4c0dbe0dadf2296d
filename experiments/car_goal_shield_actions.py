"""Which of CarGoal's six actions a critic-only shield takes when it overrides the PPO agent, and how long the car
stays in a hazard under it.

For each critic run and tau, the shielded agent drives the first test seeds (10000-, 300 steps each); every
intervention is counted by the action the shield chose and by whether the car's centre was in a hazard when it
chose it; every stay in a hazard (consecutive steps with ``margin < 0``) is recorded by its length. Results:
``results/car_goal_shield_actions.json``.

    python -m experiments.car_goal_shield_actions --agent runs/cargoal_ppo.zip \\
        --filter "classifier h(z), seed 0=runs/cargoal_clf_hj:0,0.5" --episodes 5
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from benchmarks.bench_car_goal import TEST_SEED
from benchmarks.common import save
from experiments.car_goal_filter import KEYS, MAX_STEPS, make_env, parse_filter
from sb3_hjsafe.envs.bullet_car_goal import DISCRETE_ACTION_NAMES
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.shield import ShieldedPolicy


def shield_actions(agent: Any, critic: Any, tau: float, n_episodes: int) -> dict[str, Any]:
    """Counts of the shield's actions inside and outside hazards, and the lengths of stays in hazards."""
    env = make_env()
    policy = ShieldedPolicy(agent, critic, tau=tau, **KEYS)
    chosen: dict[str, Counter[str]] = {"in a hazard": Counter(), "outside": Counter()}
    stays: list[int] = []
    for seed in range(TEST_SEED, TEST_SEED + n_episodes):
        observation, info = env.reset(seed=seed)
        stay = 0
        for _ in range(MAX_STEPS):
            action, _ = policy.predict(observation, deterministic=True)
            if bool(np.atleast_1d(policy.last_info["intervened"])[0]):
                where = "in a hazard" if info["margin"] < 0 else "outside"
                chosen[where][DISCRETE_ACTION_NAMES[int(np.asarray(action).reshape(-1)[0])]] += 1
            observation, _, terminated, truncated, info = env.step(action)
            if info["margin"] < 0:
                stay += 1
            elif stay:
                stays.append(stay)
                stay = 0
            if terminated or truncated:
                break
        if stay:
            stays.append(stay)
    env.close()
    return {
        "tau": tau,
        "episodes": n_episodes,
        "interventions": {where: dict(counts.most_common()) for where, counts in chosen.items()},
        "stays_in_hazards": {
            "n": len(stays),
            "median_steps": float(np.median(stays)) if stays else 0.0,
            "max_steps": max(stays, default=0),
        },
    }


def main(agent_path: str, filters: list[tuple[str, Path, list[float]]], n_episodes: int) -> dict[str, Any]:
    from stable_baselines3 import PPO

    th.set_num_threads(1)
    agent = PPO.load(agent_path, device="cpu")
    results = {}
    for name, run, taus in filters:
        critic = load_safety_model(run / "model.zip", device="cpu")
        results[name] = {"run": str(run), "taus": [shield_actions(agent, critic, tau, n_episodes) for tau in taus]}
    save("car_goal_shield_actions", {"agent": agent_path, "test_seed": TEST_SEED, "filters": results})
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agent", required=True, help="the saved PPO agent on the goal state (.zip)")
    parser.add_argument("--filter", type=parse_filter, action="append", required=True, help="NAME=RUN:TAU,TAU,...")
    parser.add_argument("--episodes", type=int, default=5, help="test seeds, from 10000")
    args = parser.parse_args()
    for name, result in main(args.agent, args.filter, args.episodes).items():
        for row in result["taus"]:
            print(name, "tau", row["tau"], row["interventions"], row["stays_in_hazards"])
