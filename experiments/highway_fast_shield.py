"""A kinematics DQN on highway-env's own ``highway-fast-v0``, alone and shielded by image critics, on 50 seeds.

The agent is highway-env's documented DQN, trained by rl-zoo3 (``zoo_configs/nominal/dqn.yml``); it reads the
kinematics and knows nothing of this package. Each critic is an HJDQN run of
``zoo_configs/highway/hjdqn_highway_fast.yml`` (64 px frames, three-frame greyscale history, ``HighwayMargin``).
The evaluation env gives both their own keys of one Dict observation (``kinematics`` for the agent, ``image`` for
the critic). The protocol and the shield rule are files (``--protocol``, default
``zoo_configs/protocols/highway_fast.yml``: tau chosen on 20 validation seeds as the fewest crashes that keep 90% of
the agent's mean speed, then 50 test seeds, a crash ending the episode; ``--rule``, default
``zoo_configs/rules/highway_fast.yml``: the agent's favourite as the fallback), run by
:func:`sb3_hjsafe.eval.under_protocol.evaluate_under`; each critic's evaluation is cached in its run folder per rule,
and the results file records both files' hashes and the commit. The summary gives crashes per episode, the share
kept, mean speed and its share, per critic and as mean and spread over critics. Results:
``results/highway_fast_shield.json`` (``--results`` names another file).

    python -m rl_zoo3.train --algo dqn --env highway-fast-v0 --gym-packages highway_env \\
        -conf zoo_configs/nominal/dqn.yml -f runs/agents --seed 0
    sb3-hjsafe train --algo hjdqn --env highway-fast-v0 --gym-packages highway_env \\
        --config zoo_configs/highway/hjdqn_highway_fast.yml --seed 0 --output runs/highway_fast/seed0
    python -m experiments.highway_fast_shield --agent runs/agents/dqn/highway-fast-v0_1/highway-fast-v0.zip \\
        runs/highway_fast/seed0
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-fast-v0)
import torch as th
import yaml

from benchmarks.common import save, spread
from experiments.common import cached_evaluation
from sb3_hjsafe.cli import NOMINAL_ALGOS
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule, provenance
from sb3_hjsafe.eval.under_protocol import evaluate_under
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.wrappers import GreyscaleHistory
from sb3_hjsafe.wrappers.highway import HighwayMargin

ENV_ID = "highway-fast-v0"
CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
#: each critic's evaluation, kept in its run folder (read back for the same agent, protocol and rule), one file per
#: rule (``highway_fast_<output name of the rule>.json``)
CACHE = "highway_fast"


def history_stride(spec: Any) -> int:
    """The ``GreyscaleHistory`` stride in a config's ``env_wrapper`` list (the critic's training frames)."""
    for entry in spec if isinstance(spec, list) else [spec]:
        if isinstance(entry, dict) and any(name.endswith("GreyscaleHistory") for name in entry):
            return int(next(iter(entry.values())).get("stride", 1))
    raise ValueError(f"the run's env_wrapper {spec!r} has no GreyscaleHistory: it is not a highway_fast critic run")


def env_factory(run: Path, protocol_env_kwargs: dict[str, Any] | None = None) -> Any:
    """Evaluation envs with the critic's frames (as it was trained) beside the agent's kinematics, and a protocol's
    options on top of the run's."""
    return env_factory_of(yaml.safe_load((run / "config.yml").read_text()), protocol_env_kwargs)


def env_factory_of(config: dict[str, Any], protocol_env_kwargs: dict[str, Any] | None = None) -> Any:
    """:func:`env_factory` of a critic config's hyperparameters (a run's ``config.yml``, or a config file's entry)."""
    env_kwargs = {**(config.get("env_kwargs") or {}), **(protocol_env_kwargs or {})}
    stride = history_stride(config.get("env_wrapper"))

    def make_env() -> gym.Env:
        env = HighwayMargin(gym.make(ENV_ID, **env_kwargs))
        env = gym.wrappers.AddRenderObservation(env, render_only=False, render_key="image", obs_key="kinematics")
        return GreyscaleHistory(env, stride=stride, key="image")

    return make_env


def training_of(config: dict[str, Any]) -> str:
    """A run config's backbone training in the grid's words (``frozen``, ``partial``: its last blocks, ``finetuned``),
    with ``standardised`` where its frozen tokens are standardised."""
    training = "frozen" if not config.get("finetune", True) else "partial" if config.get("finetune_blocks") else "finetuned"
    extractor = (config.get("policy_kwargs") or {}).get("features_extractor_kwargs") or {}
    return f"{training}, standardised" if extractor.get("standardize_tokens") else training


def evaluate_critic(
    run: Path, agent: Any, protocol: EvaluationProtocol, rule: ShieldRule, files: dict[str, Path]
) -> dict[str, Any]:
    config = yaml.safe_load((run / "config.yml").read_text())
    critic = load_safety_model(run / "model.zip", device="cpu")
    envs = env_factory(run, protocol.env_kwargs)
    report = evaluate_under(protocol, rule, envs, lambda env: agent, {"final": critic}, files=files)
    alone, shielded = report["unshielded"], report["shielded"]
    speeds = {"alone": alone["info_means"]["speed"], "shielded": shielded["info_means"]["speed"]}
    return {
        "run": str(run),
        "backbone": config["backbone"],
        "training": training_of(config),
        "model_mb": (run / "model.zip").stat().st_size / 1e6,
        "tau": report["tau"],
        "tau_validation": report["tau_validation"],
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
    protocol_file: Path = CONFIGS / "protocols" / "highway_fast.yml",
    rule_file: Path = CONFIGS / "rules" / "highway_fast.yml",
    results_name: str = "highway_fast_shield",
) -> dict[str, Any]:
    import importlib

    th.set_num_threads(1)
    module, name = NOMINAL_ALGOS[algo]
    agent = getattr(importlib.import_module(module), name).load(agent_path, device="cpu")
    protocol, rule = EvaluationProtocol.load(protocol_file), ShieldRule.load(rule_file)
    files = {"protocol": protocol_file, "rule": rule_file}
    made = provenance(protocol, rule, files)
    key = {"agent": str(Path(agent_path).resolve()), "protocol": made["protocol"], "rule": made["rule"]}
    results = [
        cached_evaluation(
            run / f"{CACHE}_{rule.output_name(protocol)}.json",
            key,
            lambda run=run: evaluate_critic(run, agent, protocol, rule, files),
        )
        for run in runs
    ]
    summary = {key: spread([r[key] for r in results]) for key in ("crashes_kept", "speed_kept")}
    summary["crashes_alone"] = spread([r["alone"]["violations_per_episode"] for r in results])
    summary["crashes_shielded"] = spread([r["shielded"]["violations_per_episode"] for r in results])
    summary["interventions_per_episode"] = spread([r["shielded"]["interventions_per_episode"] for r in results])
    record = {"agent": str(agent_path), "algo": algo, **made, "summary": summary, "runs": results}
    save(results_name, record)
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="critic run folders of sb3-hjsafe train (model.zip, config.yml)")
    parser.add_argument("--agent", type=Path, required=True, help="the agent's zip (rl-zoo3's output)")
    parser.add_argument("--algo", default="dqn", choices=sorted(NOMINAL_ALGOS), help="the agent's algorithm")
    parser.add_argument("--protocol", type=Path, default=CONFIGS / "protocols" / "highway_fast.yml")
    parser.add_argument("--rule", type=Path, default=CONFIGS / "rules" / "highway_fast.yml")
    parser.add_argument("--results", default="highway_fast_shield", help="name of the results file in results/")
    args = parser.parse_args()
    summary = main(args.agent, args.algo, args.runs, args.protocol, args.rule, args.results)
    for key, value in summary.items():
        print(key, value)
