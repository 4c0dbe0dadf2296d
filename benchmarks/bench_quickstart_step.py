"""Training iterations of the quickstart's HJDQN under other encoders, batch sizes and thread counts, side by side.

One iteration is what ``learn`` does per VecEnv step with ``train_freq=1``: 4 environment steps (renders and the
epsilon-greedy ``predict``) and one gradient step. Every variant is built on the quickstart's config with a
buffer already past ``learning_starts``, and the variants take turns (``benchmarks.common.interleaved``), so the
noise of this shared machine hits them alike; the ratios to the first variant are the result.

    python -m benchmarks.bench_quickstart_step          # -> benchmarks/results/quickstart_step.json
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import interleaved, save
from sb3_hjsafe.hj_dqn import HJDQN
from sb3_hjsafe.zoo.config import config_path, load_hyperparameters, split_hyperparameters

ENV_ID = "sb3_hjsafe/DubinsCar-v0"
XS = {"backbone_kwargs": {"size": "XS"}, "batch_size": 64}
#: name -> (torch threads, overrides of the shipped config)
VARIANTS: dict[str, tuple[int, dict[str, Any]]] = {
    "scratch_cnn S, batch 64, 1 thread (the earlier quickstart)": (1, {"backbone_kwargs": {}, "batch_size": 64}),
    "scratch_cnn S, batch 64, 2 threads": (2, {"backbone_kwargs": {}, "batch_size": 64}),
    "scratch_cnn XS, batch 64, 1 thread (the quickstart)": (1, XS),
    "scratch_cnn XS, batch 64, 2 threads": (2, XS),
    "scratch_cnn XS, batch 64, 1 thread, torch.compile": (1, {**XS, "compile_backbone": True}),
    "scratch_cnn XS, batch 32, 1 thread (hjdqn_scratch_xs_batch32.yml)": (1, {**XS, "batch_size": 32}),
}


def iterations(threads: int, overrides: dict[str, Any], n: int) -> Callable[[], float]:
    """A callable that runs ``n`` training iterations of one variant and returns the seconds per iteration.

    The warm-up (two iterations past ``learning_starts``) holds a ``compile_backbone`` variant's compilation,
    outside the timed rounds.
    """
    run, kwargs = split_hyperparameters({**load_hyperparameters(config_path("hjdqn"), ENV_ID), **overrides})
    env = make_vec_env(ENV_ID, n_envs=int(run["n_envs"]), seed=0, env_kwargs=run.get("env_kwargs"))
    model = HJDQN(run["policy"], env, seed=0, **{**kwargs, "train_freq": 1, "gradient_steps": 1})
    th.set_num_threads(threads)
    model.learn(model.learning_starts + 2 * env.num_envs)

    def once() -> float:
        th.set_num_threads(threads)
        start = time.perf_counter()
        model.learn(n * env.num_envs, reset_num_timesteps=False)
        return (time.perf_counter() - start) / n

    return once


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--iterations", type=int, default=100, help="iterations per variant and round")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    threads_before = th.get_num_threads()
    variants = {name: iterations(*variant, args.iterations) for name, variant in VARIANTS.items()}
    timings = interleaved(variants, rounds=args.rounds)
    th.set_num_threads(threads_before)
    first = next(iter(timings.values()))["median"]
    rows = {
        name: {**t, "ms_per_iteration": 1000 * t["median"], "ratio_to_first": t["median"] / first}
        for name, t in timings.items()
    }
    path = save("quickstart_step", {"iterations_per_round": args.iterations, "rounds": args.rounds, "variants": rows})
    for name, row in rows.items():
        print(f"{name:60s} {row['ms_per_iteration']:7.1f} ms  x{row['ratio_to_first']:.2f}")
    print(f"written to {path}")


if __name__ == "__main__":
    main()
