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
import torch as th
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, VecTransposeImage
from torch.nn import functional as F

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


def action_gap_loss(values: th.Tensor, targets: th.Tensor, actions: th.Tensor, n_actions: int) -> th.Tensor:
    """Mean squared error between each state's Q-values and its targets, both centred on their mean over the actions.

    The rows come in groups of ``n_actions``, one state with every action once (the rows of one step with
    counterfactual actions, :meth:`~sb3_hjsafe.hj.buffers.MarginStorage.sample_groups`). Centring removes what the
    actions share (the state's value, and the critic's error in it), so the loss is on the differences between the
    actions alone; it does not depend on the order of the rows within a group.

    >>> action_gap_loss(th.tensor([[1.0], [2.0], [3.0]]), th.tensor([[1.0], [1.0], [4.0]]), th.tensor([[0], [1], [2]]), 3)
    tensor(0.6667)

    :param values: ``Q(s, a)`` of each row, shape ``(G * n_actions, 1)``.
    :param targets: the target of each row, same shape.
    :param actions: the action of each row, same shape.
    :param n_actions: the rows of a group.
    :raises ValueError: if a group does not hold every action once.
    """
    check_groups(actions, n_actions)
    q, y = values.reshape(-1, n_actions), targets.reshape(-1, n_actions)
    return F.mse_loss(q - q.mean(dim=1, keepdim=True), y - y.mean(dim=1, keepdim=True))


def widened_gaps(targets: th.Tensor, actions: th.Tensor, n_actions: int, alpha: float) -> th.Tensor:
    """Advantage learning's fixed point computed from each state's own targets: ``y_max - (y_max - y) / (1 - alpha)``.

    At its fixed point advantage learning keeps ``V`` and multiplies every gap by ``1 / (1 - alpha)``; on its own it
    gets there through the target network's gaps, a step of ``1 - alpha`` at a time, and a critic that cannot resolve
    the small true gaps never builds them up. With every action's target of a state in the batch (groups of
    ``n_actions`` rows, :func:`action_gap_loss`'s layout), the widened targets are computed directly.

    >>> widened_gaps(th.tensor([[0.5], [0.25], [0.375]]), th.tensor([[0], [1], [2]]), 3, alpha=0.5)
    tensor([[0.5000],
            [0.0000],
            [0.2500]])

    :param targets: the target of each row, shape ``(G * n_actions, 1)``.
    :param actions: the action of each row, same shape (checked: every action once per group).
    :param n_actions: the rows of a group.
    :param alpha: advantage learning's ``alpha`` in ``[0, 1)``.
    """
    check_groups(actions, n_actions)
    grouped = targets.reshape(-1, n_actions)
    best = grouped.max(dim=1, keepdim=True).values
    return (best - (best - grouped) / (1.0 - alpha)).reshape(targets.shape)


def check_groups(actions: th.Tensor, n_actions: int) -> None:
    """Refuse rows that are not groups of ``n_actions`` holding each action once (``ValueError``)."""
    grouped_actions = actions.reshape(-1, n_actions).long()
    every_action = th.arange(n_actions, device=actions.device).expand_as(grouped_actions)
    if not th.equal(grouped_actions.sort(dim=1).values, every_action):
        raise ValueError(
            f"the rows must come in groups of {n_actions} holding each action once (one state with every action: "
            "counterfactual_actions=True and sample_groups)"
        )


def check_counterfactual_advantage(flag: object, counterfactual_actions: object, advantage_learning: float) -> bool:
    """``flag``, or a ``ValueError``: a bool, ``True`` only with counterfactual actions and advantage learning."""
    if not isinstance(flag, bool):
        raise ValueError(f"counterfactual_advantage must be True or False, got {flag!r}")
    if flag and (counterfactual_actions is not True or not advantage_learning):
        raise ValueError(
            "counterfactual_advantage=True widens each state's gaps from its own actions' targets by advantage "
            "learning's 1 / (1 - alpha): it needs counterfactual_actions=True (the env wrapped in "
            f"CounterfactualActions) and advantage_learning > 0 (got {counterfactual_actions!r} and {advantage_learning})"
        )
    return flag


def check_action_gap_weight(weight: object, counterfactual_actions: object) -> float:
    """``weight`` as a float, or a ``ValueError`` naming it: a number ``>= 0``, positive only with counterfactual
    actions (the loss needs every action of a state)."""
    if isinstance(weight, bool) or not isinstance(weight, int | float) or not (weight >= 0 and np.isfinite(weight)):
        raise ValueError(f"action_gap_weight must be a finite number >= 0 (0: no gap loss), got {weight!r}")
    if weight and counterfactual_actions is not True:
        raise ValueError(
            f"action_gap_weight={weight} fits the differences between the actions of one state, which needs every "
            "action of it: pass counterfactual_actions=True (with the env wrapped in CounterfactualActions), or 0"
        )
    return float(weight)
