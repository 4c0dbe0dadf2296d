"""Closed-loop evaluation of a nominal policy with and without a safety filter, on fixed seeds.

As in the paper, every filter is evaluated on the same ``n_episodes`` initial states (seeds ``seed + i``),
episodes run through violations (the environment must not end them on failure), and the report gives
violations per episode (steps whose state has ``margin < 0``), success rate, interventions per episode and
the mean decision latency (nominal + filter).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from sb3_hjsafe.common.utils import check_finite_number
from sb3_hjsafe.shield import NominalPolicy, ShieldedPolicy


@dataclass
class EpisodeResult:
    seed: int
    steps: int
    violations: int
    success: bool
    interventions: int
    decision_seconds: float


@dataclass
class EvaluationSummary:
    n_episodes: int
    violations_per_episode: float
    success_rate: float
    interventions_per_episode: float
    mean_decision_ms: float
    mean_episode_length: float

    @classmethod
    def of(cls, episodes: list[EpisodeResult]) -> EvaluationSummary:
        steps = sum(e.steps for e in episodes)
        return cls(
            n_episodes=len(episodes),
            violations_per_episode=float(np.mean([e.violations for e in episodes])),
            success_rate=float(np.mean([e.success for e in episodes])),
            interventions_per_episode=float(np.mean([e.interventions for e in episodes])),
            mean_decision_ms=1000.0 * sum(e.decision_seconds for e in episodes) / max(steps, 1),
            mean_episode_length=float(np.mean([e.steps for e in episodes])),
        )


def run_episodes(
    env: gym.Env,
    policy: NominalPolicy,
    n_episodes: int = 50,
    seed: int = 0,
    max_steps: int = 500,
    failure_key: str = "failure",
    desc: str = "evaluating",
    progress_bar: bool = True,
) -> list[EpisodeResult]:
    """Roll ``policy`` out in ``env`` for ``n_episodes`` episodes from seeds ``seed, seed + 1, ...``.

    :param env: a single (not vectorized) environment that reports ``info[failure_key]`` and ``info["success"]``
        and keeps going after failures.
    :param policy: anything with SB3's ``predict``; a :class:`ShieldedPolicy` also reports interventions.
    :param max_steps: cut episodes after this many steps.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be at least 1, got {n_episodes}")
    results = []
    for index in tqdm(range(n_episodes), desc=desc, disable=not progress_bar, leave=False):
        obs, info = env.reset(seed=seed + index)
        if failure_key not in info:
            raise ValueError(f"the environment reports no info[{failure_key!r}] (its keys: {sorted(info)})")
        violations, interventions, decision_seconds, steps, success = int(bool(info[failure_key])), 0, 0.0, 0, False
        episode_start = np.ones(1, dtype=bool)
        while steps < max_steps:
            steps += 1
            start = time.perf_counter()
            action, _ = policy.predict(obs, episode_start=episode_start, deterministic=True)
            decision_seconds += time.perf_counter() - start
            episode_start = np.zeros(1, dtype=bool)
            if isinstance(policy, ShieldedPolicy):
                interventions += int(policy.last_info["intervened"])
            obs, _, terminated, truncated, info = env.step(action)
            violations += int(bool(info[failure_key]))
            success = bool(info.get("success", False))
            if terminated or truncated:
                break
        results.append(EpisodeResult(seed + index, steps, violations, success, interventions, decision_seconds))
    return results


def compare_with_and_without_shield(
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], NominalPolicy],
    safety: Any,
    tau: float = 0.0,
    mode: str = "critic",
    n_episodes: int = 50,
    seed: int = 0,
    max_steps: int = 500,
    progress_bar: bool = True,
    world_model: Any = None,
) -> dict[str, Any]:
    """Evaluate the nominal policy alone and shielded, on the same seeds; returns summaries and per-episode rows.

    ``world_model`` is the latent world model of ``mode="lookahead"``.
    """
    report: dict[str, Any] = {"tau": tau, "mode": mode, "seed": seed, "max_steps": max_steps}
    for name in ("unshielded", "shielded"):
        env = make_env()
        nominal = make_nominal(env)
        policy: NominalPolicy = (
            ShieldedPolicy(nominal, safety, tau=tau, mode=mode, world_model=world_model) if name == "shielded" else nominal
        )
        episodes = run_episodes(env, policy, n_episodes, seed, max_steps, desc=name, progress_bar=progress_bar)
        env.close()
        report[name] = asdict(EvaluationSummary.of(episodes))
        report[f"{name}_episodes"] = [asdict(e) for e in episodes]
    return report


def markdown_table(report: dict[str, Any]) -> str:
    """The with/without-shield comparison as a markdown table."""
    lines = [
        "| filter | violations / episode | success rate | interventions / episode | decision latency (ms) |",
        "|---|---:|---:|---:|---:|",
    ]
    for name in ("unshielded", "shielded"):
        row = report[name]
        lines.append(
            f"| {name} | {row['violations_per_episode']:.2f} | {row['success_rate']:.2f} | "
            f"{row['interventions_per_episode']:.2f} | {row['mean_decision_ms']:.2f} |"
        )
    return "\n".join(lines) + "\n"


#: the switching margins :func:`select_tau` tries by default, in the units of the true Dubins margin
TAU_CANDIDATES = (0.0, 0.05, 0.1, 0.2, 0.3)


def select_tau(
    make_env: Callable[[], gym.Env],
    make_nominal: Callable[[gym.Env], NominalPolicy],
    safety: Any,
    candidates: Sequence[float] = TAU_CANDIDATES,
    n_episodes: int = 20,
    seed: int = 20_000,
    max_steps: int = 500,
    success_tolerance: float = 0.9,
    mode: str = "critic",
    progress_bar: bool = True,
    world_model: Any = None,
) -> tuple[float, list[dict[str, Any]]]:
    """Pick the switching margin on validation episodes (seeds disjoint from the test seeds).

    The chosen ``tau`` has the fewest violations among the candidates whose success rate is at least
    ``success_tolerance`` times the nominal policy's; ties go to the smaller (less intrusive) ``tau``. When no
    candidate keeps that success rate, the smallest ``tau`` is chosen.

    :return: the chosen ``tau`` and one row per candidate (its summary on the validation episodes).
    """
    if not candidates:
        raise ValueError("candidates must hold at least one tau")
    candidates = [check_finite_number("a tau candidate", tau) for tau in candidates]  # before any episode runs
    env = make_env()
    nominal_success = EvaluationSummary.of(
        run_episodes(
            env, make_nominal(env), n_episodes, seed, max_steps, desc="validation: nominal", progress_bar=progress_bar
        )
    ).success_rate
    rows = []
    for tau in sorted(candidates):
        policy = ShieldedPolicy(make_nominal(env), safety, tau=tau, mode=mode, world_model=world_model)
        episodes = run_episodes(
            env, policy, n_episodes, seed, max_steps, desc=f"validation: tau={tau}", progress_bar=progress_bar
        )
        rows.append({"tau": tau, **asdict(EvaluationSummary.of(episodes))})
    env.close()
    admissible = [row for row in rows if row["success_rate"] >= success_tolerance * nominal_success]
    chosen = min(admissible, key=lambda row: (row["violations_per_episode"], row["tau"])) if admissible else rows[0]
    return float(chosen["tau"]), rows
