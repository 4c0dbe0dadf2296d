"""The switching rule of a latent safety filter (Algorithm 1 of Tabbara et al., 2025), in one place.

Both faces of the shield call :meth:`SafetyFilter.decide`: :class:`~sb3_hjsafe.wrappers.SafetyShieldWrapper`
(around an environment) and :class:`~sb3_hjsafe.wrappers.ShieldedPolicy` (around an agent).
"""

from __future__ import annotations

import contextlib
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.preprocessing import maybe_transpose
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_hjsafe.common.utils import check_finite_number, check_observation
from sb3_hjsafe.data.dataset import action_to_vector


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
    :param world_model: a trained :class:`~sb3_hjsafe.world_model.LatentWorldModel` on the critic's own frozen
        backbone (``lookahead`` mode only).
    :param encoder_dtype: one of :data:`ENCODER_DTYPES`. ``"bfloat16"`` encodes observations under
        ``torch.autocast`` in bfloat16 (the Q head, the world model and the switch stay float32): on CPUs with
        avx512_bf16 a decision of a ViT-S/14, ViT-B/16 or ResNet-50 filter takes 0.5-0.75 of the float32 time
        (``benchmarks/bench_latency.py``; small CNNs and EfficientNet-Lite0 gain little or nothing), and ``Q``
        moves by a few percent of its spread across states, which can flip decisions that close to ``tau``.
        Models without a frozen backbone are unaffected.
    """

    def __init__(
        self,
        safety_model: SafetyCritic,
        tau: float = 0.0,
        mode: str = "critic",
        world_model: Any | None = None,
        encoder_dtype: str = "float32",
    ) -> None:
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
        if encoder_dtype not in ENCODER_DTYPES:
            raise ValueError(f"unknown encoder_dtype {encoder_dtype!r}; valid dtypes: {list(ENCODER_DTYPES)}")
        self.encoder_dtype = encoder_dtype
        self.safety_model = safety_model
        self.tau = check_finite_number("tau", tau)
        self.mode = mode
        self.lookahead = Lookahead(safety_model, world_model) if mode == "lookahead" else None
        if world_model is not None and self.lookahead is None:
            raise ValueError(f"a world model is used by mode='lookahead' only; got mode={mode!r}")

    def reset(self) -> None:
        """Forget the lookahead history (a new episode starts in every environment)."""
        if self.lookahead is not None:
            self.lookahead.reset()

    def decide(
        self, observation: Any, nominal_action: Any, episode_start: np.ndarray | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Filter one nominal action (or a batch) for one observation (or a batch).

        :param observation: a raw observation (or batch), as the environment returns it.
        :param nominal_action: the action (or batch) the nominal policy proposes.
        :param episode_start: which environments start an episode with this observation (``lookahead`` mode
            resets their history); ``None``: as after :meth:`reset`, only the first call starts episodes.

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
            with self._encoder_autocast():
                batch = encode(batch)
        if self.lookahead is None:
            value = self.safety_model.q_value(batch, nominal_batch)
        else:
            value = self.lookahead.predicted_value(batch, nominal_batch, episode_start)
        intervened = value < self.tau
        action = nominal_batch.copy()
        if intervened.any():
            safe = np.asarray(self.safety_model.safe_action(batch)).reshape(nominal_batch.shape).astype(nominal_batch.dtype)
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


class Lookahead:
    """The world-model side of the ``lookahead`` switching rule: per-environment latent and action histories.

    :param safety_model: the HJ critic, with a frozen registry backbone (its latents are what the world model reads).
    :param world_model: a :class:`~sb3_hjsafe.world_model.LatentWorldModel` trained on that same backbone.
    """

    def __init__(self, safety_model: SafetyCritic, world_model: Any) -> None:
        if world_model is None:
            raise ValueError("mode='lookahead' needs world_model=<a trained LatentWorldModel on the critic's backbone>")
        spec = getattr(safety_model, "backbone_spec", None)
        if spec is None or getattr(safety_model, "latent_observation_space", None) is None:
            raise ValueError(
                "mode='lookahead' needs a safety critic on a frozen registry backbone (HJDQN(..., backbone=<name>)), "
                "whose latents the world model predicts; this critic has no frozen backbone"
            )
        world_model.check_backbone(spec)
        if world_model.config.frameskip != 1:
            raise ValueError(
                f"mode='lookahead' predicts one environment step ahead: it needs a world model trained with "
                f"frameskip=1, got frameskip={world_model.config.frameskip}"
            )
        self.model, self.world_model = safety_model, world_model
        self.action_space = safety_model.action_space  # type: ignore[attr-defined]
        latent_space = safety_model.latent_observation_space  # type: ignore[attr-defined]
        self.image_key = getattr(safety_model, "_image_key", "image")
        self.tokens_space = latent_space.spaces[self.image_key] if isinstance(latent_space, spaces.Dict) else latent_space
        self.z_history: torch.Tensor | None = None
        self.action_history: torch.Tensor | None = None

    def reset(self) -> None:
        self.z_history = self.action_history = None

    def _latents(self, batch: Any) -> torch.Tensor:
        """World-model latents of the critic's latents (the backbone ran once, in the critic's encoder)."""
        tokens = batch[self.image_key] if isinstance(batch, dict) else batch
        proprio = batch.get("proprio") if isinstance(batch, dict) and self.world_model.proprio_size else None
        with torch.no_grad():
            visual = torch.as_tensor(np.asarray(tokens, dtype=np.float32), device=self.world_model.device)
            return self.world_model.latent(visual, proprio)

    def predicted_value(self, batch: Any, nominal: np.ndarray, episode_start: np.ndarray | None) -> np.ndarray:
        """``max_a Q(z_hat, a)``, with ``z_hat`` predicted under the nominal action; shape ``(B,)``."""
        z = self._latents(batch)
        if self.z_history is None or self.action_history is None or len(self.z_history) != len(z):
            self.z_history, self.action_history = self.world_model.initial_history(z)
        else:
            self.z_history = torch.cat([self.z_history[:, 1:], z[:, None]], dim=1)
            self.action_history = torch.cat([self.action_history[:, 1:], torch.zeros_like(self.action_history[:, :1])], 1)
            if episode_start is not None:
                starts = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(-1))
                if starts.any():
                    fresh_z, fresh_actions = self.world_model.initial_history(z[starts])
                    self.z_history[starts], self.action_history[starts] = fresh_z, fresh_actions
        self.action_history[:, -1] = self._vectors(nominal)
        with torch.no_grad():
            predicted = self.world_model.next_visual_tokens(self.z_history, self.action_history)
        latent = predicted.cpu().numpy().astype(self.tokens_space.dtype)
        # Proprioception is not predicted in the critic's space: the current one stands in for the next.
        observation = {**batch, self.image_key: latent} if isinstance(batch, dict) else latent
        return self.model.value(observation)

    def record(self, executed: np.ndarray) -> None:
        """The action actually executed becomes the newest action of the history."""
        assert self.action_history is not None  # set by predicted_value in the same decision
        self.action_history[:, -1] = self._vectors(executed)

    def _vectors(self, actions: np.ndarray) -> torch.Tensor:
        assert self.action_history is not None
        vectors = torch.as_tensor(action_to_vector(actions, self.action_space))
        return vectors.reshape(len(self.action_history), -1).to(self.action_history.device)
