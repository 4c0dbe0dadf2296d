"""Replay buffers that keep the safety margins ``h(s)`` and ``h(s')`` of every transition."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize


class MarginReplayBufferSamples(NamedTuple):
    observations: th.Tensor | TensorDict
    actions: th.Tensor
    next_observations: th.Tensor | TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    margins: th.Tensor
    """``h(s)``, shape ``(B, 1)``."""
    next_margins: th.Tensor
    """``h(s')``, shape ``(B, 1)``."""
    discounts: th.Tensor | None = None


class MarginStorage:
    """Margin arrays beside SB3's replay storage.

    The algorithm stages the margins of a step with :meth:`stage_margins` right before SB3's ``add`` (whose
    signature is fixed), and ``add`` stores them at the same position as the transition.
    """

    buffer_size: int
    n_envs: int
    pos: int
    device: th.device

    def _init_margins(self) -> None:
        self.margins = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self.next_margins = np.zeros((self.buffer_size, self.n_envs), dtype=np.float32)
        self._staged: tuple[np.ndarray, np.ndarray] | None = None

    def stage_margins(self, margins: np.ndarray, next_margins: np.ndarray) -> None:
        """Margins ``h(s)`` and ``h(s')`` (shape ``(n_envs,)``) of the transitions the next ``add`` stores."""
        self._staged = (np.asarray(margins, dtype=np.float32), np.asarray(next_margins, dtype=np.float32))

    def _store_staged(self) -> None:
        if self._staged is None:
            raise RuntimeError("a margin replay buffer got a transition without margins: call stage_margins() first")
        self.margins[self.pos], self.next_margins[self.pos] = self._staged
        self._staged = None

    def _margin_tensors(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        def pick(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array[batch_inds, env_indices].reshape(-1, 1), device=self.device)

        return pick(self.margins), pick(self.next_margins)


class MarginReplayBuffer(MarginStorage, ReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer` plus per-transition margins."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._init_margins()

    def add(self, *args: Any, **kwargs: Any) -> None:
        self._store_staged()
        super().add(*args, **kwargs)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MarginReplayBufferSamples:  # type: ignore[override]
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :]
        else:
            next_obs = self.next_observations[batch_inds, env_indices, :]
        margins, next_margins = self._margin_tensors(batch_inds, env_indices)
        return MarginReplayBufferSamples(
            observations=self.to_torch(self._normalize_obs(self.observations[batch_inds, env_indices, :], env)),  # type: ignore[arg-type]
            actions=self.to_torch(self.actions[batch_inds, env_indices, :]),
            next_observations=self.to_torch(self._normalize_obs(next_obs, env)),  # type: ignore[arg-type]
            # Time-limit truncations are not terminal: the target bootstraps through them.
            dones=self.to_torch(self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(
                -1, 1
            ),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)),
            margins=margins,
            next_margins=next_margins,
        )


class MarginDictReplayBuffer(MarginStorage, DictReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.DictReplayBuffer` plus per-transition margins."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._init_margins()

    def add(self, *args: Any, **kwargs: Any) -> None:  # type: ignore[override]
        self._store_staged()
        super().add(*args, **kwargs)

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MarginReplayBufferSamples:  # type: ignore[override]
        env_indices = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))

        def pick(observations: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
            normalized = self._normalize_obs({key: obs[batch_inds, env_indices, :] for key, obs in observations.items()}, env)
            return {key: self.to_torch(obs) for key, obs in normalized.items()}  # type: ignore[union-attr]

        margins, next_margins = self._margin_tensors(batch_inds, env_indices)
        return MarginReplayBufferSamples(
            observations=pick(self.observations),
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations=pick(self.next_observations),
            dones=self.to_torch(self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])).reshape(
                -1, 1
            ),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_indices].reshape(-1, 1), env)),
            margins=margins,
            next_margins=next_margins,
        )
