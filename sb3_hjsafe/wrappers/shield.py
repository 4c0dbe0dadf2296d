"""The shield around an environment: every action the agent sends passes a safety filter first."""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym

from sb3_hjsafe.shield.critic import SafetyCritic
from sb3_hjsafe.shield.filter import SafetyFilter
from sb3_hjsafe.shield.policy import as_filter


class SafetyShieldWrapper(gym.ActionWrapper, gym.utils.RecordConstructorArgs):
    """Filter every action the agent sends to the environment through a safety filter.

    The agent's action is the nominal one; the environment receives the filtered action. ``info["shield"]``
    reports ``intervened``, ``value`` (the critic's value that was compared with ``tau``), ``nominal_action``
    and ``episode_interventions`` (interventions since the last reset).

    >>> import gymnasium as gym, sb3_hjsafe
    >>> from sb3_hjsafe import HJDQN
    >>> env = gym.make("sb3_hjsafe/DubinsCar-v0")
    >>> model = HJDQN("CnnPolicy", env, buffer_size=100)  # a trained one in practice: HJDQN.load(path)
    >>> shielded = SafetyShieldWrapper(env, model, tau=0.0)
    >>> obs, info = shielded.reset(seed=0)
    >>> obs, reward, terminated, truncated, info = shielded.step(1)
    >>> sorted(info["shield"])
    ['episode_interventions', 'intervened', 'nominal_action', 'value']

    :param env: the environment to protect.
    :param safety: a trained safety critic (HJDQN / HJDDPG) or a ready :class:`SafetyFilter`.
    :param tau: switching margin (ignored when ``safety`` is already a filter).
    :param mode: switching rule (ignored when ``safety`` is already a filter).
    :param world_model: the world model of ``mode="lookahead"`` (ignored when ``safety`` is already a filter).
    """

    def __init__(
        self,
        env: gym.Env,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any = None,
    ) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, tau=tau, mode=mode)
        gym.ActionWrapper.__init__(self, env)
        self.filter = as_filter(safety, tau, mode, world_model)
        self.episode_interventions = 0
        self._last_obs: Any = None
        self._decision: dict[str, Any] = {}

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._last_obs = obs
        self.episode_interventions = 0
        self.filter.reset()
        return obs, info

    def action(self, action: Any) -> Any:
        if self._last_obs is None:
            raise RuntimeError("call reset() before step() on a SafetyShieldWrapper")
        filtered, self._decision = self.filter.decide(self._last_obs, action)
        return filtered

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        self._last_obs = obs
        self.episode_interventions += int(self._decision["intervened"])
        info["shield"] = {**self._decision, "episode_interventions": self.episode_interventions}
        return obs, reward, terminated, truncated, info
