"""The shield around an environment: every action the agent sends passes a safety filter first.

:class:`SafetyShieldWrapper` wraps one gymnasium environment; :class:`SafetyShieldVecEnv` wraps an SB3 VecEnv
(one batched decision per step, for all its environments).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from sb3_hjsafe.shield.critic import SafetyCritic
from sb3_hjsafe.shield.filter import SafetyFilter
from sb3_hjsafe.shield.policy import as_filter


def refuse_preferred_fallback(safety_filter: SafetyFilter, wrapper: str) -> None:
    """A wrapper sees the agent's actions but not the agent: it cannot rank actions by the agent's preferences."""
    if safety_filter.fallback != "safest":
        raise ValueError(
            f"{wrapper} sees the agent's actions, not the agent, so it cannot read the preferences that "
            f"fallback={safety_filter.fallback!r} ranks by: shield the agent with ShieldedPolicy(agent, filter) instead"
        )


class FromRule:
    """``from_rule``: a shield built as a :class:`~sb3_hjsafe.eval.protocol.ShieldRule` says."""

    @classmethod
    def from_rule(
        cls, env: Any, safety_model: SafetyCritic, rule: Any, tau: float | None = None, world_model: Any = None
    ) -> Any:
        """``env`` shielded by the filter of :meth:`SafetyFilter.from_rule` (``tau``: the chosen one where the rule's
        is ``"auto"``). The agent reads the whole observation here (the rule's ``nominal_keys`` are
        :class:`~sb3_hjsafe.shield.ShieldedPolicy`'s); a rule whose fallback needs the agent's preferences is
        refused."""
        return cls(env, SafetyFilter.from_rule(safety_model, rule, tau, world_model))  # type: ignore[call-arg]


class SafetyShieldWrapper(FromRule, gym.ActionWrapper, gym.utils.RecordConstructorArgs):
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
    :param critic_keys: the key (or keys) of Dict observations the critic reads; ``None``: all of it.
    :param rescale_gaps: undo an advantage-learning critic's widened gaps before the switch (see
        :class:`SafetyFilter`).
    """

    def __init__(
        self,
        env: gym.Env,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any = None,
        critic_keys: str | Sequence[str] | None = None,
        rescale_gaps: bool = False,
    ) -> None:
        if isinstance(env, VecEnv):
            raise TypeError("SafetyShieldWrapper wraps one gymnasium env; for an SB3 VecEnv use SafetyShieldVecEnv")
        gym.utils.RecordConstructorArgs.__init__(self, tau=tau, mode=mode, rescale_gaps=rescale_gaps)
        gym.ActionWrapper.__init__(self, env)
        self.filter = as_filter(safety, tau, mode, world_model, critic_keys, rescale_gaps)
        refuse_preferred_fallback(self.filter, type(self).__name__)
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


class SafetyShieldVecEnv(FromRule, VecEnvWrapper):
    """Filter the actions an agent sends to every environment of an SB3 VecEnv, in one batched decision per step.

    ``infos[i]["shield"]`` reports, for environment ``i``, what :class:`SafetyShieldWrapper` reports;
    ``episode_interventions`` restarts when that environment's episode ends (the VecEnv resets it).

    :param venv: the environments to protect.
    :param safety: a trained safety critic (HJDQN / HJDDPG) or a ready :class:`SafetyFilter`.
    :param tau: switching margin (ignored when ``safety`` is already a filter).
    :param mode: switching rule (ignored when ``safety`` is already a filter).
    :param world_model: the world model of ``mode="lookahead"`` (ignored when ``safety`` is already a filter).
    :param critic_keys: the key (or keys) of Dict observations the critic reads; ``None``: all of it.
    :param rescale_gaps: undo an advantage-learning critic's widened gaps before the switch (see
        :class:`SafetyFilter`).
    """

    def __init__(
        self,
        venv: VecEnv,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any = None,
        critic_keys: str | Sequence[str] | None = None,
        rescale_gaps: bool = False,
    ) -> None:
        if not isinstance(venv, VecEnv):
            raise TypeError(f"SafetyShieldVecEnv wraps an SB3 VecEnv, got {type(venv).__name__}: use SafetyShieldWrapper")
        super().__init__(venv)
        self.filter = as_filter(safety, tau, mode, world_model, critic_keys, rescale_gaps)
        refuse_preferred_fallback(self.filter, type(self).__name__)
        self.episode_interventions = np.zeros(self.num_envs, dtype=np.int64)
        self._last_obs: Any = None
        self._starts = np.ones(self.num_envs, dtype=bool)
        self._decision: dict[str, Any] = {}

    def reset(self) -> VecEnvObs:
        self._last_obs = self.venv.reset()
        self._starts[:] = True
        self.episode_interventions[:] = 0
        self.filter.reset()
        return self._last_obs

    def step_async(self, actions: np.ndarray) -> None:
        if self._last_obs is None:
            raise RuntimeError("call reset() before step() on a SafetyShieldVecEnv")
        filtered, self._decision = self.filter.decide(self._last_obs, actions, self._starts)
        self.venv.step_async(filtered)

    def step_wait(self) -> VecEnvStepReturn:
        observations, rewards, dones, infos = self.venv.step_wait()
        decision = self._decision
        self.episode_interventions += decision["intervened"]
        for i, info in enumerate(infos):
            info["shield"] = {
                "intervened": bool(decision["intervened"][i]),
                "value": float(decision["value"][i]),
                "nominal_action": decision["nominal_action"][i],
                "episode_interventions": int(self.episode_interventions[i]),
            }
        self.episode_interventions[dones] = 0
        self._starts = np.asarray(dones, dtype=bool).copy()  # SB3 has reset those: their next decision starts anew
        self._last_obs = observations
        return observations, rewards, dones, infos
