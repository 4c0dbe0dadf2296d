"""The main job: train an image-based HJDQN safety filter on the Dubins car and measure what it buys.

1. trains HJDQN (the registry's ``scratch_cnn`` encoder, trained from scratch with the critic) on
   ``sb3_hjsafe/DubinsCar-v0`` images, with the hyperparameters of ``zoo_configs/hjdqn.yml``;
2. solves the true BRS of the car on a grid (:func:`~sb3_hjsafe.eval.brs.solve_dubins_brs`);
3. picks the switching margin ``tau`` on 20 validation episodes (seeds disjoint from the test seeds) whose starts
   lie outside the true BRS (:class:`~sb3_hjsafe.eval.starts.RecoverableStarts`);
4. evaluates the PID reference controller alone, shielded, and shielded by the true BRS (the oracle), on 50
   fixed-seed test episodes from recoverable starts, where a perfect filter has no violation, and again on the
   environment's ordinary starts (some inside the BRS), for continuity with earlier results;
5. compares the learned BRS at ``theta = 0`` with the ground truth and draws both;
6. writes ``results.json``, ``episodes.json``, ``report.md``, ``brs.png`` and the model into the output folder.
"""

from __future__ import annotations

import dataclasses
import functools
import time
import warnings
from dataclasses import asdict
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from sb3_hjsafe.backbones.setup import cpp_compiler_available
from sb3_hjsafe.common.utils import write_json_atomic, write_text_atomic
from sb3_hjsafe.envs import DubinsCarEnv, DubinsPID
from sb3_hjsafe.eval.brs import DubinsBRS, GroundTruthCritic, brs_comparison, dubins_options_of, solve_dubins_brs
from sb3_hjsafe.eval.closed_loop import EvaluationSummary, format_rate, run_episodes
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule, provenance
from sb3_hjsafe.eval.starts import RecoverableStarts
from sb3_hjsafe.eval.under_protocol import evaluate_under
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.wrappers import ShieldedPolicy
from sb3_hjsafe.zoo.config import config_path, find_config, load_hyperparameters
from sb3_hjsafe.zoo.run import train

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
#: the evaluation protocol (seeds, counts, starts, the tau criterion and its tolerance), shipped as a file
PROTOCOL_FILE = "zoo_configs/protocols/dubins.yml"
#: the oracle shield switches one grid step (6 / 120) before the solved boundary: the solved values are
#: interpolated, and at tau = 0 a few episodes graze a hazard from starts outside the BRS
ORACLE_TAU = 0.05


def run_quickstart(
    output_dir: str | Path = "runs/quickstart",
    n_timesteps: int | None = None,
    n_episodes: int = 50,
    tau: float | None = None,
    seed: int = 0,
    progress_bar: bool = True,
    threads: int = 1,
    config: str | Path | None = None,
) -> dict[str, Any]:
    """Run the whole quickstart; returns what ``results.json`` holds.

    :param output_dir: where everything is written (training resumes from its checkpoints there).
    :param n_timesteps: override the config's training length.
    :param n_episodes: test episodes, from the protocol's first test seed (:data:`PROTOCOL_FILE`: ``10000, ...``;
        recoverable starts, and ordinary ones).
    :param tau: the switching margin; ``None`` selects it on the protocol's validation episodes (20, seeds
        ``20000, ...``).
    :param seed: training seed.
    :param progress_bar: show progress bars.
    :param threads: torch threads for the run (restored afterwards). One by default, whatever the machine's core
        count: another count sums in another order, and training takes another path; ``experiments/dubins_seeds.py``
        runs its seeds on one thread each, side by side, so ``make quickstart`` is its seed 0 (with the compiled
        encoder the two need not repeat each other bit for bit). The count is recorded in ``results.json``.
    :param config: an rl-zoo-format YAML with an ``sb3_hjsafe/DubinsCar-v0`` entry (default: ``zoo_configs/hjdqn.yml``).
    """
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 1:
        raise ValueError(f"threads must be an int >= 1, got {threads!r}")
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _run(Path(output_dir), n_timesteps, n_episodes, tau, seed, progress_bar, threads, config)
    finally:
        torch.set_num_threads(previous)


def _run(
    output_dir: Path,
    n_timesteps: int | None,
    n_episodes: int,
    tau: float | None,
    seed: int,
    progress_bar: bool,
    threads: int,
    config: str | Path | None,
) -> dict[str, Any]:
    started = time.perf_counter()
    protocol = dataclasses.replace(EvaluationProtocol.load(PROTOCOL_FILE), test_episodes=n_episodes)
    overrides = training_overrides(config)
    trained = train(
        "hjdqn",
        ENV_ID,
        output_dir / "train",
        config,
        n_timesteps=n_timesteps,
        seed=seed,
        overrides=overrides,
        progress_bar=progress_bar,
    )
    train_seconds = time.perf_counter() - started
    model = load_safety_model(trained.model_path, device="cpu")
    options = dubins_options_of(model)
    dubins = DubinsCarEnv(**options)
    truth = solve_dubins_brs(dubins, progress_bar=progress_bar)

    def make_eval_env() -> gym.Env:
        return gym.make(ENV_ID, terminate_on_failure=False, **options)

    def make_recoverable_env() -> gym.Env:
        return RecoverableStarts(make_eval_env(), truth)

    # tau chosen on the validation episodes from recoverable starts (the protocol's), then kept for the ordinary ones
    rule = ShieldRule(tau="auto" if tau is None else tau)
    files = {"protocol": find_config(PROTOCOL_FILE)}
    under = functools.partial(evaluate_under, protocol, make_nominal=DubinsPID, critics={"final": model}, files=files)
    recoverable = under(rule, make_recoverable_env, progress_bar=progress_bar)
    tau, validation = recoverable["tau"], recoverable["tau_validation"]
    report = under(dataclasses.replace(rule, tau=tau), make_eval_env, progress_bar=progress_bar)
    brs = brs_comparison(model, dubins, figure_path=output_dir / "brs.png", truth=truth, progress_bar=progress_bar)
    results = {
        "model": str(trained.model_path),
        "env": ENV_ID,
        "seed": seed,
        "threads": threads,
        "config": str(config_path("hjdqn", config)),
        # what this machine changed in the config (compile_backbone without a C++ compiler)
        "config_overrides": overrides,
        "brs_iou": brs["iou"],
        "brs_unsafe_called_safe": brs["unsafe_called_safe"],
        "brs": brs,
        "recoverable": {
            "shielded": _summary(recoverable["shielded"]),
            "unshielded": _summary(recoverable["unshielded"]),
            "oracle": _summary(_oracle(truth, make_recoverable_env, protocol, progress_bar)),
        },
        # the environment's ordinary starts (4 of the 50 test starts lie inside the true BRS)
        "shielded": report["shielded"],
        "unshielded": report["unshielded"],
        "recoverable_starts": _recoverable_subset(report, truth, make_eval_env),
        "oracle": _oracle(truth, make_eval_env, protocol, progress_bar),
        "tau": tau,
        "tau_validation": validation,
        "n_episodes": n_episodes,
        "test_seeds": [protocol.test_seeds[0], protocol.test_seeds[-1]],
        "validation_seeds": [protocol.validation_seeds[0], protocol.validation_seeds[-1]],
        **provenance(protocol, rule, files),
        "train_seconds": round(train_seconds, 1),
    }
    episodes = {
        f"{starts}{name}_episodes": rows[f"{name}_episodes"]
        for starts, rows in (("", report), ("recoverable_", recoverable))
        for name in ("shielded", "unshielded")
    }
    write_json_atomic(output_dir / "episodes.json", episodes)
    results["wall_seconds"] = round(time.perf_counter() - started, 1)
    results["total_seconds"] = results["wall_seconds"]  # the name earlier results use
    write_text_atomic(output_dir / "report.md", _report(results))
    write_json_atomic(output_dir / "results.json", results)
    return results


def training_overrides(config: str | Path | None) -> dict[str, Any]:
    """What the quickstart changes in its config on this machine: without a C++ compiler, ``compile_backbone``.

    The compiled encoder (``compile_backbone: true``) is what keeps the main job short, but torch.compile's CPU
    kernels need a C++ compiler. Where none is installed the run trains the same encoder eagerly (the same
    training, slower) and says so, instead of stopping on a fresh machine.
    """
    hyperparameters = load_hyperparameters(config_path("hjdqn", config), ENV_ID)
    if hyperparameters.get("compile_backbone") and not cpp_compiler_available():
        warnings.warn(
            "no C++ compiler (c++, g++ or clang++) on PATH, which torch.compile needs: the quickstart trains its "
            "encoder eagerly (compile_backbone=False): the same training, slower. Install one (e.g. apt install "
            "g++) for the compiled run",
            stacklevel=3,
        )
        return {"compile_backbone": False}
    return {}


def _summary(summary: dict[str, Any]) -> dict[str, Any]:
    """An evaluation summary with its episode count under ``episodes``, as ``results.json["recoverable"]`` has it."""
    return {"episodes": summary["n_episodes"], **summary}


def _recoverable_subset(report: dict[str, Any], truth: DubinsBRS, make_env: Any) -> dict[str, Any]:
    """The ordinary test episodes whose start lies outside the true BRS (a perfect filter has no violation there)."""
    env = make_env()
    starts = np.array([env.reset(seed=row["seed"])[1]["state"] for row in report["shielded_episodes"]])
    env.close()
    recoverable = truth.value_at(starts) >= 0
    summary: dict[str, Any] = {"n_episodes": int(recoverable.sum()), "starts_in_true_brs": int((~recoverable).sum())}
    for name in ("shielded", "unshielded"):
        violations = np.array([row["violations"] for row in report[f"{name}_episodes"]])
        summary[f"{name}_violations_per_episode"] = float(violations[recoverable].mean()) if recoverable.any() else 0.0
    return summary


def _oracle(truth: DubinsBRS, make_env: Any, protocol: EvaluationProtocol, progress_bar: bool) -> dict[str, Any]:
    """The test episodes shielded by the true BRS value (privileged state): the ceiling of any filter."""
    env = make_env()
    policy = ShieldedPolicy(DubinsPID(env), GroundTruthCritic(env, truth), tau=ORACLE_TAU)
    episodes = run_episodes(
        env, policy, protocol.test_episodes, protocol.test_seed, protocol.max_steps, desc="oracle shield",
        progress_bar=progress_bar,
    )  # fmt: skip
    env.close()
    return asdict(EvaluationSummary.of(episodes))


def _ratio(kept: float, alone: float) -> str:
    return f"{100 * kept / alone:.1f}%" if alone > 0 else "n/a (the PID alone had no violation)"


def _table(rows: dict[str, dict[str, Any]]) -> str:
    lines = [
        "| controller | violations / episode | share of the PID's | success rate | interventions / episode |",
        "|---|---:|---:|---:|---:|",
    ]
    alone = rows["PID alone"]["violations_per_episode"]
    for name, row in rows.items():
        lines.append(
            f"| {name} | {row['violations_per_episode']:.2f} | {_ratio(row['violations_per_episode'], alone)} | "
            f"{format_rate(row['success_rate'])} | {row['interventions_per_episode']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def _report(results: dict[str, Any]) -> str:
    first, last = results["test_seeds"]
    recoverable, subset = results["recoverable"], results["recoverable_starts"]

    def rows(where: dict[str, Any]) -> dict[str, dict[str, Any]]:
        return {"PID alone": where["unshielded"], "PID + learned filter": where["shielded"], "PID + true BRS": where["oracle"]}

    parts = [
        "# Dubins quickstart\n\n",
        f"HJDQN safety filter on {results['env']} images (encoder trained from scratch, seed {results['seed']}, "
        f"{results['threads']} torch thread(s)), PID reference controller, {results['n_episodes']} fixed-seed test "
        f"episodes (seeds {first}-{last}), tau = {results['tau']}. The true-BRS shield (privileged state) switches at "
        f"tau = {ORACLE_TAU}.\n\n",
        "## Recoverable starts\n\nStarts outside the true BRS (redrawn where the ordinary start lies inside it), "
        "where a perfect filter has no violation:\n\n",
        _table(rows(recoverable)),
        "\n## Ordinary starts\n\nThe environment's own starts, as earlier results were measured: "
        f"{subset['starts_in_true_brs']} of them lie inside the true BRS, where no filter can avoid the violations "
        f"(over the other {subset['n_episodes']}: {subset['shielded_violations_per_episode']:.2f} shielded vs "
        f"{subset['unshielded_violations_per_episode']:.2f} unshielded violations per episode).\n\n",
        _table(rows(results)),
        f"\nBRS at theta = 0: IoU with the ground truth {results['brs_iou']:.3f}; "
        f"unsafe states called safe {100 * results['brs_unsafe_called_safe']:.1f}%. Figure: `brs.png`.\n\n",
    ]
    if results["tau_validation"]:
        parts.append(
            f"tau chosen on validation episodes from recoverable starts (seeds {results['validation_seeds'][0]}-"
            f"{results['validation_seeds'][1]}): the fewest violations at a success rate of at least "
            f"{results['protocol']['tau_tolerance']:.0%} of the PID's ({PROTOCOL_FILE}).\n\n"
        )
        parts.append("| tau | violations / episode | success rate |\n|---:|---:|---:|\n")
        parts += [
            f"| {r['tau']} | {r['violations_per_episode']:.2f} | {format_rate(r['success_rate'])} |\n"
            for r in results["tau_validation"]
        ]
        parts.append("\n")
    parts.append(f"Training took {results['train_seconds']:.0f} s; the whole run {results['wall_seconds']:.0f} s.\n")
    return "".join(parts)
