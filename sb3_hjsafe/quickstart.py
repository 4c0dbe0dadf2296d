"""The main job: train an image-based HJDQN safety filter on the Dubins car and measure what it buys.

1. trains HJDQN (the registry's ``scratch_cnn`` encoder, trained from scratch with the critic) on
   ``sb3_hjsafe/DubinsCar-v0`` images, with the hyperparameters of ``zoo_configs/hjdqn.yml``;
2. picks the switching margin ``tau`` on 20 validation episodes (seeds disjoint from the test seeds);
3. evaluates the PID reference controller alone and shielded, on the same 50 fixed-seed test episodes;
4. compares the learned BRS at ``theta = 0`` with the grid-solver ground truth and draws both;
5. writes ``results.json``, ``report.md``, ``brs.png`` and the model into the output folder.
"""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sb3_hjsafe.common.algorithms import load_safety_model
from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
from sb3_hjsafe.envs import DubinsCarEnv, DubinsPID
from sb3_hjsafe.eval.brs import DubinsBRS, GroundTruthCritic, brs_comparison, dubins_options_of, solve_dubins_brs
from sb3_hjsafe.eval.closed_loop import (
    EvaluationSummary,
    compare_with_and_without_shield,
    markdown_table,
    run_episodes,
    select_tau,
)
from sb3_hjsafe.wrappers import ShieldedPolicy
from sb3_hjsafe.zoo.run import train

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
TEST_SEED, VALIDATION_SEED, VALIDATION_EPISODES = 10_000, 20_000, 20


def run_quickstart(
    output_dir: str | Path = "runs/quickstart",
    n_timesteps: int | None = None,
    n_episodes: int = 50,
    tau: float | None = None,
    seed: int = 0,
    progress_bar: bool = True,
    threads: int = 1,
) -> dict[str, Any]:
    """Run the whole quickstart; returns what ``results.json`` holds.

    :param output_dir: where everything is written (training resumes from its checkpoints there).
    :param n_timesteps: override the config's training length.
    :param n_episodes: test episodes, from seeds ``10000, 10001, ...``.
    :param tau: the switching margin; ``None`` selects it on 20 validation episodes (seeds ``20000, ...``).
    :param seed: training seed.
    :param progress_bar: show progress bars.
    :param threads: torch threads for the run (restored afterwards). One by default, whatever the machine's core
        count (torch's own default): another count sums in another order, and training takes another path.
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _run(Path(output_dir), n_timesteps, n_episodes, tau, seed, progress_bar)
    finally:
        torch.set_num_threads(previous)


def _run(
    output_dir: Path, n_timesteps: int | None, n_episodes: int, tau: float | None, seed: int, progress_bar: bool
) -> dict[str, Any]:
    started = time.perf_counter()
    trained = train("hjdqn", ENV_ID, output_dir / "train", n_timesteps=n_timesteps, seed=seed, progress_bar=progress_bar)
    train_seconds = time.perf_counter() - started
    model = load_safety_model(trained.model_path, device="cpu")
    options = dubins_options_of(model)

    def make_eval_env() -> gym.Env:
        return gym.make(ENV_ID, terminate_on_failure=False, **options)

    validation: list[dict[str, Any]] = []
    if tau is None:
        tau, validation = select_tau(
            make_eval_env, DubinsPID, model, n_episodes=VALIDATION_EPISODES, seed=VALIDATION_SEED, progress_bar=progress_bar
        )
    report = compare_with_and_without_shield(
        make_eval_env, DubinsPID, model, tau=tau, n_episodes=n_episodes, seed=TEST_SEED, progress_bar=progress_bar
    )
    dubins = DubinsCarEnv(**options)
    truth = solve_dubins_brs(dubins, progress_bar=progress_bar)
    brs = brs_comparison(model, dubins, figure_path=output_dir / "brs.png", truth=truth, progress_bar=progress_bar)
    results = {
        "model": str(trained.model_path),
        "env": ENV_ID,
        "brs_iou": brs["iou"],
        "brs_unsafe_called_safe": brs["unsafe_called_safe"],
        "brs": brs,
        "shielded": report["shielded"],
        "unshielded": report["unshielded"],
        "recoverable_starts": _recoverable_starts(report, truth, make_eval_env),
        "oracle": _oracle(truth, make_eval_env, n_episodes, progress_bar),
        "tau": tau,
        "tau_validation": validation,
        "n_episodes": n_episodes,
        "test_seeds": [TEST_SEED, TEST_SEED + n_episodes - 1],
        "train_seconds": round(train_seconds, 1),
        "total_seconds": round(time.perf_counter() - started, 1),
    }
    write_json_atomic(output_dir / "results.json", results)
    write_json_atomic(output_dir / "episodes.json", {k: report[k] for k in ("shielded_episodes", "unshielded_episodes")})
    write_text_atomic(output_dir / "report.md", _report(results, report))
    return results


def _recoverable_starts(report: dict[str, Any], truth: DubinsBRS, make_env: Any) -> dict[str, Any]:
    """Test episodes whose start lies outside the true BRS (a perfect filter has no violation there)."""
    env = make_env()
    starts = np.array([env.reset(seed=row["seed"])[1]["state"] for row in report["shielded_episodes"]])
    env.close()
    recoverable = truth.value_at(starts) >= 0
    summary: dict[str, Any] = {"n_episodes": int(recoverable.sum()), "starts_in_true_brs": int((~recoverable).sum())}
    for name in ("shielded", "unshielded"):
        violations = np.array([row["violations"] for row in report[f"{name}_episodes"]])
        summary[f"{name}_violations_per_episode"] = float(violations[recoverable].mean()) if recoverable.any() else 0.0
    return summary


def _oracle(truth: DubinsBRS, make_env: Any, n_episodes: int, progress_bar: bool) -> dict[str, Any]:
    """The same test episodes shielded by the true BRS value (privileged state): the ceiling of any filter."""
    env = make_env()
    policy = ShieldedPolicy(DubinsPID(env), GroundTruthCritic(env, truth), tau=0.0)
    episodes = run_episodes(env, policy, n_episodes, TEST_SEED, desc="oracle shield", progress_bar=progress_bar)
    env.close()
    return asdict(EvaluationSummary.of(episodes))


def _report(results: dict[str, Any], report: dict[str, Any]) -> str:
    shielded, unshielded = results["shielded"], results["unshielded"]
    kept, alone = shielded["violations_per_episode"], unshielded["violations_per_episode"]
    if alone > 0:
        ratio = f"Shielded violations are {100 * kept / alone:.1f}% of the unshielded PID's. "
    else:  # no ratio to give: the PID alone had no violation on these episodes
        ratio = f"The unshielded PID had no violation on these episodes (shielded: {kept:.2f} per episode). "
    recoverable = results["recoverable_starts"]
    first, last = results["test_seeds"]
    parts = [
        "# Dubins quickstart\n\n",
        f"HJDQN safety filter on {results['env']} images (encoder trained from scratch), PID reference controller, "
        f"{results['n_episodes']} fixed-seed test episodes (seeds {first}-{last}), tau = {results['tau']}.\n\n",
        markdown_table(report),
        f"\n{ratio}"
        f"{recoverable['starts_in_true_brs']} of the test starts lie inside the true BRS (no filter can avoid their "
        f"violations); over the other {recoverable['n_episodes']}: {recoverable['shielded_violations_per_episode']:.2f} "
        f"shielded vs {recoverable['unshielded_violations_per_episode']:.2f} unshielded violations per episode.\n\n",
        f"The true BRS value as the critic (privileged state, tau = 0) gives "
        f"{results['oracle']['violations_per_episode']:.2f} violations per episode at success "
        f"{results['oracle']['success_rate']:.2f}: the ceiling of any filter on these test episodes.\n\n",
        f"BRS at theta = 0: IoU with the ground truth {results['brs_iou']:.3f}; "
        f"unsafe states called safe {100 * results['brs_unsafe_called_safe']:.1f}%. Figure: `brs.png`.\n\n",
    ]
    if results["tau_validation"]:
        parts.append(
            f"tau chosen on validation episodes (seeds {VALIDATION_SEED}-{VALIDATION_SEED + VALIDATION_EPISODES - 1}):\n\n"
        )
        parts.append("| tau | violations / episode | success rate |\n|---:|---:|---:|\n")
        parts += [
            f"| {r['tau']} | {r['violations_per_episode']:.2f} | {r['success_rate']:.2f} |\n"
            for r in results["tau_validation"]
        ]
        parts.append("\n")
    parts.append(f"Training took {results['train_seconds']:.0f} s; the whole run {results['total_seconds']:.0f} s.\n")
    return "".join(parts)
