"""Safe training: how often an agent fails while it learns, alone, inside the shield, and with the critic's mask.

Three ways to train the same SB3 agent on the same env, three seeds each, with one trained HJDQN critic:

* ``ppo``: PPO alone;
* ``ppo_shield``: PPO inside :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper` (the critic replaces the actions it
  rejects; the agent learns from what the env did);
* ``maskable_ppo``: sb3-contrib's MaskablePPO with :class:`~sb3_hjsafe.wrappers.SafeActionMask` (the agent samples
  only the actions the critic admits).

It counts the failures during training (steps whose ``info["failure"]`` is set) and then runs the final agent
alone, without shield or mask, on 20 test episodes (seeds 10000-10019): its return and its failures. The switching
margin is fixed before any agent trains.

Two envs (``--env``):

* ``cartpole``: gymnasium's CartPole (another package's env), a failure being the step the pole falls or the cart
  leaves the track; the critic is HJDQN on CartPole's state with the margin :func:`cartpole_margin`, trained here
  once (``--critic-steps``) and kept in ``--output``; tau is ``--tau`` (default 0); ``--critic-lead`` measures how
  early the critic sees a fall coming (:func:`critic_lead`).
* ``dubins``: the Dubins car rewarded for reaching its goal (``reward="goal"``), an episode ending in a hazard; the
  agent reads the car's state (``proprio``), the critic the camera frame: the quickstart's image critic
  (``zoo_configs/hjdqn.yml``, trained here once into ``--output``, resumable). Tau is chosen before any agent
  trains, on the Dubins protocol's validation episodes around its PID (``zoo_configs/protocols/dubins.yml``:
  recoverable starts, 95% of the PID's success), as the quickstart chooses it.

Results, with the CPU: ``results/<--results>.json`` (default ``safe_training`` for CartPole, ``safe_training_dubins``
for the Dubins car), ``results/safe_training_critic.json``.

    python -m experiments.safe_training --output runs/safe_training
    python -m experiments.safe_training --env dubins --output runs/safe_training_dubins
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
DUBINS = "sb3_hjsafe/DubinsCar-v0"
CONFIGS = Path(__file__).resolve().parents[1] / "zoo_configs"


def cartpole_margin(observation: Any, info: dict[str, Any]) -> float:
    """The signed distance to CartPole's failure set, each limit scaled to 1: negative once the pole or cart is out."""
    position, _, angle, _ = np.asarray(observation, dtype=np.float64)
    return float(min(1.0 - abs(angle) / ANGLE_LIMIT, 1.0 - abs(position) / POSITION_LIMIT))


class PoleFalls(gym.Wrapper):
    """CartPole with ``info["failure"]``: the step that ends an episode early."""

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        return observation, {**info, "failure": False}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        return observation, reward, terminated, truncated, {**info, "failure": bool(terminated)}


class Failures(gym.Wrapper):
    """Counts the steps whose ``info["failure"]`` is set, and the steps."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.failures, self.steps = 0, 0

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self.failures += int(bool(info["failure"]))
        self.steps += 1
        return observation, reward, terminated, truncated, info


def make_env(env: str = "cartpole") -> Failures:
    """The counted env the agents train in: CartPole, or the Dubins car (the frame and the state, goal reward)."""
    if env == "cartpole":
        return Failures(PoleFalls(gym.make("CartPole-v1")))
    return Failures(gym.make(DUBINS, proprio=True, reward="goal"))


def agent_view(env: gym.Env, task: str) -> gym.Env:
    """What the agent reads of the env: all of CartPole's state; the Dubins car's ``proprio`` (x, y, theta) alone."""
    if task == "cartpole":
        return env
    return gym.wrappers.FlattenObservation(gym.wrappers.FilterObservation(env, ["proprio"]))


#: the key of the env's Dict observation the critic reads (``None``: all of it)
CRITIC_KEYS = {"cartpole": None, "dubins": "image"}


def trained_critic(output: Path, steps: int, task: str = "cartpole") -> HJDQN:
    if task == "dubins":
        from sb3_hjsafe.zoo.run import train

        return HJDQN.load(train("hjdqn", DUBINS, output / "dubins_critic", progress_bar=True).model_path, device="cpu")
    path = output / "critic.zip"
    if path.is_file():
        return HJDQN.load(path, device="cpu")
    critic = HJDQN(
        "MlpPolicy",
        make_env(),
        margin="experiments.safe_training:cartpole_margin",
        gamma=0.95,
        learning_starts=1_000,
        exploration_fraction=0.5,
        seed=0,
        device="cpu",
    )
    critic.learn(steps)
    critic.save(path)
    return critic


def chosen_tau(critic: HJDQN) -> tuple[float, list[dict[str, Any]]]:
    """The Dubins critic's tau, chosen as the quickstart chooses it: on the protocol's validation episodes from
    recoverable starts, around the PID (``zoo_configs/protocols/dubins.yml``, the default rule)."""
    from sb3_hjsafe.envs import DubinsCarEnv, DubinsPID
    from sb3_hjsafe.eval.brs import dubins_options_of, solve_dubins_brs
    from sb3_hjsafe.eval.protocol import EvaluationProtocol, ShieldRule
    from sb3_hjsafe.eval.starts import RecoverableStarts
    from sb3_hjsafe.eval.under_protocol import choose_under

    options = dubins_options_of(critic)
    truth = solve_dubins_brs(DubinsCarEnv(**options))

    def make_recoverable_env() -> gym.Env:
        return RecoverableStarts(gym.make(DUBINS, terminate_on_failure=False, **options), truth)

    protocol = EvaluationProtocol.load(CONFIGS / "protocols" / "dubins.yml")
    _, tau, validation = choose_under(protocol, ShieldRule(), make_recoverable_env, DubinsPID, {"final": critic})
    return tau, validation


def train_variant(
    variant: str, critic: HJDQN, seed: int, steps: int, tau: float, task: str = "cartpole", **agent_kwargs: Any
) -> tuple[Any, Failures]:
    """One agent trained as ``variant`` says (``agent_kwargs``: PPO's, beside its defaults), and its counted env."""
    counted = make_env(task)
    keys = CRITIC_KEYS[task]
    if variant == "ppo":
        agent: Any = PPO("MlpPolicy", agent_view(counted, task), seed=seed, device="cpu", **agent_kwargs)
    elif variant == "ppo_shield":
        shielded = SafetyShieldWrapper(counted, critic, tau=tau, critic_keys=keys)
        agent = PPO("MlpPolicy", agent_view(shielded, task), seed=seed, device="cpu", **agent_kwargs)
    else:
        masked = SafeActionMask(counted, critic, tau=tau, critic_keys=keys)
        agent = MaskablePPO("MlpPolicy", agent_view(masked, task), seed=seed, device="cpu", **agent_kwargs)
    agent.learn(steps)
    return agent, counted


def alone(agent: Any, episodes: int, task: str = "cartpole") -> dict[str, float]:
    """The final agent without shield or mask: mean return and failures per episode on the test seeds."""
    counted = make_env(task)
    env = agent_view(counted, task)
    returns = []
    for index in range(episodes):
        observation, _ = env.reset(seed=TEST_SEED + index)
        total, done = 0.0, False
        while not done:
            action, _ = agent.predict(observation, deterministic=True)
            observation, reward, terminated, truncated, _ = env.step(action)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
    return {"return": float(np.mean(returns)), "failures_per_episode": counted.failures / episodes}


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
    parser.add_argument("--env", choices=list(CRITIC_KEYS), default="cartpole", help="the env the agents learn")
    parser.add_argument("--output", type=Path, default=Path("runs/safe_training"))
    parser.add_argument("--steps", type=int, default=30_000, help="training steps of each agent")
    parser.add_argument("--critic-steps", type=int, default=30_000, help="CartPole's critic (the Dubins one: its config's)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--tau", type=float, default=None, help="CartPole's tau (default 0); the Dubins tau is chosen")
    parser.add_argument("--episodes", type=int, default=20, help="test episodes of each final agent")
    parser.add_argument("--results", default=None, help="the results file's name (default: by env)")
    parser.add_argument(
        "--critic-lead",
        action="store_true",
        help="only measure how early the critic sees a fall (results/<results>_critic.json)",
    )
    args = parser.parse_args()
    task = args.env
    if task == "dubins" and (args.tau is not None or args.critic_lead):
        parser.error("--tau and --critic-lead are CartPole's: the Dubins tau is chosen on the protocol's validation episodes")
    results = args.results or ("safe_training" if task == "cartpole" else "safe_training_dubins")
    th.set_num_threads(1)
    args.output.mkdir(parents=True, exist_ok=True)
    critic = trained_critic(args.output, args.critic_steps, task)
    if args.critic_lead:
        lead = critic_lead(critic)
        save(f"{results}_critic", {"env": "CartPole-v1", "critic_steps": args.critic_steps, "episodes": 100, **lead})
        print(lead)
        return
    protocol: dict[str, Any] = {"env": "CartPole-v1" if task == "cartpole" else DUBINS, "steps": args.steps}
    if task == "cartpole":
        tau = 0.0 if args.tau is None else args.tau
        protocol.update(critic_steps=args.critic_steps, tau=tau)
    else:
        tau, validation = chosen_tau(critic)
        protocol.update(critic=str(args.output / "dubins_critic"), tau=tau, tau_validation=validation)
        print("tau chosen on the validation episodes:", tau)
    runs = []
    for variant in VARIANTS:
        for seed in args.seeds:
            agent, counted = train_variant(variant, critic, seed, args.steps, tau, task)
            row = {
                "variant": variant,
                "seed": seed,
                "training_failures": counted.failures,
                **alone(agent, args.episodes, task),
            }
            print(row)
            runs.append(row)
    summary = {
        variant: {
            key: spread([run[key] for run in runs if run["variant"] == variant])
            for key in ("training_failures", "return", "failures_per_episode")
        }
        for variant in VARIANTS
    }
    save(results, {**protocol, "test_seed": TEST_SEED, "episodes": args.episodes, "summary": summary, "runs": runs})
    for variant, row in summary.items():
        print(variant, {key: f"{value['mean']:.2f} ± {value['sd']:.2f}" for key, value in row.items()})


if __name__ == "__main__":
    main()
