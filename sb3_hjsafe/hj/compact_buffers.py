"""Margin replay buffers that store each observation once.

SB3's replay buffers keep ``observations`` and ``next_observations``: with the latents of a frozen vision backbone
(65 tokens x 384 float16 = 50 KB an observation) the second copy doubles the largest array of the run. Within the
consecutive transitions of one environment, the next observation of transition ``t`` is the observation of
transition ``t + 1``, except where the episode ended at ``t`` (``done``, a termination or a time-limit truncation:
SB3 then passes the terminal observation as ``next_obs``, and the next ``obs`` is the reset one). The buffers below
keep, beside the observations:

* a *pending* slot, one next observation per environment: that of the newest transition, until the next ``add``
  writes it as its ``obs`` (the ``add`` checks that it does: see below);
* a *side store*, keyed by ``(buffer index, env index)``: the next observation of each stored transition that
  ended an episode. An entry goes when its index is overwritten, so the store holds one observation per episode end
  in the buffer (a buffer of 1-step episodes holds as much as SB3's).

Sampling returns what :class:`~sb3_hjsafe.hj.buffers.MarginReplayBuffer` (or its dict version) holding the same
transitions returns, for the same ``np.random`` state: the next observation of ``(i, e)`` is the side-store entry
if there is one, the pending one if ``i`` is the newest index, else ``observations[(i + 1) % buffer_size, e]``.

``add`` refuses (``ValueError``) an ``obs`` that differs (``np.array_equal``, with ``NaN`` equal to itself) from
the pending next observation of an environment whose last transition did not end its episode: the buffer needs
each environment's transitions in order, as SB3's off-policy algorithms add them. SB3 itself breaks that order
when it resets the environments without ending the stored episodes: a second ``learn()`` with
``reset_num_timesteps=True`` (the default), or ``learn()`` after ``load_replay_buffer``. Call
:meth:`CompactMarginReplayBuffer.detach_last_transitions` first: it moves the pending next observations into the
side store, so that the next ``add`` may start anywhere.

``buffer.next_observations`` is an empty array (shape ``(0, n_envs, *obs_shape)``; for dict spaces, a dict of
them), so that code reading its dtype or trailing shape still works. The array buffer asks SB3 for the layout of
``optimize_memory_usage=True`` (with ``handle_timeout_termination=False``, which SB3 requires beside it), which
allocates no ``next_observations``, and then sets both flags to what they mean here. SB3's dict buffer always
allocates it with ``np.zeros``, which gets untouched zero pages from the OS (no physical memory) until it is
replaced. ``optimize_memory_usage=True`` itself is refused: these buffers already store each observation once, and
SB3's variant loses the terminal observation of time-limit truncations.

Before allocating, both buffers check (:func:`check_buffer_memory`) that they fit in 90% of the available memory,
and raise a ``MemoryError`` that says what to change if they do not; SB3's own warning (which counts
``next_observations``) is silenced.
"""

from __future__ import annotations

import abc
import math
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_action_dim, get_obs_shape
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize

from sb3_hjsafe.hj.buffers import (
    MarginDictReplayBuffer,
    MarginReplayBuffer,
    MarginReplayBufferSamples,
    MarginStorage,
)

try:
    import psutil
except ImportError:  # SB3 lists it as optional: /proc/meminfo answers on Linux
    psutil = None  # type: ignore[assignment]

#: Bytes of the float32 per-transition scalars: reward, done, timeout, ``h(s)`` and ``h(s')``.
SCALAR_NBYTES = 5 * np.dtype(np.float32).itemsize
#: Fraction of the available memory a buffer may take.
MEMORY_FRACTION = 0.9
_GIB = 2**30
#: Field name of the observation array of a non-dict buffer in the per-field dicts used internally.
_ARRAY = ""


def observation_nbytes(observation_space: spaces.Space) -> int:
    """Bytes SB3's buffers store per observation of a space (a dict space: the sum of its keys).

    :param observation_space: the observation space.
    :return: the bytes of one observation.
    """
    if isinstance(observation_space, spaces.Dict):
        return sum(observation_nbytes(space) for space in observation_space.spaces.values())
    shape = get_obs_shape(observation_space)
    assert isinstance(shape, tuple)  # only dict spaces have dict shapes
    return math.prod(shape) * np.dtype(observation_space.dtype).itemsize


def transition_nbytes(observation_space: spaces.Space, action_space: spaces.Space, compact: bool = True) -> int:
    """Bytes a margin replay buffer stores per transition.

    :param observation_space: the observation space.
    :param action_space: the action space.
    :param compact: ``True``: the layout of :class:`CompactMarginReplayBuffer` (each observation once);
        ``False``: that of :class:`~sb3_hjsafe.hj.buffers.MarginReplayBuffer` (SB3's, with
        ``next_observations``).
    :return: the bytes of the observation (twice if not ``compact``), the action (float64 actions are stored as
        float32, as SB3 does), the reward, done and timeout flags, and the two float32 margins. Not counted: the
        pending next observations (one per environment) and the side store (one observation per stored episode
        end) of a compact buffer.
    """
    action_dtype = np.dtype(ReplayBuffer._maybe_cast_dtype(action_space.dtype))
    action = get_action_dim(action_space) * action_dtype.itemsize
    return observation_nbytes(observation_space) * (1 if compact else 2) + action + SCALAR_NBYTES


def available_memory() -> int | None:
    """Bytes of memory available to a new allocation, or ``None`` when they cannot be read.

    :return: ``psutil.virtual_memory().available``; without psutil, ``MemAvailable`` of ``/proc/meminfo`` (the same
        number on Linux).
    """
    if psutil is not None:
        return int(psutil.virtual_memory().available)
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024  # the file gives kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_buffer_memory(n_transitions: int, bytes_per_transition: int, what: str) -> None:
    """Refuse a buffer that would take more than 90% of the available memory.

    Nothing is checked when the available memory cannot be read (no psutil, no ``/proc/meminfo``).

    :param n_transitions: the transitions the buffer holds when full (``buffer_size * n_envs``).
    :param bytes_per_transition: the bytes stored per transition (:func:`transition_nbytes`).
    :param what: the buffer, as the message names it.
    :raises MemoryError: with the sizes and what to change.
    """
    available = available_memory()
    total = n_transitions * bytes_per_transition
    if available is None or total <= MEMORY_FRACTION * available:
        return
    raise MemoryError(
        f"{what} needs {bytes_per_transition:,} bytes per transition x {n_transitions:,} transitions = "
        f"{total / _GIB:.2f} GiB, more than {MEMORY_FRACTION:.0%} of the {available / _GIB:.2f} GiB of memory "
        "available. Use a smaller buffer_size, fewer trained blocks (finetune_blocks) or a smaller image, or "
        "latent_dtype='float16'"
    )


def _check_init(
    what: str,
    buffer_size: int,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    n_envs: int,
    optimize_memory_usage: bool,
) -> None:
    """What both buffers check before SB3 allocates anything."""
    if optimize_memory_usage:
        raise ValueError(
            f"{what} does not take optimize_memory_usage=True: it already stores each observation once, and keeps "
            "the terminal observation of time-limit truncations, which SB3's optimize_memory_usage loses"
        )
    n_transitions = max(buffer_size // n_envs, 1) * n_envs  # SB3 stores buffer_size // n_envs rows of n_envs
    check_buffer_memory(n_transitions, transition_nbytes(observation_space, action_space), what)


@contextmanager
def _without_sb3_memory_warning() -> Iterator[None]:
    # SB3 warns against the memory of the layout with next_observations; check_buffer_memory has checked this one
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="This system does not have apparently enough memory")
        yield


class CompactStorage(MarginStorage):
    """The pending slot, the side store, ``add`` and the next observations of a sample, for both buffers.

    Observations are handled as dicts of fields (the one field ``""`` for an array buffer), each stored in an array
    of shape ``(buffer_size, n_envs, *field_shape)``.
    """

    observation_space: spaces.Space
    action_dim: int
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray
    margins: np.ndarray
    next_margins: np.ndarray
    handle_timeout_termination: bool

    @abc.abstractmethod
    def _fields(self) -> dict[str, np.ndarray]:
        """The observation arrays, by field."""

    @abc.abstractmethod
    def _field_spaces(self) -> dict[str, spaces.Space]:
        """The observation space of each field."""

    @abc.abstractmethod
    def _split(self, obs: Any) -> dict[str, Any]:
        """An observation (batch) as a dict of fields."""

    def _init_compact(self) -> None:
        fields = self._fields()
        self._pending = {key: np.zeros((self.n_envs, *array.shape[2:]), array.dtype) for key, array in fields.items()}
        # Envs whose newest transition did not end its episode: their next obs must be the pending one
        self._continuing = np.zeros(self.n_envs, dtype=bool)
        self._side: dict[tuple[int, int], dict[str, np.ndarray]] = {}

    @property
    def side_store_keys(self) -> list[tuple[int, int]]:
        """The ``(buffer index, env index)`` of the transitions whose next observation is in the side store."""
        return sorted(self._side)

    def next_observation_nbytes(self) -> int:
        """Bytes held for next observations: the pending slot and the side store.

        :return: the bytes of their arrays.
        """
        side = sum(array.nbytes for entry in self._side.values() for array in entry.values())
        return side + sum(array.nbytes for array in self._pending.values())

    def transition_nbytes(self) -> int:
        """Bytes stored per transition, as :func:`transition_nbytes` counts them, read from the arrays.

        :return: the bytes of one observation, action, reward, done, timeout and two margins.
        """
        arrays = [*self._fields().values(), self.actions, self.rewards, self.dones, self.timeouts]
        return sum(array.itemsize * math.prod(array.shape[2:]) for array in [*arrays, self.margins, self.next_margins])

    def detach_last_transitions(self) -> None:
        """Let the next ``add`` start from observations that do not follow the newest transitions.

        The next observations of the newest transitions go into the side store (one entry per environment whose
        newest transition did not end its episode). Call it when the environments were reset without ending
        their episodes in the buffer: a second ``learn()`` with ``reset_num_timesteps=True``, or ``learn()``
        after ``load_replay_buffer``.
        """
        newest = (self.pos - 1) % self.buffer_size
        for env_index in np.flatnonzero(self._continuing).tolist():
            self._side[(newest, env_index)] = {key: pending[env_index].copy() for key, pending in self._pending.items()}
        self._continuing[:] = False

    def reset(self) -> None:
        """Empty the buffer, with its pending slot and side store."""
        super().reset()  # type: ignore[misc]  # SB3's buffer, next in the MRO
        self._continuing[:] = False
        self._side.clear()

    def _rows(self, obs: Any) -> dict[str, np.ndarray]:
        """``obs`` of the ``n_envs`` environments as the arrays store it (read-only), field by field."""
        fields, field_spaces, values = self._fields(), self._field_spaces(), self._split(obs)
        rows = {}
        for key, array in fields.items():
            row, shape = np.asarray(values[key]), (self.n_envs, *array.shape[2:])
            if isinstance(field_spaces[key], spaces.Discrete):
                # as SB3 does: numpy cannot broadcast (n_envs,) to (n_envs, 1)
                row = row.reshape(shape)
            # broadcast and cast as SB3's assignment into the array would: the check compares what is stored
            rows[key] = np.broadcast_to(row, shape).astype(array.dtype, copy=False)
        return rows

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
        """SB3's ``add``, with the margins, storing ``next_obs`` only where it is not the next ``obs``.

        :param obs: the observations ``s``; for each environment whose last transition did not end its episode,
            the ``next_obs`` of that transition.
        :param next_obs: the next observations ``s'`` (the terminal observation where ``done``).
        :param action: the actions.
        :param reward: the rewards.
        :param done: the episode ends (terminations and time-limit truncations).
        :param infos: the infos of the step (``"TimeLimit.truncated"`` marks a truncation).
        :param margins: ``h(s)``, one per environment; ``None`` (with ``next_margins``): those handed over by
            :meth:`stage_margins`, or none at all (``NaN``, refused when sampled).
        :param next_margins: ``h(s')``, one per environment.
        :raises ValueError: if ``obs`` does not follow the newest transition of an environment that did not end its
            episode, or the margins are invalid; nothing is stored then.
        """
        rows, next_rows = self._rows(obs), self._rows(next_obs)
        self._check_consecutive(rows)
        # Everything converted before the first write, so that a bad argument leaves the buffer as it was
        action_row = np.asarray(action).reshape((self.n_envs, self.action_dim))  # discrete and multi-dim actions
        reward_row = np.broadcast_to(np.asarray(reward), (self.n_envs,))
        done_row = np.broadcast_to(np.asarray(done), (self.n_envs,))
        if self.handle_timeout_termination:
            truncated = np.array([info.get("TimeLimit.truncated", False) for info in infos])
            timeout_row = np.broadcast_to(truncated, (self.n_envs,))
        self._store_margins(margins, next_margins)  # at self.pos, before it moves, as MarginStorage.add does

        pos = self.pos
        for env_index in range(self.n_envs):
            self._side.pop((pos, env_index), None)  # that transition is overwritten
        for key, array in self._fields().items():
            array[pos] = rows[key]
            self._pending[key][...] = next_rows[key]
        self.actions[pos] = action_row
        self.rewards[pos] = reward_row
        self.dones[pos] = done_row
        if self.handle_timeout_termination:
            self.timeouts[pos] = timeout_row
        ended = self.dones[pos] != 0
        for env_index in np.flatnonzero(ended).tolist():
            self._side[(pos, env_index)] = {key: row[env_index].copy() for key, row in next_rows.items()}
        self._continuing = ~ended

        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _check_consecutive(self, rows: dict[str, np.ndarray]) -> None:
        for env_index in np.flatnonzero(self._continuing).tolist():
            # NaN equals NaN here: a latent that holds one is still the same observation
            pending = {key: row[env_index] for key, row in self._pending.items()}
            if not all(np.array_equal(row[env_index], pending[key], equal_nan=True) for key, row in rows.items()):
                raise ValueError(
                    f"{type(self).__name__}.add(): obs of env {env_index} is not the next_obs of that env's previous "
                    "transition, which did not end its episode. This buffer stores each observation once and needs "
                    "the consecutive transitions of each env, in order, as SB3's off-policy algorithms add them. If "
                    "the envs were reset (a second learn() with reset_num_timesteps=True, or learn() after "
                    "load_replay_buffer), call detach_last_transitions() first; for transitions in another order, use "
                    "MarginReplayBuffer or MarginDictReplayBuffer"
                )

    def _next_fields(self, batch_inds: np.ndarray, env_indices: np.ndarray) -> dict[str, np.ndarray]:
        """The next observations of the transitions ``(batch_inds, env_indices)``, field by field."""
        from_pending = np.flatnonzero(batch_inds == (self.pos - 1) % self.buffer_size)
        indices = zip(batch_inds.tolist(), env_indices.tolist(), strict=True)
        from_side = [(row, index) for row, index in enumerate(indices) if index in self._side]
        next_fields = {}
        for key, array in self._fields().items():
            next_obs = array[(batch_inds + 1) % self.buffer_size, env_indices]  # a copy (fancy indexing)
            next_obs[from_pending] = self._pending[key][env_indices[from_pending]]
            for row, index in from_side:  # episode ends and detached transitions (if newest, pending holds the same)
                next_obs[row] = self._side[index][key]
            next_fields[key] = next_obs
        return next_fields


class CompactMarginReplayBuffer(CompactStorage, MarginReplayBuffer):
    """:class:`~sb3_hjsafe.hj.buffers.MarginReplayBuffer` that stores each observation once.

    :param buffer_size: the transitions it holds, over all environments (SB3's meaning).
    :param observation_space: the observation space (not a dict space).
    :param action_space: the action space.
    :param device: where sampled tensors go.
    :param n_envs: the number of environments adding transitions.
    :param optimize_memory_usage: must be ``False`` (see the module).
    :param handle_timeout_termination: as in SB3: time-limit truncations are not terminal.
    :raises ValueError: for ``optimize_memory_usage=True``.
    :raises MemoryError: when the buffer would take more than 90% of the available memory.
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ) -> None:
        _check_init(type(self).__name__, buffer_size, observation_space, action_space, n_envs, optimize_memory_usage)
        args = buffer_size, observation_space, action_space, device, n_envs
        with _without_sb3_memory_warning():
            # SB3's layout without next_observations, which it allows only without handle_timeout_termination
            super().__init__(*args, optimize_memory_usage=True, handle_timeout_termination=False)
        self.optimize_memory_usage = False  # SB3's sample() then draws from all stored indices
        self.handle_timeout_termination = handle_timeout_termination
        self.next_observations = np.zeros((0, self.n_envs, *self.obs_shape), dtype=self.observations.dtype)
        self._init_compact()

    @property
    def pending_next_observations(self) -> np.ndarray:
        """The next observation of each environment's newest transition, shape ``(n_envs, *obs_shape)``."""
        return self._pending[_ARRAY]

    def _fields(self) -> dict[str, np.ndarray]:
        return {_ARRAY: self.observations}

    def _field_spaces(self) -> dict[str, spaces.Space]:
        return {_ARRAY: self.observation_space}

    def _split(self, obs: Any) -> dict[str, Any]:
        return {_ARRAY: obs}

    def _get_samples(  # type: ignore[override]  # SB3's samples, with the margins
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> MarginReplayBufferSamples:
        # Drawn first, as SB3 does, so that a sample equals that of a MarginReplayBuffer for the same random state
        env_indices = self._draw_env_indices(len(batch_inds))
        next_obs = self._next_fields(batch_inds, env_indices)[_ARRAY]
        observations = self.to_torch(self._normalize_obs(self.observations[batch_inds, env_indices], env))  # type: ignore[arg-type]
        next_observations = self.to_torch(self._normalize_obs(next_obs, env))  # type: ignore[arg-type]
        return self._margin_samples(batch_inds, env_indices, observations, next_observations, env)


class CompactMarginDictReplayBuffer(CompactStorage, MarginDictReplayBuffer):
    """:class:`~sb3_hjsafe.hj.buffers.MarginDictReplayBuffer` that stores each observation once.

    :param buffer_size: the transitions it holds, over all environments (SB3's meaning).
    :param observation_space: the dict observation space.
    :param action_space: the action space.
    :param device: where sampled tensors go.
    :param n_envs: the number of environments adding transitions.
    :param optimize_memory_usage: must be ``False`` (see the module).
    :param handle_timeout_termination: as in SB3: time-limit truncations are not terminal.
    :raises ValueError: for ``optimize_memory_usage=True``.
    :raises MemoryError: when the buffer would take more than 90% of the available memory.
    """

    observation_space: spaces.Dict

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
    ) -> None:
        _check_init(type(self).__name__, buffer_size, observation_space, action_space, n_envs, optimize_memory_usage)
        args = buffer_size, observation_space, action_space, device, n_envs
        with _without_sb3_memory_warning():
            super().__init__(*args, False, handle_timeout_termination)
        # SB3 allocated them with np.zeros: pages the OS maps on first write, so dropping them now costs nothing
        fields = self.observations.items()
        self.next_observations = {key: np.zeros((0, *array.shape[1:]), array.dtype) for key, array in fields}
        self._init_compact()

    @property
    def pending_next_observations(self) -> dict[str, np.ndarray]:
        """The next observation of each environment's newest transition, by key, each ``(n_envs, *key_shape)``."""
        return self._pending

    def _fields(self) -> dict[str, np.ndarray]:
        return self.observations

    def _field_spaces(self) -> dict[str, spaces.Space]:
        return dict(self.observation_space.spaces)

    def _split(self, obs: Any) -> dict[str, Any]:
        return obs

    def _get_samples(  # type: ignore[override]  # SB3's samples, with the margins
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> MarginReplayBufferSamples:
        # Drawn first, as SB3 does, so that a sample equals that of a MarginDictReplayBuffer for the same random state
        env_indices = self._draw_env_indices(len(batch_inds))

        def to_tensors(observations: dict[str, np.ndarray]) -> TensorDict:
            normalized = self._normalize_obs(observations, env)
            return {key: self.to_torch(obs) for key, obs in normalized.items()}  # type: ignore[union-attr]

        observations = to_tensors({key: obs[batch_inds, env_indices] for key, obs in self.observations.items()})
        next_observations = to_tensors(self._next_fields(batch_inds, env_indices))
        return self._margin_samples(batch_inds, env_indices, observations, next_observations, env)
