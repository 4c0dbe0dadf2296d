"""The main job: train an image-based HJDQN safety filter on the Dubins car and measure what it buys.

1. trains HJDQN (encoder trained from scratch: SB3's NatureCNN) on ``sb3_hjsafe/DubinsCar-v0`` images, with
   the hyperparameters of ``zoo_configs/hjdqn.yml``;
2. evaluates the PID reference controller alone and shielded, on the same 50 fixed-seed episodes;
3. compares the learned BRS at ``theta = 0`` with the grid-solver ground truth and draws both;
4. writes ``results.json``, ``report.md``, ``brs.png`` and the model into the output folder.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import gymnasium as gym

from sb3_hjsafe.common.algorithms import load_safety_model
from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
from sb3_hjsafe.envs import DubinsCarEnv, DubinsPID
from sb3_hjsafe.eval.brs import brs_comparison, dubins_options_of
from sb3_hjsafe.eval.closed_loop import compare_with_and_without_shield, markdown_table
from sb3_hjsafe.zoo.run import train

ENV_ID = "sb3_hjsafe/DubinsCar-v0"


def run_quickstart(
    output_dir: str | Path = "runs/quickstart",
    n_timesteps: int | None = None,
    n_episodes: int = 50,
    tau: float = 0.0,
    seed: int = 0,
    eval_seed: int = 10_000,
    progress_bar: bool = True,
) -> dict[str, Any]:
    """Run the whole quickstart; returns what ``results.json`` holds."""
    output_dir = Path(output_dir)
    started = time.perf_counter()
    trained = train("hjdqn", ENV_ID, output_dir / "train", n_timesteps=n_timesteps, seed=seed, progress_bar=progress_bar)
    train_seconds = time.perf_counter() - started
    model = load_safety_model(trained.model_path, device="cpu")

    def make_eval_env() -> gym.Env:
        return gym.make(ENV_ID, terminate_on_failure=False)

    report = compare_with_and_without_shield(
        make_eval_env, DubinsPID, model, tau=tau, n_episodes=n_episodes, seed=eval_seed, progress_bar=progress_bar
    )
    brs = brs_comparison(
        model, DubinsCarEnv(**dubins_options_of(model)), figure_path=output_dir / "brs.png", progress_bar=progress_bar
    )
    results = {
        "model": str(trained.model_path),
        "env": ENV_ID,
        "brs_iou": brs["iou"],
        "brs_unsafe_called_safe": brs["unsafe_called_safe"],
        "brs": brs,
        "shielded": report["shielded"],
        "unshielded": report["unshielded"],
        "tau": tau,
        "n_episodes": n_episodes,
        "eval_seeds": [eval_seed, eval_seed + n_episodes - 1],
        "train_seconds": round(train_seconds, 1),
        "total_seconds": round(time.perf_counter() - started, 1),
    }
    write_json_atomic(output_dir / "results.json", results)
    write_json_atomic(output_dir / "episodes.json", {k: report[k] for k in ("shielded_episodes", "unshielded_episodes")})
    write_text_atomic(output_dir / "report.md", _report(results, report))
    return results


def _report(results: dict[str, Any], report: dict[str, Any]) -> str:
    shielded, unshielded = results["shielded"], results["unshielded"]
    ratio = shielded["violations_per_episode"] / max(unshielded["violations_per_episode"], 1e-9)
    return (
        "# Dubins quickstart\n\n"
        f"HJDQN safety filter on {results['env']} images (encoder trained from scratch), PID reference controller, "
        f"{results['n_episodes']} fixed-seed episodes (seeds {results['eval_seeds'][0]}-{results['eval_seeds'][1]}), "
        f"tau = {results['tau']}.\n\n"
        + markdown_table(report)
        + f"\nShielded violations are {100 * ratio:.1f}% of the unshielded PID's.\n\n"
        f"BRS at theta = 0: IoU with the ground truth {results['brs_iou']:.3f}; "
        f"unsafe states called safe {100 * results['brs_unsafe_called_safe']:.1f}%. Figure: `brs.png`.\n\n"
        f"Training took {results['train_seconds']:.0f} s; the whole run {results['total_seconds']:.0f} s.\n"
    )
