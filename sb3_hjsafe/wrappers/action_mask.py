"""The critic's admissible actions as an action mask: safe training with sb3-contrib's ``MaskablePPO``.

A shield replaces an action after the agent chose it; a mask keeps the agent from choosing it. sb3-contrib's
``MaskablePPO`` reads each environment's ``action_masks()`` before it samples, and learns the distribution over
the actions left: with the critic's mask (:meth:`~sb3_hjsafe.shield.SafetyFilter.admissible_actions`: the
actions whose value is at least ``tau``, the safest alone where none is) the agent trains without taking an
action the critic rejects, and its gradients are those of the policy it will run.

>>> from sb3_contrib import MaskablePPO                                  # doctest: +SKIP
>>> env = SafeActionMask(gym.make("MyLavaGap-v0"), HJDQN.load("lava_critic"), tau=0.0)  # doctest: +SKIP
>>> agent = MaskablePPO("CnnPolicy", env).learn(100_000)                 # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_hjsafe.shield.critic import SafetyCritic
from sb3_hjsafe.shield.filter import SafetyFilter
from sb3_hjsafe.shield.policy import as_filter


class SafeActionMask(gym.Wrapper):
    """An environment whose ``action_masks()`` are the critic's admissible actions in its current state.

    ``MaskablePPO`` (and sb3-contrib's ``get_action_masks``) call ``action_masks()`` on each env; ``info["action_mask"]``
    holds the mask of the state a step returns, for logs. The env itself is not changed: an action outside the mask
    still runs (a mask is the agent's constraint, not the env's).

    :param env: an environment with Discrete actions.
    :param safety: a trained HJDQN critic, or a ready :class:`~sb3_hjsafe.shield.SafetyFilter` (critic mode).
    :param tau: the switching margin an action's value must reach (ignored when ``safety`` is a filter).
    :param critic_keys: the keys of Dict observations the critic reads; ``None``: the whole observation.
    :param rescale_gaps: compare each action's value with its advantage-learning gap undone (see
        :class:`~sb3_hjsafe.shield.SafetyFilter`).
    """

    def __init__(
        self,
        env: gym.Env,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        critic_keys: str | Sequence[str] | None = None,
        rescale_gaps: bool = False,
    ) -> None:
        super().__init__(env)
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ValueError(f"an action mask needs Discrete actions; this env's are {env.action_space}")
        self.filter = as_filter(safety, tau, "critic", critic_keys=critic_keys, rescale_gaps=rescale_gaps)
        self.filter.admissible_actions(env.observation_space.sample())  # a critic that cannot mask is refused now
        self._mask: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(**kwargs)
        self._mask = self.filter.admissible_actions(observation)
        return observation, {**info, "action_mask": self._mask}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._mask = self.filter.admissible_actions(observation)
        return observation, reward, terminated, truncated, {**info, "action_mask": self._mask}

    def action_masks(self) -> np.ndarray:
        """The critic's admissible actions in the current state (what ``MaskablePPO`` reads)."""
        if self._mask is None:
            raise RuntimeError("action_masks() before reset(): the mask is that of the current state")
        return self._mask
