"""What HJDQN and HJDDPG add to their SB3 parents, written once.

* the margins ``h(s)``, ``h(s')`` of every transition go into the replay buffer beside it;
* the reach-avoid target replaces the reward target (one call, :meth:`HJMixin.hj_target`);
* the discount follows an optional :class:`~sb3_hjsafe.common.reach_avoid.GammaSchedule`;
* the logger records the discount and the fraction of sampled states inside the failure set.
"""

from __future__ import annotations

import math
from copy import deepcopy
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv, VecNormalize

from sb3_hjsafe.common.buffers import MarginDictReplayBuffer, MarginReplayBuffer, MarginReplayBufferSamples, MarginStorage
from sb3_hjsafe.common.margins import CallableMargin, MarginFn, MarginSource, check_finite_margins, make_margin_source
from sb3_hjsafe.common.reach_avoid import GammaSchedule, reach_avoid_target
from sb3_hjsafe.common.torch_layers import resolve_class_names


class HJMixin:
    """Reach-avoid learning on top of an SB3 off-policy algorithm (place it before the algorithm in the bases)."""

    # Provided by the SB3 algorithm this mixin is combined with.
    env: VecEnv | None
    gamma: float
    observation_space: spaces.Space
    replay_buffer_class: type[ReplayBuffer] | None
    replay_buffer: ReplayBuffer | None
    n_steps: int
    policy_kwargs: dict[str, Any]
    _n_updates: int
    _last_obs: Any
    _vec_normalize_env: VecNormalize | None
    logger: Logger

    def _init_hj(
        self,
        margin: str | MarginFn | MarginSource,
        margin_key: str,
        gamma_schedule: GammaSchedule | dict | None,
        ignore_done: bool,
        margin_scale: float,
    ) -> None:
        if not (isinstance(margin_scale, int | float) and math.isfinite(margin_scale) and margin_scale > 0):
            raise ValueError(f"margin_scale must be a positive finite number, got {margin_scale!r}")
        self.margin_source = make_margin_source(margin, margin_key)
        self.gamma_schedule = GammaSchedule.from_spec(gamma_schedule)
        self.ignore_done = bool(ignore_done)
        self.margin_scale = float(margin_scale)
        self._current_margins: np.ndarray | None = None

    def _setup_margin_buffer(self) -> None:
        """Pick the margin-keeping replay buffer (call before the parent's ``_setup_model``)."""
        if self.n_steps != 1:
            raise ValueError(f"n_steps={self.n_steps}: the reach-avoid target is one-step; use n_steps=1")
        self.policy_kwargs = resolve_class_names(self.policy_kwargs) or {}
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = MarginDictReplayBuffer if is_dict else MarginReplayBuffer
        elif not issubclass(self.replay_buffer_class, MarginStorage):
            raise ValueError(
                f"replay_buffer_class={self.replay_buffer_class.__name__} does not keep safety margins; use "
                f"MarginReplayBuffer or MarginDictReplayBuffer from sb3_hjsafe.common.buffers (or a subclass)"
            )
        if self.gamma_schedule is not None:
            self.gamma = self.gamma_schedule(0)
        self.margin_source.bind(self)  # a failure classifier checks it was trained on this model's backbone

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_current_margins"]  # type: ignore[misc]

    # ------------------------------------------------------------------ collecting margins
    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        previous_obs = self._last_obs
        result = super()._setup_learn(*args, **kwargs)  # type: ignore[misc]
        if self._last_obs is not previous_obs or self._current_margins is None:
            assert self.env is not None  # set by _setup_learn
            margins = self.margin_source.reset_margins(self._last_obs, self.env.unwrapped.reset_infos)
            self._current_margins = self._checked(margins, allow_nan=True)
        return result

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        assert isinstance(replay_buffer, MarginStorage) and self._current_margins is not None and self.env is not None
        original_reward = self._vec_normalize_env.get_original_reward() if self._vec_normalize_env is not None else reward
        next_obs = (
            _with_terminal_observations(new_obs, dones, infos) if isinstance(self.margin_source, CallableMargin) else new_obs
        )
        next_margins = self._checked(self.margin_source.step_margins(next_obs, original_reward, infos))
        margins = np.where(np.isnan(self._current_margins), next_margins, self._current_margins)
        replay_buffer.stage_margins(margins, next_margins)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[misc]
        # The agent is now in the returned states, or in the first states of new episodes where one ended.
        current = next_margins.copy()
        if np.any(dones):
            reset = self._checked(self.margin_source.reset_margins(new_obs, self.env.unwrapped.reset_infos), allow_nan=True)
            current[dones] = reset[dones]
        self._current_margins = current

    def _checked(self, margins: np.ndarray, allow_nan: bool = False) -> np.ndarray:
        check_finite_margins(margins, self.margin_source, allow_nan=allow_nan)
        return margins * self.margin_scale

    # ------------------------------------------------------------------ training
    def _update_gamma(self) -> None:
        if self.gamma_schedule is not None:
            self.gamma = self.gamma_schedule(self._n_updates)
        self.logger.record("train/gamma", self.gamma)

    def hj_target(self, data: MarginReplayBufferSamples, next_values: th.Tensor) -> th.Tensor:
        """The reach-avoid target of a sampled batch, given ``V_target(s')``."""
        return reach_avoid_target(data.margins, next_values, data.next_margins, data.dones, self.gamma, self.ignore_done)

    def _record_hj(self, critic_losses: list[float], unsafe_fractions: list[float]) -> None:
        self.logger.record("train/critic_loss", float(np.mean(critic_losses)))
        self.logger.record("train/unsafe_fraction", float(np.mean(unsafe_fractions)))


def _with_terminal_observations(new_obs: Any, dones: np.ndarray, infos: list[dict[str, Any]]) -> Any:
    """``new_obs`` with the terminal observation in place of the reset one for each finished episode."""
    if not np.any(dones):
        return new_obs
    next_obs = deepcopy(new_obs)
    for index in np.flatnonzero(dones):
        terminal = infos[index].get("terminal_observation")
        if terminal is None:
            continue
        if isinstance(next_obs, dict):
            for key in next_obs:
                next_obs[key][index] = terminal[key]
        else:
            next_obs[index] = terminal
    return next_obs
