"""The outcomes of the actions not taken, as replay-buffer transitions of their own.

:class:`~sb3_hjsafe.wrappers.counterfactual.CounterfactualActions` puts, in each step's ``info``, what every other
action would have done from the same state. ``HJDQN(..., counterfactual_actions=True)`` stores each of them as a
transition ``(s, a', s'_{a'})`` beside the real one, so that every visited state is seen with every action and the
critic learns the ranking of the actions from the states themselves. This module turns one step's infos into those
transitions, in the form the replay buffer stores (transposed images, or a frozen backbone's latents).

A counterfactual transition is stored as the end of an episode (``done``, with ``TimeLimit.truncated`` unless its
copy terminated): the compact buffers then keep its next observation apart, and the target bootstraps from it
exactly as from a real one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecTransposeImage

#: the ``info`` key of the outcomes of the actions not taken
COUNTERFACTUALS_KEY = "counterfactuals"


@dataclass(frozen=True)
class CounterfactualBatch:
    """One other action of every environment of a step: ``actions``, ``rewards``, ... one entry per environment."""

    actions: np.ndarray
    observations: list[Any]
    rewards: np.ndarray
    terminated: np.ndarray
    infos: list[dict[str, Any]]

    def end_infos(self) -> list[dict[str, Any]]:
        """The infos a replay buffer reads to store these transitions as episode ends: truncations unless terminal."""
        return [{"TimeLimit.truncated": not terminated} for terminated in self.terminated]


def counterfactual_batches(infos: list[dict[str, Any]], taken: np.ndarray) -> list[CounterfactualBatch]:
    """A step's counterfactual outcomes, grouped so that batch ``k`` holds each environment's ``k``-th other action.

    :param infos: the step's infos, each with ``info["counterfactuals"]``.
    :param taken: the actions taken, one per environment.
    :raises ValueError: when an info has no counterfactuals, or the environments report different numbers of them,
        or one names the action taken.
    """
    missing = [index for index, info in enumerate(infos) if COUNTERFACTUALS_KEY not in info]
    if missing:
        raise ValueError(
            f"counterfactual_actions=True, but the infos of env(s) {missing} have no {COUNTERFACTUALS_KEY!r}: wrap each "
            "env in sb3_hjsafe.wrappers.counterfactual.CounterfactualActions (rl-zoo3 configs: env_wrapper), or pass "
            "counterfactual_actions=False"
        )
    outcomes = [info[COUNTERFACTUALS_KEY] for info in infos]
    counts = sorted({len(entries) for entries in outcomes})
    if len(counts) != 1:
        raise ValueError(f"the envs report different numbers of counterfactual actions ({counts}); each must report all")
    flat_taken = np.asarray(taken).reshape(len(infos))
    for index, entries in enumerate(outcomes):
        if any(int(entry["action"]) == int(flat_taken[index]) for entry in entries):
            raise ValueError(
                f"env {index}'s counterfactuals include the action it took ({int(flat_taken[index])}): they must be "
                "the outcomes of the other actions"
            )
    batches = []
    for k in range(counts[0]):
        column = [entries[k] for entries in outcomes]
        batches.append(
            CounterfactualBatch(
                actions=np.array([entry["action"] for entry in column]),
                observations=[entry["observation"] for entry in column],
                rewards=np.array([entry["reward"] for entry in column], dtype=np.float32),
                terminated=np.array([entry["terminated"] for entry in column], dtype=bool),
                infos=[entry["info"] for entry in column],
            )
        )
    return batches


def stack_observations(observations: list[Any]) -> Any:
    """One observation per environment, batched as a VecEnv returns them (dicts of arrays stay dicts)."""
    if isinstance(observations[0], dict):
        return {key: np.stack([np.asarray(obs[key]) for obs in observations]) for key in observations[0]}
    return np.stack([np.asarray(obs) for obs in observations])


def check_counterfactual_env(env: VecEnv, is_latent_env: Callable[[VecEnvWrapper], bool]) -> None:
    """Refuse a VecEnv whose wrappers change observations in a way the counterfactual ones cannot follow.

    :param env: the training VecEnv.
    :param is_latent_env: whether a wrapper is the algorithm's own latent encoder.
    :raises ValueError: naming the wrapper.
    """
    layer: VecEnv = env
    while isinstance(layer, VecEnvWrapper):
        if not isinstance(layer, VecMonitor | VecTransposeImage) and not is_latent_env(layer):
            raise ValueError(
                f"counterfactual_actions=True stores the counterfactual observations as the env returns them through "
                f"VecTransposeImage, VecMonitor and the frozen backbone's encoder only; {type(layer).__name__} "
                "changes observations or rewards in a way they cannot follow (VecNormalize's statistics, "
                "VecFrameStack's history): remove it, or pass counterfactual_actions=False"
            )
        layer = layer.venv


def stored_observations(env: VecEnv, observations: list[Any], encode: Callable[[Any], Any] | None) -> Any:
    """Raw counterfactual observations (one per environment) in the form the replay buffer stores.

    :param env: the training VecEnv (checked with :func:`check_counterfactual_env`).
    :param observations: one raw observation per environment, as the gymnasium env returned it.
    :param encode: the frozen backbone's encoding of a batch (channel-first images), or ``None`` without one.
    """
    batch = stack_observations(observations)
    transposer = env
    while isinstance(transposer, VecEnvWrapper) and not isinstance(transposer, VecTransposeImage):
        transposer = transposer.venv
    if isinstance(transposer, VecTransposeImage):
        batch = transposer.transpose_observations(batch)
    return batch if encode is None else encode(batch)
