"""Replay buffers that keep the safety margins ``h(s)`` and ``h(s')`` of every transition.

``add`` and ``extend`` take the margins as keyword arguments, beside SB3's own arguments::

    buffer.add(obs, next_obs, action, reward, done, infos, margins=h_s, next_margins=h_next)
    buffer.extend(observations, next_observations, actions, rewards, dones, infos, margins=hs, next_margins=h_nexts)

A transition added without them (SB3 code that knows nothing of margins) is stored with ``NaN`` margins, which
mark it as unknown: sampling it raises a ``ValueError``, so that no reach-avoid target is ever computed from a
made-up margin. HJDQN and HJDDPG add the transitions they collect with their margins (see
:mod:`sb3_hjsafe.hj.mixin`).
"""

from __future__ import annotations

from typing import Any, NamedTuple, cast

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
    """Margin arrays beside SB3's replay storage, written by ``add`` at the position of the transition.

    SB3's off-policy algorithms call ``add`` with a fixed signature; an algorithm that knows the margins of the
    step it is about to store hands them over first with :meth:`stage_margins`, and the next ``add`` that gets
    no margins of its own stores them.
    """

    buffer_size: int
    n_envs: int
    pos: int
    full: bool
    device: th.device
    #: the environment columns :meth:`sample_groups` fixes while it samples (a class default: buffers pickled before
    #: it existed load without one)
    _preset_env_indices: np.ndarray | None = None

    def _init_margins(self) -> None:
        self.margins = np.full((self.buffer_size, self.n_envs), np.nan, dtype=np.float32)
        self.next_margins = np.full((self.buffer_size, self.n_envs), np.nan, dtype=np.float32)
        self._staged: tuple[np.ndarray, np.ndarray] | None = None

    def _draw_env_indices(self, n: int) -> np.ndarray:
        """The environment column of each of ``n`` sampled rows: drawn as SB3 draws them, or those
        :meth:`sample_groups` fixed."""
        preset = self._preset_env_indices
        return preset if preset is not None else np.random.randint(0, high=self.n_envs, size=(n,))

    def sample_groups(self, n_groups: int, group_size: int, env: VecNormalize | None = None) -> MarginReplayBufferSamples:
        """``n_groups`` groups of ``group_size`` consecutive rows of one environment each, group after group.

        With counterfactual actions every environment step fills ``n_actions`` consecutive rows, one per action,
        all from the same state (``HJDQN(counterfactual_actions=True)``): a group is then one state with every
        action. Groups start at multiples of ``group_size``, so the buffer size must be one.

        :param n_groups: how many groups.
        :param group_size: rows in a group.
        :param env: SB3's ``VecNormalize`` to normalise with, as in ``sample``.
        :raises ValueError: if the buffer size or the rows stored are not a multiple of ``group_size``.
        """
        filled = self.buffer_size if self.full else self.pos
        if self.buffer_size % group_size or filled % group_size or not filled:
            raise ValueError(
                f"sample_groups needs whole groups of {group_size} rows: the buffer holds {filled} of {self.buffer_size} "
                f"rows (both must be positive multiples of {group_size}; with counterfactual actions, make buffer_size "
                "a multiple of the number of actions)"
            )
        starts = np.random.randint(0, filled // group_size, size=n_groups) * group_size
        batch_inds = (starts[:, None] + np.arange(group_size)).reshape(-1)
        self._preset_env_indices = np.repeat(np.random.randint(0, high=self.n_envs, size=n_groups), group_size)
        try:
            return self._get_samples(batch_inds, env)  # type: ignore[attr-defined]  # SB3's buffer, next in the MRO
        finally:
            self._preset_env_indices = None

    def stage_margins(self, margins: np.ndarray, next_margins: np.ndarray) -> None:
        """Margins ``h(s)`` and ``h(s')`` (shape ``(n_envs,)``) of the transitions the next ``add`` stores.

        :param margins: ``h(s)`` of each environment's transition.
        :param next_margins: ``h(s')`` of each environment's transition.
        """
        self._staged = (self._margin_row("margins", margins), self._margin_row("next_margins", next_margins))

    def _margin_row(self, name: str, values: Any) -> np.ndarray:
        row = np.asarray(values, dtype=np.float32)
        if row.size != self.n_envs:
            raise ValueError(f"{name} must hold one margin per environment ({self.n_envs}), got an array of shape {row.shape}")
        row = row.reshape(self.n_envs)
        if not np.isfinite(row).all():
            raise ValueError(f"{name} must be finite, got {row.tolist()}")
        return row

    def _store_margins(self, margins: Any, next_margins: Any) -> None:
        """Write the margins of the transition ``add`` is storing at ``self.pos`` (before SB3 moves ``pos``)."""
        if (margins is None) != (next_margins is None):
            given, missing = ("margins", "next_margins") if next_margins is None else ("next_margins", "margins")
            raise ValueError(f"add() got {given} without {missing}: pass both h(s) and h(s'), or neither")
        if margins is not None:
            row, next_row = self._margin_row("margins", margins), self._margin_row("next_margins", next_margins)
        elif self._staged is not None:
            row, next_row = self._staged
        else:  # unknown: sampling this transition is refused
            row = next_row = np.full(self.n_envs, np.nan, dtype=np.float32)
        self.margins[self.pos], self.next_margins[self.pos] = row, next_row
        self._staged = None

    def extend(self, *args: Any, margins: Any = None, next_margins: Any = None, **kwargs: Any) -> None:
        """Add a batch of transitions: SB3's ``extend``, with their margins.

        :param args: SB3's ``add`` arguments, each with the batch on its first axis.
        :param margins: ``h(s)`` of each transition, shape ``(batch, n_envs)``; ``None`` (with ``next_margins``):
            the transitions are stored without margins, and sampling them raises a ``ValueError``.
        :param next_margins: ``h(s')`` of each transition, shape ``(batch, n_envs)``.
        :param kwargs: ignored, as SB3's ``extend`` does.
        """
        if margins is None and next_margins is None:
            for data in zip(*args, strict=True):
                self.add(*data)  # type: ignore[attr-defined]
            return
        if margins is None or next_margins is None:
            raise ValueError("extend() got only one of margins and next_margins: pass both h(s) and h(s'), or neither")
        for transition, row, next_row in zip(zip(*args, strict=True), margins, next_margins, strict=True):
            self.add(*transition, margins=row, next_margins=next_row)  # type: ignore[attr-defined]

    def _margin_tensors(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> tuple[th.Tensor, th.Tensor]:
        margins, next_margins = self.margins[batch_inds, env_indices], self.next_margins[batch_inds, env_indices]
        if np.isnan(margins).any() or np.isnan(next_margins).any():
            size = (self.buffer_size if self.full else self.pos) * self.n_envs
            unknown = int(np.isnan(self.margins).sum()) - (self.buffer_size * self.n_envs - size)
            raise ValueError(
                f"sampled transitions that have no safety margins ({unknown} of the {size} stored transitions were "
                "added without them): the reach-avoid target needs h(s) and h(s') of every transition. Pass them to "
                "add(..., margins=, next_margins=) or extend(..., margins=, next_margins=)"
            )

        def as_tensor(array: np.ndarray) -> th.Tensor:
            return th.as_tensor(array.reshape(-1, 1), device=self.device)

        return as_tensor(margins), as_tensor(next_margins)

    def _margin_samples(
        self,
        batch_inds: np.ndarray,
        env_indices: np.ndarray,
        observations: th.Tensor | TensorDict,
        next_observations: th.Tensor | TensorDict,
        env: VecNormalize | None,
    ) -> MarginReplayBufferSamples:
        """The samples at ``(batch_inds, env_indices)``: the given observations, SB3's other fields and the margins.

        Every buffer here draws ``env_indices`` first, as SB3 does, and reads its observations its own way.
        """
        where = batch_inds, env_indices
        buffer = cast(ReplayBuffer, self)
        margins, next_margins = self._margin_tensors(batch_inds, env_indices)
        return MarginReplayBufferSamples(
            observations=observations,
            actions=buffer.to_torch(buffer.actions[where]),
            next_observations=next_observations,
            # Time-limit truncations are not terminal: the target bootstraps through them.
            dones=buffer.to_torch(buffer.dones[where] * (1 - buffer.timeouts[where])).reshape(-1, 1),
            rewards=buffer.to_torch(buffer._normalize_reward(buffer.rewards[where].reshape(-1, 1), env)),
            margins=margins,
            next_margins=next_margins,
        )

    def add(
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        *,
        margins: Any = None,
        next_margins: Any = None,
    ) -> None:
        """SB3's ``add``, with the margins of the transitions.

        :param obs: the observations ``s``.
        :param next_obs: the next observations ``s'``.
        :param action: the actions.
        :param reward: the rewards.
        :param done: the termination flags.
        :param infos: the infos of the step.
        :param margins: ``h(s)``, one per environment; ``None`` (with ``next_margins``): those handed over by
            :meth:`stage_margins`, or none at all (``NaN``, refused when sampled).
        :param next_margins: ``h(s')``, one per environment.
        """
        self._store_margins(margins, next_margins)
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]  # SB3's buffer, next in the MRO


class MarginReplayBuffer(MarginStorage, ReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.ReplayBuffer` plus per-transition margins."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._init_margins()

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MarginReplayBufferSamples:  # type: ignore[override]
        env_indices = self._draw_env_indices(len(batch_inds))
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_indices, :]
        else:
            next_obs = self.next_observations[batch_inds, env_indices, :]
        observations = self.to_torch(self._normalize_obs(self.observations[batch_inds, env_indices, :], env))  # type: ignore[arg-type]
        next_observations = self.to_torch(self._normalize_obs(next_obs, env))  # type: ignore[arg-type]
        return self._margin_samples(batch_inds, env_indices, observations, next_observations, env)


class MarginDictReplayBuffer(MarginStorage, DictReplayBuffer):
    """SB3's :class:`~stable_baselines3.common.buffers.DictReplayBuffer` plus per-transition margins."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._init_margins()

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> MarginReplayBufferSamples:  # type: ignore[override]
        env_indices = self._draw_env_indices(len(batch_inds))

        def pick(observations: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
            normalized = self._normalize_obs({key: obs[batch_inds, env_indices, :] for key, obs in observations.items()}, env)
            return {key: self.to_torch(obs) for key, obs in normalized.items()}  # type: ignore[union-attr]

        return self._margin_samples(batch_inds, env_indices, pick(self.observations), pick(self.next_observations), env)
