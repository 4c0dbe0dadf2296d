"""The world-model side of the ``lookahead`` switching rule: per-environment latent and action histories."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from sb3_hjsafe.common.actions import action_to_vector
from sb3_hjsafe.shield.critic import SafetyCritic


class Lookahead:
    """Predicts the next latent under the nominal action and values it with the critic.

    :param safety_model: the HJ critic, with a frozen registry backbone (its latents are what the world model reads).
    :param world_model: a :class:`~sb3_hjsafe.world_model.LatentWorldModel` trained on that same backbone.
    """

    def __init__(self, safety_model: SafetyCritic, world_model: Any) -> None:
        if world_model is None:
            raise ValueError("mode='lookahead' needs world_model=<a trained LatentWorldModel on the critic's backbone>")
        encoder, spec = safety_model.latent_encoder, safety_model.backbone_spec
        if encoder is None or spec is None:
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
        if bool(world_model.proprio_size) and not encoder.has_proprio:
            raise ValueError(
                f"the world model reads proprioception of size {world_model.proprio_size}, but the critic's observations "
                f"hold none under {encoder.proprio_key!r}"
            )
        self.model, self.world_model, self.encoder = safety_model, world_model, encoder
        self.action_space = safety_model.action_space
        self.z_history: torch.Tensor | None = None
        self.action_history: torch.Tensor | None = None

    def reset(self) -> None:
        self.z_history = self.action_history = None

    def _world_latents(self, latents: Any) -> torch.Tensor:
        """World-model latents of the critic's latents (the backbone ran once, in the critic's encoder)."""
        proprio = self.encoder.proprio(latents) if self.world_model.proprio_size else None
        with torch.no_grad():
            tokens = np.asarray(self.encoder.images(latents), dtype=np.float32)
            visual = torch.as_tensor(tokens, device=self.world_model.device)
            return self.world_model.latent(visual, proprio)

    def predicted_value(self, latents: Any, nominal: np.ndarray, episode_start: np.ndarray | None) -> np.ndarray:
        """``max_a Q(z_hat, a)``, with ``z_hat`` predicted under the nominal action; shape ``(B,)``.

        :param latents: the critic's latents of the current observations (from its ``encode_batch``).
        :param nominal: the nominal actions, one per observation.
        :param episode_start: which environments start an episode now (their history restarts).
        """
        z = self._world_latents(latents)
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
        tokens = predicted.cpu().numpy().astype(self.encoder.latent_dtype)
        # Proprioception is not predicted in the critic's space: the current one stands in for the next.
        return self.model.latent_value(self.encoder.with_tokens(latents, tokens))

    def record(self, executed: np.ndarray) -> None:
        """The action actually executed becomes the newest action of the history."""
        if self.action_history is None:
            raise RuntimeError("Lookahead.record() follows predicted_value() in the same decision")
        self.action_history[:, -1] = self._vectors(executed)

    def _vectors(self, actions: np.ndarray) -> torch.Tensor:
        assert self.action_history is not None  # set by predicted_value before any use
        vectors = torch.as_tensor(action_to_vector(actions, self.action_space))
        return vectors.reshape(len(self.action_history), -1).to(self.action_history.device)
