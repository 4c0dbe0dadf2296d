"""What a safety filter needs of a safety model: the :class:`SafetyCritic` protocol.

:class:`~sb3_hjsafe.HJDQN` and :class:`~sb3_hjsafe.HJDDPG` provide it. A filter converts each observation once
(:func:`~sb3_hjsafe.common.utils.observation_batch`), asks the critic for the latents of that batch
(:meth:`SafetyCritic.encode_batch`: a frozen backbone runs there, once per decision) and then calls only the
``latent_*`` methods.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np
from gymnasium import spaces

if TYPE_CHECKING:
    from sb3_hjsafe.backbones.encoding import LatentEncoder
    from sb3_hjsafe.backbones.spec import BackboneSpec


@runtime_checkable
class SafetyCritic(Protocol):
    """A safety value ``Q(z, a)`` over latents ``z`` of raw observations, and the action it deems safest."""

    @property
    def observation_space(self) -> spaces.Space:
        """The raw observation space (channel-first images), as the model was built on."""
        ...

    @property
    def action_space(self) -> spaces.Space:
        """The action space of the environment."""
        ...

    @property
    def latent_encoder(self) -> LatentEncoder | None:
        """The frozen-backbone encoder whose latents the critic reads; ``None`` when it reads raw observations."""
        ...

    @property
    def backbone_spec(self) -> BackboneSpec | None:
        """The identity of the critic's backbone; ``None`` without one."""
        ...

    def encode_batch(self, batch: Any) -> Any:
        """The critic's input for a checked batch of raw observations in :attr:`observation_space`'s layout."""
        ...

    def latent_q_value(self, latents: Any, actions: np.ndarray) -> np.ndarray:
        """``Q(z, a)``, shape ``(B,)``."""
        ...

    def latent_value(self, latents: Any) -> np.ndarray:
        """``V(z) = max_a Q(z, a)``, shape ``(B,)``."""
        ...

    def latent_safe_action(self, latents: Any) -> np.ndarray:
        """``argmax_a Q(z, a)`` in the env's action space, shape ``(B, ...)``."""
        ...


#: What replaces a nominal action the switch rejects: ``"safest"``, ``argmax_a Q(z, a)`` (Algorithm 1); or
#: ``"preferred"`` (Discrete actions, critic mode): of the actions whose own value passes the switch, the one the
#: nominal policy prefers (its ``preferences`` in :meth:`~sb3_hjsafe.shield.SafetyFilter.decide`), the safest
#: where none passes.
FALLBACKS = ("safest", "preferred")

#: the members :func:`check_safety_critic` requires
CRITIC_MEMBERS = (
    "observation_space",
    "action_space",
    "latent_encoder",
    "backbone_spec",
    "encode_batch",
    "latent_q_value",
    "latent_value",
    "latent_safe_action",
)


def check_safety_critic(model: Any) -> SafetyCritic:
    """``model`` if it offers the :class:`SafetyCritic` interface, else a ``TypeError`` naming what it lacks.

    :param model: the safety model a filter was given.
    """
    missing = [name for name in CRITIC_MEMBERS if not hasattr(model, name)]
    if missing:
        raise TypeError(
            f"{type(model).__name__} cannot act as a safety critic: it lacks {missing}. "
            f"Use a trained HJDQN or HJDDPG model (sb3_hjsafe.HJDQN.load(path))."
        )
    return model


def gap_scale(safety_model: Any, mode: str, rescale_gaps: bool) -> float | None:
    """``1 - alpha`` of a critic trained with advantage learning ``alpha`` when ``rescale_gaps``, else ``None``.

    :raises ValueError: ``rescale_gaps`` outside ``critic`` mode (the lookahead compares ``V``, which advantage
        learning leaves as it is) or for a critic trained without advantage learning (nothing to undo).
    """
    if not isinstance(rescale_gaps, bool):
        raise ValueError(f"rescale_gaps must be True or False, got {rescale_gaps!r}")
    if not rescale_gaps:
        return None
    if mode != "critic":
        raise ValueError(f"rescale_gaps=True applies to mode='critic' only (the lookahead compares V); got mode={mode!r}")
    alpha = float(getattr(safety_model, "advantage_learning", 0.0) or 0.0)
    if alpha <= 0.0:
        raise ValueError(
            f"rescale_gaps=True undoes advantage learning, and this {type(safety_model).__name__} was trained without "
            "it (advantage_learning=0): drop rescale_gaps"
        )
    return 1.0 - alpha


def check_fallback(fallback: Any, safety_model: Any, mode: str, backend: str) -> str:
    """``fallback`` if this filter can use it (:data:`FALLBACKS`), else a ``ValueError``.

    ``"preferred"`` ranks the actions of a Discrete space by the critic's value of each (an HJDQN's
    ``latent_q_values``), in critic mode, and runs in torch: the exported graph reads no preferences.
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"unknown fallback {fallback!r}; valid fallbacks: {list(FALLBACKS)}")
    if fallback == "preferred":
        if not isinstance(safety_model.action_space, spaces.Discrete) or not hasattr(safety_model, "latent_q_values"):
            raise ValueError(
                f"fallback='preferred' ranks discrete actions by their values: it needs an HJDQN critic, got "
                f"{type(safety_model).__name__} with {safety_model.action_space}"
            )
        if mode != "critic":
            raise ValueError(f"fallback='preferred' applies to mode='critic' only; got mode={mode!r}")
        if backend != "torch":
            raise ValueError(
                f"fallback='preferred' runs on backend='torch' only (the exported graph reads no preferences); "
                f"got backend={backend!r}"
            )
    return str(fallback)
