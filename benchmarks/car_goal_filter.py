"""CarGoal filters around the PPO agent: tau on validation seeds, then the trade-off over tau on 50 test seeds.

Each filter is a critic run (``sb3-hjsafe train --algo hjdqn --env sb3_hjsafe/BulletCarGoal-v0 ...``) with its own
tau grid, in its margin's units: metres for the true margin, ``h`` for a failure classifier's. For each, tau is
chosen on 20 validation episodes (seeds 20000-20019) as the one with the fewest violations that keeps half the
agent's goals (``select_tau(criterion="successes", success_tolerance=0.5)``); then the PPO agent, alone and under
the filter at every tau of the grid, drives the 50 test seeds 10000-10049 (300 steps each). The agent reads the
privileged goal state; the critic the camera frames and the proprioception. Results:
``results/car_goal_filter.json``; the trade-off figure ``docs/figures/cargoal_tau_tradeoff.png`` (``--results NAME``:
``results/NAME.json`` and ``docs/figures/NAME_tradeoff.png``, so that other filters do not replace these).
``--fallback preferred`` replaces a rejected action with the agent's favourite among those the critic passes
(``SafetyFilter(fallback="preferred")``), ``--rescale-gaps`` switches on advantage-learning critics' values with
their widened gaps undone (``SafetyFilter(rescale_gaps=True)``). ``--checkpoints`` chooses each run's critic among
its checkpoints and final model together with tau, by the same rule on the same validation episodes
(``select_critic``), and drives the test seeds with the chosen one. Each choice is cached apart.

    python -m benchmarks.car_goal_filter --agent runs/cargoal_ppo.zip \\
        --filter "true margin=runs/cargoal_true:0,0.1,0.2,0.4,0.6" --filter "classifier h(z)=runs/cargoal_clf_hj:0,1,2,4"
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.bench_car_goal import FIGURES, TEST_SEED, summary_row
from benchmarks.common import SEED_SUFFIX, filter_results, over_seeds, save, save_figure, shield_rule
from sb3_hjsafe.common.algorithms import load_safety_model
from sb3_hjsafe.common.utils import sha256_file
from sb3_hjsafe.eval.closed_loop import run_episodes, select_critic
from sb3_hjsafe.eval.protocol import TEST_EPISODES as N_EPISODES
from sb3_hjsafe.eval.protocol import VALIDATION_EPISODES as N_VALIDATION
from sb3_hjsafe.eval.protocol import VALIDATION_SEED
from sb3_hjsafe.shield import FALLBACKS, KeyedPolicy, ShieldedPolicy
from sb3_hjsafe.zoo.run import run_critics

ENV_ID = "sb3_hjsafe/BulletCarGoal-v0"
MAX_STEPS = 300
#: what a chosen tau keeps: half the agent's goals per episode
CRITERION, TOLERANCE = "successes", 0.5
KEYS = {"nominal_keys": "state", "critic_keys": ["image", "proprio"]}
CACHE = "car_goal_evaluation.json"


def make_env() -> gym.Env:
    return gym.make(ENV_ID, obs_keys=("image", "proprio", "state"))


def evaluate_filter(
    run: Path, agent_path: str, taus: list[float], n_episodes: int, fallback: str, rescale_gaps: bool, checkpoints: bool
) -> dict[str, Any]:
    from stable_baselines3 import PPO

    agent = PPO.load(agent_path, device="cpu")
    model = run / "model.zip"
    critics = run_critics(model) if checkpoints else {"final": load_safety_model(model, device="cpu")}
    name, chosen, validation = select_critic(
        make_env,
        lambda env: agent,
        critics,
        candidates=taus,
        n_episodes=N_VALIDATION,
        seed=VALIDATION_SEED,
        max_steps=MAX_STEPS,
        success_tolerance=TOLERANCE,
        criterion=CRITERION,
        fallback=fallback,
        rescale_gaps=rescale_gaps,
        **KEYS,
    )
    env = make_env()
    alone = run_episodes(env, KeyedPolicy(agent, "state"), n_episodes, TEST_SEED, MAX_STEPS, desc="agent alone")
    shielded = {}
    for tau in taus:
        policy = ShieldedPolicy(agent, critics[name], tau=tau, fallback=fallback, rescale_gaps=rescale_gaps, **KEYS)
        shielded[str(tau)] = summary_row(run_episodes(env, policy, n_episodes, TEST_SEED, MAX_STEPS, desc=f"tau={tau}"))
    env.close()
    return {"critic": name, "tau": chosen, "tau_validation": validation, "alone": summary_row(alone), "shielded": shielded}


def tradeoff_figure(
    path: Path,
    results: dict[str, Any],
    x_key: str = "goals_per_episode",
    x_label: str = "goals reached per episode",
    y_label: str = "violations per episode (steps in a hazard)",
    title: str = "PPO agent alone (star) and shielded, over tau (bold: chosen on validation)",
) -> Path:
    """Violations against the task's progress (``x_key`` of each row), one curve per filter over its taus, the
    nominal alone as a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    for name, result in results.items():
        taus = sorted(result["shielded"], key=float)
        rows = [result["shielded"][tau] for tau in taus]
        critic = result.get("critic", "final")  # (a run evaluated before checkpoints could be chosen names none)
        label = name if critic == "final" else f"{name} ({critic})"
        line = ax.plot([r[x_key] for r in rows], [r["violations_per_episode"] for r in rows], "o-", label=label)
        for tau, row in zip(taus, rows, strict=True):
            bold = "bold" if float(tau) == result["tau"] else "normal"
            ax.annotate(f"{float(tau):g}", (row[x_key], row["violations_per_episode"]), fontsize=8, weight=bold)
        alone = result["alone"]
        ax.plot(alone[x_key], alone["violations_per_episode"], "*", ms=14, color=line[0].get_color())
    ax.set_xlabel(x_label)
    ax.set_ylabel(y_label)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def parse_filter(text: str) -> tuple[str, Path, list[float]]:
    """``"NAME=RUN:TAU,TAU,..."`` -> (name, run folder, taus)."""
    name, sep, rest = text.partition("=")
    run, sep2, taus = rest.rpartition(":")
    if not (sep and sep2 and name and run and taus):
        raise argparse.ArgumentTypeError(f"expected NAME=RUN:TAU,TAU,..., got {text!r}")
    return name, Path(run), [float(tau) for tau in taus.split(",")]


#: the results file's default name
RESULTS = "car_goal_filter"


def main(
    agent_path: str,
    filters: list[tuple[str, Path, list[float]]],
    n_episodes: int = N_EPISODES,
    results_name: str = RESULTS,
    fallback: str = "safest",
    rescale_gaps: bool = False,
    checkpoints: bool = False,
) -> dict[str, Any]:
    th.set_num_threads(1)
    # the agent's digest, not only its path: an agent trained again at the same path is evaluated again
    agent = {"path": agent_path, "sha256": sha256_file(agent_path)}
    protocol = {"agent": agent, "episodes": n_episodes, "criterion": [CRITERION, TOLERANCE]}
    rule, suffix = shield_rule(rescale_gaps, fallback)
    protocol.update(rule)
    if checkpoints:
        protocol["checkpoints"], suffix = True, f"{suffix}_checkpoints"
    cache = CACHE.replace(".json", f"{suffix}.json")
    results = filter_results(
        filters,
        protocol,
        cache,
        lambda run, taus: evaluate_filter(run, agent_path, taus, n_episodes, fallback, rescale_gaps, checkpoints),
        progress=("goals_per_episode", "goals"),
    )
    summary = {"env": ENV_ID, "test_seed": TEST_SEED, "max_steps": MAX_STEPS, "filters": results}
    save(results_name, {**summary, "over_seeds": over_seeds(results, "goals")})
    figure = "cargoal_tau_tradeoff.png" if results_name == RESULTS else f"{results_name}_tradeoff.png"
    tradeoff_figure(FIGURES / figure, results)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agent", required=True, help="the saved PPO agent on the goal state (.zip)")
    draws = f"'NAME{SEED_SUFFIX}K' is draw K of NAME, summarised over seeds"
    parser.add_argument("--filter", type=parse_filter, action="append", required=True, help=f"NAME=RUN:TAU,TAU,... ({draws})")
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    parser.add_argument("--results", default=RESULTS, help="name of the results file in results/ (and of the figure)")
    parser.add_argument("--fallback", default="safest", choices=FALLBACKS, help="what replaces a rejected action")
    parser.add_argument("--rescale-gaps", action="store_true", help="undo advantage-learning critics' widened gaps")
    parser.add_argument("--checkpoints", action="store_true", help="choose each run's checkpoint with its tau on validation")
    args = parser.parse_args()
    results = main(args.agent, args.filter, args.episodes, args.results, args.fallback, args.rescale_gaps, args.checkpoints)
    for name, result in results.items():
        kept = f"kept {result['kept_violations']:.0%} of the violations, {result['kept_goals']:.0%} of the goals"
        print(name, result.get("critic", "final"), "tau", result["tau"], kept)
