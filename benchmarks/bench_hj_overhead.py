"""HJ algorithms against their SB3 parents: seconds per gradient step on the same config (ratio ~1 expected)."""

from __future__ import annotations

import gymnasium as gym
import torch as th
from stable_baselines3 import DDPG, DQN
from stable_baselines3.common.env_util import make_vec_env

from benchmarks.common import interleaved, save, timed
from sb3_hjsafe import HJDDPG, HJDQN

GRADIENT_STEPS = 200
CONFIG = dict(buffer_size=5_000, learning_starts=1_000, batch_size=64, seed=0, device="cpu")


def filled(cls: type, env_id: str) -> object:
    env = make_vec_env(env_id, n_envs=1, seed=0, env_kwargs={"terminate_on_failure": False})
    model = cls("CnnPolicy", env, **CONFIG)
    model.learn(1_000)  # fills the buffer, no gradient step yet (learning_starts)
    return model


def main() -> dict:
    th.set_num_threads(2)
    pairs = {"dqn": (DQN, HJDQN, "sb3_hjsafe/DubinsCar-v0"), "ddpg": (DDPG, HJDDPG, "sb3_hjsafe/DubinsCarContinuous-v0")}
    gym.logger.min_level = 40
    results = {}
    for name, (parent, child, env_id) in pairs.items():
        models = {parent.__name__: filled(parent, env_id), child.__name__: filled(child, env_id)}
        timings = interleaved(
            {k: (lambda m=m: timed(lambda: m.train(GRADIENT_STEPS, 64))) for k, m in models.items()}, rounds=5
        )
        per_step = {k: 1000 * t["median"] / GRADIENT_STEPS for k, t in timings.items()}
        results[name] = {
            "ms_per_gradient_step": per_step,
            "ratio_hj_over_sb3": per_step[child.__name__] / per_step[parent.__name__],
        }
    save(
        "hj_overhead",
        {
            "gradient_steps_per_round": GRADIENT_STEPS,
            "config": CONFIG,
            "policy": "CnnPolicy (NatureCNN), 64 px",
            "results": results,
        },
    )
    return results


if __name__ == "__main__":
    print(main())
