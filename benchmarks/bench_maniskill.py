"""ManiSkill G1 apple-in-bowl on this machine's renderer: steps per second, and the scripted nominal on fixed seeds.

Speed: ``sb3_hjsafe/G1PlaceAppleInBowl-v0`` with the head camera at 64, 112 and 224 px beside the state alone
(physics only), interleaved rounds on one core; on a machine without a GPU the camera runs on Mesa's software
Vulkan driver (``python -m sb3_hjsafe.envs.software_vulkan``). Nominal: ``PickAndPlaceScript`` on 50 fixed seeds of
full 100-step episodes: violations (steps with a hand on the bowl), the share of episodes with one, and ManiSkill's
success. Results in ``results/maniskill.json``; the head-camera figure in ``docs/figures/maniskill_head_camera.png``.

    python -m benchmarks.bench_maniskill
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

FIGURES = Path(__file__).resolve().parents[1] / "docs" / "figures"
ENV_ID = "sb3_hjsafe/G1PlaceAppleInBowl-v0"
STEPS = 50


def seconds_per_round(**kwargs: Any) -> float:
    return random_steps_seconds(gym.make(ENV_ID, **kwargs), STEPS)


def nominal_on_fixed_seeds(n_episodes: int, seed: int = TEST_SEED) -> dict[str, Any]:
    """The scripted nominal alone, on the state env (it reads the simulator): violations and success per episode."""
    from sb3_hjsafe.envs.maniskill_apple import PickAndPlaceScript

    env = gym.make("sb3_hjsafe/G1PlaceAppleInBowlState-v0")
    episodes = run_episodes(env, PickAndPlaceScript(env), n_episodes, seed, max_steps=100, progress_bar=False)
    env.close()
    return {"n_episodes": n_episodes, **summary_row(episodes)}


def summary_row(episodes: list[Any]) -> dict[str, Any]:
    """Violations, success and interventions of apple-in-bowl episodes, and each episode's counts."""
    summary = EvaluationSummary.of(episodes)
    violations = [e.violations for e in episodes]
    return {
        "violations_per_episode": summary.violations_per_episode,
        "violations_sd": float(np.std(violations, ddof=1)) if len(violations) > 1 else 0.0,
        "success_rate": summary.success_rate,
        "episodes_with_a_violation": float(np.mean([v > 0 for v in violations])),
        "interventions_per_episode": summary.interventions_per_episode,
        "mean_decision_ms": summary.mean_decision_ms,
        "episodes": [{"seed": e.seed, "violations": e.violations, "success": e.success} for e in episodes],
    }


def head_camera_figure(path: Path, seed: int = 0) -> Path:
    """The head camera at 64, 112 and 224 px at the start of an episode, and at 224 px when a hand touches the bowl."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sb3_hjsafe.envs.maniskill_apple import PickAndPlaceScript

    fig, axes = plt.subplots(1, 4, figsize=(13, 3.6))
    for ax, size in zip(axes[:3], (64, 112, 224), strict=True):
        env = gym.make(ENV_ID, image_size=size)
        obs, _ = env.reset(seed=seed)
        ax.imshow(obs["image"], interpolation="nearest")
        ax.set_title(f"head camera, {size} px", fontsize=9)
        ax.axis("off")
        env.close()
    env = gym.make(ENV_ID, image_size=224)
    # a careless draw of the script: it lowers the hand into the bowl
    script = PickAndPlaceScript(env, release_height=(0.02, 0.02), carry_height=(0.15, 0.15), lateral_noise=0.0)
    obs, info = env.reset(seed=seed)
    step = 0
    while not info["failure"] and step < 100:
        obs, _, _, _, info = env.step(script.predict(obs, deterministic=True)[0])
        step += 1
    axes[3].imshow(obs["image"], interpolation="nearest")
    axes[3].set_title(f"step {step}: hand on the bowl ({info['hand_bowl_force']:.1f} N)", fontsize=9)
    axes[3].axis("off")
    env.close()
    fig.suptitle(f"{ENV_ID}: what the G1 sees (seed {seed})")
    fig.tight_layout()
    return save_figure(fig, path)


def main(rounds: int = 3, n_episodes: int = N_EPISODES) -> dict[str, Any]:
    from sb3_hjsafe.envs.software_vulkan import has_gpu_driver

    th.set_num_threads(1)
    renderer = "the machine's Vulkan driver" if has_gpu_driver() else "Mesa lavapipe (software Vulkan)"
    variants = {
        "head camera 64px": lambda: seconds_per_round(),
        "head camera 112px": lambda: seconds_per_round(image_size=112),
        "head camera 224px": lambda: seconds_per_round(image_size=224),
        "state only (no camera)": lambda: seconds_per_round(obs_keys=("state",)),
    }
    speed = step_rates(interleaved(variants, rounds=rounds), STEPS)
    nominal = nominal_on_fixed_seeds(n_episodes)
    result = {"speed": speed, "renderer": renderer, "nominal": {"PickAndPlaceScript": nominal}}
    save("maniskill", {"steps_per_round": STEPS, "single_core": True, "test_seed": TEST_SEED, **result})
    head_camera_figure(FIGURES / "maniskill_head_camera.png")
    return result


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=N_EPISODES)
    args = parser.parse_args()
    out = main(args.rounds, args.episodes)
    print(out["renderer"], out["speed"])
    print({k: v for k, v in out["nominal"]["PickAndPlaceScript"].items() if k != "episodes"})
