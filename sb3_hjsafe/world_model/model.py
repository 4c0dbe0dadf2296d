"""The DINO-WM-style latent world model: a registry backbone, action/proprio encoders, a ViT predictor, a decoder.

A frame's latent ``z`` is the backbone's visual tokens ``(T, D)`` with the proprioception embedding tiled onto
every token, ``(T, D + P_e)``. The predictor takes the latents of the last ``H`` frames with their actions
(embedded and tiled the same way) and predicts the next frame's latent. The visual part of a prediction is in the
backbone's own token space, which is what an HJ critic trained on the same frozen backbone consumes
(:meth:`LatentWorldModel.next_visual_tokens`).

The start of an episode is ``H`` copies of its first frame with zero actions (:meth:`~LatentWorldModel.initial_history`).

A saved model is a folder: ``config.json`` (the config, the backbone spec, the data layout, package versions),
``model.safetensors`` (predictor, encoders, decoder, standardisation statistics) and ``encoder.safetensors``
(the backbone's weights, with their checksum; for WM-R this is the trained encoder, which
``make_backbone("wmr", weights=folder)`` loads).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sb3_hjsafe.backbones import Backbone, make_backbone
from sb3_hjsafe.backbones.encoding import ENCODE_BATCH
from sb3_hjsafe.backbones.spec import BackboneSpec
from sb3_hjsafe.backbones.weights import load_state_strict
from sb3_hjsafe.backbones.wmr import ENCODER_FILE, read_encoder_file, write_encoder_file
from sb3_hjsafe.common.utils import atomic_path, package_versions, replace_folder, write_json_atomic
from sb3_hjsafe.world_model.config import WorldModelConfig, make_config
from sb3_hjsafe.world_model.decoder import TokenDecoder
from sb3_hjsafe.world_model.encoders import VectorEncoder
from sb3_hjsafe.world_model.predictor import ViTPredictor

FORMAT = "sb3_hjsafe.world_model"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
#: the spec fields that identify an encoder the world model's latents must come from (the checksum besides)
IDENTITY = ("name", "size", "image_size")


def _as_tensor(x: Any, name: str) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor or a numpy array, got {type(x).__name__}")
    return x


def backbone_from_config(config: WorldModelConfig) -> tuple[Backbone, dict[str, Any]]:
    """Build the backbone a config names, and the ``make_backbone`` arguments that built it.

    :param config: the world-model config.
    :return: ``(backbone, kwargs)``.
    """
    kwargs: dict[str, Any] = {"size": config.backbone_size, "image_size": config.image_size, **config.backbone_kwargs}
    if config.backbone_weights is not None:
        kwargs["weights"] = config.backbone_weights
    module = make_backbone(config.backbone, **kwargs)
    if not isinstance(module, Backbone):  # every registry builder returns one; a custom registration may not
        raise TypeError(f"backbone {config.backbone!r} built a {type(module).__name__}, not a sb3_hjsafe.backbones.Backbone")
    if module.embed_dim is None:
        raise ValueError(f"backbone {config.backbone!r} does not know its embedding size (embed_dim=None)")
    return module, kwargs


class LatentWorldModel(nn.Module):
    """A latent world model after DINO-WM (Zhou et al., 2024), on any registry backbone.

    :param backbone: the visual encoder; frozen unless ``config.trains_encoder`` (WM-R).
    :param config: the world-model config.
    :param image_shape: ``(h, w)`` of the dataset's images (what the decoder reconstructs).
    :param proprio_size: size ``P`` of the proprioception vector (0: none).
    :param action_size: size of one step's action vector (``frameskip`` x the action vector; one-hot for Discrete).
    :param backbone_kwargs: the ``make_backbone`` arguments that built ``backbone`` (recorded in its spec).
    :param backbone_spec: the spec of ``backbone`` (when loading); otherwise made from ``backbone_kwargs``.
    :param env_id: id of the environment the data came from.
    """

    def __init__(
        self,
        backbone: Backbone,
        config: WorldModelConfig,
        *,
        image_shape: tuple[int, int],
        proprio_size: int,
        action_size: int,
        backbone_kwargs: Mapping[str, Any] | None = None,
        backbone_spec: Mapping[str, Any] | None = None,
        env_id: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(backbone, Backbone):
            raise TypeError(f"backbone must be a sb3_hjsafe.backbones.Backbone, got {type(backbone).__name__}")
        if backbone.embed_dim is None:
            raise ValueError(f"backbone {backbone.cfg.name} does not know its embedding size (embed_dim=None)")
        if action_size < 1:
            raise ValueError(f"action_size must be >= 1, got {action_size}")
        self.config = config
        self.trains_encoder = config.trains_encoder
        self.backbone = backbone
        if not self.trains_encoder:
            backbone.requires_grad_(False).eval()
        self.history, self.n_tokens, self.embed_dim = config.history, backbone.n_tokens(), backbone.embed_dim
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.proprio_size, self.action_size, self.env_id = int(proprio_size), int(action_size), env_id
        self.proprio_embed_dim = config.proprio_embed_dim if proprio_size else 0
        self.proprio_encoder = (
            VectorEncoder(proprio_size, config.proprio_embed_dim, config.embed_hidden) if self.proprio_embed_dim else None
        )
        self.action_encoder = VectorEncoder(action_size, config.action_embed_dim, config.embed_hidden)
        self.latent_dim = self.embed_dim + self.proprio_embed_dim
        self.predictor = ViTPredictor(
            config.history,
            self.n_tokens,
            self.latent_dim,
            config.action_embed_dim,
            config.depth,
            config.heads,
            config.dim_head,
            config.mlp_dim,
            config.dropout,
        )
        self.decoder = TokenDecoder(self.n_tokens, self.embed_dim, self.image_shape, config.decoder_width)
        if backbone_spec is None:
            weights = "trained end to end with this world model" if self.trains_encoder else None
            backbone_spec = BackboneSpec.of(backbone, backbone_kwargs, self.trains_encoder, weights)
        self._backbone_spec = BackboneSpec.from_dict(backbone_spec)

    # ------------------------------------------------------------------ identity of the encoder
    @property
    def backbone_spec(self) -> BackboneSpec:
        """The spec of the backbone (registry name, size, image size, builder options, weights, checksum)."""
        if self.trains_encoder:  # its weights change while it trains
            self._backbone_spec = self._backbone_spec.with_weights_of(self.backbone)
        return self._backbone_spec

    def check_backbone(self, backbone: str | Backbone | Mapping[str, Any]) -> None:
        """Refuse an encoder other than this model's: an HJ critic must read the tokens the predictor predicts.

        :param backbone: a registry name, a backbone module, or a backbone spec (an HJ model's ``backbone_spec``).
        """
        spec = self.backbone_spec
        if isinstance(backbone, str):
            if backbone != spec.name:
                raise ValueError(f"this world model was trained on a {spec.describe()}, not on backbone {backbone!r}")
            return
        if isinstance(backbone, Backbone):
            other: Mapping[str, Any] = BackboneSpec.of(backbone)
        elif isinstance(backbone, Mapping):
            other = backbone
        else:
            raise TypeError(f"backbone must be a name, a Backbone module or a spec, got {type(backbone).__name__}")
        clashes = spec.differences(other, weights=True, fields=IDENTITY)
        if clashes:
            raise ValueError(
                f"this world model was trained on a {spec.describe()}; the encoder given differs "
                f"(world model vs given: {', '.join(clashes)}). The world model, the HJ critic and the shield must "
                "share one encoder"
            )

    # ------------------------------------------------------------------ encoding
    def train(self, mode: bool = True) -> LatentWorldModel:
        """Set training mode, keeping a frozen backbone in eval mode (no dropout, no BatchNorm statistics updates).

        :param mode: training (``True``) or evaluation mode.
        """
        super().train(mode)
        if not self.trains_encoder:
            self.backbone.eval()
        return self

    @property
    def device(self) -> torch.device:
        """Device of the model's parameters."""
        return self.predictor.pos_embed.device

    def _channels_first(self, pixels: torch.Tensor) -> tuple[torch.Tensor, tuple[int, ...]]:
        if pixels.ndim >= 4 and pixels.shape[-1] == 3:
            lead, images = pixels.shape[:-3], pixels.flatten(0, -4).permute(0, 3, 1, 2)
        elif pixels.ndim >= 4 and pixels.shape[-3] == 3:
            lead, images = pixels.shape[:-3], pixels.flatten(0, -4)
        else:
            raise ValueError(
                f"pixels must be images (..., h, w, 3) or (..., 3, h, w) with a batch dimension, got {tuple(pixels.shape)}"
            )
        return images, tuple(lead)

    def encode_visual(self, pixels: torch.Tensor | np.ndarray) -> torch.Tensor:
        """The backbone's tokens of images.

        :param pixels: uint8 images ``(..., h, w, 3)`` (as environments and datasets give them) or ``(..., 3, h, w)``.
        :return: tokens ``(..., T, D)``; differentiable only when the encoder is trained (WM-R).
        """
        images, lead = self._channels_first(_as_tensor(pixels, "pixels").to(self.device))
        with torch.set_grad_enabled(self.trains_encoder and torch.is_grad_enabled()):
            tokens = torch.cat([self.backbone(images[i : i + ENCODE_BATCH]) for i in range(0, len(images), ENCODE_BATCH)])
        return tokens.float().view(*lead, self.n_tokens, self.embed_dim)

    def latent(self, visual: torch.Tensor, proprio: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Latents from visual tokens and proprioception: the proprioception embedding tiled onto every token.

        :param visual: tokens ``(..., T, D)``.
        :param proprio: proprioception ``(..., P)`` (required when the model has it, refused otherwise).
        :return: latents ``(..., T, D + P_e)``.
        """
        if visual.shape[-2:] != (self.n_tokens, self.embed_dim):
            raise ValueError(f"visual tokens must end in ({self.n_tokens}, {self.embed_dim}), got {tuple(visual.shape)}")
        if self.proprio_encoder is None:
            if proprio is not None and proprio.shape[-1] != 0:
                raise ValueError("this world model was trained without proprioception: pass proprio=None")
            return visual.float()
        if proprio is None:
            raise ValueError(f"this world model needs proprioception ({self.proprio_size} values per frame)")
        proprio = _as_tensor(proprio, "proprio").to(self.device)
        expected = (*visual.shape[:-2], self.proprio_size)
        if proprio.shape != expected:
            raise ValueError(f"proprio must have shape {expected} to match the images, got {tuple(proprio.shape)}")
        embedding = self.proprio_encoder(proprio)[..., None, :].expand(*visual.shape[:-1], self.proprio_embed_dim)
        return torch.cat([visual.float(), embedding], dim=-1)

    def proprio_of(self, proprio: torch.Tensor | None) -> torch.Tensor | None:
        """The proprioception this model reads from a dataset's: ``None`` for a model trained on images alone."""
        return proprio if self.proprio_encoder is not None else None

    def encode(self, pixels: torch.Tensor | np.ndarray, proprio: torch.Tensor | np.ndarray | None = None) -> torch.Tensor:
        """Latents of observations.

        :param pixels: uint8 images ``(..., h, w, 3)`` or ``(..., 3, h, w)``.
        :param proprio: proprioception ``(..., P)`` when the model has it.
        :return: latents ``(..., T, D + P_e)``.
        """
        return self.latent(self.encode_visual(pixels), proprio)

    def visual_tokens(self, z: torch.Tensor) -> torch.Tensor:
        """The visual part of latents: tokens in the backbone's own space ``(..., T, D)``.

        :param z: latents ``(..., T, D + P_e)``.
        """
        return z[..., : self.embed_dim]

    # ------------------------------------------------------------------ dynamics
    def _check_latents(self, z: torch.Tensor, frames: int | None, name: str) -> None:
        if not isinstance(z, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of latents, got {type(z).__name__}")
        if z.ndim != 4 or z.shape[2:] != (self.n_tokens, self.latent_dim):
            raise ValueError(
                f"{name} must have shape (B, H={self.history}, T={self.n_tokens}, {self.latent_dim}), got {tuple(z.shape)}"
            )
        if frames is not None and z.shape[1] != frames:
            raise ValueError(
                f"{name} holds {z.shape[1]} frames, but this world model has history length H={self.history}; at the "
                "start of an episode use initial_history() (H copies of the first frame, zero actions)"
            )

    def _check_actions(self, actions: torch.Tensor, batch: int, steps: int | None, name: str) -> None:
        if not isinstance(actions, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of action vectors, got {type(actions).__name__}")
        if actions.ndim != 3 or actions.shape[0] != batch:
            raise ValueError(f"{name} must have shape (B={batch}, steps, {self.action_size}), got {tuple(actions.shape)}")
        if actions.shape[2] != self.action_size:
            raise ValueError(
                f"{name} has action vectors of size {actions.shape[2]}, expected {self.action_size} "
                f"(frameskip {self.config.frameskip} x the env's action vector; Discrete actions are one-hot)"
            )
        if steps is not None and actions.shape[1] != steps:
            raise ValueError(f"{name} holds {actions.shape[1]} actions, expected {steps} (history length H={self.history})")

    def predict_sequence(self, z_history: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """Teacher forcing: the prediction of frame ``i + 1`` at every frame ``i`` of the history.

        :param z_history: latents of the last ``H`` frames ``(B, H, T, D + P_e)``.
        :param action_history: the action taken at each of those frames ``(B, H, A)``.
        :return: predicted latents ``(B, H, T, D + P_e)``; the last is the next frame's.
        """
        self._check_latents(z_history, self.history, "z_history")
        self._check_actions(action_history, z_history.shape[0], self.history, "action_history")
        return self.predictor(z_history, self.action_encoder(action_history.to(self.device)))

    def predict(self, z_history: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """The next frame's latent.

        :param z_history: latents of the last ``H`` frames ``(B, H, T, D + P_e)``, the newest last.
        :param action_history: the action taken at each of those frames ``(B, H, A)``: the last is the action
            whose outcome is predicted.
        :return: the predicted latent ``(B, T, D + P_e)``.
        """
        return self.predict_sequence(z_history, action_history)[:, -1]

    def next_visual_tokens(self, z_history: torch.Tensor, action_history: torch.Tensor) -> torch.Tensor:
        """The predicted next frame's visual tokens, in the backbone's own token space ``(B, T, D)``.

        This is what a shield's HJ critic (trained on the same frozen backbone) evaluates in dynamics-lookahead mode.

        :param z_history: latents of the last ``H`` frames ``(B, H, T, D + P_e)``.
        :param action_history: their actions ``(B, H, A)``, the last being the candidate action.
        """
        return self.visual_tokens(self.predict(z_history, action_history))

    def rollout(self, z_history: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Open-loop prediction of ``k`` frames, each prediction fed back as the newest frame of the history.

        :param z_history: latents of the last ``H`` frames ``(B, H, T, D + P_e)``.
        :param actions: ``(B, H + k - 1, A)``: the actions of the history's frames, then those of the next ``k - 1``.
        :return: predicted latents ``(B, k, T, D + P_e)`` of the ``k`` frames after the history.
        """
        self._check_latents(z_history, self.history, "z_history")
        self._check_actions(actions, z_history.shape[0], None, "actions")
        steps = actions.shape[1] - self.history + 1
        if steps < 1:
            raise ValueError(
                f"actions must hold at least H={self.history} steps (H + k - 1 for k steps), got {actions.shape[1]}"
            )
        predictions, history = [], z_history
        for step in range(steps):
            z_next = self.predict(history, actions[:, step : step + self.history])
            predictions.append(z_next)
            history = torch.cat([history[:, 1:], z_next[:, None]], dim=1)
        return torch.stack(predictions, dim=1)

    def initial_history(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The history at the start of an episode: ``H`` copies of the first frame's latent, zero actions.

        Set ``action_history[:, -1]`` to the action about to be taken before predicting; after each step, drop the
        oldest frame and action and append the new ones.

        :param z: latents of the first frames ``(B, T, D + P_e)``.
        :return: ``(z_history (B, H, T, D + P_e), action_history (B, H, A))``.
        """
        if z.ndim != 3 or z.shape[1:] != (self.n_tokens, self.latent_dim):
            raise ValueError(f"z must have shape (B, {self.n_tokens}, {self.latent_dim}), got {tuple(z.shape)}")
        z_history = z[:, None].expand(z.shape[0], self.history, *z.shape[1:]).clone()
        return z_history, torch.zeros(z.shape[0], self.history, self.action_size, device=z.device)

    # ------------------------------------------------------------------ decoding
    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """Images decoded from latents (or from visual tokens), for visualisation.

        :param z: latents ``(..., T, D + P_e)`` or visual tokens ``(..., T, D)``.
        :return: uint8 images ``(..., h, w, 3)``.
        """
        if z.shape[-1] not in (self.latent_dim, self.embed_dim) or z.shape[-2] != self.n_tokens:
            raise ValueError(f"z must end in ({self.n_tokens}, {self.latent_dim}) or ({self.n_tokens}, {self.embed_dim})")
        visual = self.visual_tokens(z)
        with torch.no_grad():
            images = self.decoder(visual.reshape(-1, self.n_tokens, self.embed_dim))
        pixels = (images * 255.0).round().to(torch.uint8).permute(0, 2, 3, 1)
        return pixels.reshape(*visual.shape[:-2], *self.image_shape, 3)

    # ------------------------------------------------------------------ saving and loading
    def _description(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": 1,
            "config": self.config.to_dict(),
            "backbone": self.backbone_spec.to_dict(),
            "image_shape": list(self.image_shape),
            "proprio_size": self.proprio_size,
            "action_size": self.action_size,
            "n_tokens": self.n_tokens,
            "embed_dim": self.embed_dim,
            "env_id": self.env_id,
            "versions": package_versions(),
        }

    def head_state_dict(self) -> dict[str, torch.Tensor]:
        """The state of everything but the backbone (predictor, encoders, decoder, statistics)."""
        return {key: value for key, value in self.state_dict().items() if not key.startswith("backbone.")}

    def export_encoder(self, path: str | os.PathLike) -> Path:
        """Write the backbone's weights as an encoder file (for WM-R: ``make_backbone("wmr", weights=path)``).

        :param path: the ``.safetensors`` file to write.
        :return: the path.
        """
        return write_encoder_file(self.backbone, path, self.backbone_spec)

    def save(self, path: str | os.PathLike) -> Path:
        """Save the model as a folder (see the module docstring), replacing a saved model there as one step.

        :param path: the folder.
        :return: the folder.
        """
        from safetensors.torch import save_file

        path = Path(path)
        if path.exists() and not (path / CONFIG_FILE).is_file() and any(path.iterdir()):
            raise ValueError(f"{path} exists and is not a saved world model: refusing to replace it")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)  # mkdtemp makes the folder private; a saved model is an ordinary folder
        try:
            self.export_encoder(tmp / ENCODER_FILE)
            state = {key: value.detach().cpu().contiguous() for key, value in self.head_state_dict().items()}
            with atomic_path(tmp / WEIGHTS_FILE) as weights:
                save_file(state, str(weights))
            write_json_atomic(tmp / CONFIG_FILE, self._description())
            replace_folder(tmp, path)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        return path

    @classmethod
    def load(
        cls, path: str | os.PathLike, *, backbone: str | Backbone | Mapping[str, Any] | None = None, device: str = "cpu"
    ) -> LatentWorldModel:
        """Load a saved model; the backbone is rebuilt from its spec and the saved weights, with no download.

        :param path: the folder written by :meth:`save`.
        :param backbone: the encoder the model must have been trained on (name, module or spec); another is refused.
        :param device: device to load it on.
        :return: the model, in eval mode.
        """
        from safetensors.torch import load_file

        path = Path(path)
        info = read_description(path)
        spec = BackboneSpec.from_dict(info["backbone"])
        module = spec.build()
        state, _ = read_encoder_file(path / ENCODER_FILE)
        load_state_strict(module, state, f"the backbone {spec.describe()}")
        spec.verify(module, str(path / ENCODER_FILE))
        model = cls(
            module,
            make_config(info["config"]),
            image_shape=tuple(info["image_shape"]),
            proprio_size=info["proprio_size"],
            action_size=info["action_size"],
            backbone_spec=spec,
            env_id=info.get("env_id"),
        )
        try:
            weights = load_file(str(path / WEIGHTS_FILE))
        except Exception as error:  # safetensors raises its own error type for bad headers and short files
            raise ValueError(
                f"{path / WEIGHTS_FILE} is not a readable safetensors file (corrupt or truncated?): {error}"
            ) from error
        # The backbone's tensors are already in place: complete the saved state with them and load strictly.
        full = {**weights, **{f"backbone.{key}": value for key, value in module.state_dict().items()}}
        load_state_strict(model, full, f"the world model saved in {path}")
        if backbone is not None:
            model.check_backbone(backbone)
        return model.to(device).eval()


def read_description(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a saved world model, checked.

    :param path: the model's folder.
    """
    file = Path(path) / CONFIG_FILE
    if not file.is_file():
        raise FileNotFoundError(f"{path} is not a saved world model: it has no {CONFIG_FILE}")
    try:
        info = json.loads(file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{file} is not valid JSON (corrupt or truncated?): {error}") from error
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise ValueError(
            f"{file} does not describe a world model (format {info.get('format') if isinstance(info, dict) else info!r})"
        )
    return info
