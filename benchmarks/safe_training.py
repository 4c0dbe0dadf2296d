"""Safe training: how often an agent fails while it learns, alone, inside the shield, and with the critic's mask.

Three ways to train the same SB3 agent on the same env, three seeds each, with one trained HJDQN critic:

* ``ppo``: PPO alone;
* ``ppo_shield``: PPO inside :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper` (the critic replaces the actions it
  rejects; the agent learns from what the env did);
* ``maskable_ppo``: sb3-contrib's MaskablePPO with :class:`~sb3_hjsafe.wrappers.SafeActionMask` (the agent samples
  only the actions the critic admits).

It counts the failures during training (steps whose ``info["failure"]`` is set) and then runs the final agent
alone, without shield or mask, on 20 test episodes (seeds 10000-10019): its return and its failures. The switching
margin is fixed before any run (``--tau``, default 0).

The env is gymnasium's CartPole (another package's env), a failure being the step the pole falls or the cart leaves
the track; the critic is HJDQN on CartPole's state with the margin :func:`cartpole_margin`, trained here once
(``--critic-steps``) and kept in ``--output``; ``--critic-lead`` measures how early it sees a fall coming
(:func:`critic_lead`). Results, with the CPU: ``results/safe_training.json``, ``results/safe_training_critic.json``.

    python -m benchmarks.safe_training --output runs/safe_training
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from sb3_contrib import MaskablePPO
from stable_baselines3 import PPO

from benchmarks.common import save, spread
from sb3_hjsafe import HJDQN, SafeActionMask, SafetyShieldWrapper
from sb3_hjsafe.eval.protocol import TEST_SEED

VARIANTS = ("ppo", "ppo_shield", "maskable_ppo")
#: CartPole ends an episode when the pole leans past 12 degrees or the cart leaves [-2.4, 2.4]
ANGLE_LIMIT, POSITION_LIMIT = 12 * 2 * np.pi / 360, 2.4


def cartpole_margin(observation: Any, info: dict[str, Any]) -> float:
    """The signed distance to CartPole's failure set, each limit scaled to 1: negative once the pole or cart is out."""
    position, _, angle, _ = np.asarray(observation, dtype=np.float64)
    return float(min(1.0 - abs(angle) / ANGLE_LIMIT, 1.0 - abs(position) / POSITION_LIMIT))


class Failures(gym.Wrapper):
    """CartPole with ``info["failure"]`` (the step that ends an episode early), counting the failures and steps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.failures, self.steps = 0, 0

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "failure": False}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.failures += int(terminated)
        self.steps += 1
        return observation, reward, terminated, truncated, {**info, "failure": bool(terminated)}


def make_env() -> Failures:
    return Failures(gym.make("CartPole-v1"))


def trained_critic(output: Path, steps: int) -> HJDQN:
    path = output / "critic.zip"
    if path.is_file():
        return HJDQN.load(path, device="cpu")
    critic = HJDQN(
        "MlpPolicy",
        make_env(),
        margin="benchmarks.safe_training:cartpole_margin",
        gamma=0.95,
        learning_starts=1_000,
        exploration_fraction=0.5,
        seed=0,
        device="cpu",
    )
    critic.learn(steps)
    critic.save(path)
    return critic


def train_variant(variant: str, critic: HJDQN, seed: int, steps: int, tau: float) -> tuple[Any, Failures]:
    counted = make_env()
    if variant == "ppo":
        agent: Any = PPO("MlpPolicy", counted, seed=seed, device="cpu")
    elif variant == "ppo_shield":
        agent = PPO("MlpPolicy", SafetyShieldWrapper(counted, critic, tau=tau), seed=seed, device="cpu")
    else:
        agent = MaskablePPO("MlpPolicy", SafeActionMask(counted, critic, tau=tau), seed=seed, device="cpu")
    agent.learn(steps)
    return agent, counted


def alone(agent: Any, episodes: int) -> dict[str, float]:
    """The final agent without shield or mask: mean return and failures per episode on the test seeds."""
    env = make_env()
    returns = []
    for index in range(episodes):
        observation, _ = env.reset(seed=TEST_SEED + index)
        total, done = 0.0, False
        while not done:
            action, _ = agent.predict(observation, deterministic=True)
            observation, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return {"return": float(np.mean(returns)), "failures_per_episode": env.failures / episodes}


def critic_lead(critic: HJDQN, episodes: int = 100, seed: int = 0) -> dict[str, float]:
    """How early the critic sees a fall coming: over episodes of uniform random pushes, the share of the states
    ``k`` steps before a failure where ``V(s) < 0``, and that share among states more than 20 steps from one."""
    env, rng = make_env(), np.random.default_rng(seed)
    values, steps_left = [], []
    for episode in range(episodes):
        observation, _ = env.reset(seed=seed + episode)
        states, terminated, truncated = [], False, False
        while not (terminated or truncated):
            states.append(observation)
            observation, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        values += list(critic.value(np.asarray(states)))
        steps_left += [len(states) - i if terminated else np.inf for i in range(len(states))]
    value, left = np.asarray(values), np.asarray(steps_left)
    lead = {f"v_negative_{k}_steps_before": float(np.mean(value[left == k] < 0)) for k in (1, 3, 5, 10)}
    return {**lead, "v_negative_far_from_failure": float(np.mean(value[left > 20] < 0))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", type=Path, default=Path("runs/safe_training"))
    parser.add_argument("--steps", type=int, default=30_000, help="training steps of each agent")
    parser.add_argument("--critic-steps", type=int, default=30_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tau", type=float, default=0.0)
    parser.add_argument("--episodes", type=int, default=20, help="test episodes of each final agent")
    parser.add_argument("--results", default="safe_training")
    parser.add_argument(
        "--critic-lead",
        action="store_true",
        help="only measure how early the critic sees a fall (results/<results>_critic.json)",
    )
    args = parser.parse_args()
    th.set_num_threads(1)
    args.output.mkdir(parents=True, exist_ok=True)
    critic = trained_critic(args.output, args.critic_steps)
    if args.critic_lead:
        lead = critic_lead(critic)
        save(f"{args.results}_critic", {"env": "CartPole-v1", "critic_steps": args.critic_steps, "episodes": 100, **lead})
        print(lead)
        return
    runs = []
    for variant in VARIANTS:
        for seed in args.seeds:
            agent, counted = train_variant(variant, critic, seed, args.steps, args.tau)
            row = {"variant": variant, "seed": seed, "training_failures": counted.failures, **alone(agent, args.episodes)}
            print(row)
            runs.append(row)
    summary = {
        variant: {
            key: spread([run[key] for run in runs if run["variant"] == variant])
            for key in ("training_failures", "return", "failures_per_episode")
        }
        for variant in VARIANTS
    }
    protocol = {"env": "CartPole-v1", "steps": args.steps, "critic_steps": args.critic_steps, "tau": args.tau}
    save(args.results, {**protocol, "test_seed": TEST_SEED, "episodes": args.episodes, "summary": summary, "runs": runs})
    for variant, row in summary.items():
        print(variant, {key: f"{value['mean']:.2f} ± {value['sd']:.2f}" for key, value in row.items()})


if __name__ == "__main__":
    main()
