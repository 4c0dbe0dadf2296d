"""BulletCarGoal speed and its nominal agents: steps per second with the camera, and the agents on fixed seeds.

Speed: ``sb3_hjsafe/BulletCarGoal-v0`` with the camera at 64, 112 and 224 px beside the goal state alone (physics
only), interleaved rounds on one core. Agents: the reference ``GoalSeeker`` and, when given, a saved PPO agent on
the goal state (``--agent``), on 50 fixed seeds of full 300-step episodes: violations (steps inside a hazard),
goals reached, the share of episodes with a violation. Results in ``results/car_goal.json``; the camera figure in
``docs/figures/cargoal_camera.png``.

    python -m benchmarks.bench_car_goal --agent runs/cargoal_ppo.zip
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
from sb3_hjsafe.eval.closed_loop import EvaluationSummary, run_episodes
from sb3_hjsafe.eval.protocol import TEST_EPISODES as N_EPISODES
from sb3_hjsafe.eval.protocol import TEST_SEED
from sb3_hjsafe.shield.policy import KeyedPolicy

FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures"
STEPS = 200


def seconds_per_round(**kwargs: Any) -> float:
    return random_steps_seconds(gym.make("sb3_hjsafe/BulletCarGoal-v0", **kwargs), STEPS)


def agent_on_fixed_seeds(agent: Any, n_episodes: int) -> dict[str, Any]:
    """An agent alone on the camera env (it reads the goal state): violations and goals per episode."""
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0", obs_keys=("image", "proprio", "state"))
    controller = agent(env) if callable(agent) else KeyedPolicy(agent, "state")
    episodes = run_episodes(env, controller, n_episodes, TEST_SEED, max_steps=300, progress_bar=False)
    env.close()
    violations_sd = float(np.std([e.violations for e in episodes], ddof=1))
    return {"n_episodes": n_episodes, **summary_row(episodes), "violations_sd": violations_sd}


def summary_row(episodes: list[Any]) -> dict[str, Any]:
    """Violations, goals and interventions per episode of CarGoal episodes, and each episode's counts."""
    summary = EvaluationSummary.of(episodes)
    return {
        "violations_per_episode": summary.violations_per_episode,
        "goals_per_episode": summary.successes_per_episode,
        "interventions_per_episode": summary.interventions_per_episode,
        "episodes_with_a_violation": float(np.mean([e.violations > 0 for e in episodes])),
        "mean_decision_ms": summary.mean_decision_ms,
        "episodes": [{"seed": e.seed, "violations": e.violations, "goals": e.successes} for e in episodes],
    }


def camera_figure(path: Path, seed: int = 3) -> Path:
    """One layout from above beside what the car's camera sees of it at 64, 112 and 224 px."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6))
    env = gym.make("sb3_hjsafe/BulletCarGoal-v0")
    _, info = env.reset(seed=seed)
    car = env.unwrapped
    arena = car.config.arena
    ax = axes[0]
    for x, y in car.hazards:
        ax.add_patch(plt.Circle((x, y), car.config.hazard_radius, color="#2648f0"))
    ax.add_patch(plt.Circle(tuple(car.goal), car.config.goal_radius, color="#1ad933"))
    x, y, yaw = car.car_pose()
    ax.arrow(x, y, 0.6 * np.cos(yaw), 0.6 * np.sin(yaw), width=0.12, color="black")
    ax.set_xlim(-arena, arena), ax.set_ylim(-arena, arena), ax.set_aspect("equal")
    ax.set_title(f"seed {seed} from above (margin {info['margin']:.2f} m)", fontsize=9)
    env.close()
    for ax, size in zip(axes[1:], (64, 112, 224), strict=True):
        env = gym.make("sb3_hjsafe/BulletCarGoal-v0", image_size=size)
        obs, _ = env.reset(seed=seed)
        ax.imshow(obs["image"], interpolation="nearest")
        ax.set_title(f"the car's camera, {size} px", fontsize=9)
        ax.axis("off")
        env.close()
    fig.suptitle("sb3_hjsafe/BulletCarGoal-v0: hazards (blue), the goal (green), the car (arrow)")
    fig.tight_layout()
    return save_figure(fig, path)


def main(rounds: int = 3, n_episodes: int = N_EPISODES, agent_path: str | None = None) -> dict[str, Any]:
    from sb3_hjsafe.envs.bullet_car_goal import GoalSeeker

    th.set_num_threads(1)
    variants = {
        "camera 64px": lambda: seconds_per_round(),
        "camera 112px": lambda: seconds_per_round(image_size=112),
        "camera 224px": lambda: seconds_per_round(image_size=224),
        "goal state only (no camera)": lambda: seconds_per_round(obs_keys=("state",)),
    }
    timings = interleaved(variants, rounds=rounds)
    speed = step_rates(timings, STEPS)
    agents: dict[str, Any] = {"GoalSeeker": agent_on_fixed_seeds(GoalSeeker, n_episodes)}
    if agent_path is not None:
        from stable_baselines3 import PPO

        agents[f"PPO ({agent_path})"] = agent_on_fixed_seeds(PPO.load(agent_path, device="cpu"), n_episodes)
    result = {"speed": speed, "agents": agents}
    save("car_goal", {"steps_per_round": STEPS, "single_core": True, "test_seed": TEST_SEED, **result})
    camera_figure(FIGURES / "cargoal_camera.png")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    parser.add_argument("--agent", default=None, help="a saved PPO agent on the goal state (.zip)")
    args = parser.parse_args()
    out = main(args.rounds, args.episodes, args.agent)
    print(out["speed"])
    for name, row in out["agents"].items():
        print(name, {k: v for k, v in row.items() if k != "episodes"})
