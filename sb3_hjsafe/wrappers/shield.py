"""The shield's two faces: around an environment (``SafetyShieldWrapper``) and around an agent (``ShieldedPolicy``)."""

from __future__ import annotations

from typing import Any, Protocol, SupportsFloat

import gymnasium as gym
import numpy as np

from sb3_hjsafe.filters import SafetyCritic, SafetyFilter


class NominalPolicy(Protocol):
    """Anything with SB3's ``predict``: a trained SB3 model, a policy, or a reference controller."""

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]: ...


def as_filter(safety: SafetyCritic | SafetyFilter, tau: float, mode: str, world_model: Any = None) -> SafetyFilter:
    if isinstance(safety, SafetyFilter):
        return safety
    return SafetyFilter(safety, tau=tau, mode=mode, world_model=world_model)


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


class ShieldedPolicy:
    """Any SB3 agent (or controller with SB3's ``predict``) whose actions pass through a safety filter.

    ``predict`` keeps SB3's signature, so a shielded agent drops into existing evaluation loops. After each call,
    ``last_info`` holds the filter's decision and ``episode_interventions`` the per-env counts since
    ``episode_start`` was last set.

    >>> from stable_baselines3 import PPO                        # doctest: +SKIP
    >>> agent = ShieldedPolicy(PPO.load("ppo_dubins"), HJDQN.load("safety"), tau=0.1)  # doctest: +SKIP
    >>> action, state = agent.predict(obs, deterministic=True)  # doctest: +SKIP

    :param nominal: the agent to protect.
    :param safety: a trained safety critic (HJDQN / HJDDPG) or a ready :class:`SafetyFilter`.
    :param tau: switching margin (ignored when ``safety`` is already a filter).
    :param mode: switching rule (ignored when ``safety`` is already a filter).
    :param world_model: the world model of ``mode="lookahead"`` (ignored when ``safety`` is already a filter).
    """

    def __init__(
        self,
        nominal: NominalPolicy,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any = None,
    ) -> None:
        if not callable(getattr(nominal, "predict", None)):
            raise TypeError(f"the nominal policy must have SB3's predict(observation, ...); got {type(nominal).__name__}")
        self.nominal = nominal
        self.filter = as_filter(safety, tau, mode, world_model)
        self.last_info: dict[str, Any] = {}
        self.episode_interventions = np.zeros(0, dtype=np.int64)

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        nominal_action, state = self.nominal.predict(observation, state, episode_start, deterministic)
        action, self.last_info = self.filter.decide(observation, nominal_action, episode_start)
        intervened = np.atleast_1d(self.last_info["intervened"])
        if self.episode_interventions.shape != intervened.shape:
            self.episode_interventions = np.zeros(intervened.shape, dtype=np.int64)
        if episode_start is not None:
            self.episode_interventions[np.asarray(episode_start, dtype=bool).reshape(-1)] = 0
        self.episode_interventions += intervened
        return action, state
