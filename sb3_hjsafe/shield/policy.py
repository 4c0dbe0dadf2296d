"""A shielded agent: any SB3 model (or controller with SB3's ``predict``) whose actions pass a safety filter."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_hjsafe.common.utils import select_keys
from sb3_hjsafe.shield.critic import SafetyCritic
from sb3_hjsafe.shield.filter import SafetyFilter


class NominalPolicy(Protocol):
    """Anything with SB3's ``predict``: a trained SB3 model, a policy, or a reference controller."""

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]: ...


def as_filter(
    safety: SafetyCritic | SafetyFilter,
    tau: float,
    mode: str,
    world_model: Any = None,
    critic_keys: str | Sequence[str] | None = None,
    rescale_gaps: bool = False,
    fallback: str = "safest",
) -> SafetyFilter:
    """``safety`` if it already is a filter, else a filter around the critic with these settings."""
    if isinstance(safety, SafetyFilter):
        if critic_keys is not None and critic_keys != safety.critic_keys:
            raise ValueError(f"critic_keys={critic_keys!r} applies to a critic; the filter given reads {safety.critic_keys!r}")
        if rescale_gaps and not safety.rescale_gaps:
            raise ValueError("rescale_gaps=True applies to a critic; the filter given was built without it")
        if fallback != "safest" and fallback != safety.fallback:
            raise ValueError(f"fallback={fallback!r} applies to a critic; the filter given has fallback={safety.fallback!r}")
        return safety
    return SafetyFilter(
        safety,
        tau=tau,
        mode=mode,
        world_model=world_model,
        critic_keys=critic_keys,
        rescale_gaps=rescale_gaps,
        fallback=fallback,
    )


def scoring_policy(agent: Any) -> Any:
    """The SB3 policy of ``agent`` (a model, or a policy itself), whose scores ``fallback="preferred"`` reads.

    :raises TypeError: ``agent`` is no SB3 model or policy (a controller with ``predict`` only).
    """
    policy = getattr(agent, "policy", agent)
    if not callable(getattr(policy, "obs_to_tensor", None)):
        raise TypeError(
            f"fallback='preferred' needs per-action scores of the nominal policy, and {type(agent).__name__} is not an "
            "SB3 model or policy (DQN, QR-DQN, PPO, A2C): use fallback='safest'"
        )
    return policy


def action_preferences(policy: Any, observation: Any) -> np.ndarray:
    """An SB3 agent's score of every discrete action, shape ``(B, n_actions)``: what ``fallback="preferred"`` ranks.

    DQN-style policies give their Q-values (``q_net``; QR-DQN the mean of its quantiles), actor-critic ones (PPO,
    A2C) the logits of their action distribution.

    :param policy: an SB3 model or policy with Discrete actions.
    :param observation: what it reads (a batch, or one observation).
    :raises TypeError: ``policy`` gives no per-action scores (a controller with ``predict`` only).
    """
    policy = scoring_policy(policy)
    obs_tensor, _ = policy.obs_to_tensor(observation)
    with th.no_grad():
        if hasattr(policy, "quantile_net"):
            scores = policy.quantile_net(obs_tensor).mean(dim=1)
        elif hasattr(policy, "q_net"):
            scores = policy.q_net(obs_tensor)
        elif callable(getattr(policy, "get_distribution", None)):
            distribution = policy.get_distribution(obs_tensor).distribution
            if not isinstance(distribution, th.distributions.Categorical):
                raise TypeError(
                    f"fallback='preferred' ranks discrete actions; this policy's are {type(distribution).__name__}"
                )
            scores = distribution.logits
        else:
            raise TypeError(f"{type(policy).__name__} gives no per-action scores (no q_net, quantile_net or distribution)")
    return scores.cpu().numpy()


class KeyedPolicy:
    """A policy that reads only some keys of a Dict observation: the nominal agent alone, beside its shielded self.

    :class:`ShieldedPolicy` hands its nominal policy ``nominal_keys`` of each observation through one of these;
    evaluating that agent without the shield, in the same environment, needs the same selection.

    :param policy: anything with SB3's ``predict``.
    :param keys: the key (or keys) of Dict observations it reads; ``None``: all of it.
    """

    def __init__(self, policy: NominalPolicy, keys: str | Sequence[str] | None = None) -> None:
        if not callable(getattr(policy, "predict", None)):
            raise TypeError(f"the nominal policy must have SB3's predict(observation, ...); got {type(policy).__name__}")
        self.policy, self.keys = policy, keys

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        own = select_keys(observation, self.keys, "the nominal policy")
        space = getattr(self.policy, "observation_space", None)
        if isinstance(own, Mapping) and space is not None and not isinstance(space, spaces.Dict):
            raise ValueError(
                f"the nominal policy reads a {space}, but the observation is a Dict with keys {sorted(own)}: name the "
                "key it reads (nominal_keys=..., --nominal-keys / --controller-keys on the command line)"
            )
        return self.policy.predict(own, state, episode_start, deterministic)


class ShieldedPolicy:
    """Any SB3 agent (or controller with SB3's ``predict``) whose actions pass through a safety filter.

    ``predict`` keeps SB3's signature, so a shielded agent drops into existing evaluation loops. After each call,
    ``last_info`` holds the filter's decision and ``episode_interventions`` the per-env counts since
    ``episode_start`` was last set.

    >>> from stable_baselines3 import PPO                        # doctest: +SKIP
    >>> agent = ShieldedPolicy(PPO.load("ppo_dubins"), HJDQN.load("safety"), tau=0.1)  # doctest: +SKIP
    >>> action, state = agent.predict(obs, deterministic=True)  # doctest: +SKIP

    An agent and a critic that read different observations (a kinematics DQN, an image critic) take their own
    keys of one Dict observation: ``ShieldedPolicy(dqn, critic, nominal_keys="kinematics", critic_keys="image")``.

    :param nominal: the agent to protect.
    :param safety: a trained safety critic (HJDQN / HJDDPG) or a ready :class:`SafetyFilter`.
    :param tau: switching margin (ignored when ``safety`` is already a filter).
    :param mode: switching rule (ignored when ``safety`` is already a filter).
    :param world_model: the world model of ``mode="lookahead"`` (ignored when ``safety`` is already a filter).
    :param nominal_keys: the key (or keys) of Dict observations the nominal policy reads; ``None``: all of it.
    :param critic_keys: the key (or keys) of Dict observations the critic reads (see :class:`SafetyFilter`).
    :param rescale_gaps: undo an advantage-learning critic's widened gaps before the switch (see
        :class:`SafetyFilter`).
    :param fallback: what replaces a rejected nominal action (see :class:`SafetyFilter`); with ``"preferred"``
        the agent's own scores of each action (:func:`action_preferences`) rank the admissible ones.
    """

    def __init__(
        self,
        nominal: NominalPolicy,
        safety: SafetyCritic | SafetyFilter,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any = None,
        nominal_keys: str | Sequence[str] | None = None,
        critic_keys: str | Sequence[str] | None = None,
        rescale_gaps: bool = False,
        fallback: str = "safest",
    ) -> None:
        self.reader = KeyedPolicy(nominal, nominal_keys)  # (checks that it has a predict)
        self.nominal = nominal
        self.nominal_keys = nominal_keys
        self.filter = as_filter(safety, tau, mode, world_model, critic_keys, rescale_gaps, fallback)
        if self.filter.fallback == "preferred":
            scoring_policy(nominal)  # a controller without scores is refused here, not at its first step
        self.last_info: dict[str, Any] = {}
        self.episode_interventions: np.ndarray = np.zeros(0, dtype=np.int64)

    @classmethod
    def from_rule(
        cls, nominal: NominalPolicy, safety_model: SafetyCritic, rule: Any, tau: float | None = None, world_model: Any = None
    ) -> ShieldedPolicy:
        """``nominal`` shielded as a :class:`~sb3_hjsafe.eval.protocol.ShieldRule` says (its keys, mode, fallback and
        gap rescaling; the filter of :meth:`SafetyFilter.from_rule`, ``tau`` the chosen one where the rule's is
        ``"auto"``)."""
        nominal_keys = rule.filter_options()["nominal_keys"]
        return cls(nominal, SafetyFilter.from_rule(safety_model, rule, tau, world_model), nominal_keys=nominal_keys)

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        nominal_action, state = self.reader.predict(observation, state, episode_start, deterministic)
        preferences = None
        if self.filter.fallback == "preferred":
            preferences = action_preferences(self.nominal, select_keys(observation, self.nominal_keys, "the nominal policy"))
        action, self.last_info = self.filter.decide(observation, nominal_action, episode_start, preferences)
        intervened = np.atleast_1d(self.last_info["intervened"])
        if self.episode_interventions.shape != intervened.shape:
            self.episode_interventions = np.zeros(intervened.shape, dtype=np.int64)
        if episode_start is not None:
            self.episode_interventions[np.asarray(episode_start, dtype=bool).reshape(-1)] = 0
        self.episode_interventions += intervened
        return np.asarray(action), state  # an ndarray for one observation too, as SB3's predict returns
