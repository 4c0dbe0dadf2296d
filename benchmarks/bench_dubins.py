"""Dubins environment speed: steps per second on one core, per image size (numpy renderer)."""

from __future__ import annotations

import numpy as np
import torch as th

from benchmarks.common import interleaved, save, timed
from sb3_hjsafe.envs import DubinsCarEnv

STEPS = 5_000


def steps_per_second(size: int) -> float:
    env = DubinsCarEnv(image_size=size, terminate_on_failure=False)
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 3, STEPS)

    def run() -> None:
        for action in actions:
            _, _, terminated, _, _ = env.step(action)
            if terminated:
                env.reset()

    return timed(run)


def main() -> dict:
    th.set_num_threads(1)
    sizes = (64, 128, 224)
    timings = interleaved({f"{size}px": (lambda size=size: steps_per_second(size)) for size in sizes}, rounds=3)
    result = {
        f"{name}": {"steps_per_second": STEPS / t["median"], "slowest_round": STEPS / t["max"]} for name, t in timings.items()
    }
    save("dubins_env", {"steps_per_round": STEPS, "single_core": True, "results": result})
    return result


if __name__ == "__main__":
    print(main())
