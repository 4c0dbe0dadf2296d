"""Dubins environment speed: steps per second on one core, per image size (numpy renderer)."""

from __future__ import annotations

import torch as th

from benchmarks.common import interleaved, random_steps_seconds, save, step_rates
from sb3_hjsafe.envs import DubinsCarEnv

STEPS = 5_000


def seconds_per_round(size: int) -> float:
    return random_steps_seconds(DubinsCarEnv(image_size=size, terminate_on_failure=False), STEPS)


def main() -> dict:
    th.set_num_threads(1)
    sizes = (64, 128, 224)
    timings = interleaved({f"{size}px": (lambda size=size: seconds_per_round(size)) for size in sizes}, rounds=3)
    result = step_rates(timings, STEPS)
    save("dubins_env", {"steps_per_round": STEPS, "single_core": True, "results": result})
    return result


if __name__ == "__main__":
    print(main())
