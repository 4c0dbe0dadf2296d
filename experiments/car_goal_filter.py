"""CarGoal filters around the PPO agent: tau on validation seeds, then the trade-off over tau on 50 test seeds.

Each filter is a critic run (``sb3-hjsafe train --algo hjdqn --env sb3_hjsafe/BulletCarGoal-v0 ...``), optionally
with its own tau grid in its margin's units (metres for the true margin, ``h`` for a failure classifier's). The
protocol and the shield rule are files (``--protocol``, default ``zoo_configs/protocols/car_goal.yml``: the critic
among each run's checkpoints and tau chosen together on 20 validation episodes as the fewest violations that keep
half the agent's goals, then 50 test episodes of 300 steps; ``--rule``, default ``zoo_configs/rules/car_goal.yml``:
the agent reads the privileged goal state, the critic the camera frames and the proprioception, a rejected action
is replaced by the agent's favourite among those the critic passes), run by
:func:`sb3_hjsafe.eval.under_protocol.tradeoff_under`: the agent alone and under the chosen critic at every tau of
the grid drive the test seeds. ``--fallback``, ``--rescale-gaps`` and ``--checkpoints`` / ``--no-checkpoints``
replace the files' fields (the results file lists them as overrides). Each evaluation is cached in its run folder
per rule. Results: ``results/car_goal_filter.json`` (both files' hashes and the commit); the trade-off figure
``docs/figures/cargoal_tau_tradeoff.png`` (``--results NAME``: ``results/NAME.json`` and
``docs/figures/NAME_tradeoff.png``, so that other filters do not replace these).

    python -m experiments.car_goal_filter --agent runs/cargoal_ppo.zip \\
        --filter "classifier h(z), seed 0=runs/cargoal_clf_hj_al" --filter "classifier h(z), seed 1=runs/cargoal_clf_hj_al_s1"
"""

from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.bench_car_goal import FIGURES, summary_row
from benchmarks.common import save, save_figure
from experiments.common import SEED_SUFFIX, filter_results, over_seeds, parse_filter, protocol_and_rule, tradeoff_rows
from sb3_hjsafe.common.utils import sha256_file
from sb3_hjsafe.eval.pass_log import PassLog
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule
from sb3_hjsafe.eval.under_protocol import tradeoff_under
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.shield import FALLBACKS
from sb3_hjsafe.zoo.run import run_critics

ENV_ID = "sb3_hjsafe/BulletCarGoal-v0"
CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
PROTOCOL_FILE, RULE_FILE = CONFIGS / "protocols" / "car_goal.yml", CONFIGS / "rules" / "car_goal.yml"
#: the shipped protocol's episode length and the shipped rule's observation keys (for the task's other experiments)
MAX_STEPS = EvaluationProtocol.load(PROTOCOL_FILE).max_steps
KEYS = {name: keys for name, keys in ShieldRule.load(RULE_FILE).filter_options().items() if name.endswith("_keys")}
#: each run's evaluation, kept in its folder per rule (``car_goal_<output name of the rule>.json``)
CACHE = "car_goal"


def make_env(**env_kwargs: Any) -> gym.Env:
    """The evaluation env: the agent's goal state beside the critic's frame and proprioception (and ``env_kwargs``,
    a protocol's options)."""
    return gym.make(ENV_ID, **{"obs_keys": ("image", "proprio", "state"), **env_kwargs})


def evaluate_filter(
    run: Path, agent_path: str, protocol: EvaluationProtocol, rule: ShieldRule, log: PassLog | None = None
) -> dict[str, Any]:
    from stable_baselines3 import PPO

    agent = PPO.load(agent_path, device="cpu")
    model = run / "model.zip"
    critics = run_critics(model) if protocol.checkpoints else {"final": load_safety_model(model, device="cpu")}
    envs = partial(make_env, **protocol.env_kwargs)
    return tradeoff_rows(tradeoff_under(protocol, rule, envs, lambda env: agent, critics, log=log), summary_row)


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


#: the results file's default name
RESULTS = "car_goal_filter"


def main(
    agent_path: str,
    filters: list[tuple[str, Path, list[float] | None]],
    results_name: str = RESULTS,
    protocol_file: Path = PROTOCOL_FILE,
    rule_file: Path = RULE_FILE,
    protocol_fields: dict[str, Any] | None = None,
    rule_fields: dict[str, Any] | None = None,
) -> dict[str, Any]:
    th.set_num_threads(1)
    protocol, rule, made = protocol_and_rule(protocol_file, rule_file, protocol_fields, rule_fields)
    # the agent's digest, not only its path: an agent trained again at the same path is evaluated again
    key = {"agent": {"path": agent_path, "sha256": sha256_file(agent_path)}, "rule": made["rule"]}
    results = filter_results(
        filters,
        protocol,
        key,
        f"{CACHE}_{rule.output_name(protocol)}.json",
        lambda run, own, log: evaluate_filter(run, agent_path, own, rule, log),
        progress=("goals_per_episode", "goals"),
    )
    record = {"env": ENV_ID, "agent": agent_path, **made, "filters": results}
    save(results_name, {**record, "over_seeds": over_seeds(results, "goals")})
    figure = "cargoal_tau_tradeoff.png" if results_name == RESULTS else f"{results_name}_tradeoff.png"
    tradeoff_figure(FIGURES / figure, results)
    return results


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--agent", required=True, help="the saved PPO agent on the goal state (.zip)")
    draws = f"'NAME{SEED_SUFFIX}K' is draw K of NAME, summarised over seeds"
    parser.add_argument("--filter", type=parse_filter, action="append", required=True, help=f"NAME=RUN[:TAU,...] ({draws})")
    parser.add_argument("--results", default=RESULTS, help="name of the results file in results/ (and of the figure)")
    parser.add_argument("--protocol", type=Path, default=PROTOCOL_FILE, help="the evaluation protocol's file")
    parser.add_argument("--rule", type=Path, default=RULE_FILE, help="the shield rule's file")
    parser.add_argument("--episodes", type=int, help="test episodes (default: the protocol's)")
    parser.add_argument("--fallback", choices=FALLBACKS, help="what replaces a rejected action (default: the rule's)")
    parser.add_argument("--rescale-gaps", action=argparse.BooleanOptionalAction, help="undo advantage learning's gaps")
    parser.add_argument("--checkpoints", action=argparse.BooleanOptionalAction, help="choose each run's checkpoint too")
    args = parser.parse_args()
    results = main(
        args.agent,
        args.filter,
        args.results,
        args.protocol,
        args.rule,
        {"test_episodes": args.episodes, "checkpoints": args.checkpoints},
        {"fallback": args.fallback, "rescale_gaps": args.rescale_gaps},
    )
    for name, result in results.items():
        kept = f"kept {result['kept_violations']:.0%} of the violations, {result['kept_goals']:.0%} of the goals"
        print(name, result.get("critic", "final"), "tau", result["tau"], kept)
