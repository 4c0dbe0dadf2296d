"""HighwayFollow filters over training seeds: tau on validation seeds, then PID vs shielded PID on 50 test seeds.

Each run folder is one ``sb3-hjsafe train --algo hjdqn --env sb3_hjsafe/HighwayFollow-v0 --seed S`` output. The
protocol and the shield rule are files (``--protocol``, default ``zoo_configs/protocols/highway_follow.yml``: tau
chosen on 20 validation seeds among 0 to 8 m of margin as the fewest collisions that keep 90% of the PID's return,
the distance travelled, see ``HighwayFollowEnv._reward``; then ``FollowPID`` alone and shielded on 50 test seeds,
highway-env's ``crashed`` ending the episode; ``--rule``, default ``zoo_configs/rules/auto_tau.yml``), run by
:func:`sb3_hjsafe.eval.under_protocol.evaluate_under`; the results file records both files' hashes and the commit.
The summary gives each seed's share of the PID's collisions kept and of its distance, and their mean and spread
over the seeds; a figure shows one test episode with the shield's interventions marked. Results:
``results/highway_follow_seeds.json``.

    python -m experiments.highway_follow_seeds runs/highway_follow/seed0 runs/highway_follow/seed1 runs/highway_follow/seed2
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.bench_highway import FIGURES, TEST_SEED
from benchmarks.common import save, save_figure, spread
from experiments.common import cached_evaluation
from sb3_hjsafe.envs.highway_follow import ACCELERATION_RANGE, FollowPID
from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule, provenance
from sb3_hjsafe.eval.under_protocol import evaluate_under
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.shield import ShieldedPolicy
from sb3_hjsafe.zoo.run import evaluation_env_kwargs, trained_observation_options

ENV_ID = "sb3_hjsafe/HighwayFollow-v0"
CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"
#: each run's evaluation, kept in its folder per rule (``highway_follow_<output name of the rule>.json``): a benchmark
#: run again (more seeds trained) evaluates only new runs
CACHE = "highway_follow"


def observation_options(run: Path) -> dict[str, Any]:
    """The observation options the run's model was trained with (the training distribution is left out)."""
    return trained_observation_options(run / "model.zip", ENV_ID)


def evaluate_run(run: Path, protocol: EvaluationProtocol, rule: ShieldRule, files: dict[str, Path]) -> dict[str, Any]:
    """Tau on the validation seeds (where the rule says ``auto``), then the test comparison, for one run folder."""
    model = load_safety_model(run / "model.zip", device="cpu")
    options = observation_options(run)  # recorded with the result
    env_kwargs = evaluation_env_kwargs(run / "model.zip", ENV_ID, protocol.env_kwargs)

    def make_env() -> gym.Env:
        return gym.make(ENV_ID, **env_kwargs)

    report = evaluate_under(protocol, rule, make_env, FollowPID, {"final": model}, files=files)
    pid, shielded = report["unshielded"], report["shielded"]
    return {
        "run": str(run),
        "options": options,
        "tau": report["tau"],
        "tau_validation": report["tau_validation"],
        "pid": pid,
        "shielded": shielded,
        "collisions_kept": shielded["violations_per_episode"] / max(pid["violations_per_episode"], 1e-9),
        "distance_kept": shielded["mean_return"] / pid["mean_return"],
        "episodes": {"pid": report["unshielded_episodes"], "shielded": report["shielded_episodes"]},
    }


def episode_trace(run: Path, tau: float, seed: int, max_steps: int) -> dict[str, list[Any]]:
    """One test episode driven by the PID alone and shielded: gap, value, interventions, frames."""
    model = load_safety_model(run / "model.zip", device="cpu")
    traces: dict[str, Any] = {}
    for name in ("pid", "shielded"):
        env = gym.make(ENV_ID, **observation_options(run))
        pid = FollowPID(env, seed=seed)  # the same noise alone and shielded
        policy = ShieldedPolicy(pid, model, tau=tau) if name == "shielded" else None
        obs, info = env.reset(seed=seed)
        rows: dict[str, list[Any]] = {"gap": [], "value": [], "intervened": [], "acceleration": [], "frames": []}
        start = np.ones(1, dtype=bool)
        for _ in range(max_steps):
            if policy is None:
                action, _ = pid.predict(obs, episode_start=start)
                value, intervened = float(model.value(obs)[0]), False
            else:
                action, _ = policy.predict(obs, episode_start=start)
                value, intervened = policy.last_info["value"], policy.last_info["intervened"]
            start = np.zeros(1, dtype=bool)
            rows["gap"].append(info["margin"])
            rows["value"].append(value)
            rows["intervened"].append(bool(intervened))
            low, high = ACCELERATION_RANGE
            rows["acceleration"].append(low + (high - low) * int(action) / (env.action_space.n - 1))
            rows["frames"].append(env.render())
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                rows["crashed"] = info["crashed"]
                break
        traces[name] = rows
    return traces


def figure_episode(run: Path, tau: float, seeds: list[int], max_steps: int, tries: int = 20) -> tuple[int, dict[str, Any]]:
    """The first of ``seeds`` (episodes the PID crashed in) whose fresh draw crashes alone and not shielded.

    The PID's noise runs on across the evaluation's episodes, so a fresh draw of a seed (the PID's noise seeded
    by it) differs from its test episode; the figure's episode is chosen among fresh draws, the last one tried
    where none fits.
    """
    seed, traces = TEST_SEED, {}
    for seed in (seeds or [TEST_SEED])[:tries]:
        traces = episode_trace(run, tau, seed, max_steps)
        if traces["pid"].get("crashed") and not traces["shielded"].get("crashed"):
            break
    return seed, traces


def episode_figure(path: Path, traces: dict[str, Any], tau: float, seed: int) -> Path:
    """The margin and the critic's value over one episode, PID alone and shielded, interventions in red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 6.5), constrained_layout=True)
    grid = fig.add_gridspec(3, 4, height_ratios=[1.2, 1.2, 1.0])
    margin_axes, value_axes = fig.add_subplot(grid[0, :]), fig.add_subplot(grid[1, :])
    for name, style in (("pid", "--"), ("shielded", "-")):
        rows = traces[name]
        t = np.arange(len(rows["gap"])) * 0.2
        label = f"{'FollowPID alone' if name == 'pid' else 'FollowPID + shield'}{' (crashed)' if rows.get('crashed') else ''}"
        margin_axes.plot(t, rows["gap"], style, color="black" if name == "pid" else "tab:blue", label=label)
        value_axes.plot(t, rows["value"], style, color="black" if name == "pid" else "tab:blue", label=label)
        if name == "shielded":
            hit = np.asarray(rows["intervened"])
            for axes, key in ((margin_axes, "gap"), (value_axes, "value")):
                axes.scatter(t[hit], np.asarray(rows[key])[hit], color="tab:red", s=14, zorder=3, label="intervention")
    margin_axes.axhline(0.0, color="grey", lw=0.8)
    margin_axes.set_ylabel("margin h (m)")
    margin_axes.set_title(
        f"HighwayFollow, env seed {seed}: the PID alone and shielded, interventions in red (tau = {tau:g} m)"
    )
    margin_axes.legend(loc="upper right", fontsize=8)
    value_axes.axhline(tau, color="tab:red", lw=0.8, ls=":", label="tau")
    value_axes.set_ylabel("critic value V(s)")
    value_axes.set_xlabel("time (s)")
    rows = traces["shielded"]
    hits = [i for i, hit in enumerate(rows["intervened"]) if hit] or [0]
    # a second before the first intervention, the first one, the middle one, the last frame
    picks = [max(hits[0] - 5, 0), hits[0], hits[len(hits) // 2], len(rows["frames"]) - 1]
    for column, index in enumerate(picks):
        axes = fig.add_subplot(grid[2, column])
        axes.imshow(rows["frames"][index])
        intervenes = rows["intervened"][index]
        title = f"t = {index * 0.2:.1f} s{' (intervenes)' if intervenes else ''}"
        axes.set_title(title, color="tab:red" if intervenes else "black", fontsize=9)
        axes.set_xticks([])
        axes.set_yticks([])
    return save_figure(fig, path, dpi=110)


def main(
    runs: list[Path],
    protocol_file: Path = CONFIGS / "protocols" / "highway_follow.yml",
    rule_file: Path = CONFIGS / "rules" / "auto_tau.yml",
    results_name: str = "highway_follow_seeds",
    figure: bool = True,
) -> dict[str, Any]:
    th.set_num_threads(1)
    protocol, rule = EvaluationProtocol.load(protocol_file), ShieldRule.load(rule_file)
    files = {"protocol": protocol_file, "rule": rule_file}
    made = provenance(protocol, rule, files)
    key = {"protocol": made["protocol"], "rule": made["rule"]}
    results = [
        cached_evaluation(
            run / f"{CACHE}_{rule.output_name(protocol)}.json", key, lambda run=run: evaluate_run(run, protocol, rule, files)
        )
        for run in runs
    ]
    summary = {key: spread([r[key] for r in results]) for key in ("collisions_kept", "distance_kept")}
    summary["pid_collisions_per_episode"] = spread([r["pid"]["violations_per_episode"] for r in results])
    summary["shielded_collisions_per_episode"] = spread([r["shielded"]["violations_per_episode"] for r in results])
    summary["interventions_per_episode"] = spread([r["shielded"]["interventions_per_episode"] for r in results])
    save(results_name, {**made, "summary": summary, "runs": results})
    if not figure:
        return summary
    first = results[0]
    crashed = [e["seed"] for e in first["episodes"]["pid"] if e["violations"]]
    seed, traces = figure_episode(runs[0], first["tau"], crashed, protocol.max_steps)
    episode_figure(FIGURES / "highway_follow_episode.png", traces, first["tau"], seed)
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of sb3-hjsafe train (model.zip, config.yml)")
    parser.add_argument("--protocol", type=Path, default=CONFIGS / "protocols" / "highway_follow.yml")
    parser.add_argument("--rule", type=Path, default=CONFIGS / "rules" / "auto_tau.yml")
    parser.add_argument("--results", default="highway_follow_seeds", help="name of the results file (results/NAME.json)")
    parser.add_argument("--no-figure", action="store_true", help="skip the episode figure")
    args = parser.parse_args()
    summary = main(args.runs, args.protocol, args.rule, args.results, not args.no_figure)
    for key, value in summary.items():
        print(key, value)
