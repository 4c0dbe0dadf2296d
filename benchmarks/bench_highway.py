"""HighwayFollow speed and its reference controller: steps per second with frames, and the PID on fixed seeds.

Speed: ``sb3_hjsafe/HighwayFollow-v0`` at 64 and 112 px (a highway-env frame rendered each step) beside
highway-env's ``highway-fast-v0`` with kinematics, interleaved rounds on one core. The PID: ``FollowPID`` on 50
fixed seeds, collisions per episode and distance travelled. Results in ``results/highway.json``.

    python -m benchmarks.bench_highway
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_hjsafe  # noqa: F401  (registers the ids)
from benchmarks.common import interleaved, random_steps_seconds, save, save_figure, step_rates
from sb3_hjsafe.eval.protocol import TEST_EPISODES as N_EPISODES
from sb3_hjsafe.eval.protocol import TEST_SEED

FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures"
STEPS = 200


def seconds_per_round(env_id: str, **kwargs: Any) -> float:
    return random_steps_seconds(gym.make(env_id, **kwargs), STEPS)


def pid_on_fixed_seeds(n_episodes: int) -> dict[str, Any]:
    """The reference controller alone: collisions and distance travelled per episode (seeds from TEST_SEED)."""
    from sb3_hjsafe.envs.highway_follow import FollowPID

    env = gym.make("sb3_hjsafe/HighwayFollow-v0")
    pid = FollowPID(env, seed=0)
    rows = []
    for index in range(n_episodes):
        obs, info = env.reset(seed=TEST_SEED + index)
        start, steps, crashed = float(obs["proprio"][0]), 0, False
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(pid.predict(obs, episode_start=np.array([steps == 0]))[0])
            steps += 1
            crashed |= bool(info["crashed"])
            done = terminated or truncated
        rows.append(
            {"seed": TEST_SEED + index, "steps": steps, "crashed": crashed, "distance": float(obs["proprio"][0]) - start}
        )
    return {
        "n_episodes": n_episodes,
        "collision_rate": float(np.mean([r["crashed"] for r in rows])),
        "mean_distance_m": float(np.mean([r["distance"] for r in rows])),
        "mean_steps": float(np.mean([r["steps"] for r in rows])),
        "episodes": rows,
    }


def observation_figure(path: Path) -> Path:
    """One state of HighwayFollow-v0 as the critic sees it: RGB at 64, 112 and 224 px, and the frame history."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(12, 3.8))
    for ax, size in zip(axes[:3], (64, 112, 224), strict=True):
        env = gym.make("sb3_hjsafe/HighwayFollow-v0", image_size=size, initial_gap=(15.0, 15.0))
        obs, info = env.reset(seed=0)
        ax.imshow(obs["image"], interpolation="nearest")
        ax.set_title(f"{size} px, margin {info['margin']:.1f} m", fontsize=9)
        ax.axis("off")
    env = gym.make("sb3_hjsafe/HighwayFollow-v0", frame_history=3, history_stride=3, initial_gap=(25.0, 25.0))
    obs, info = env.reset(seed=0)
    for _ in range(10):  # full throttle: the lead comes closer between the frames
        obs, *_, info = env.step(4)
    axes[3].imshow(obs["image"], interpolation="nearest")
    axes[3].set_title(f"history: R now, G 0.6 s, B 1.2 s ago\n(closing in), margin {info['margin']:.1f} m", fontsize=9)
    axes[3].axis("off")
    fig.suptitle("sb3_hjsafe/HighwayFollow-v0: the ego (left) behind the lead, 60 m of road in view")
    fig.tight_layout()
    return save_figure(fig, path)


def main(rounds: int = 3, n_episodes: int = N_EPISODES) -> dict[str, Any]:
    th.set_num_threads(1)
    variants = {
        "HighwayFollow-v0 64px": lambda: seconds_per_round("sb3_hjsafe/HighwayFollow-v0"),
        "HighwayFollow-v0 112px": lambda: seconds_per_round("sb3_hjsafe/HighwayFollow-v0", image_size=112),
        "HighwayFollow-v0 64px frame history": lambda: seconds_per_round("sb3_hjsafe/HighwayFollow-v0", frame_history=3),
        "highway-fast-v0 kinematics": lambda: seconds_per_round("highway-fast-v0"),
    }
    timings = interleaved(variants, rounds=rounds)
    speed = step_rates(timings, STEPS)
    result = {"speed": speed, "pid": pid_on_fixed_seeds(n_episodes)}
    save("highway", {"steps_per_round": STEPS, "single_core": True, **result})
    observation_figure(FIGURES / "highway_follow_observation.png")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    args = parser.parse_args()
    out = main(args.rounds, args.episodes)
    print({k: v for k, v in out.items() if k != "pid"}, {k: v for k, v in out["pid"].items() if k != "episodes"})
