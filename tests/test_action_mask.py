"""The critic's admissible actions as a mask, and sb3-contrib's MaskablePPO training inside it (gymnasium's CartPole)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from sb3_contrib import MaskablePPO
from test_lookahead import ToyLatentCritic, ToyWorldModel

from sb3_hjsafe import HJDQN, SafeActionMask, SafetyFilter


class PushCritic:
    """``Q(s, left) = s[2] * 10``, ``Q(s, right) = -s[2] * 10``: the push towards the pole's lean keeps it up."""

    observation_space, action_space = spaces.Box(-np.inf, np.inf, (4,)), spaces.Discrete(2)
    latent_encoder = backbone_spec = None

    def encode_batch(self, batch):
        return np.asarray(batch, dtype=np.float64)

    def latent_q_values(self, z):
        return th.as_tensor(np.stack([-10.0 * z[:, 2], 10.0 * z[:, 2]], axis=1))

    def latent_q_value(self, z, actions):
        return self.latent_q_values(z).numpy()[np.arange(len(z)), np.asarray(actions).reshape(-1)]

    def latent_value(self, z):
        return self.latent_q_values(z).numpy().max(axis=1)

    def latent_safe_action(self, z):
        return self.latent_q_values(z).numpy().argmax(axis=1)


def test_admissible_actions_are_those_whose_value_reaches_tau_else_the_safest_alone():
    leaning_right = np.array([0.0, 0.0, 0.05, 0.0])  # Q(left) = -0.5, Q(right) = 0.5
    upright = np.zeros(4)  # both 0
    assert SafetyFilter(PushCritic(), tau=0.0).admissible_actions(leaning_right).tolist() == [False, True]
    assert SafetyFilter(PushCritic(), tau=-1.0).admissible_actions(leaning_right).tolist() == [True, True]
    assert SafetyFilter(PushCritic(), tau=1.0).admissible_actions(leaning_right).tolist() == [False, True]  # safest
    batch = SafetyFilter(PushCritic(), tau=0.0).admissible_actions(np.stack([leaning_right, -leaning_right, upright]))
    assert batch.tolist() == [[False, True], [True, False], [True, True]]


def test_maskable_ppo_only_takes_actions_the_critic_admits():
    taken = []

    class Record(gym.Wrapper):  # inside the mask: sees each action and the mask of the state it was taken in
        def step(self, action):
            taken.append((int(action), mask.action_masks().copy()))
            return self.env.step(action)

    mask = SafeActionMask(gym.make("CartPole-v1"), PushCritic(), tau=0.0)
    agent = MaskablePPO("MlpPolicy", Record(mask), n_steps=128, batch_size=64, seed=0, device="cpu")
    agent.learn(256)
    assert len(taken) >= 256 and all(admitted[action] for action, admitted in taken)
    assert any(not admitted.all() for _, admitted in taken)  # the mask did exclude actions
    obs, info = mask.reset(seed=0)
    assert info["action_mask"].tolist() == SafetyFilter(PushCritic()).admissible_actions(obs).tolist()


def test_a_trained_hjdqn_masks_and_what_cannot_mask_is_refused():
    critic = HJDQN("MlpPolicy", "CartPole-v1", margin=lambda obs, info: 0.2 - abs(obs[2]), learning_starts=10, device="cpu")
    env = SafeActionMask(gym.make("CartPole-v1"), critic, tau=0.0)
    env.reset(seed=0)
    assert env.action_masks().dtype == bool and env.action_masks().shape == (2,) and env.action_masks().any()
    with pytest.raises(ValueError, match="an action mask needs Discrete actions; this env's are Box"):
        SafeActionMask(gym.make("MountainCarContinuous-v0"), critic)

    class ToyQValues(ToyLatentCritic):
        def latent_q_values(self, z):
            return th.as_tensor(np.repeat(self.latent_value(z)[:, None], 3, axis=1))

    lookahead = SafetyFilter(ToyQValues(), tau=0.5, mode="lookahead", world_model=ToyWorldModel())
    with pytest.raises(ValueError, match="admissible actions are those of mode='critic'"):
        lookahead.admissible_actions(np.array([[1.0]], dtype=np.float32))
    with pytest.raises(RuntimeError, match=r"action_masks\(\) before reset\(\)"):
        SafeActionMask(gym.make("CartPole-v1"), PushCritic()).action_masks()

    class ValueOnly:  # a critic with Q(s, a) for given actions only, no value per action
        observation_space, action_space = PushCritic.observation_space, PushCritic.action_space
        latent_encoder = backbone_spec = None
        encode_batch, latent_q_value = PushCritic.encode_batch, PushCritic.latent_q_value
        latent_value, latent_safe_action = PushCritic.latent_value, PushCritic.latent_safe_action

    with pytest.raises(ValueError, match="they need an HJDQN critic, got ValueOnly"):
        SafeActionMask(gym.make("CartPole-v1"), ValueOnly())
