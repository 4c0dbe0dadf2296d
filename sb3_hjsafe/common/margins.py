"""Where the safety margin ``h(s)`` of a state comes from: the env's ``info``, its reward, or a function.

A margin source turns what a ``VecEnv`` returns into one margin per environment, for the first state of an
episode (``reset_margins``) and for the state each step returns (``step_margins``). ``h > 0`` is safe.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from torch import nn

MarginFn = Callable[[Any, dict[str, Any]], float]


class MarginSource(ABC):
    """Base class: one margin per environment, ``NaN`` where the source cannot tell (see :class:`RewardMargin`)."""

    #: a short description used in error messages
    name: str = "margin source"

    @abstractmethod
    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        """Margins of the first states of episodes, shape ``(n_envs,)``."""

    @abstractmethod
    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        """Margins of the states a step returned (terminal states for finished episodes), shape ``(n_envs,)``."""

    def bind(self, model: Any) -> None:
        """Check that this source suits ``model`` (called when the HJ model is set up; a no-op by default).

        :param model: the HJ model that reads margins from this source.
        """
        return None


class InfoMargin(MarginSource):
    """The margin the environment reports in ``info[key]`` with every state (the package's env convention)."""

    def __init__(self, key: str = "margin") -> None:
        self.key = key
        self.name = f"info[{key!r}]"

    def _read(self, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        values = []
        for index, info in enumerate(infos):
            if self.key not in info:
                raise ValueError(
                    f"env {index} returned no {self.name} (its info keys: {sorted(info)}). Use an environment that "
                    f"reports the safety margin there, set margin_key to the right key, or pass margin='reward' "
                    f"or a callable margin=lambda obs, info: ..."
                )
            values.append(info[self.key])
        return np.asarray(values, dtype=np.float32)

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._read(infos)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._read(infos)


class RewardMargin(MarginSource):
    """The reward of a step is the margin of the state it returns (``DubinsCarEnv(reward="margin")`` does so).

    The first state of an episode has no reward; it takes the margin of its successor (one time step away).
    """

    name = "reward"

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return np.full(len(infos), np.nan, dtype=np.float32)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return np.asarray(rewards, dtype=np.float32).reshape(-1)


class CallableMargin(MarginSource):
    """``fn(observation, info) -> float`` for the observation of one environment and the info returned with it.

    The observation is the one SB3 stores: image observations arrive channel-first (SB3's ``VecTransposeImage``),
    and with a frozen backbone they arrive encoded, as latents.
    """

    def __init__(self, fn: MarginFn) -> None:
        self.fn = fn
        self.name = f"margin function {getattr(fn, '__name__', type(fn).__name__)}"

    def _apply(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        def one(index: int) -> Any:
            if isinstance(observations, dict):
                return {key: value[index] for key, value in observations.items()}
            return observations[index]

        return np.asarray([float(self.fn(one(i), info)) for i, info in enumerate(infos)], dtype=np.float32)

    def reset_margins(self, observations: Any, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._apply(observations, infos)

    def step_margins(self, observations: Any, rewards: np.ndarray, infos: Sequence[dict[str, Any]]) -> np.ndarray:
        return self._apply(observations, infos)


def make_margin_source(spec: str | MarginFn | MarginSource, key: str = "margin") -> MarginSource:
    """Build a margin source from ``"info"`` (``info[key]``), ``"reward"``, a callable, a :class:`MarginSource`
    or a trained :class:`~sb3_hjsafe.classifier.FailureClassifier` (its ``h(z)``, see
    :class:`~sb3_hjsafe.classifier.ClassifierMargin`)."""
    if isinstance(spec, MarginSource):
        return spec
    if isinstance(spec, nn.Module):
        from sb3_hjsafe.classifier import ClassifierMargin, FailureClassifier  # loads the backbones: only when used

        if not isinstance(spec, FailureClassifier):
            raise TypeError(f"a module as margin must be a sb3_hjsafe.classifier.FailureClassifier, not {type(spec).__name__}")
        return ClassifierMargin(spec)
    if isinstance(spec, str):
        if spec == "info":
            return InfoMargin(key)
        if spec == "reward":
            return RewardMargin()
        raise ValueError(
            f"unknown margin source {spec!r}; valid: 'info', 'reward', a callable, a MarginSource or a FailureClassifier"
        )
    if callable(spec):
        return CallableMargin(spec)
    raise TypeError(
        f"margin must be 'info', 'reward', a callable, a MarginSource or a FailureClassifier, got {type(spec).__name__}"
    )


def check_finite_margins(margins: np.ndarray, source: MarginSource, allow_nan: bool = False) -> None:
    """Raise a ``ValueError`` naming the environments whose margin is NaN or infinite."""
    bad = ~np.isfinite(margins)
    if allow_nan:
        bad &= ~np.isnan(margins)
    if bad.any():
        envs = np.flatnonzero(bad).tolist()
        raise ValueError(f"{source.name} gave non-finite margin(s) {margins[bad].tolist()} for env(s) {envs}")
