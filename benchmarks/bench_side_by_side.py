"""Validation episodes side by side: the cost of choosing tau one episode at a time and N at a time.

``select_tau`` runs every (critic, tau) pair on the same validation episodes; with a vision critic most of an
episode's time is the backbone's forward pass on one frame. Run side by side
(:func:`sb3_hjsafe.eval.closed_loop.run_episodes` on several envs), the episodes are the same but the critic
decides for all of them in one batch. This times the Dubins car's shielded PID under a trained critic (a run's
``model.zip``) on the same validation seeds, one at a time and N at a time, in interleaved rounds, and checks that
every variant ran the same episodes. Results, with the CPU's model and flags: ``results/side_by_side.json``.

    python -m benchmarks.bench_side_by_side --model runs/grid/dubins_pretrained/cells/dinov2_cls-frozen-seed0/model.zip
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial

import gymnasium as gym
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from benchmarks.common import interleaved, save, timed
from sb3_hjsafe import DubinsPID
from sb3_hjsafe.eval.closed_loop import run_episodes
from sb3_hjsafe.hj.algorithms import load_safety_model
from sb3_hjsafe.shield import ShieldedPolicy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a Dubins critic's model.zip")
    parser.add_argument("--episodes", type=int, default=20, help="validation episodes of one (critic, tau) pair")
    parser.add_argument("--side-by-side", type=int, nargs="+", default=[5, 10, 20])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--tau", type=float, default=0.1)
    parser.add_argument("--output", default="side_by_side", help="results/<output>.json")
    args = parser.parse_args()
    th.set_num_threads(1)
    critic = load_safety_model(args.model, device="cpu")

    def make_env() -> gym.Env:
        return gym.make("sb3_hjsafe/DubinsCar-v0", terminate_on_failure=False)

    episodes: dict[str, list[tuple[int, int, bool | None]]] = {}

    def one_at_a_time() -> None:
        env = make_env()
        result = run_episodes(env, ShieldedPolicy(DubinsPID(env), critic, args.tau), args.episodes, 20_000, progress_bar=False)
        episodes["1"] = [(e.steps, e.violations, e.success) for e in result]

    def side_by_side(n: int) -> Callable[[], None]:
        def run() -> None:
            vec = DummyVecEnv([make_env] * n)
            policy = ShieldedPolicy(DubinsPID(vec), critic, args.tau)
            result = run_episodes(vec, policy, args.episodes, 20_000, progress_bar=False)
            episodes[str(n)] = [(e.steps, e.violations, e.success) for e in result]

        return run

    variants = {"1": one_at_a_time, **{str(n): side_by_side(n) for n in args.side_by_side}}
    timings = interleaved({name: partial(timed, run) for name, run in variants.items()}, rounds=args.rounds)
    same = {name: rows == episodes["1"] for name, rows in episodes.items()}
    base = timings["1"]["median"]
    rows = {name: {**t, "speed_up": base / t["median"], "same_episodes": same[name]} for name, t in timings.items()}
    for name, row in rows.items():
        print(f"{name:>3} at a time: {row['median']:.1f} s ({row['speed_up']:.2f}x), same episodes: {row['same_episodes']}")
    save(args.output, {"model": args.model, "episodes": args.episodes, "tau": args.tau, "threads": 1, "rows": rows})


if __name__ == "__main__":
    main()
