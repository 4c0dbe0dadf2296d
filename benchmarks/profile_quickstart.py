"""Where one training iteration of the quickstart goes: a cProfile of HJDQN's ``learn`` on its own config.

One iteration is ``n_envs`` environment steps (renders included) and ``gradient_steps`` gradient steps. The
profile runs the quickstart's config (``zoo_configs/hjdqn.yml``) for ``--iterations`` iterations after the
replay buffer holds ``learning_starts`` transitions, groups the time of the functions that matter by what they do,
and writes ``benchmarks/results/quickstart_profile.md`` (and the raw numbers beside it, as JSON).

    python -m benchmarks.profile_quickstart --iterations 500 --threads 1

``--override key=value`` (YAML values) profiles a variant of the config, e.g. ``--override train_freq=2``.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time
from typing import Any

import torch as th
import yaml
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import RESULTS, cpu_flags, cpu_model, save
from sb3_hjsafe.common.utils import write_text_atomic
from sb3_hjsafe.hj_dqn import HJDQN
from sb3_hjsafe.zoo.config import config_path, load_hyperparameters, split_hyperparameters

ENV_ID = "sb3_hjsafe/DubinsCar-v0"

#: (label, file fragment, function name): the cumulative time of these functions, as cProfile measures it
PARTS = (
    ("whole iteration: learn", "base_class.py", "learn"),
    ("collecting: collect_rollouts (env steps, renders, predict, buffer add)", "off_policy_algorithm.py", "collect_rollouts"),
    ("  predict (epsilon-greedy action: CNN forward on 4 frames)", "off_policy_algorithm.py", "_sample_action"),
    ("  env steps (VecEnv step_wait)", "dummy_vec_env.py", "step_wait"),
    ("    renders (DubinsCarEnv.render_state)", "dubins.py", "render_state"),
    ("  replay buffer add (with margins)", "hj_mixin.py", "_store_transition"),
    ("  logger dump", "logger.py", "dump"),
    ("training: HJDQN.train", "hj_dqn.py", "train"),
    ("  replay sampling (indices, gather, to tensor)", "buffers.py", "sample"),
    ("  uint8 to float and scaling (preprocess_obs)", "preprocessing.py", "preprocess_obs"),
    ("  Q-values of s' for double DQN, both networks (_next_q_values)", "hj_dqn.py", "_next_q_values"),
    ("  Q-values of s, and predict's (QNetwork.forward)", "dqn/policies.py", "forward"),
    ("  the backbone, every pass (BackboneExtractor.tokens)", "extractor.py", "tokens"),
    ("  backward", "_tensor.py", "backward"),
    ("  gradient clipping", "clip_grad.py", "clip_grad_norm_"),
    ("  optimizer step", "optimizer.py", "wrapper"),
    ("  loss.item() and logging of the step", "hj_mixin.py", "_record_hj"),
)


def profile(iterations: int, threads: int, overrides: dict[str, Any]) -> dict[str, Any]:
    th.set_num_threads(threads)
    run, kwargs = split_hyperparameters({**load_hyperparameters(config_path("hjdqn"), ENV_ID), **overrides})
    n_envs = int(run.get("n_envs", 1))
    env = make_vec_env(ENV_ID, n_envs=n_envs, seed=0, env_kwargs=run.get("env_kwargs"))
    model = HJDQN(run.get("policy", "CnnPolicy"), env, seed=0, **kwargs)
    model.learn(model.learning_starts + n_envs)  # fill the buffer to where training starts, untimed
    steps = iterations * n_envs
    profiler = cProfile.Profile()
    started = time.perf_counter()
    profiler.enable()
    model.learn(steps, reset_num_timesteps=False)
    profiler.disable()
    wall = time.perf_counter() - started
    stats = pstats.Stats(profiler)
    rows = []
    for label, fragment, name in PARTS:
        seconds = sum(
            entry[3]
            for (filename, _, function), entry in stats.stats.items()  # type: ignore[attr-defined]
            if function == name and filename.endswith(fragment)
        )
        rows.append({"part": label, "ms_per_iteration": 1000 * seconds / iterations})
    text = io.StringIO()
    pstats.Stats(profiler, stream=text).sort_stats("tottime").print_stats(15)
    return {
        "iterations": iterations,
        "n_envs": n_envs,
        "gradient_steps_per_iteration": int(kwargs.get("gradient_steps", 1)) / int(kwargs.get("train_freq", 1)),
        "threads": threads,
        "overrides": overrides,
        "wall_ms_per_iteration": 1000 * wall / iterations,
        "parts": rows,
        "top_functions": text.getvalue(),
    }


def markdown(result: dict[str, Any]) -> str:
    lines = [
        "# Where a quickstart training iteration goes\n",
        f"Command: `python -m benchmarks.profile_quickstart --iterations {result['iterations']} "
        f"--threads {result['threads']}`" + "".join(f" --override {k}={v}" for k, v in result["overrides"].items()),
        f"\nCPU: {cpu_model()} ({', '.join(cpu_flags())}); torch threads: {result['threads']}. One iteration: "
        f"{result['n_envs']} env steps, {result['gradient_steps_per_iteration']:g} gradient step(s). "
        f"Wall time per iteration under the profiler: {result['wall_ms_per_iteration']:.1f} ms (cProfile adds some).\n",
        "Times are cumulative per function (an indented row is part of the row above it). What was done about "
        "them, with the timings of the variants side by side: `docs/notes/quickstart_speed.md`.\n",
        "| part | ms / iteration |",
        "|---|---:|",
    ]
    lines += [f"| {row['part'].replace('  ', '&nbsp;&nbsp;')} | {row['ms_per_iteration']:.1f} |" for row in result["parts"]]
    lines += ["", "Functions with the most own time:", "", "```", result["top_functions"].strip()[-4000:], "```", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=500)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--name", default="quickstart_profile", help="result file stem in benchmarks/results")
    args = parser.parse_args()
    overrides = {}
    for item in args.override:
        key, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--override takes KEY=VALUE, got {item!r}")
        overrides[key] = yaml.safe_load(value)
    result = profile(args.iterations, args.threads, overrides)
    save(args.name, result)
    write_text_atomic(RESULTS / f"{args.name}.md", markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
