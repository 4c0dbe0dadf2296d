"""How the nominal agent acts in an evaluation: deterministically, sampled from its policy, or epsilon-noisy.

Evaluation calls ``predict(..., deterministic=True)``, which is SB3's greedy action. For an agent whose users run
its sampled policy (a PPO agent often gets stuck when greedy), or one deployed with exploration noise, the numbers
of the greedy agent are not its own. :class:`ActingNominal` wraps any object with SB3's ``predict`` and acts in one
named mode whatever the caller asks, so every evaluation path (tau choice, test episodes, videos) runs the agent as
chosen:

* ``"deterministic"``: ``predict(..., deterministic=True)``, SB3's greedy action (the default);
* ``"sampled"``: ``predict(..., deterministic=False)``, an action drawn from the agent's policy (torch's RNG);
* ``"epsilon:<rate>"``: the greedy action, replaced with probability ``rate`` by a uniform draw of the action
  space (a copy of the env's space, seeded with ``seed``: the env's own space and its generator are left as they
  are), as SB3's DQN explores; in a batch of observations each row draws on its own.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

KINDS = ("deterministic", "sampled", "epsilon")


@dataclass(frozen=True)
class NominalMode:
    """One way of acting (:func:`parse_nominal_mode` reads it from text): ``kind`` and, for ``epsilon``, its rate."""

    kind: str = "deterministic"
    epsilon: float = 0.0

    def __str__(self) -> str:
        return f"epsilon:{self.epsilon:g}" if self.kind == "epsilon" else self.kind


def parse_nominal_mode(text: str | NominalMode) -> NominalMode:
    """``"deterministic"``, ``"sampled"`` or ``"epsilon:<rate>"`` (rate in ``[0, 1]``) as a :class:`NominalMode`."""
    if isinstance(text, NominalMode):
        return text
    kind, _, rate = str(text).partition(":")
    if kind not in KINDS or (kind == "epsilon") != bool(rate):
        raise ValueError(
            f"unknown nominal mode {text!r}; valid: 'deterministic', 'sampled', 'epsilon:<rate>' (e.g. epsilon:0.1)"
        )
    if kind != "epsilon":
        return NominalMode(kind)
    try:
        epsilon = float(rate)
    except ValueError:
        epsilon = float("nan")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"the epsilon of nominal mode {text!r} must be a number in [0, 1], got {rate!r}")
    return NominalMode("epsilon", epsilon)


class ActingNominal:
    """``agent`` acting in ``mode`` through SB3's ``predict``, whatever ``deterministic`` its caller passes; its other
    attributes are the agent's own (its policy, whose scores ``fallback="preferred"`` reads).

    :param agent: any object with SB3's ``predict`` (a saved agent, a reference controller).
    :param mode: a :class:`NominalMode` or its text.
    :param action_space: the env's action space (what epsilon draws from).
    :param seed: seeds the epsilon draws.

    >>> agent = ActingNominal(DubinsPID(env), "epsilon:0.2", env.action_space, seed=0)  # doctest: +SKIP
    """

    def __init__(self, agent: Any, mode: str | NominalMode, action_space: spaces.Space, seed: int = 0) -> None:
        self.agent = agent
        self.mode = parse_nominal_mode(mode)
        self.rng = np.random.default_rng(seed)
        self.action_space = copy.deepcopy(action_space)  # seeding the env's own space would change its draws
        self.action_space.seed(int(self.rng.integers(2**31)))

    def predict(
        self, observation: Any, state: Any = None, episode_start: np.ndarray | None = None, deterministic: bool = True
    ) -> tuple[np.ndarray, Any]:
        action, state = self.agent.predict(observation, state, episode_start, self.mode.kind != "sampled")
        if self.mode.kind != "epsilon":
            return action, state
        action = np.array(action)
        one_shape = self.action_space.shape or ()
        rows = action.reshape((-1, *one_shape)) if action.ndim > len(one_shape) else action.reshape((1, *one_shape))
        for row in np.flatnonzero(self.rng.random(len(rows)) < self.mode.epsilon):
            rows[row] = self.action_space.sample()
        return rows.reshape(action.shape), state

    def __getattr__(self, name: str) -> Any:  # only for names not set in __init__: the agent's own
        return getattr(self.__dict__["agent"], name)


def acting(make_nominal: Any, mode: str | NominalMode, seed: int = 0) -> Any:
    """``env -> nominal`` acting in ``mode``: ``make_nominal`` itself for ``"deterministic"`` (no wrapper)."""
    mode = parse_nominal_mode(mode)
    if mode.kind == "deterministic":
        return make_nominal
    return lambda env: ActingNominal(make_nominal(env), mode, env.action_space, seed)
