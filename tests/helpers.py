"""Constants and helpers shared by the test modules (``from helpers import ...``; conftest.py holds fixtures only).

pytest puts this folder on ``sys.path`` (``rootdir/tests`` has no ``__init__.py``, and the default ``prepend``
import mode inserts it), so the test modules import this file by its name.
"""

import json

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

#: Small images keep CNN tests fast; 40 px is the smallest size SB3's NatureCNN accepts with margin.
SMALL_IMAGE = 40
#: A NatureCNN with a 16-d output and one 16-unit hidden layer: the smallest CnnPolicy of the tests.
TINY_CNN = {"features_extractor_kwargs": {"features_dim": 16}, "net_arch": [16]}
#: Overrides of the Dubins entry of zoo_configs/hjdqn.yml that make a training run tiny (its scratch_cnn at the
#: tiny size, on small images, eager: compiling would take longer than the run)
TINY_HJDQN = {
    "compile_backbone": False,
    "buffer_size": 500,
    "learning_starts": 50,
    "batch_size": 16,
    "n_envs": 1,
    "backbone_kwargs": {"size": "tiny"},
    "policy_kwargs": {"net_arch": [16]},
    "env_kwargs": {"image_size": SMALL_IMAGE},
}


def cli_overrides(hyperparameters: dict) -> list[str]:
    """``--hyperparams`` arguments (``KEY=VALUE``, values in YAML syntax) for a dict of hyperparameters."""
    return [f"{key}={json.dumps(value)}" for key, value in hyperparameters.items()]


class TableCritic:
    """A safety critic with ``Q(z, .) = (3, 1, 2)`` in every state, as if trained with advantage learning ``alpha``:
    hand-computed switch and fallback decisions (the shield reads observations as latents)."""

    observation_space, action_space = spaces.Box(-1, 1, (1,)), spaces.Discrete(3)
    latent_encoder = backbone_spec = None
    q = np.array([3.0, 1.0, 2.0])

    def __init__(self, alpha: float = 0.0) -> None:
        self.advantage_learning = alpha

    def encode_batch(self, batch):
        return batch

    def latent_q_values(self, z):
        return th.as_tensor(np.tile(self.q, (len(z), 1)))

    def latent_q_value(self, z, actions):
        return self.q[np.asarray(actions).reshape(-1)]

    def latent_value(self, z):
        return np.full(len(z), self.q.max())

    def latent_safe_action(self, z):
        return np.zeros(len(z), dtype=int)


def pole_margin(obs, info) -> float:
    """A margin for gymnasium's CartPole: the pole within 0.2 rad of upright."""
    return 0.2 - abs(float(obs[2]))


def cartpole_observations(n: int = 64) -> np.ndarray:
    """``n`` observations of gymnasium's CartPole under random pushes (seed 0), episodes restarted as they end."""
    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    rng, observations = np.random.default_rng(0), []
    while len(observations) < n:
        observations.append(obs)
        obs, _, terminated, truncated, _ = env.step(int(rng.integers(2)))
        if terminated or truncated:
            obs, _ = env.reset()
    return np.stack(observations)
