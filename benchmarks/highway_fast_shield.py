"""A kinematics DQN on highway-env's own ``highway-fast-v0``, alone and shielded by image critics, on 50 seeds.

The agent is highway-env's documented DQN, trained by rl-zoo3 (``zoo_configs/nominal/dqn.yml``); it reads the
kinematics and knows nothing of this package. Each critic is an HJDQN run of
``zoo_configs/highway/hjdqn_highway_fast.yml`` (64 px frames, three-frame greyscale history, ``HighwayMargin``).
The evaluation env gives both their own keys of one Dict observation (``kinematics`` for the agent, ``image`` for
the critic); tau is chosen on 20 validation seeds (20000-20019) as the one with the fewest crashes that keeps 90%
of the agent's mean speed (the bar the test seeds are judged by); then the agent alone and shielded drive the 50
test seeds 10000-10049 (crashes end the episode, as highway-env has it). ``--rescale-gaps`` switches on the
advantage-learning critics' values with their widened gaps undone (``SafetyFilter(rescale_gaps=True)``); its
evaluations are cached apart; ``--fallback preferred`` replaces a rejected action with the agent's own favourite
among those the critic passes (``SafetyFilter(fallback="preferred")``). The summary gives crashes per episode,
the share kept, mean speed and its share, per critic and as mean and spread over critics. Results:
``results/highway_fast_shield.json`` (``--results`` names another file).

    python -m rl_zoo3.train --algo dqn --env highway-fast-v0 --gym-packages highway_env \\
        -conf zoo_configs/nominal/dqn.yml -f runs/agents --seed 0
    sb3-hjsafe train --algo hjdqn --env highway-fast-v0 --gym-packages highway_env \\
        --config zoo_configs/highway/hjdqn_highway_fast.yml --seed 0 --output runs/highway_fast/seed0
    python -m benchmarks.highway_fast_shield --agent runs/agents/dqn/highway-fast-v0_1/highway-fast-v0.zip \\
        runs/highway_fast/seed0
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-fast-v0)
import numpy as np
import torch as th
import yaml

from benchmarks.bench_highway import TEST_SEED
from benchmarks.common import cached_evaluation, save, shield_rule, spread
from sb3_hjsafe.cli import NOMINAL_ALGOS
from sb3_hjsafe.common.algorithms import load_safety_model
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield, select_tau
from sb3_hjsafe.shield.critic import FALLBACKS
from sb3_hjsafe.wrappers import GreyscaleHistory
from sb3_hjsafe.wrappers.highway import HighwayMargin

ENV_ID = "highway-fast-v0"
#: the switching margins tried, in metres of margin; below 0 for critics trained with advantage learning, whose
#: Q(s, a) of every action but the best lies below V(s)
TAU_CANDIDATES = (-8.0, -4.0, -2.0, 0.0, 2.0, 4.0, 8.0, 12.0, 16.0, 20.0)
#: with ``--rescale-gaps`` the values compared are the plain HJ values (margins of tens of metres on an open road),
#: so the candidates reach higher
TAU_CANDIDATES_RESCALED = (0.0, 4.0, 8.0, 12.0, 16.0, 20.0, 24.0, 28.0, 32.0, 40.0)
#: the share of the agent's mean speed on the validation seeds that a tau must keep (the bar on the test seeds)
SPEED_KEPT = 0.9
VALIDATION_SEED = 20_000
N_VALIDATION = 20
N_EPISODES = 50
#: each critic's evaluation, kept in its run folder (read back for the same agent and protocol), one file per
#: choice of options (``<CACHE>[_rescaled][_preferred].json``)
CACHE = "highway_fast_evaluation"
KEYS = {"failure_key": "crashed", "success_key": None, "nominal_keys": "kinematics", "critic_keys": "image"}


class SpeedLog(gym.Wrapper):
    """Keeps ``info["speed"]`` of every step, per episode, for the mean speed of an evaluation."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.episodes: list[list[float]] = []

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        self.episodes.append([])
        return self.env.reset(**kwargs)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.episodes[-1].append(float(info["speed"]))
        return obs, reward, terminated, truncated, info


def history_stride(spec: Any) -> int:
    """The ``GreyscaleHistory`` stride in a config's ``env_wrapper`` list (the critic's training frames)."""
    for entry in spec if isinstance(spec, list) else [spec]:
        if isinstance(entry, dict) and any(name.endswith("GreyscaleHistory") for name in entry):
            return int(next(iter(entry.values())).get("stride", 1))
    raise ValueError(f"the run's env_wrapper {spec!r} has no GreyscaleHistory: it is not a highway_fast critic run")


def env_factory(run: Path, logs: list[SpeedLog]) -> Any:
    """Evaluation envs with the critic's frames (as it was trained) beside the agent's kinematics."""
    config = yaml.safe_load((run / "config.yml").read_text())
    env_kwargs, stride = config.get("env_kwargs") or {}, history_stride(config.get("env_wrapper"))

    def make_env() -> gym.Env:
        env = HighwayMargin(gym.make(ENV_ID, **env_kwargs))
        env = gym.wrappers.AddRenderObservation(env, render_only=False, render_key="image", obs_key="kinematics")
        log = SpeedLog(GreyscaleHistory(env, stride=stride, key="image"))
        logs.append(log)
        return log

    return make_env


def mean_speed(log: SpeedLog) -> float:
    return float(np.mean([speed for episode in log.episodes for speed in episode]))


def choose_tau(rows: list[dict[str, Any]], log: SpeedLog, n_validation: int) -> float:
    """The fewest crashes among the taus that keep :data:`SPEED_KEPT` of the agent's validation speed.

    ``select_tau`` drove the agent alone, then each candidate in increasing order, ``n_validation`` episodes each,
    on the one env of ``log``; each row gains its mean speed and its share of the agent's. Ties go to the smaller
    tau; where none keeps the speed, the smallest tau is chosen.
    """
    if len(log.episodes) != n_validation * (1 + len(rows)):
        raise RuntimeError(f"{len(log.episodes)} validation episodes logged, expected {n_validation} x {1 + len(rows)}")
    chunks = [log.episodes[i * n_validation : (i + 1) * n_validation] for i in range(1 + len(rows))]
    speeds = [float(np.mean([speed for episode in chunk for speed in episode])) for chunk in chunks]
    for row, speed in zip(rows, speeds[1:], strict=True):
        row["mean_speed"], row["speed_kept"] = speed, speed / speeds[0]
    admissible = [row for row in rows if row["speed_kept"] >= SPEED_KEPT]
    chosen = min(admissible, key=lambda row: (row["violations_per_episode"], row["tau"])) if admissible else rows[0]
    return float(chosen["tau"])


def evaluate_critic(
    run: Path, agent: Any, n_episodes: int, n_validation: int, rescale_gaps: bool, fallback: str
) -> dict[str, Any]:
    critic = load_safety_model(run / "model.zip", device="cpu")
    logs: list[SpeedLog] = []
    make_env = env_factory(run, logs)
    _, validation = select_tau(
        make_env,
        lambda env: agent,
        critic,
        candidates=TAU_CANDIDATES_RESCALED if rescale_gaps else TAU_CANDIDATES,
        n_episodes=n_validation,
        seed=VALIDATION_SEED,
        max_steps=1000,
        rescale_gaps=rescale_gaps,
        fallback=fallback,
        **KEYS,
    )
    tau = choose_tau(validation, logs[0], n_validation)
    logs.clear()
    report = compare_with_and_without_shield(
        make_env,
        lambda env: agent,
        critic,
        tau=tau,
        n_episodes=n_episodes,
        seed=TEST_SEED,
        max_steps=1000,
        rescale_gaps=rescale_gaps,
        fallback=fallback,
        **KEYS,
    )
    alone, shielded = report["unshielded"], report["shielded"]
    speeds = {"alone": mean_speed(logs[0]), "shielded": mean_speed(logs[1])}
    return {
        "run": str(run),
        "tau": tau,
        "tau_validation": validation,
        "alone": alone,
        "shielded": shielded,
        "mean_speed": speeds,
        "crashes_kept": shielded["violations_per_episode"] / max(alone["violations_per_episode"], 1e-9),
        "speed_kept": speeds["shielded"] / speeds["alone"],
    }


def main(
    agent_path: Path,
    algo: str,
    runs: list[Path],
    n_episodes: int,
    n_validation: int,
    results_name: str = "highway_fast_shield",
    rescale_gaps: bool = False,
    fallback: str = "safest",
) -> dict[str, Any]:
    import importlib

    th.set_num_threads(1)
    module, name = NOMINAL_ALGOS[algo]
    agent = getattr(importlib.import_module(module), name).load(agent_path, device="cpu")
    rule, suffix = shield_rule(rescale_gaps, fallback)
    protocol = {
        "agent": str(Path(agent_path).resolve()),
        "episodes": n_episodes,
        "validation_episodes": n_validation,
        "tau_candidates": list(TAU_CANDIDATES_RESCALED if rescale_gaps else TAU_CANDIDATES),
        "tau_keeps": f"{SPEED_KEPT:.0%} of the agent's mean speed",
        **rule,
    }
    cache = f"{CACHE}{suffix}.json"
    results = [
        cached_evaluation(
            run / cache,
            protocol,
            lambda run=run: evaluate_critic(run, agent, n_episodes, n_validation, rescale_gaps, fallback),
        )
        for run in runs
    ]
    summary = {key: spread([r[key] for r in results]) for key in ("crashes_kept", "speed_kept")}
    summary["crashes_alone"] = spread([r["alone"]["violations_per_episode"] for r in results])
    summary["crashes_shielded"] = spread([r["shielded"]["violations_per_episode"] for r in results])
    summary["interventions_per_episode"] = spread([r["shielded"]["interventions_per_episode"] for r in results])
    record = {"agent": str(agent_path), "algo": algo, "summary": summary, "runs": results}
    save(results_name, record)
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="critic run folders of sb3-hjsafe train (model.zip, config.yml)")
    parser.add_argument("--agent", type=Path, required=True, help="the agent's zip (rl-zoo3's output)")
    parser.add_argument("--algo", default="dqn", choices=sorted(NOMINAL_ALGOS), help="the agent's algorithm")
    parser.add_argument("--episodes", type=int, default=N_EPISODES, help="test episodes per critic")
    parser.add_argument("--validation-episodes", type=int, default=N_VALIDATION, help="episodes that choose tau")
    parser.add_argument("--results", default="highway_fast_shield", help="name of the results file in results/")
    parser.add_argument(
        "--rescale-gaps", action="store_true", help="undo the critics' advantage-learning gaps before the switch"
    )
    parser.add_argument("--fallback", default="safest", choices=FALLBACKS, help="what replaces a rejected action")
    args = parser.parse_args()
    summary = main(
        args.agent,
        args.algo,
        args.runs,
        args.episodes,
        args.validation_episodes,
        args.results,
        args.rescale_gaps,
        args.fallback,
    )
    for key, value in summary.items():
        print(key, value)
