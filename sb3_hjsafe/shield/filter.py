"""The switching rule of a latent safety filter (Algorithm 1 of Tabbara et al., 2025), in one place.

Both faces of the shield call :meth:`SafetyFilter.decide`: :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper`
(around an environment) and :class:`~sb3_hjsafe.shield.ShieldedPolicy` (around an agent).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from sb3_hjsafe.common.utils import check_finite_number, observation_batch, select_keys
from sb3_hjsafe.shield.critic import SafetyCritic, check_safety_critic
from sb3_hjsafe.shield.lookahead import Lookahead

#: Switching rules: ``"critic"`` compares ``Q(z, a_nom)`` with ``tau`` (the paper's critic-only mode);
#: ``"lookahead"`` compares ``max_a Q(z_hat, a)`` with ``tau``, ``z_hat`` the world model's prediction of the next
#: latent under ``a_nom`` (the paper's dynamics-lookahead mode).
MODES = ("critic", "lookahead")
#: What ``encoder_dtype`` accepts: the frozen backbone runs in float32, or under ``torch.autocast`` in bfloat16.
ENCODER_DTYPES = ("float32", "bfloat16")


class SafetyFilter:
    """Least-restrictive safety filter: keep the nominal action unless the safety critic says it is unsafe.

    ``critic`` mode (Algorithm 1, critic-only): ``p = Q(z, a_nom)``; if ``p < tau`` the filter returns the safe
    action ``argmax_a Q(z, a)``, else ``a_nom``. A larger ``tau`` intervenes earlier (more conservative).

    ``lookahead`` mode (dynamics lookahead): ``p = max_a Q(z_hat, a)`` with ``z_hat`` the next latent that
    ``world_model`` predicts from the last ``H`` latents and actions and ``a_nom``; the same switch follows. The
    filter then keeps each environment's history: :meth:`reset` (or ``episode_start`` in :meth:`decide`) starts an
    episode with ``H`` copies of its first latent and zero actions, as the paper does, and the action executed is
    appended after every decision. The critic and the world model must share one frozen encoder (checked).

    Each observation is converted once (channel order, checks, batching), encoded once by the critic's
    :class:`~sb3_hjsafe.backbones.encoding.LatentEncoder`, and the critic's ``latent_*`` methods read the latents.

    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> class Critic:  # Q(s, a) = s[0] - a: a one-dimensional toy that reads its observations as they are
    ...     observation_space, action_space = spaces.Box(-10, 10, (1,)), spaces.Discrete(2)
    ...     latent_encoder = backbone_spec = None
    ...     def encode_batch(self, batch): return batch
    ...     def latent_q_value(self, z, actions): return z[:, 0] - actions.reshape(-1)
    ...     def latent_value(self, z): return z[:, 0]
    ...     def latent_safe_action(self, z): return np.zeros(len(z), dtype=int)
    >>> action, info = SafetyFilter(Critic(), tau=0.5).decide(np.array([1.0]), 1)
    >>> int(action), bool(info["intervened"]), float(info["value"])
    (0, True, 0.0)

    :param safety_model: a :class:`~sb3_hjsafe.shield.SafetyCritic` such as a trained HJDQN or HJDDPG.
    :param tau: the switching margin, a finite number (in the critic's units; the paper uses ``tau >= 0``).
    :param mode: the switching rule, one of :data:`MODES`.
    :param world_model: a trained :class:`~sb3_hjsafe.world_model.LatentWorldModel` on the critic's own frozen
        backbone (``lookahead`` mode only).
    :param encoder_dtype: one of :data:`ENCODER_DTYPES`. ``"bfloat16"`` encodes observations under
        ``torch.autocast`` in bfloat16 (the Q head, the world model and the switch stay float32): faster on CPUs
        with native bf16 (avx512_bf16 or AMX; see the latency results in ``docs/results/``), much slower where
        bf16 is emulated, and ``Q`` moves by a few percent of its spread across states, which can flip decisions
        that close to ``tau``. Models without a frozen backbone are unaffected.
    """

    def __init__(
        self,
        safety_model: SafetyCritic,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any | None = None,
        encoder_dtype: str = "float32",
        critic_keys: str | Sequence[str] | None = None,
    ) -> None:
        self.safety_model = check_safety_critic(safety_model)
        self.critic_keys = critic_keys
        if mode not in MODES:
            raise ValueError(f"unknown shield mode {mode!r}; valid modes: {list(MODES)}")
        if encoder_dtype not in ENCODER_DTYPES:
            raise ValueError(f"unknown encoder_dtype {encoder_dtype!r}; valid dtypes: {list(ENCODER_DTYPES)}")
        if world_model is not None and mode != "lookahead":
            raise ValueError(f"a world model is used by mode='lookahead' only; got mode={mode!r}")
        self.encoder_dtype = encoder_dtype
        self.tau = check_finite_number("tau", tau)
        self.mode = mode
        self.lookahead = Lookahead(safety_model, world_model) if mode == "lookahead" else None

    def reset(self) -> None:
        """Forget the lookahead history (a new episode starts in every environment)."""
        if self.lookahead is not None:
            self.lookahead.reset()

    def decide(
        self, observation: Any, nominal_action: Any, episode_start: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter one nominal action (or a batch) for one raw observation (or a batch).

        :param observation: a raw observation (or batch), as the environment returns it.
        :param nominal_action: the action (or batch) the nominal policy proposes.
        :param episode_start: which environments start an episode with this observation (``lookahead`` mode
            resets their history); ``None``: as after :meth:`reset`, only the first call starts episodes.

        :return: the action to execute and ``{"intervened", "value", "nominal_action"}`` (scalars for a single
            observation, arrays for a batch).
        """
        critic = self.safety_model
        observation = select_keys(observation, self.critic_keys, "the critic")
        batch, vectorized = observation_batch(observation, critic.observation_space)
        n = len(next(iter(batch.values()))) if isinstance(batch, dict) else len(batch)
        nominal = np.asarray(nominal_action)
        nominal_batch = nominal if vectorized else nominal.reshape(1, *nominal.shape)
        if len(nominal_batch) != n:
            raise ValueError(f"got {len(nominal_batch)} nominal action(s) for {n} observation(s)")

        with self._encoder_autocast():
            latents = critic.encode_batch(batch)  # the frozen backbone, if any, runs here and only here
        if self.lookahead is None:
            value = critic.latent_q_value(latents, nominal_batch)
        else:
            value = self.lookahead.predicted_value(latents, nominal_batch, episode_start)
        intervened = value < self.tau
        action = nominal_batch.copy()
        if intervened.any():
            safe = np.asarray(critic.latent_safe_action(latents)).reshape(nominal_batch.shape).astype(nominal_batch.dtype)
            action[intervened] = safe[intervened]
        if self.lookahead is not None:
            self.lookahead.record(action)
        if vectorized:
            return action, {"intervened": intervened, "value": value, "nominal_action": nominal_batch}
        return action[0], {"intervened": bool(intervened[0]), "value": float(value[0]), "nominal_action": nominal_batch[0]}

    def _encoder_autocast(self) -> contextlib.AbstractContextManager:
        if self.encoder_dtype == "float32":
            return contextlib.nullcontext()
        device = torch.device(getattr(self.safety_model, "device", "cpu"))
        return torch.autocast(device.type, dtype=torch.bfloat16)
