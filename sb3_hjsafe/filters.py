"""The switching rule of a latent safety filter (Algorithm 1 of Tabbara et al., 2025), in one place.

Both faces of the shield call :meth:`SafetyFilter.decide`: :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper`
(around an environment) and :class:`~sb3_hjsafe.wrappers.ShieldedPolicy` (around an agent).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.preprocessing import maybe_transpose
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_hjsafe.common.utils import check_finite_number, check_observation


@runtime_checkable
class SafetyCritic(Protocol):
    """What a filter needs of a safety model; :class:`~sb3_hjsafe.HJDQN` and :class:`~sb3_hjsafe.HJDDPG` provide it.

    All three take a batch of raw observations, as the environment returns them.
    """

    observation_space: spaces.Space

    def q_value(self, observation: Any, actions: np.ndarray) -> np.ndarray:
        """``Q(s, a)``, shape ``(B,)``."""
        ...

    def value(self, observation: Any) -> np.ndarray:
        """``V(s) = max_a Q(s, a)``, shape ``(B,)``."""
        ...

    def safe_action(self, observation: Any) -> np.ndarray:
        """``argmax_a Q(s, a)`` in the env's action space, shape ``(B, ...)``."""
        ...


#: Switching rules: ``"critic"`` compares ``Q(z, a_nom)`` with ``tau`` (the paper's critic-only mode).
MODES = ("critic",)


class SafetyFilter:
    """Least-restrictive safety filter: keep the nominal action unless the safety critic says it is unsafe.

    ``critic`` mode (Algorithm 1, critic-only): ``p = Q(z, a_nom)``; if ``p < tau`` the filter returns the safe
    action ``argmax_a Q(z, a)``, else ``a_nom``. A larger ``tau`` intervenes earlier (more conservative).

    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> class Critic:  # Q(s, a) = s[0] - a: a one-dimensional toy
    ...     observation_space = spaces.Box(-10, 10, (1,))
    ...     def q_value(self, obs, actions): return obs[:, 0] - actions.reshape(-1)
    ...     def value(self, obs): return obs[:, 0]
    ...     def safe_action(self, obs): return np.zeros(len(obs), dtype=int)
    >>> action, info = SafetyFilter(Critic(), tau=0.5).decide(np.array([1.0]), 1)
    >>> int(action), bool(info["intervened"]), float(info["value"])
    (0, True, 0.0)

    :param safety_model: a :class:`SafetyCritic` such as a trained HJDQN or HJDDPG.
    :param tau: the switching margin, a finite number (in the critic's units; the paper uses ``tau >= 0``).
    :param mode: the switching rule, one of :data:`MODES`.
    """

    def __init__(self, safety_model: SafetyCritic, tau: float = 0.0, mode: str = "critic") -> None:
        missing = [
            name for name in ("q_value", "value", "safe_action", "observation_space") if not hasattr(safety_model, name)
        ]
        if missing:
            raise TypeError(
                f"{type(safety_model).__name__} cannot act as a safety critic: it lacks {missing}. "
                f"Use a trained HJDQN or HJDDPG model (sb3_hjsafe.HJDQN.load(path))."
            )
        if mode not in MODES:
            raise ValueError(f"unknown shield mode {mode!r}; valid modes: {list(MODES)}")
        self.safety_model = safety_model
        self.tau = check_finite_number("tau", tau)
        self.mode = mode

    def decide(self, observation: Any, nominal_action: Any) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter one nominal action (or a batch) for one observation (or a batch).

        :return: the action to execute and ``{"intervened", "value", "nominal_action"}`` (scalars for a single
            observation, arrays for a batch).
        """
        space = self.safety_model.observation_space
        observation = _to_model_layout(observation, space)
        check_observation(observation, space)
        vectorized = is_vectorized_observation(observation, space)
        batch = observation if vectorized else _add_batch_dim(observation)
        n = len(next(iter(batch.values()))) if isinstance(batch, dict) else len(batch)
        nominal = np.asarray(nominal_action)
        nominal_batch = nominal if vectorized else nominal.reshape(1, *nominal.shape)
        if len(nominal_batch) != n:
            raise ValueError(f"got {len(nominal_batch)} nominal action(s) for {n} observation(s)")

        encode = getattr(self.safety_model, "encode_observation", None)
        if callable(encode):
            # A model with a frozen backbone encodes the batch once; q_value and safe_action then take the latents.
            batch = encode(batch)
        value = self.safety_model.q_value(batch, nominal_batch)
        intervened = value < self.tau
        action = nominal_batch.copy()
        if intervened.any():
            safe = np.asarray(self.safety_model.safe_action(batch)).reshape(nominal_batch.shape).astype(nominal_batch.dtype)
            action[intervened] = safe[intervened]
        if vectorized:
            return action, {"intervened": intervened, "value": value, "nominal_action": nominal_batch}
        return action[0], {"intervened": bool(intervened[0]), "value": float(value[0]), "nominal_action": nominal_batch[0]}


def _add_batch_dim(observation: Any) -> Any:
    if isinstance(observation, dict):
        return {key: np.asarray(value)[None] for key, value in observation.items()}
    return np.asarray(observation)[None]


def _to_model_layout(observation: Any, space: spaces.Space) -> Any:
    """Channel-last images from the env become the channel-first layout SB3's image policies were built with."""
    if isinstance(space, spaces.Dict) and isinstance(observation, dict):
        return {
            key: _to_model_layout(value, space[key]) if key in space.spaces else value for key, value in observation.items()
        }
    if isinstance(space, spaces.Box):
        return maybe_transpose(np.asarray(observation), space)
    return observation
